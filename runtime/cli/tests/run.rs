//! `marta run` as a process: signals end it safely, a killed run's log reads back, and
//! a mismatched policy never gets to enable torque.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn policy(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/policies")
        .join(name)
}

/// Start an open-ended run logging to `log`, and wait until its first block is on disk.
fn start(log: &Path) -> Child {
    let child = marta()
        .args(["run", "--forever", "--json", "--policy"])
        .arg(policy("hold.onnx"))
        .arg("--log")
        .arg(log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Not a timing assertion: a generous bound on waiting for the first block (a record
    // that reads back; the header alone is about 2 kB).
    let t = Instant::now();
    while marta_runtime::recorder::read_log(log).map_or(0, |l| l.records.len()) == 0 {
        assert!(t.elapsed() < Duration::from_secs(60), "the run wrote no log block");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} failed");
}

#[test]
fn sigint_holds_then_turns_torque_off_and_flushes_the_log() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sigint.log");
    let child = start(&log);
    signal(&child, "-INT");
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ended_by"], "signal", "{v}");
    assert!(v["fault"].is_null(), "{v}");
    assert_eq!(v["torque_off_at_end"], true);
    assert!(v["hold_cycles"].as_u64().unwrap() > 0);
    let l = marta_runtime::recorder::read_log(&log).unwrap();
    assert!(l.truncated.is_none(), "{:?}", l.truncated);
    assert_eq!(l.records.len() as u64, v["log_records"].as_u64().unwrap());
    let last = l.records.last().unwrap();
    assert_ne!(
        last.flags & marta_runtime::safety::flags::HOLD,
        0,
        "the run must end holding"
    );
}

#[test]
fn sigterm_is_a_stop_too() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sigterm.log");
    let child = start(&log);
    signal(&child, "-TERM");
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ended_by"], "signal");
}

#[test]
fn a_sigkilled_runs_log_reads_back_to_its_last_flushed_block() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sigkill.log");
    let mut child = start(&log);
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, "-KILL");
    let _ = child.wait();
    let l = marta_runtime::recorder::read_log(&log).unwrap();
    assert!(l.records.len() >= 50, "{} records", l.records.len());
    // Consecutive cycles, no gap, from the first block on.
    for w in l.records.windows(2) {
        assert_eq!(w[1].cycle, w[0].cycle + 1);
    }
    let size = std::fs::metadata(&log).unwrap().len();
    assert!(size > 2000);
}

#[test]
fn a_mismatched_policy_is_refused_before_torque() {
    let out = marta()
        .args(["run", "--seconds", "1", "--json", "--policy"])
        .arg(policy("wrong_limits.onnx"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("joint LeftKneePitch limits"), "{err}");
    assert!(out.stdout.is_empty(), "no run summary: nothing ran");
}

#[test]
fn log_export_writes_mcap_and_csv() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("short.log");
    let out = marta()
        .args(["run", "--seconds", "0.5", "--policy"])
        .arg(policy("hold.onnx"))
        .arg("--log")
        .arg(&log)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (mcap, csv) = (dir.path().join("short.mcap"), dir.path().join("short.csv"));
    let out = marta()
        .args(["log", "export"])
        .arg(&log)
        .arg("--mcap")
        .arg(&mcap)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let head = lines.next().unwrap();
    assert!(head.starts_with("cycle,t_s,flags,") && head.contains("LeftKneePitch.target"));
    let n_cols = head.split(',').count();
    let rows: Vec<&str> = lines.collect();
    let l = marta_runtime::recorder::read_log(&log).unwrap();
    assert_eq!(rows.len(), l.records.len());
    assert!(rows.iter().all(|r| r.split(',').count() == n_cols));
    // The simulator's truth, in columns of its own: the ball where the log has it.
    let col = head
        .split(',')
        .position(|c| c == "sim_truth.ball.x")
        .expect("a truth column");
    for (row, r) in rows.iter().zip(&l.records) {
        let x: f32 = row.split(',').nth(col).unwrap().parse().unwrap();
        assert_eq!(x, r.sim_truth.unwrap().ball.unwrap()[0]);
    }
    let bytes = std::fs::read(&mcap).unwrap();
    assert_eq!(&bytes[..8], b"\x89MCAP0\r\n", "MCAP magic");
    assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n", "MCAP footer magic");
}

/// The deployed kick's lifecycle on the simulator, with a clip-less policy: ramp, the
/// policy, and `--seconds` is the whole run; it completes with exit 0 and no fault.
#[test]
fn a_completed_run_exits_zero() {
    let out = marta()
        .args(["run", "--seconds", "1.5", "--ramp", "0.3", "--json", "--policy"])
        .arg(policy("hold.onnx"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ended_by"], "completed", "{v}");
    assert!(v["fault"].is_null(), "{v}");
    let total: u64 = ["ramp_cycles", "cycles", "recover_cycles", "stand_cycles"]
        .iter()
        .map(|k| v[k].as_u64().unwrap())
        .sum();
    assert_eq!(total, 150, "--seconds is the whole run: {v}");
}

/// `--repeat 2` with the shipped kick: two kicks (each one pass over its clip), a
/// recovery and a stand after each (2 x (1 s ramp + 1.53 s clip + 0.5 s settle + 0.5 s
/// return) + 1 s between: 8.07 s of the 9). A dry run (hung, nothing written), so that what is
/// counted is the lifecycle, not whether the policy stands after its kick.
#[test]
fn repeat_2_kicks_twice() {
    let out = marta()
        .args([
            "run",
            "--dry-run",
            "--seconds",
            "9",
            "--repeat",
            "2",
            "--stand-s",
            "1",
            "--json",
            "--policy",
        ])
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../policies/kick.onnx"))
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        out.status.success(),
        !matches!(v["ended_by"].as_str(), Some("fault" | "error")),
        "{v}"
    );
    assert_eq!(v["ended_by"], "completed", "{v}");
    assert_eq!(v["kicks"], 2, "{v}");
    // 1.53 s at 25 Hz: 39 policy steps per kick (phase 0 .. 38/38.25).
    assert_eq!(v["cycles"], 78, "{v}");
}

/// A dry run in the simulator: the robot hangs from its pelvis (nothing falls), torque
/// is never enabled, it completes.
#[test]
fn a_dry_run_in_the_simulator_hangs_from_the_pelvis() {
    let out = marta()
        .args(["run", "--dry-run", "--seconds", "3", "--json", "--policy"])
        .arg(policy("hold.onnx"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ended_by"], "completed", "{v}");
    assert_eq!(v["torque_enabled"], false, "{v}");
    assert!(v["pelvis_moved_m"].as_f64().unwrap() < 1e-9, "{v}");
}

/// Regression (issue 11, item 2): a `--seconds` that ends inside the kick is refused
/// before torque (usage, exit 2), with what the kick needs; nothing runs.
#[test]
fn a_seconds_that_ends_inside_the_kick_is_refused() {
    let out = marta()
        .args(["run", "--seconds", "2", "--json", "--policy"])
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../policies/kick.onnx"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--seconds 2 ends inside the kick") && err.contains("give --seconds 3.54 or more"),
        "{err}"
    );
    assert!(out.stdout.is_empty(), "no run summary: nothing ran");
}

/// Bad lifecycle arguments are one clear line and a non-zero exit.
#[test]
fn bad_repeat_and_stand_are_refused() {
    for (args, what) in [
        (vec!["--repeat", "0"], "'--repeat <REPEAT>': 0 is outside [1, 100]"),
        (
            vec!["--stand-s", "nan"],
            "'--stand-s <STAND_S>': NaN is not a number in [0, 600]",
        ),
        (vec!["--recover=-1"], "'--recover <RECOVER>': -1 is outside [0, 30]"),
    ] {
        let out = marta()
            .args(["run", "--policy"])
            .arg(policy("hold.onnx"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(what), "{args:?}: {err}");
    }
}
