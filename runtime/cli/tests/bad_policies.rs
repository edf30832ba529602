//! Policy files and rates every command must refuse the same way (issue 14): `marta policy
//! check`, `run` and `eval` load a policy through one loader, so a file one refuses, all
//! refuse with the same one-line message, a non-zero exit and no panic. A run that ends by
//! a fault exits non-zero, and a closed stdout is a clean end.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn policy(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/policies")
        .join(name)
}

/// The one error line of a refused command (and that it was refused cleanly).
fn error_line(what: &str, out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{what} succeeded: {err}");
    assert!(!err.contains("panicked"), "{what} panicked: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("warning:")).collect();
    assert_eq!(lines.len(), 1, "{what}: one line, got {err}");
    lines[0].to_string()
}

/// `policy check`, `run` and `eval` on a file, with extra arguments for each.
fn refusals(file: &str, extra: &[&str]) -> Vec<String> {
    let p = policy(file);
    let cmds: [&[&str]; 3] = [
        &["policy", "check"],
        &["run", "--seconds", "1", "--json"],
        &["eval", "--episodes", "1", "--json"],
    ];
    cmds.iter()
        .map(|c| {
            let out = marta().args(*c).args(extra).arg("--policy").arg(&p).output().unwrap();
            assert!(out.stdout.is_empty(), "{c:?} {file}: nothing ran, nothing printed");
            error_line(&format!("{c:?} {file}"), &out)
        })
        .collect()
}

/// Regression (issue 14, defects 1, 4, 6): these files were accepted by `policy check`,
/// `run` and `eval` (the dangling output made all three panic inside tract-onnx).
#[test]
fn a_bad_policy_file_is_refused_by_check_run_and_eval_with_the_same_line() {
    for (file, want) in [
        (
            "start_knee_10rad.onnx",
            "start pose: joint LeftKneePitch at 10.0000 rad",
        ),
        (
            "start_nan.onnx",
            "start pose: joint LeftKneePitch is NaN rad, not a finite angle",
        ),
        (
            "start_inf.onnx",
            "start pose: joint LeftKneePitch is inf rad, not a finite angle",
        ),
        ("dangling_output.onnx", "graph output \"action\" is produced by no node"),
        (
            "dup_key.onnx",
            "metadata key marta.start_pose_rad appears more than once",
        ),
        ("int64_input.onnx", "input \"obs\" is int64"),
        (
            "nan_always.onnx",
            "outputs NaN on joint LeftLegYaw (native) for a finite observation",
        ),
    ] {
        let lines = refusals(file, &[]);
        assert!(lines[0].contains(want), "{file}: {}", lines[0]);
        assert!(
            lines.iter().all(|l| *l == lines[0]),
            "{file}: not the same line: {lines:#?}"
        );
    }
}

/// Regression (issue 14, defect 6): `policy check --rate nan` said "ok at NaN Hz", and
/// `policy check` accepted 0 Hz and 1 GHz, which `run` refuses.
#[test]
fn a_bad_rate_is_refused_by_check_and_run_with_the_same_line() {
    for rate in ["nan", "0", "1e9", "inf"] {
        let p = policy("hold.onnx");
        let check = marta()
            .args(["policy", "check", "--rate", rate, "--policy"])
            .arg(&p)
            .output()
            .unwrap();
        let run = marta()
            .args(["run", "--seconds", "1", "--rate", rate, "--policy"])
            .arg(&p)
            .output()
            .unwrap();
        let (a, b) = (error_line("check", &check), error_line("run", &run));
        // Refused by the shared argument parser, before any file is read (the loader's own
        // rate check, `check_rate_hz`, stays behind it for rates from a file).
        assert!(
            a.contains("'--rate <RATE>'") && a.contains("[1, 1000]"),
            "--rate {rate}: {a}"
        );
        assert_eq!(a, b, "--rate {rate}");
    }
}

/// Regression (issue 14, defects 2 and 3): a policy that answers NaN on the robot (0 / 0
/// at the task's ball offset) was held for the whole run, which ended with exit 0 and
/// `faults: []`. It must fault: held, torque off, `ended_by: fault`, a non-zero exit. On
/// tract, the NaN came out as -1 and drove every joint to its lower limit.
#[test]
fn a_run_whose_policy_answers_nan_faults_and_exits_non_zero() {
    for file in ["nan_on_robot.onnx", "nan_on_robot_tract.onnx"] {
        let out = marta()
            .args(["run", "--seconds", "2", "--ramp", "0.2", "--json", "--policy"])
            .arg(policy(file))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{file}: exit 0");
        assert!(!err.contains("panicked"), "{err}");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["ended_by"], "fault", "{file}: {v}");
        assert_eq!(v["fault"]["kind"], "nonfinite", "{file}: {v}");
        assert_eq!(v["cycles"], 1, "{file}: the first NaN action is the fault");
        assert_eq!(v["torque_off_at_end"], true);
        assert!(v["hold_cycles"].as_u64().unwrap() > 0);
        let faults = v["faults"].to_string();
        assert!(
            faults.contains("policy: the action was NaN/Inf for 1 cycles in a row (held)"),
            "{faults}"
        );
        assert!(
            err.contains("the run ended by fault: policy: the action was NaN/Inf"),
            "{err}"
        );
    }
}

/// Regression (issue 14, defect 4): `marta policy infer ... | head` panicked ("failed
/// printing to stdout: Broken pipe").
#[test]
fn a_closed_stdout_is_a_clean_end() {
    let dir = tempfile::tempdir().unwrap();
    let obs = dir.path().join("obs.json");
    // ~2,000 actions, about 1 MB of JSON: far more than a pipe buffer.
    let row = format!("[{}]", vec!["0.1"; 103].join(","));
    std::fs::write(&obs, format!("[{}]", vec![row; 2000].join(","))).unwrap();
    let mut child = marta()
        .args(["policy", "infer", "--policy"])
        .arg(policy("hold.onnx"))
        .arg("--obs")
        .arg(&obs)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut head = [0u8; 16];
    child.stdout.take().unwrap().read_exact(&mut head).unwrap(); // then the pipe closes
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.is_empty(), "{err}");
}
