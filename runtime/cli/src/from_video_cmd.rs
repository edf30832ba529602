//! `marta motion from-video`: a video of a human kick to a reference motion for Marta.
//!
//! ```text
//! marta motion from-video VIDEO --out REF.json [--method balanced|ik] [--kick-foot auto|left|right] [--plots DIR] [--json]
//! marta motion from-video --landmarks CLIP.landmarks.json --out REF.json ...   (no pose model)
//!
//!  VIDEO ──extract──► REF.landmarks.json ──convert──► KeypointClip ──retarget──► REF.json
//!        tools/pose/extract_pose.py      motion::landmarks       motion::balance (default)
//!        (.venv-pose, BlazePose)         (z up, root from the      or motion::retarget (ik);
//!                                         support foot's contact)   today's reference format
//!                         --plots DIR: DIR/<clip>.contact_sheet.png (tools/pose/contact_sheet.py)
//! ```
//!
//! The extractor runs from the pose environment `.venv-pose` of the checkout the binary
//! was built in (or found in: the binary's own folders are searched first), made by
//! `bash scripts/setup-python.sh` (`MARTA_POSE_VENV=DIR` names another one). The landmark file is kept beside the reference
//! (`REF.landmarks.json`), so the pose can be re-retargeted without the model. Every
//! stage's wall time is reported. On a failure nothing is written at `--out`: the
//! reference is written to a temporary file beside it and renamed when complete.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use marta_sim::model::RobotModel;
use marta_sim::motion::landmarks::Landmarks;
use marta_sim::motion::reference::Procedure;
use marta_sim::motion::retarget::kicking_foot;
use marta_sim::motion::{self, ReferenceMotion};
use serde::Serialize;

use crate::load_config;
use crate::motion_cmd::{retarget_with, BalanceArgs, KickFootArg, MethodArg};

/// `marta motion from-video`
#[derive(Debug, Args)]
pub struct FromVideoArgs {
    /// The video of the kick (anything FFmpeg decodes: mp4, avi, mov, ...).
    #[arg(required_unless_present = "landmarks", conflicts_with = "landmarks")]
    video: Option<PathBuf>,
    /// Start from a landmark file (`marta-landmarks/1`) instead of a video: no pose model runs.
    #[arg(long)]
    landmarks: Option<PathBuf>,
    /// Where to write the reference motion (JSON); the landmark file goes beside it as
    /// `<stem>.landmarks.json`.
    #[arg(long)]
    out: PathBuf,
    /// Which foot kicks in the video. Marta kicks with her right foot: a left-footed
    /// kick is mirrored.
    #[arg(long, value_enum, default_value_t = KickFootArg::Auto)]
    kick_foot: KickFootArg,
    #[command(flatten)]
    balance: BalanceArgs,
    /// Write a contact sheet (key frames: the video with its 2D landmarks, the human's 3D
    /// skeleton, Marta's retargeted pose) into this folder.
    #[arg(long)]
    plots: Option<PathBuf>,
    /// How the human's pose becomes Marta's. `balanced`: the optimisation Marta can perform
    /// open-loop (support foot fixed and flat, the CoM over the support pads, joint limits
    /// and servo speeds, the legs apart, the kicking foot through the ball, the clip slowed
    /// where the servos need it, a gain profile). `ik`: per-joint inverse kinematics of
    /// every frame (a copy of the human, fast, which Marta cannot stand through).
    #[arg(long, value_enum, default_value_t = MethodArg::Balanced)]
    method: MethodArg,
    /// What the policy imitates, in [1, 2]: 1 = joint angles (IK), 2 = rescaled positions.
    #[arg(long, default_value_t = 1, allow_hyphen_values = true, value_parser = crate::args::int_in(1u8, 2))]
    procedure: u8,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Wall time of each stage, s.
#[derive(Debug, Default, Serialize)]
struct Timings {
    /// The extractor as a whole (Python start, imports, decoding, pose, filtering, writing).
    extract_s: f64,
    /// Of which: decoding the video (the extractor's own figure).
    extract_decode_s: Option<f64>,
    /// Of which: the pose estimator over all frames.
    extract_pose_s: Option<f64>,
    /// Pose estimator frames per second (wall clock).
    extract_pose_frames_per_s: Option<f64>,
    /// The same after the first frame, whose call also loads the model.
    extract_pose_steady_frames_per_s: Option<f64>,
    /// CPU time of the pose estimator, all threads (its cost whatever else the machine runs).
    extract_pose_cpu_s: Option<f64>,
    /// Reading and converting the landmark file (root track, key points).
    convert_s: f64,
    /// Loading the robot model and retargeting.
    retarget_s: f64,
    /// Writing the reference.
    write_s: f64,
    /// The contact sheet (with `--plots`).
    plots_s: Option<f64>,
    /// From start to end.
    total_s: f64,
}

#[derive(Debug, Serialize)]
struct Summary<'a> {
    out: String,
    landmarks: String,
    contact_sheet: Option<String>,
    clip: &'a str,
    video_sha256: &'a str,
    frames: usize,
    fps: f64,
    filled_frames: Vec<usize>,
    duration_s: f64,
    method: &'static str,
    kick_foot: &'static str,
    kick_foot_auto: &'static str,
    mirrored: bool,
    root_travel_m: f64,
    retarget: &'a motion::reference::RetargetInfo,
    timings: Timings,
}

/// Environment variable naming another pose environment than the checkout's `.venv-pose`.
pub const POSE_VENV_VAR: &str = "MARTA_POSE_VENV";

/// The checkout that holds the pose tools: the first folder above the binary that has
/// `tools/pose/extract_pose.py`, else the checkout of the working directory
/// ([`crate::paths::checkout`]).
fn checkout_root() -> Option<PathBuf> {
    let has_tools = |p: &Path| p.join("tools/pose/extract_pose.py").is_file();
    if let Ok(exe) = std::env::current_exe() {
        if let Some(p) = exe.ancestors().skip(1).find(|p| has_tools(p)) {
            return Some(p.to_path_buf());
        }
    }
    crate::paths::checkout().filter(|p| has_tools(p))
}

/// `(python of .venv-pose, checkout root)`, or the error that tells the user what to do.
fn pose_env() -> anyhow::Result<(PathBuf, PathBuf)> {
    let root = checkout_root().context(
        "the pose extractor tools/pose/extract_pose.py was not found above this binary nor in the \
         checkout of the working directory: run marta from a checkout of the project",
    )?;
    let venv = std::env::var_os(POSE_VENV_VAR).map_or_else(|| root.join(".venv-pose"), PathBuf::from);
    let python = venv.join("bin/python");
    if !python.is_file() {
        bail!(
            "the pose environment {} is missing: run `bash scripts/setup-python.sh` in {}",
            venv.display(),
            root.display()
        );
    }
    Ok((python, root))
}

/// The line a tool printed last on stderr (its one-line reason), or its exit status.
fn failure_line(stderr: &[u8], status: std::process::ExitStatus) -> String {
    String::from_utf8_lossy(stderr)
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .map(|l| l.trim().to_string())
        .unwrap_or_else(|| format!("exited with {status} and said nothing"))
}

/// `REF.json` -> `REF.landmarks.json` (same folder).
fn landmarks_beside(out: &Path) -> PathBuf {
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("reference");
    out.with_file_name(format!("{stem}.landmarks.json"))
}

/// Write `text` to a temporary file beside `path`, then rename it: never a partial file.
fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    let name = path.file_name().and_then(|s| s.to_str()).unwrap_or("out");
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let res = std::fs::write(&tmp, text).and_then(|()| std::fs::rename(&tmp, path));
    if let Err(e) = res {
        let _ = std::fs::remove_file(&tmp);
        bail!("{}: {e}", path.display());
    }
    Ok(())
}

fn extract(video: &Path, landmarks: &Path, t: &mut Timings) -> anyhow::Result<()> {
    // Checked here too, so a missing file is named even without the pose environment.
    if !video.exists() {
        bail!("{}: no such file", video.display());
    }
    let (python, root) = pose_env()?;
    let script = root.join("tools/pose/extract_pose.py");
    let start = Instant::now();
    let out = Command::new(&python)
        .arg(&script)
        .arg(video)
        .arg("--out")
        .arg(landmarks)
        .arg("--json")
        .output()
        .with_context(|| format!("cannot run {} {}", python.display(), script.display()))?;
    t.extract_s = start.elapsed().as_secs_f64();
    if !out.status.success() {
        // The extractor's line already names the video.
        bail!("{}", failure_line(&out.stderr, out.status));
    }
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).with_context(|| {
        format!(
            "the extractor's summary is not JSON: {}",
            String::from_utf8_lossy(&out.stdout).trim()
        )
    })?;
    t.extract_decode_s = s["decode_s"].as_f64();
    t.extract_pose_s = s["estimate_s"].as_f64();
    t.extract_pose_frames_per_s = s["estimate_frames_per_s"].as_f64();
    t.extract_pose_steady_frames_per_s = s["estimate_steady_frames_per_s"].as_f64();
    t.extract_pose_cpu_s = s["estimate_cpu_s"].as_f64();
    Ok(())
}

fn contact_sheet(
    video: Option<&Path>,
    landmarks: &Path,
    reference: &Path,
    dir: &Path,
    clip: &str,
) -> anyhow::Result<PathBuf> {
    let (python, root) = pose_env()?;
    std::fs::create_dir_all(dir).with_context(|| format!("--plots {}", dir.display()))?;
    let png = dir.join(format!("{clip}.contact_sheet.png"));
    let script = root.join("tools/pose/contact_sheet.py");
    let mut cmd = Command::new(&python);
    cmd.arg(&script)
        .arg("--landmarks")
        .arg(landmarks)
        .arg("--ref")
        .arg(reference)
        .arg("--out")
        .arg(&png);
    if let Some(v) = video {
        cmd.arg("--video").arg(v);
    }
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!("contact sheet: {}", failure_line(&out.stderr, out.status));
    }
    Ok(png)
}

/// Run `marta motion from-video`.
pub fn run(a: FromVideoArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut t = Timings::default();
    if a.out.is_dir() {
        bail!("--out {}: is a folder, not a file to write", a.out.display());
    }
    // Up front, before the pose model runs: never write over an input.
    let mut inputs: Vec<(&str, &Path)> = vec![("--config", &a.config)];
    if let Some(lm) = &a.landmarks {
        inputs.push(("--landmarks", lm));
    }
    if let Some(video) = &a.video {
        inputs.push(("VIDEO", video));
        crate::args::refuse_overwrite(("the landmark file", &landmarks_beside(&a.out)), &[("VIDEO", video)])?;
    }
    crate::args::refuse_overwrite(("--out", &a.out), &inputs)?;
    // The landmark file: made from the video beside the reference, or given.
    let lm_path = match (&a.video, &a.landmarks) {
        (Some(video), _) => {
            let lm_path = landmarks_beside(&a.out);
            extract(video, &lm_path, &mut t)?;
            lm_path
        }
        (None, Some(lm)) => lm.clone(),
        (None, None) => bail!("give a VIDEO or --landmarks FILE"),
    };

    let t0 = Instant::now();
    let lm = Landmarks::load(&lm_path)?;
    let stem = Path::new(&lm.video_file)
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("clip")
        .to_string();
    let clip = lm.to_clip(&format!("video-{stem}"), &lm_path.display().to_string())?;
    let track = lm.root_track();
    t.convert_s = t0.elapsed().as_secs_f64();

    let t0 = Instant::now();
    let cfg = load_config(&a.config)?;
    let model = RobotModel::new(&cfg)?;
    let (auto_right, _) = kicking_foot(&clip);
    let opts = motion::RetargetOptions {
        procedure: if a.procedure == 1 {
            Procedure::One
        } else {
            Procedure::Two
        },
        mirror: a.kick_foot.mirror(),
        ..motion::RetargetOptions::default()
    };
    let r: ReferenceMotion = retarget_with(a.method, &clip, &cfg, &model, &opts, a.kick_foot.foot(), &a.balance)?;
    t.retarget_s = t0.elapsed().as_secs_f64();

    let t0 = Instant::now();
    write_atomic(&a.out, &r.to_json())?;
    t.write_s = t0.elapsed().as_secs_f64();

    let sheet = match &a.plots {
        Some(dir) => {
            let t0 = Instant::now();
            let png = contact_sheet(a.video.as_deref(), &lm_path, &a.out, dir, &stem)?;
            t.plots_s = Some(t0.elapsed().as_secs_f64());
            Some(png)
        }
        None => None,
    };
    t.total_s = start.elapsed().as_secs_f64();

    let side = |right: bool| if right { "right" } else { "left" };
    // The human's kicking foot as the retarget used it (a left-footed kick is mirrored).
    let kick_foot = side(!r.meta.retarget.mirrored);
    let travel = track.root.last().map_or(0.0, |p| (p - track.root[0]).xy().norm());
    let info = &r.meta.retarget;
    let s = Summary {
        out: a.out.display().to_string(),
        landmarks: lm_path.display().to_string(),
        contact_sheet: sheet.as_ref().map(|p| p.display().to_string()),
        clip: &r.meta.clip_id,
        video_sha256: &lm.video_sha256,
        frames: lm.len(),
        fps: lm.fps,
        filled_frames: (0..lm.len()).filter(|&i| lm.frames[i].filled).collect(),
        duration_s: r.duration_s(),
        method: match a.method {
            MethodArg::Ik => "ik",
            MethodArg::Balanced => "balanced",
        },
        kick_foot,
        kick_foot_auto: side(auto_right),
        mirrored: info.mirrored,
        root_travel_m: travel,
        retarget: info,
        timings: t,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        let tm = &s.timings;
        println!(
            "{}: clip \"{}\", {} frames at {:.2} fps ({} filled), {:.3} s; {} foot{} (auto: {}){}; \
             human root travel {:.2} m; scale {:.3}, strike at {:.3} s",
            s.out,
            s.clip,
            s.frames,
            s.fps,
            s.filled_frames.len(),
            s.duration_s,
            s.kick_foot,
            if s.mirrored { ", mirrored to the right" } else { "" },
            s.kick_foot_auto,
            if a.kick_foot == KickFootArg::Auto {
                ""
            } else {
                " overridden"
            },
            s.root_travel_m,
            info.scale,
            info.strike_time_s
        );
        println!("  landmarks: {}", s.landmarks);
        if let Some(p) = &s.contact_sheet {
            println!("  contact sheet: {p}");
        }
        let extract = match (a.video.is_some(), tm.extract_pose_s, tm.extract_pose_frames_per_s) {
            (true, Some(p), Some(f)) => format!(
                "extract {:.2} s (pose {p:.2} s, {f:.1} frames/s, {:.1} after the first, which loads the model; {:.2} s CPU)",
                tm.extract_s,
                tm.extract_pose_steady_frames_per_s.unwrap_or(f64::NAN),
                tm.extract_pose_cpu_s.unwrap_or(f64::NAN)
            ),
            (true, _, _) => format!("extract {:.2} s", tm.extract_s),
            (false, _, _) => "extract none (landmark file given)".to_string(),
        };
        println!(
            "  time: {extract}, convert {:.3} s, retarget {:.3} s, write {:.3} s{}, total {:.2} s",
            tm.convert_s,
            tm.retarget_s,
            tm.write_s,
            tm.plots_s.map_or(String::new(), |p| format!(", plots {p:.2} s")),
            tm.total_s
        );
    }
    Ok(())
}
