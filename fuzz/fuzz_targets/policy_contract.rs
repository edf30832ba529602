//! The ONNX contract reader: `policy::read_contract` (the protobuf parse of a policy
//! file and its `metadata_props` read as the contract) on any bytes, and the comparison
//! of whatever it accepts with the robot's contract. Neither may panic.
#![no_main]

use std::path::Path;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use marta_config::RobotConfig;
use marta_runtime::contract::Contract;

/// The shipped robot and its contract at 100 Hz (loaded once).
fn robot() -> &'static (RobotConfig, Contract) {
    static C: OnceLock<(RobotConfig, Contract)> = OnceLock::new();
    C.get_or_init(|| {
        let cfg = marta_config::load(marta_config::default_config_path()).expect("the shipped config loads");
        let c = Contract::for_robot(&cfg, 0.01, "", 0.0, &cfg.neutral_pose());
        (cfg, c)
    })
}

fuzz_target!(|data: &[u8]| {
    match marta_runtime::policy::read_contract(Path::new("fuzz.onnx"), data) {
        Ok(c) => {
            let (cfg, expected) = robot();
            let _ = c.differences(expected);
            // What `marta run` compares a file with: the robot's contract with the file's
            // clip and start pose.
            let _ = Contract::for_policy_file(cfg, 0.01, &c).differences(&c);
            let _ = c.to_metadata();
        }
        Err(e) => {
            let _ = e.to_string();
        }
    }
});
