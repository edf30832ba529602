//! `marta log replay` and `marta log events` on a recorded simulator run: the policy that
//! ran reproduces the logged actions (difference 0), another policy does not (a large
//! difference, a non-zero exit naming the joint and cycle).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(path)
}

fn text(o: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Record a short simulated kick: ramp 0.2 s, the whole kick (a begun kick is always
/// finished), its settle and return to standing (2.73 s in all), a short stand. A dry
/// run (hung from the pelvis): the SAC kick falls in its settle on most seeds, and the
/// replay needs the policy's cycles, not a standing robot.
fn record(log: &Path) {
    let o = marta()
        .args([
            "run",
            "--seconds",
            "3",
            "--ramp",
            "0.2",
            "--dry-run",
            "--json",
            "--policy",
        ])
        .arg(repo("policies/kick.onnx"))
        .arg("--log")
        .arg(log)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
}

fn replay(log: &Path, policy: &str) -> (Output, serde_json::Value) {
    let o = marta()
        .args(["log", "replay", "--json", "--policy"])
        .arg(repo(policy))
        .arg(log)
        .output()
        .unwrap();
    let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&o)));
    (o, v)
}

#[test]
fn a_recorded_run_replays_to_its_own_actions_and_not_to_another_policys() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("kick.log");
    record(&log);

    let (o, v) = replay(&log, "policies/kick.onnx");
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(v["pass"], true, "{v}");
    let compared = v["compared"].as_u64().unwrap();
    assert!(compared >= 10, "{v}");
    assert!(
        v["skipped"].as_u64().unwrap() > 0,
        "the ramp's records are not the policy's: {v}"
    );
    let same = v["max_abs_diff"].as_f64().unwrap();
    assert!(same <= 1e-6, "the policy that ran differs from its own log by {same}");

    let (o, v) = replay(&log, "policies/kick-far.onnx");
    assert!(!o.status.success(), "{}", text(&o));
    assert_eq!(v["pass"], false, "{v}");
    assert_eq!(v["compared"].as_u64().unwrap(), compared);
    let other = v["max_abs_diff"].as_f64().unwrap();
    assert!(other > 0.05, "another policy differs by only {other}: {v}");
    let joint = v["worst_joint"].as_str().unwrap();
    let cycle = v["worst_cycle"].as_u64().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(joint) && err.contains(&format!("cycle {cycle}")) && err.contains("tolerance"),
        "{err}"
    );

    // The same log as text: a match line, and the device history of a clean run.
    let o = marta()
        .args(["log", "replay", "--policy"])
        .arg(repo("policies/kick.onnx"))
        .arg(&log)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains(": match"), "{}", text(&o));
    let o = marta().args(["log", "events"]).arg(&log).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("every device fresh and without error"),
        "{}",
        text(&o)
    );
}

#[test]
fn replay_refuses_a_file_that_is_not_a_log_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let bogus = dir.path().join("bogus.log");
    std::fs::write(&bogus, b"MARTALOG\x02\x00\x00\x00rest").unwrap();
    let o = marta()
        .args(["log", "replay", "--policy"])
        .arg(repo("policies/kick.onnx"))
        .arg(&bogus)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("format version 2") && !err.contains("panicked"), "{err}");
}

/// A servo that stops answering on the (virtual) hardware: the run ends by the guard's
/// fault, and the log alone says which servo on which bus went stale first.
#[test]
fn a_guard_fault_on_the_hardware_is_explained_from_its_log() {
    use std::io::{BufRead, BufReader, Write};
    use std::process::Stdio;
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("fault.log");
    let mut serve = marta()
        .args(["sim", "serve", "--json", "--no-hold", "--stdin-eof-exits"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(serve.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"));
    let config = v["config"].as_str().unwrap().to_string();
    let run = marta()
        .args([
            "run",
            "--robot",
            "hardware",
            "--seconds",
            "30",
            "--json",
            "--config",
            &config,
            "--policy",
        ])
        .arg(repo("runtime/tests/policies/hold.onnx"))
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Not a timing assertion: a generous bound on waiting for the first block.
    let t = std::time::Instant::now();
    while marta_runtime::recorder::read_log(&log).map_or(0, |l| l.records.len()) == 0 {
        assert!(t.elapsed().as_secs() < 60, "the run wrote no log block");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let mut stdin = serve.stdin.take().unwrap();
    writeln!(stdin, "fault silent:left_leg:13").unwrap();
    stdin.flush().unwrap();
    let out = run.wait_with_output().unwrap();
    drop(stdin);
    serve.wait().unwrap();
    assert!(!out.status.success(), "{}", text(&out));
    let o = marta().args(["log", "events"]).arg(&log).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let ev = String::from_utf8_lossy(&o.stdout);
    let first_fault = ev
        .lines()
        .find(|l| l.contains(": FAULT;"))
        .unwrap_or_else(|| panic!("{ev}"));
    assert!(
        first_fault.contains("servo 13 (LeftPelvisPitch) on bus left_leg: stale"),
        "{first_fault}\n{ev}"
    );
    let o = marta().args(["log", "info"]).arg(&log).output().unwrap();
    let info = String::from_utf8_lossy(&o.stdout);
    assert!(
        info.contains("first fault: ") && info.contains("servo 13 (LeftPelvisPitch) on bus left_leg: stale "),
        "{info}"
    );
}
