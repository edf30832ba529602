//! A gain schedule the buses cannot take is refused when the policy is loaded, before any
//! torque: the shipped kick's D phases on a Protocol 2.0 bus (whose servos keep their
//! configured D) are refused by `marta policy check` and by `marta run`, in one line that
//! names the joint, its bus and servo ID.

#![cfg(feature = "sim")]

use std::path::PathBuf;
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn d_phases_on_a_protocol_2_bus_are_refused_before_torque() {
    let shipped = std::fs::read_to_string(repo().join("firmware-config/marta.toml")).unwrap();
    let urdf = repo().join("firmware-config/urdf/marta.urdf");
    let text = shipped
        .replacen("protocol = 1.0", "protocol = 2.0", 1)
        .replace("urdf = \"urdf/marta.urdf\"", &format!("urdf = \"{}\"", urdf.display()));
    assert_ne!(text, shipped);
    let dir = std::env::temp_dir().join(format!("marta-gains-v2-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("marta.toml");
    std::fs::write(&cfg, text).unwrap();
    let policy = repo().join("policies/kick-video-ft48.onnx");
    for args in [
        vec!["policy", "check", "--policy"],
        vec!["run", "--seconds", "30", "--json", "--policy"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_marta"))
            .args(&args)
            .arg(&policy)
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}: {err}");
        assert!(
            out.stdout.is_empty(),
            "{args:?}: nothing ran: {}",
            String::from_utf8_lossy(&out.stdout)
        );
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(
            err.contains("Protocol 2.0") && err.contains("servo ID 11") && err.contains("LeftLegYaw"),
            "{args:?}: {err}"
        );
    }
    // The same config and a policy without D phases: accepted.
    let out = Command::new(env!("CARGO_BIN_EXE_marta"))
        .args(["policy", "check", "--policy"])
        .arg(repo().join("runtime/tests/policies/hold.onnx"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_dir_all(&dir).ok();
}
