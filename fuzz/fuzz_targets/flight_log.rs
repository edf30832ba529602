//! The flight-log reader: `recorder::parse_log` on any bytes (a log cut, flipped or made
//! up). It may refuse or report damage; it may not panic, and what it reads back must be
//! consistent: no more records than the bytes can hold, a header naming every joint.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use marta_runtime::recorder::parse_log;

fuzz_target!(|data: &[u8]| {
    match parse_log(data, Path::new("fuzz.log")) {
        Ok(log) => {
            // Each record costs at least its 2-byte length and a few postcard bytes.
            assert!(log.records.len() <= data.len() / 2, "{} records from {} bytes", log.records.len(), data.len());
            assert_eq!(log.header.joints.len(), marta_config::JOINT_COUNT, "accepted header {:?}", log.header.joints);
            let _ = log.damage();
        }
        Err(e) => {
            let _ = e.to_string();
        }
    }
});
