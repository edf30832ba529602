//! `marta motion from-video` end to end: the committed 6_freekick video to a reference,
//! a committed landmark file to a reference, and bad input (one line, non-zero exit, no
//! panic or traceback, nothing written at `--out`).
//!
//! The extractor runs from the checkout's `.venv-pose` (`bash scripts/setup-python.sh`;
//! `scripts/test.sh` makes it before these tests).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use marta_sim::motion::ReferenceMotion;

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn video() -> PathBuf {
    root().join("sim/data/video/6_freekick.mp4")
}

fn pose_python() -> PathBuf {
    let p = root().join(".venv-pose/bin/python");
    assert!(
        p.is_file(),
        "{} is missing: run `bash scripts/setup-python.sh`",
        p.display()
    );
    p
}

fn from_video(input: &Path, out: &Path) -> Output {
    marta()
        .args(["motion", "from-video"])
        .arg(input)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// One line on stderr that contains `expected`, a failure exit, and no file at all in `dir`
/// but the input.
fn assert_refused(out: &Output, expected: &str, dir: &Path, input: &Path) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded: {err}");
    // 4: a bad landmark file (a bad input file); 1: the pose extractor failed on the video.
    assert!(
        matches!(out.status.code(), Some(1 | 4)),
        "{:?}: {err}",
        out.status.code()
    );
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "not one line: {err}");
    assert!(lines[0].starts_with("error: ") && lines[0].contains(expected), "{err}");
    assert!(!err.contains("panicked") && !err.contains("Traceback"), "{err}");
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p != input)
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn the_6_freekick_video_becomes_a_reference_with_its_landmarks_and_a_contact_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("6_freekick.json");
    let plots = dir.path().join("plots");
    let o = marta()
        .args(["motion", "from-video"])
        .arg(video())
        .arg("--out")
        .arg(&out)
        .arg("--plots")
        .arg(&plots)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["clip"], "video-6_freekick", "{v}");
    assert_eq!(v["frames"], 36);
    assert_eq!(v["method"], "balanced", "{v}");
    assert_eq!(v["kick_foot"], "right", "{v}");
    for k in [
        "extract_s",
        "extract_pose_s",
        "extract_pose_frames_per_s",
        "extract_pose_steady_frames_per_s",
        "extract_pose_cpu_s",
        "convert_s",
        "retarget_s",
        "write_s",
        "plots_s",
        "total_s",
    ] {
        assert!(v["timings"][k].as_f64().is_some_and(|t| t > 0.0), "timings.{k}: {v}");
    }
    let r = ReferenceMotion::load(&out).unwrap();
    assert_eq!(r.meta.clip_id, "video-6_freekick");
    assert!(r.meta.source.contains("sha256=2dabb1d7e0289950"), "{}", r.meta.source);
    // The balanced retarget: a gain profile, and the clip slowed to what the servos follow.
    assert!(r.gains().is_some(), "no gain profile: not the balanced retarget");
    assert!(r.duration_s() > 10.0, "{} s", r.duration_s());
    // The landmark file beside the reference is the committed one, within the extractor
    // test's tolerance (tools/pose/tests): here, the same frames and video.
    let lm = marta_sim::motion::landmarks::Landmarks::load(&dir.path().join("6_freekick.landmarks.json")).unwrap();
    assert_eq!(lm.len(), 36);
    let png = plots.join("6_freekick.contact_sheet.png");
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 50_000,
        "{}",
        bytes.len()
    );
}

#[test]
fn a_committed_landmark_file_becomes_the_same_reference_without_the_pose_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ref.json");
    let lm = root().join("sim/data/motion/video/6_freekick.landmarks.json");
    // No pose environment is needed without --plots.
    let run = |out: &Path, extra: &[&str]| {
        marta()
            .args(["motion", "from-video", "--landmarks"])
            .arg(&lm)
            .arg("--out")
            .arg(out)
            .args(extra)
            .env("MARTA_POSE_VENV", dir.path().join("none"))
            .output()
            .unwrap()
    };
    let from_landmarks = |out: &Path, extra: &[&str]| {
        let o = run(out, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        o
    };
    let o = from_landmarks(&out, &[]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("time: extract none (landmark file given)") && text.contains("total"),
        "{text}"
    );
    assert!(!dir.path().join("ref.landmarks.json").exists());
    // The default (balanced) retarget of the committed landmarks is the committed
    // training reference, frame for frame and gain for gain: one pipeline makes both.
    let json = |p: &Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap() };
    // `made` is the committed file `name` in every field the pipeline writes.
    let same_as = |made: &serde_json::Value, name: &str| -> serde_json::Value {
        let committed = json(&root().join(name));
        for k in ["frames", "gains", "retarget", "duration_s", "procedure"] {
            assert!(made[k] == committed[k], "{k} differs from {name}");
        }
        committed
    };
    let committed = same_as(&json(&out), "sim/data/motion/6_freekick_ref.json");
    // `--ball fastest-low`: the same motion, the ball where the swing's toe meets it low
    // and fast: the committed experiment's reference (policies/experiments/video-strike-prior).
    let fast = dir.path().join("fast.json");
    from_landmarks(&fast, &["--ball", "fastest-low"]);
    let fast = json(&fast);
    same_as(&fast, "policies/experiments/video-strike-prior/reference.json");
    assert_eq!(fast["gains"], committed["gains"]);
    assert_ne!(fast["retarget"]["ball_m"], committed["retarget"]["ball_m"]);
    // ... which the per-joint copy has no part in: refused, one line, exit 2.
    let refused = dir.path().join("refused.json");
    let o = run(&refused, &["--method", "ik", "--ball", "fastest-low"]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--method balanced") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!refused.exists());
    for (args, says) in [
        (
            &["--method", "ik", "--strike-speed", "0.5"][..],
            "--strike-speed is an option of the balanced retarget",
        ),
        (
            &["--method", "ik", "--arm-weight", "0.1"][..],
            "--arm-weight is an option of the balanced retarget",
        ),
        (&["--strike-speed", "1.5"][..], "1.5"),
        (&["--arm-weight", "-1"][..], "-1"),
    ] {
        let o = run(&refused, args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says) && err.trim().lines().count() == 1, "{args:?}: {err}");
        assert!(!refused.exists());
    }
    // `--method ik`: the per-joint copy of every frame, the human's own timing, no gains.
    let ik = dir.path().join("ik.json");
    let o = from_landmarks(&ik, &["--method", "ik", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["method"], "ik", "{v}");
    let r = ReferenceMotion::load(&ik).unwrap();
    assert!(r.gains().is_none());
    assert!(r.duration_s() < 3.0, "{} s", r.duration_s());
}

#[test]
fn bad_videos_are_one_line_and_write_nothing() {
    let python = pose_python();
    let cases: [(&str, &str); 5] = [
        ("empty.mp4", "empty file (0 bytes)"),
        ("notes.mp4", "not a video that can be decoded"),
        ("truncated.mp4", "truncated or damaged MP4"),
        ("black.mp4", "no person detected in any of the 10 frames"),
        ("missing.mp4", "missing.mp4: no such file"),
    ];
    for (name, expected) in cases {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join(name);
        match name {
            "empty.mp4" => std::fs::write(&input, b"").unwrap(),
            "notes.mp4" => std::fs::write(&input, "a text file, not a video\n".repeat(40)).unwrap(),
            "truncated.mp4" => {
                let bytes = std::fs::read(video()).unwrap();
                std::fs::write(&input, &bytes[..20_000]).unwrap();
            }
            "black.mp4" => {
                let code = "import cv2, numpy as np, sys\n\
                    w = cv2.VideoWriter(sys.argv[1], cv2.VideoWriter_fourcc(*'mp4v'), 25.0, (320, 240))\n\
                    [w.write(np.zeros((240, 320, 3), np.uint8)) for _ in range(10)]\n\
                    w.release()\n";
                let s = Command::new(&python).args(["-c", code]).arg(&input).status().unwrap();
                assert!(s.success());
            }
            _ => {}
        }
        let out = dir.path().join("ref.json");
        let o = from_video(&input, &out);
        assert_refused(&o, expected, dir.path(), &input);
    }
}

#[test]
fn a_missing_pose_environment_says_how_to_make_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ref.json");
    let o = marta()
        .args(["motion", "from-video"])
        .arg(video())
        .arg("--out")
        .arg(&out)
        .env("MARTA_POSE_VENV", dir.path().join("no-venv"))
        .output()
        .unwrap();
    assert_refused(&o, "run `bash scripts/setup-python.sh`", dir.path(), Path::new(""));
}

#[test]
fn a_bad_landmark_file_names_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(root().join("sim/data/motion/video/6_freekick.landmarks.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["frames"][7]["world"][28] = serde_json::json!([0.1, null, 0.2]);
    let input = dir.path().join("bad.landmarks.json");
    std::fs::write(&input, v.to_string()).unwrap();
    let out = dir.path().join("ref.json");
    let o = marta()
        .args(["motion", "from-video", "--landmarks"])
        .arg(&input)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&o, "frames[7].world[28] (right_ankle)", dir.path(), &input);
}
