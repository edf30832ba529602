//! `marta eval --engine mujoco` as a process: the second engine runs the same episode
//! protocol as rapier (the same loop, so the same ramp, policy and hold cycles, the same
//! JSON keys), its robot stands, a push is drawn from the seed alone (the same in both
//! engines), and a missing MuJoCo environment is one clear line.
//!
//! Needs `.venv-mujoco` (`bash scripts/setup-python.sh --mujoco`; `scripts/test.sh` makes
//! it before the Rust tests).

#![cfg(feature = "sim")]

use std::path::PathBuf;
use std::process::{Command, Output};

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn eval(extra: &[&str]) -> Output {
    marta()
        .current_dir(repo())
        .args([
            "eval",
            "--episodes",
            "2",
            "--seconds",
            "1",
            "--ramp",
            "0.5",
            "--hold",
            "1",
            "--json",
            "--policy",
        ])
        .arg(repo().join("runtime/tests/policies/hold.onnx"))
        .args(extra)
        .output()
        .unwrap()
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn keys(v: &serde_json::Value) -> Vec<String> {
    let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
    k.sort();
    k
}

#[test]
fn both_engines_run_the_same_episode_protocol_and_the_robot_stands_in_mujoco() {
    let rapier = json(&eval(&[]));
    let mujoco = json(&eval(&["--engine", "mujoco"]));
    assert_eq!(rapier["engine"], "rapier");
    assert_eq!(mujoco["engine"], "mujoco");
    assert_eq!(mujoco["d_reading"]["d_term"], "error", "{mujoco}");
    assert_eq!(rapier["d_reading"]["d_term"], "error", "{rapier}");
    // The same figures and the same per-episode keys.
    assert_eq!(keys(&rapier), keys(&mujoco));
    let (pr, pm) = (&rapier["per_episode"], &mujoco["per_episode"]);
    for i in 0..2 {
        assert_eq!(keys(&pr[i]), keys(&pm[i]));
        // One loop: the same cycles in each phase, the same end.
        for k in [
            "ramp_cycles",
            "policy_cycles",
            "hold_cycles",
            "ended_by",
            "seed",
            "cycle_s",
        ] {
            assert_eq!(pr[i][k], pm[i][k], "{k}: rapier {} mujoco {}", pr[i], pm[i]);
        }
        assert_eq!(pm[i]["ended_by"], "completed", "{}", pm[i]);
        assert_eq!(pm[i]["upright"], true, "{}", pm[i]);
        assert_eq!(pm[i]["hit"], false, "{}", pm[i]);
        assert!(pm[i]["contact_s"].is_null(), "{}", pm[i]);
        // Standing: the chest where rapier has it, within a centimetre.
        let (cr, cm) = (
            pr[i]["chest_height_m"].as_f64().unwrap(),
            pm[i]["chest_height_m"].as_f64().unwrap(),
        );
        assert!((cr - cm).abs() < 0.01, "chest: rapier {cr} mujoco {cm}");
    }
    // The same seed, the same episode (noise, the IMU's clock phase).
    let again = json(&eval(&["--engine", "mujoco"]));
    assert_eq!(
        again["per_episode"][1]["chest_height_m"],
        mujoco["per_episode"][1]["chest_height_m"]
    );
    assert_eq!(
        again["per_episode"][1]["tilt_deg"],
        mujoco["per_episode"][1]["tilt_deg"]
    );
}

#[test]
fn a_push_is_drawn_from_the_seed_and_is_the_same_in_both_engines() {
    // The shipped video kick's reference has a single support to push in; 0.1 s of it.
    let args = [
        "--policy",
        "policies/kick-video-ft48.onnx",
        "--episodes",
        "2",
        "--seconds",
        "0.1",
        "--ramp",
        "0.2",
        "--hold",
        "0",
        "--settle",
        "0",
        "--json",
        "--push",
        "1.5",
    ];
    let run = |engine: &str| {
        json(
            &marta()
                .current_dir(repo())
                .args(["eval", "--engine", engine])
                .args(args)
                .output()
                .unwrap(),
        )
    };
    let (r, m) = (run("rapier"), run("mujoco"));
    assert_eq!(r["push_n_s"], 1.5);
    for i in 0..2 {
        let (pr, pm) = (&r["per_episode"][i]["push"], &m["per_episode"][i]["push"]);
        assert_eq!(pr, pm, "episode {i}");
        assert_eq!(pr["impulse_n_s"], 1.5);
        let a = pr["direction_rad"].as_f64().unwrap();
        assert!((0.0..std::f64::consts::TAU).contains(&a), "{pr}");
        let t = pr["clip_t_s"].as_f64().unwrap();
        assert!(t > 0.0, "{pr}");
    }
    assert_ne!(
        r["per_episode"][0]["push"]["direction_rad"],
        r["per_episode"][1]["push"]["direction_rad"]
    );
}

#[test]
fn a_missing_mujoco_environment_is_one_clear_line() {
    let out = marta()
        .current_dir(repo())
        .env("MARTA_MUJOCO_VENV", "/nonexistent/venv")
        .args(["eval", "--engine", "mujoco", "--episodes", "1", "--policy"])
        .arg(repo().join("runtime/tests/policies/hold.onnx"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("/nonexistent/venv") && err.contains("setup-python.sh --mujoco"),
        "{err}"
    );
}

#[test]
fn a_mujoco_world_that_dies_is_a_clear_error_not_a_hang() {
    // An environment whose Python has no MuJoCo: the world dies at its import, and its own
    // last line comes through in one line, with a non-zero exit.
    let dir = std::env::temp_dir().join(format!("marta-mj-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("bin")).unwrap();
    let python = dir.join("bin/python");
    let _ = std::fs::remove_file(&python);
    std::os::unix::fs::symlink("/usr/bin/python3", &python).unwrap();
    let out = marta()
        .current_dir(repo())
        .env("MARTA_MUJOCO_VENV", &dir)
        .args(["eval", "--engine", "mujoco", "--episodes", "1", "--policy"])
        .arg(repo().join("runtime/tests/policies/hold.onnx"))
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("MuJoCo world stopped") && err.contains("has no mujoco") && err.contains("--mujoco"),
        "{err}"
    );
}
