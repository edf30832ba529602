//! The robot configuration loader: `marta_config::load_str` on any text (anchored at the
//! shipped `marta.toml`, so its URDF resolves). It may refuse; it may not panic, and what
//! it accepts must be a robot the runtime can trust: finite limits with min < max, a
//! finite neutral pose inside them, positive bauds, and a fingerprint.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = marta_config::default_config_path();
    match marta_config::load_str(text, &path) {
        Ok(cfg) => {
            let neutral = cfg.neutral_pose();
            for (j, joint) in cfg.joints.iter().enumerate() {
                assert!(
                    joint.min_rad.is_finite() && joint.max_rad.is_finite() && joint.min_rad < joint.max_rad,
                    "accepted joint {} limits [{}, {}]",
                    joint.name,
                    joint.min_rad,
                    joint.max_rad
                );
                assert!(
                    neutral[j] >= joint.min_rad && neutral[j] <= joint.max_rad,
                    "accepted joint {} neutral {} outside [{}, {}]",
                    joint.name,
                    neutral[j],
                    joint.min_rad,
                    joint.max_rad
                );
            }
            for b in &cfg.buses {
                assert!(b.baud > 0, "accepted bus {} at 0 baud", b.name);
            }
            let _ = cfg.fingerprint();
        }
        Err(e) => {
            let _ = e.to_string();
        }
    }
});
