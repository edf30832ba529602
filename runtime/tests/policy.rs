//! Loading real ONNX files (made by scripts/make_test_policies.py): the contract is
//! checked before anything runs, and every refusal says what differs.

use std::path::PathBuf;

use marta_runtime::contract::{Contract, ACTION_SIZE, OBS_SIZE};
use marta_runtime::policy::{Policy, PolicyError};

fn file(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/policies")
        .join(name)
}

fn expected(rate_hz: f64) -> Contract {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    Contract::for_robot(&cfg, 1.0 / rate_hz, "", 0.0, &cfg.neutral_pose())
}

fn refusal(name: &str, rate: f64) -> String {
    match Policy::load(file(name), &expected(rate)) {
        Ok(_) => panic!("{name} was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_committed_test_policies_match_the_robot_config() {
    if let Err(e) = Policy::load(file("hold.onnx"), &expected(100.0)) {
        panic!(
            "{e}\nregenerate the test policies:\n  cargo run -p marta-cli -- policy contract --rate 100 > /tmp/contract.json\n  \
             .venv/bin/python scripts/make_test_policies.py --contract /tmp/contract.json --out runtime/tests/policies"
        );
    }
}

#[test]
fn hold_runs_allocation_free_and_agrees_with_tract() {
    let mut p = Policy::load(file("hold.onnx"), &expected(100.0)).unwrap();
    assert_eq!(p.backend(), "native");
    assert!(p.allocation_free());
    assert!(p.parity_with_tract(32).unwrap() <= 1e-5);
    let mut a = [0.0; ACTION_SIZE];
    p.infer(&[0.3; OBS_SIZE], &mut a).unwrap();
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let map = marta_runtime::contract::ActionMap::new(&cfg);
    let mut q = [0.0; 25];
    map.to_targets(&a, &mut q);
    for (j, jc) in cfg.joints.iter().enumerate() {
        assert!((f64::from(q[j]) - jc.neutral_rad).abs() < 2e-3, "{}: {}", jc.name, q[j]);
    }
}

#[test]
fn a_2x512_mlp_matches_tract_to_1e5() {
    let mut p = Policy::load(file("mlp_2x512.onnx"), &expected(100.0)).unwrap();
    assert_eq!(p.widths().unwrap(), vec![OBS_SIZE, 512, 512, ACTION_SIZE]);
    let worst = p.parity_with_tract(64).unwrap();
    assert!(worst <= 1e-5, "{worst}");
}

#[test]
fn an_unsupported_graph_falls_back_to_tract() {
    let mut p = Policy::load(file("leaky.onnx"), &expected(100.0)).unwrap();
    assert_eq!(p.backend(), "tract");
    assert!(!p.allocation_free());
    let mut a = [0.0; ACTION_SIZE];
    p.infer(&[0.0; OBS_SIZE], &mut a).unwrap();
    assert!(a.iter().all(|v| v.is_finite()));
}

#[test]
fn wrong_observation_size_is_refused() {
    let msg = refusal("wrong_obs.onnx", 100.0);
    assert!(msg.contains("input has 100 features, the observation has 103"), "{msg}");
}

#[test]
fn different_joint_order_is_refused_naming_the_joints() {
    let msg = refusal("wrong_order.onnx", 100.0);
    assert!(
        msg.contains("joint order differs from index 0: policy \"LeftPelvisRoll\" vs robot \"LeftLegYaw\""),
        "{msg}"
    );
}

#[test]
fn different_limits_are_refused_naming_the_joint_and_values() {
    let msg = refusal("wrong_limits.onnx", 100.0);
    assert!(
        msg.contains("joint LeftKneePitch limits: policy [-87.68, 60.00] deg vs robot [-87.68, 69.20] deg"),
        "{msg}"
    );
}

#[test]
fn a_different_rate_is_refused() {
    let msg = refusal("hold.onnx", 50.0);
    assert!(
        msg.contains("control period: policy 0.01 s (100.0 Hz) vs run 0.02 s (50.0 Hz)"),
        "{msg}"
    );
}

#[test]
fn a_corrupt_file_is_an_error_not_a_panic() {
    let err = Policy::load(file("corrupt.onnx"), &expected(100.0)).unwrap_err();
    assert!(matches!(err, PolicyError::Onnx { .. }), "{err}");
    assert!(err.to_string().contains("corrupt.onnx"));
    // Any prefix of a valid file, and garbage, are errors too.
    let bytes = std::fs::read(file("hold.onnx")).unwrap();
    for n in [0, 1, 17, 1000, bytes.len() - 1] {
        assert!(
            Policy::from_bytes(&file("cut.onnx"), &bytes[..n], &expected(100.0)).is_err(),
            "prefix {n}"
        );
    }
    let garbage: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    assert!(Policy::from_bytes(&file("garbage.onnx"), &garbage, &expected(100.0)).is_err());
    let missing = Policy::load(file("does_not_exist.onnx"), &expected(100.0)).unwrap_err();
    assert!(matches!(missing, PolicyError::Io { .. }));
}

/// The shipped kick policies are residual graphs (an MLP plus the reference prior, a
/// Fourier series of the phase input): they must run on the native evaluator, without
/// allocating in the loop, and agree with tract.
#[test]
fn the_shipped_residual_kicks_run_allocation_free_and_agree_with_tract() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    for name in ["kick.onnx", "kick-far.onnx"] {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../policies").join(name);
        let bytes = std::fs::read(&path).unwrap();
        let file = marta_runtime::policy::read_contract(&path, &bytes).unwrap();
        let expected = Contract::for_policy_file(&cfg, file.control_period_s, &file);
        let mut p = Policy::from_bytes(&path, &bytes, &expected).unwrap();
        assert_eq!(p.backend(), "native", "{name}");
        assert!(p.allocation_free());
        assert_eq!(p.widths().unwrap(), vec![OBS_SIZE, 512, 512, ACTION_SIZE], "{name}");
        let worst = p.parity_with_tract(64).unwrap();
        assert!(worst <= 1e-5, "{name}: {worst}");
        // Random observations put the phase input off the unit circle; on it (here at
        // phase 0.3, in a standing observation) the Fourier prior must agree as well.
        let mut obs = [0.0f32; OBS_SIZE];
        let at = marta_runtime::contract::obs_offset("phase").unwrap();
        let angle = std::f32::consts::TAU * 0.3;
        (obs[at], obs[at + 1]) = (angle.sin(), angle.cos());
        let (mut a, mut b) = ([0.0; ACTION_SIZE], [0.0; ACTION_SIZE]);
        p.infer(&obs, &mut a).unwrap();
        p.infer_tract(&obs, &mut b).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-5, "{name}: {x} vs {y}");
        }
    }
}
