//! `marta eval`: a kick policy evaluated as in thesis Table 4 over many seeded simulated
//! episodes, by the evaluation engine beside the environment ([`marta_sim::eval`]: ramp,
//! one kick, hold through the runtime's control loop; metrics by the `[safety]` table).
//! This command keeps the arguments, the report and the plots, and records the episodes
//! for `--foxglove` (the live view) and `--video` (an animation per episode) through the
//! engine's [`EpisodeRecorder`] hook.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use clap::Args;
use marta_runtime::control::{LoopConfig, StandPose};
use marta_runtime::recorder::{LogHeader, Record, Recorder};
use marta_sim::env::HIT_DISPLACEMENT_M;
use marta_sim::eval::mujoco::{DTerm, MujocoSettings};
use marta_sim::eval::{
    aggregate, check_clip, mean_std, run_episodes_recorded, Aggregate, Engine, EpisodeMetrics, EpisodeRecorder,
    EvalSetup, PushSpec, Track,
};
use marta_sim::eval_support::EvalProbe;
use marta_sim::model::RobotModel;
use marta_sim::motion::keypoints::Keypoint;
use marta_sim::motion::reference::ReferenceMotion;
use plotters::prelude::*;
use serde::Serialize;

use crate::foxglove_out::{Channels, LiveView};
use crate::load_config;
use crate::log_render::{render_records, LogRenderer, Rendered};
use crate::policy_cmd::{load_policy, LoadedPolicy};
use crate::video::VideoFormat;

/// `marta eval`
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The ONNX policy.
    #[arg(long)]
    pub policy: PathBuf,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// The reference motion the policy imitates (pose and ankle errors; the ball is where
    /// the policy's contract puts it).
    /// Default: the shipped reference (`sim/data/motion/*_ref.json`) of the policy's clip.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Episodes, in [1, 100000].
    #[arg(long, default_value_t = 50, allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 100_000))]
    pub episodes: usize,
    /// Seconds of policy per episode (after the ramp), in [0.01, 600] (default: the
    /// policy's clip duration, one kick, or 2 s for a policy without a clip). An episode
    /// is one kick: longer than the clip is refused (the phase never wraps).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.01, MAX_EPISODE_S))]
    pub seconds: Option<f64>,
    /// Min-jerk ramp to the policy's start pose, s, in [0.2, 60].
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.2, 60.0))]
    pub ramp: f64,
    /// After the kick, run the policy with its phase held at 0 for this long before the
    /// hold, s, in [0, 60], as the deployed loop's settle. Default: the stand the policy
    /// trained on after its kick (`marta.trained_stand_s`), 0 for a policy trained on a
    /// looping clip.
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 60.0))]
    pub settle: Option<f64>,
    /// Hold of the last targets after the policy, s, in [0, 60]; upright is judged at its
    /// end (default: the config's `[safety] upright_hold_s`, 2 s).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 60.0))]
    pub hold: Option<f64>,
    /// Seed of episode 0 (episode i uses seed + i), in [0, 18446744073709551615].
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, u64::MAX))]
    pub seed: u64,
    /// Threads the episodes run on, in [1, 64].
    #[arg(long, default_value_t = 2, allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 64))]
    pub threads: usize,
    /// Multiplies every servo's stall torque, in [0.1, 10].
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.1, 10.0))]
    pub torque_scale: f64,
    /// Write the plots (ankles_top.png, pelvis_top.png, chest_height.png,
    /// min_foot_ball.png, ball_travel.png) into this folder.
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Serve the episodes live to Foxglove (WebSocket; the channels of `marta log export
    /// --mcap`, the simulator's ball included) on HOST:PORT (default 127.0.0.1:8765; port 0
    /// picks a free one). One episode at a time, at the pace of its clock (real time), its
    /// clock continuing the last served one's; an episode that starts while another is served
    /// (--threads > 1) is not served. Fed from the flight recorder's thread, never from the
    /// control loop; the metrics are the same with or without it.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove: Option<String>,
    /// Write one animation per episode into this folder (`episode_0000.gif`, ...): the
    /// measured robot from the side and from above, the ball, the reference's pose and key
    /// points ghosted (`marta log render`'s frames).
    #[arg(long, value_name = "DIR")]
    pub video: Option<PathBuf>,
    /// The format of --video's animations.
    #[arg(long, value_enum, default_value_t = VideoFormat::Gif)]
    pub video_format: VideoFormat,
    /// Control cycles per animation frame of --video, in [1, 1000].
    #[arg(long, default_value_t = 3, allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 1000))]
    pub video_every: usize,
    /// Width of each of --video's two panels, px, in [100, 2000].
    #[arg(long, default_value_t = 320, allow_hyphen_values = true, value_parser = crate::args::int_in(100u32, 2000))]
    pub video_panel: u32,
    /// Print only the JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// Domain randomisation: each episode's world (servos, armature, masses, friction,
    /// latency, IMU, ball) drawn from the config's `[randomize]` table and the episode's
    /// seed, as `marta-train --randomize` trains; the draws are in the JSON per episode.
    /// With `--engine mujoco` the same draws apply where the MuJoCo world models them
    /// (all but the ball's restitution).
    #[arg(long)]
    pub randomize: bool,
    /// The physics engine: the project's rapier simulator, or MuJoCo (a model generated
    /// from the URDF and the config alone, in `.venv-mujoco`: `bash scripts/setup-python.sh
    /// --mujoco`; `MARTA_MUJOCO_VENV=DIR` names another environment). The episode protocol,
    /// the control loop and the metrics are the same.
    #[arg(long, value_enum, default_value_t = EngineArg::Rapier)]
    pub engine: EngineArg,
    /// What the MX-64's D register acts on, in either engine: the position error's
    /// derivative (`error`, the e-manual's PID: a goal step kicks it) or the measured
    /// position's (`position`). The firmware does not publish which.
    #[arg(long, value_enum, default_value_t = DTermArg::Error)]
    pub d_term: DTermArg,
    /// The interval the servo differentiates over, ms, in [1, 100] (whole physics steps
    /// of 1 ms).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 100.0))]
    pub d_interval_ms: f64,
    /// A horizontal impulse of N_S newton-seconds on the torso's centre of mass at a
    /// random instant of the reference's single support (its direction random too; both
    /// drawn from the episode's seed, the same in both engines, listed per episode in the
    /// JSON), in [0, 20].
    #[arg(long, value_name = "N_S", allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 20.0))]
    pub push: Option<f64>,
}

/// `--engine`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EngineArg {
    /// rapier3d (`sim/`).
    Rapier,
    /// MuJoCo (`tools/mujoco/marta_mujoco.py`).
    Mujoco,
}

/// `--d-term`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DTermArg {
    /// d(error)/dt.
    Error,
    /// -d(position)/dt.
    Position,
}

/// The MuJoCo world's settings for `--engine mujoco`, or the error that says what to do.
fn mujoco_settings(a: &EvalArgs) -> anyhow::Result<MujocoSettings> {
    let script = crate::paths::in_checkout(marta_sim::eval::mujoco::WORLD_SCRIPT);
    ensure!(
        script.is_file(),
        "--engine mujoco: the MuJoCo world {} was not found: run marta inside a checkout of the project",
        script.display()
    );
    let root = script
        .ancestors()
        .nth(3)
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    let python = marta_sim::eval::mujoco::python_in(&root);
    ensure!(
        python.is_file(),
        "--engine mujoco: the MuJoCo environment {} is missing: run `bash scripts/setup-python.sh --mujoco` in {}",
        python.display(),
        root.display()
    );
    Ok(MujocoSettings {
        python,
        script,
        config: a.config.clone(),
        d_term: a.d_term.into(),
        d_interval_ms: a.d_interval_ms,
    })
}

impl From<DTermArg> for DTerm {
    fn from(a: DTermArg) -> Self {
        match a {
            DTermArg::Error => DTerm::Error,
            DTermArg::Position => DTerm::Position,
        }
    }
}

/// The shipped reference motion of the policies before the video reference (the DeepMimic
/// kick retargeted to Marta), also the reference of a policy that names no clip.
pub fn default_reference_path() -> PathBuf {
    crate::paths::in_checkout("sim/data/motion/kick_ref.json")
}

/// The shipped reference motion (`sim/data/motion/*_ref.json`) whose clip id is `clip`
/// (`""`, a policy without a clip: [`default_reference_path`]), with its path. An error names
/// the clip and the folder when none is.
pub fn shipped_reference_for(clip: &str) -> anyhow::Result<(PathBuf, ReferenceMotion)> {
    let default = default_reference_path();
    if clip.is_empty() {
        return Ok((default.clone(), load_reference(&default)?));
    }
    let dir = default.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("cannot list the shipped reference motions in {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with("_ref.json"))
        })
        .collect();
    files.sort();
    for f in files {
        if let Ok(r) = ReferenceMotion::load(&f) {
            if r.meta.clip_id == clip {
                return Ok((f, r));
            }
        }
    }
    bail!(
        "the policy imitates clip \"{clip}\", and no shipped reference motion in {} is that clip (pass --reference)",
        dir.display()
    )
}

fn load_reference(path: &Path) -> anyhow::Result<ReferenceMotion> {
    ReferenceMotion::load(path).with_context(|| format!("cannot load reference motion {}", path.display()))
}

/// The summary `marta eval --json` prints.
#[derive(Debug, Serialize)]
struct EvalSummary {
    policy: String,
    reference: String,
    episodes: usize,
    #[serde(flatten)]
    figures: Aggregate,
    rate_hz: f64,
    seconds: f64,
    ramp_s: f64,
    settle_s: f64,
    hold_s: f64,
    seed: u64,
    threads: usize,
    torque_scale: f64,
    /// Episodes drawn from the `[randomize]` ranges.
    randomize: bool,
    /// The physics engine (`rapier` or `mujoco`).
    engine: &'static str,
    /// The servos' D-term reading (`--d-term`, `--d-interval-ms`), both engines.
    d_reading: DReadingSummary,
    /// The push's impulse (`--push`), N s.
    #[serde(skip_serializing_if = "Option::is_none")]
    push_n_s: Option<f64>,
    /// Per MX servo, the seconds of one kick and its settle spent above its configured P
    /// gain (the policy's gain schedule against `marta.toml`), joint order.
    above_configured_p_s: Vec<JointSeconds>,
    /// The ball model: `(mass kg, restitution, rolling resistance)` of the nominal ball.
    ball: BallSummary,
    wall_s: f64,
    /// The live view's address (`--foxglove`).
    #[serde(skip_serializing_if = "Option::is_none")]
    foxglove: Option<String>,
    /// The animations written (`--video`), in episode order.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    videos: Vec<Rendered>,
    per_episode: Vec<EpisodeMetrics>,
}

/// Seconds of one joint.
#[derive(Debug, Serialize)]
struct JointSeconds {
    joint: String,
    s: f64,
}

/// The servos' D-term reading of an evaluation.
#[derive(Debug, Serialize)]
struct DReadingSummary {
    d_term: DTerm,
    d_interval_ms: f64,
}

/// The nominal ball of an evaluation (the simulator's `BallModel`).
#[derive(Debug, Serialize)]
struct BallSummary {
    model: &'static str,
    mass_kg: f64,
    restitution: f64,
    rolling_resistance: f64,
    roll_distance_at_1_m_s_m: f64,
}

/// A per-episode value of the table (`None`: not measured).
type Column<'a> = &'a dyn Fn(&EpisodeMetrics) -> Option<f64>;

/// Longest episode, s (the bound of `--seconds`).
const MAX_EPISODE_S: f64 = 600.0;

/// Run `marta eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let wall = Instant::now();
    // --episodes, --threads, --ramp, --hold, --torque-scale: ranges in their parsers.
    let cfg = Arc::new(load_config(&a.config)?);
    // The contract, checked as `marta run` does (one loader), before any episode.
    let LoadedPolicy {
        policy,
        rate_hz: rate,
        expected,
        bytes,
    } = load_policy(&cfg, &a.policy, None)?;
    let contract = policy.contract().clone();
    drop(policy);
    let (reference_path, reference) = match &a.reference {
        Some(p) => (p.clone(), load_reference(p)?),
        None => shipped_reference_for(&contract.reference_clip)?,
    };
    reference
        .check_robot(&cfg)
        .with_context(|| format!("reference motion {}", reference_path.display()))?;
    if let Some(warning) = check_clip(&contract, &reference, &reference_path)? {
        if !a.json {
            eprintln!("warning: {warning}");
        }
    }

    let seconds = a.seconds.unwrap_or(if contract.clip_duration_s > 0.0 {
        contract.clip_duration_s
    } else {
        2.0
    });
    // --seconds is bounded by its parser; the clip's duration comes from the file.
    ensure!(
        seconds > 0.0 && seconds <= MAX_EPISODE_S,
        "{}: clip duration {seconds} s is outside (0, {MAX_EPISODE_S}]; give --seconds",
        a.policy.display()
    );
    ensure!(
        contract.clip_duration_s <= 0.0 || seconds <= contract.clip_duration_s + 0.5 / rate,
        "--seconds {seconds} is longer than the policy's clip ({} s): an episode is one kick, whose phase never wraps",
        contract.clip_duration_s
    );
    let period_s = 1.0 / rate;
    let hold_s = a.hold.unwrap_or(cfg.safety.upright_hold_s);
    let settle_s = a.settle.unwrap_or(contract.trained_stand_s.unwrap_or(0.0));
    let lc = LoopConfig {
        period_ns: (period_s * 1e9).round() as u64,
        // An episode: ramp, one kick of `seconds`, the settle, then the hold (no recovery,
        // no stand).
        duration_ns: 0,
        kicks: 1,
        kick_ns: (seconds * 1e9).round() as u64,
        recover_s: 0.0,
        settle_s,
        stand_pose: StandPose::Neutral,
        stand_s: 0.0,
        stand_after: false,
        ramp_s: a.ramp,
        hold_s,
        dry_run: false,
        clip_duration_s: contract.clip_duration_s,
        wall_clock: false,
    };
    let randomize = match (a.randomize, cfg.randomize) {
        (false, _) => None,
        (true, Some(r)) => Some(r),
        (true, None) => bail!(
            "--randomize: {} has no [randomize] table (the ranges to draw from)",
            a.config.display()
        ),
    };
    let engine = match a.engine {
        EngineArg::Rapier => Engine::Rapier,
        EngineArg::Mujoco => Engine::Mujoco(mujoco_settings(&a)?),
    };
    let push = match a.push {
        None => None,
        Some(impulse_n_s) => Some(PushSpec::in_single_support(impulse_n_s, &reference).with_context(|| {
            format!(
                "--push: the reference {} never lifts its kicking foot: there is no single support to push in",
                reference_path.display()
            )
        })?),
    };
    let model = Arc::new(RobotModel::new(&cfg)?);
    let probe = EvalProbe::new(&cfg, &model)?;
    let setup = EvalSetup {
        cfg: &cfg,
        model: &model,
        probe: &probe,
        reference: &reference,
        lc,
        period_s,
        seed: a.seed,
        torque_scale: a.torque_scale,
        randomize,
        engine,
        push,
        d_reading: marta_sim::servo::DTermReading {
            on_position: a.d_term == DTermArg::Position,
            interval_steps: a.d_interval_ms.round() as u32,
        },
    };
    if let Some(dir) = &a.video {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create --video {}", dir.display()))?;
    }
    let header = LogHeader::new(&cfg, period_s, format!("marta eval --policy {}", a.policy.display()));
    let live = match &a.foxglove {
        Some(addr) => {
            let live = LiveView::start(addr, &cfg, &header)?;
            eprintln!("foxglove: live view on {}", live.url());
            Some(live)
        }
        None => None,
    };
    let videos = match &a.video {
        Some(dir) => Some(Videos {
            dir: dir.clone(),
            renderer: LogRenderer::new(&cfg, a.video_panel, Some(reference.clone()))?,
            format: a.video_format,
            every: a.video_every,
            seed: a.seed,
        }),
        None => None,
    };
    let recording = EvalRecording::new(header, live.as_ref().map(LiveView::channels), videos);
    let bar = crate::progress::bar(a.episodes as u64, "episodes", a.json);
    let (per_episode, tracks) = run_episodes_recorded(
        &setup,
        &a.policy,
        &bytes,
        &expected,
        a.episodes,
        a.threads,
        &|| bar.inc(1),
        recording.as_ref().map(|r| r as &dyn EpisodeRecorder),
    )?;
    bar.finish_and_clear();
    let foxglove = live.map(|l| {
        let url = l.url().to_string();
        l.stop();
        url
    });
    let videos = match recording {
        Some(r) => r.into_videos()?,
        None => Vec::new(),
    };

    let configured = marta_runtime::gains::configured_p_gains(&cfg);
    let above = contract.gains_for(&cfg).seconds_above(&configured, seconds, settle_s);
    let above_configured_p_s = cfg
        .joints
        .iter()
        .zip(above)
        .filter(|(j, _)| j.gains.p().is_some())
        .map(|(j, s)| JointSeconds {
            joint: j.name.clone(),
            s,
        })
        .collect();
    let mut summary = summarise(
        &a,
        &reference_path,
        rate,
        seconds,
        settle_s,
        hold_s,
        per_episode,
        wall.elapsed().as_secs_f64(),
    );
    summary.foxglove = foxglove;
    summary.videos = videos;
    summary.above_configured_p_s = above_configured_p_s;
    if let (Some(dir), false) = (&a.video, a.json) {
        println!("{} animations in {}", summary.videos.len(), dir.display());
    }
    if let Some(dir) = &a.plots {
        let ref_track = reference_track(&reference, tracks.first(), period_s, seconds);
        // The ball where the episodes put it: the policy's contract offset from the standing
        // right ankle (a reference's own ball may sit elsewhere: same motion, other placement).
        let ball = marta_sim::robot::ball_at_offset(&model, &cfg, contract.ball_offset_m);
        plots(dir, &summary, &tracks, &ref_track, ball.into(), &probe)?;
        if !a.json {
            println!("plots in {}", dir.display());
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_table(&summary);
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn summarise(
    a: &EvalArgs,
    reference_path: &Path,
    rate: f64,
    seconds: f64,
    settle_s: f64,
    hold_s: f64,
    per_episode: Vec<EpisodeMetrics>,
    wall_s: f64,
) -> EvalSummary {
    EvalSummary {
        policy: a.policy.display().to_string(),
        reference: reference_path.display().to_string(),
        episodes: per_episode.len(),
        figures: aggregate(&per_episode),
        rate_hz: rate,
        seconds,
        ramp_s: a.ramp,
        settle_s,
        hold_s,
        seed: a.seed,
        threads: a.threads,
        torque_scale: a.torque_scale,
        randomize: a.randomize,
        engine: match a.engine {
            EngineArg::Rapier => "rapier",
            EngineArg::Mujoco => "mujoco",
        },
        d_reading: DReadingSummary {
            d_term: a.d_term.into(),
            d_interval_ms: a.d_interval_ms,
        },
        push_n_s: a.push,
        above_configured_p_s: Vec::new(),
        ball: {
            let b = marta_sim::robot::BallModel::TURF;
            BallSummary {
                model: "artificial turf: rolling resistance on the ground only, no damping",
                mass_kg: b.mass_kg,
                restitution: b.restitution,
                rolling_resistance: b.rolling_resistance,
                roll_distance_at_1_m_s_m: b.roll_distance_m(1.0),
            }
        },
        wall_s,
        foxglove: None,
        videos: Vec::new(),
        per_episode,
    }
}

/// `--video`: where and how the episodes are animated.
struct Videos {
    dir: PathBuf,
    renderer: LogRenderer,
    format: VideoFormat,
    every: usize,
    seed: u64,
}

/// No episode is being served live.
const FREE: usize = usize::MAX;

/// One episode's recording: its records for the animation, and whether it is served live.
#[derive(Default)]
struct EpisodeLog {
    records: Option<Arc<std::sync::Mutex<Vec<Record>>>>,
    live: bool,
    /// The last served record's shifted time, ns.
    last_ns: Arc<std::sync::atomic::AtomicU64>,
}

/// The episodes' recorders for `--foxglove` and `--video` (each episode a [`Recorder`]
/// without a file whose tap, on the recorder's thread, serves and/or keeps the records).
struct EvalRecording {
    header: LogHeader,
    period_ns: u64,
    live: Option<Arc<Channels>>,
    /// The episode served now ([`FREE`]: none).
    serving: std::sync::atomic::AtomicUsize,
    /// Where the next served episode's clock starts, ns.
    next_ns: std::sync::atomic::AtomicU64,
    videos: Option<Videos>,
    episodes: std::sync::Mutex<std::collections::BTreeMap<usize, EpisodeLog>>,
    written: std::sync::Mutex<Vec<(usize, Rendered)>>,
    errors: std::sync::Mutex<Vec<String>>,
}

impl EvalRecording {
    fn new(header: LogHeader, live: Option<Arc<Channels>>, videos: Option<Videos>) -> Option<Self> {
        if live.is_none() && videos.is_none() {
            return None;
        }
        Some(EvalRecording {
            period_ns: (header.period_s * 1e9).round() as u64,
            header,
            live,
            serving: std::sync::atomic::AtomicUsize::new(FREE),
            next_ns: std::sync::atomic::AtomicU64::new(0),
            videos,
            episodes: std::sync::Mutex::new(std::collections::BTreeMap::new()),
            written: std::sync::Mutex::new(Vec::new()),
            errors: std::sync::Mutex::new(Vec::new()),
        })
    }

    fn error(&self, e: String) {
        self.errors.lock().unwrap_or_else(|p| p.into_inner()).push(e);
    }

    /// The animations written, in episode order; the first failure of any.
    fn into_videos(self) -> anyhow::Result<Vec<Rendered>> {
        let errors = self.errors.into_inner().unwrap_or_else(|p| p.into_inner());
        if let Some(e) = errors.first() {
            bail!("{e}");
        }
        let mut w = self.written.into_inner().unwrap_or_else(|p| p.into_inner());
        w.sort_by_key(|(i, _)| *i);
        Ok(w.into_iter().map(|(_, r)| r).collect())
    }
}

impl EpisodeRecorder for EvalRecording {
    fn start(&self, i: usize) -> Option<Recorder> {
        use std::sync::atomic::Ordering;
        let live = self.live.clone().filter(|_| {
            self.serving
                .compare_exchange(FREE, i, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
        });
        let records = self
            .videos
            .as_ref()
            .map(|_| Arc::new(std::sync::Mutex::new(Vec::with_capacity(1024))));
        if live.is_none() && records.is_none() {
            // Another episode is being served and no animation is made.
            return None;
        }
        let ep = EpisodeLog {
            records: records.clone(),
            live: live.is_some(),
            last_ns: Arc::default(),
        };
        let (last, shift) = (ep.last_ns.clone(), self.next_ns.load(Ordering::Acquire));
        self.episodes.lock().unwrap_or_else(|p| p.into_inner()).insert(i, ep);
        // Served at the pace of the robot clock: the tap (the recorder's thread) waits for
        // each record's time; the loop never does (its ring holds 1024 records).
        let mut pace: Option<(Instant, u64)> = None;
        let tap = move |r: &Record| {
            if let Some(ch) = &live {
                let (w0, t0) = *pace.get_or_insert((Instant::now(), r.t_ns));
                let due = w0 + std::time::Duration::from_nanos(r.t_ns.saturating_sub(t0));
                std::thread::sleep(due.saturating_duration_since(Instant::now()));
                let mut shifted = *r;
                shifted.t_ns = r.t_ns + shift;
                last.store(shifted.t_ns, Ordering::Release);
                ch.log(&shifted);
            }
            if let Some(v) = &records {
                v.lock().unwrap_or_else(|p| p.into_inner()).push(*r);
            }
        };
        match Recorder::start(None, &self.header, Some(Box::new(tap))) {
            Ok(r) => Some(r),
            Err(e) => {
                self.error(format!("episode {i}: {e}"));
                None
            }
        }
    }

    fn finish(&self, i: usize, recorder: Recorder) {
        use std::sync::atomic::Ordering;
        if let Err(e) = recorder.finish() {
            self.error(format!("episode {i}: {e}"));
        }
        let ep = self
            .episodes
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&i)
            .unwrap_or_default();
        if ep.live {
            self.next_ns
                .store(ep.last_ns.load(Ordering::Acquire) + self.period_ns, Ordering::Release);
            self.serving.store(FREE, Ordering::Release);
        }
        if let (Some(v), Some(records)) = (&self.videos, ep.records) {
            let records = std::mem::take(&mut *records.lock().unwrap_or_else(|p| p.into_inner()));
            let out = v.dir.join(format!("episode_{i:04}.{}", v.format.extension()));
            let name = format!("episode {i} (seed {})", v.seed.wrapping_add(i as u64));
            match render_records(&v.renderer, &records, self.header.period_s, v.every, &name, &out) {
                Ok(r) => self.written.lock().unwrap_or_else(|p| p.into_inner()).push((i, r)),
                Err(e) => self.error(format!("episode {i}: {}: {e:#}", out.display())),
            }
        }
    }
}

fn print_table(s: &EvalSummary) {
    println!(
        "{}: {} episodes at {} Hz, {:.2} s of policy (ramp {} s, settle {} s, hold {} s), seed {}, {:.1} s wall{}",
        s.policy,
        s.episodes,
        s.rate_hz,
        s.seconds,
        s.ramp_s,
        s.settle_s,
        s.hold_s,
        s.seed,
        s.wall_s,
        format!(
            ", {}{}{}",
            s.engine,
            if s.randomize { ", randomised" } else { "" },
            s.push_n_s.map(|p| format!(", push {p} N s")).unwrap_or_default()
        )
    );
    let col = |f: Column| {
        let v: Vec<f64> = s.per_episode.iter().filter_map(f).filter(|x| x.is_finite()).collect();
        let (m, sd) = mean_std(v.iter().copied());
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (m, sd, lo, hi)
    };
    println!(
        "{:<22} {:>10} {:>10} {:>10} {:>10}",
        "metric", "mean", "std", "min", "max"
    );
    let rows: [(&str, Column); 8] = [
        ("cycle [s]", &|m| Some(m.cycle_s)),
        ("contact [s]", &|m| m.contact_s),
        ("ball travel [m]", &|m| Some(m.ball_travel_m)),
        ("min foot-ball [m]", &|m| Some(m.min_foot_ball_m)),
        ("chest height [m]", &|m| Some(m.chest_height_m)),
        ("torso tilt [deg]", &|m| Some(m.tilt_deg)),
        ("pose RMSE [deg]", &|m| m.pose_rmse_deg),
        ("ankle error [m]", &|m| m.ankle_error_m),
    ];
    for (name, f) in rows {
        let (m, sd, lo, hi) = col(f);
        println!("{name:<22} {m:>10.4} {sd:>10.4} {lo:>10.4} {hi:>10.4}");
    }
    println!(
        "{:<22} {:>9.1}%\n{:<22} {:>9.1}%\n{:<22} {:>10}",
        "upright", s.figures.upright_pct, "hit", s.figures.hit_pct, "faulted", s.figures.faulted
    );
    let stiff: Vec<&JointSeconds> = s.above_configured_p_s.iter().filter(|j| j.s > 0.0).collect();
    if let Some(top) = stiff.iter().max_by(|a, b| a.s.total_cmp(&b.s)) {
        println!(
            "{} of {} MX servos above their configured P, up to {:.2} s a kick ({})",
            stiff.len(),
            s.above_configured_p_s.len(),
            top.s,
            top.joint
        );
    }
    for m in s.per_episode.iter().filter(|m| !m.faults.is_empty()) {
        println!("episode {} ({}): {}", m.episode, m.ended_by, m.faults.join("; "));
    }
}

/// The reference's `(pelvis, left ankle, right ankle)` xy over the policy phase, shifted
/// so its pelvis at t = 0 is on the first plotted run's pelvis at its policy start.
fn reference_track(reference: &ReferenceMotion, first: Option<&Track>, period_s: f64, seconds: f64) -> Track {
    let r0 = reference.sample(0.0).root.translation;
    let shift = first
        .and_then(|t| t.first())
        .map_or([0.0; 2], |p| [p[0][0] - r0.x, p[0][1] - r0.y]);
    let n = (seconds / period_s).round() as usize;
    (0..=n)
        .map(|k| {
            let r = reference.sample(k as f64 * period_s);
            let xy = |k: Keypoint| {
                let p = r.robot_points[k.index()];
                [p.x + shift[0], p.y + shift[1]]
            };
            [xy(Keypoint::Pelvis), xy(Keypoint::LeftAnkle), xy(Keypoint::RightAnkle)]
        })
        .collect()
}

fn plots(
    dir: &Path,
    s: &EvalSummary,
    tracks: &[Track],
    ref_track: &Track,
    ball: [f64; 3],
    probe: &EvalProbe,
) -> anyhow::Result<()> {
    crate::plot::register_font()?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let e = |name: &str| {
        let p = dir.join(name);
        move |err: Box<dyn std::error::Error>| anyhow::anyhow!("drawing {}: {err}", p.display())
    };
    let p = dir.join("ankles_top.png");
    top_view(
        &p,
        (1400, 700),
        &[("right ankle", 2), ("left ankle", 1)],
        tracks,
        ref_track,
        ball,
    )
    .map_err(e("ankles_top.png"))?;
    let p = dir.join("pelvis_top.png");
    top_view(&p, (800, 700), &[("pelvis", 0)], tracks, ref_track, ball).map_err(e("pelvis_top.png"))?;

    let per = &s.per_episode;
    let standing = probe.torso_standing_height_m();
    per_run(
        &dir.join("chest_height.png"),
        "final chest (torso) height per run",
        "m",
        &per.iter().map(|m| m.chest_height_m).collect::<Vec<_>>(),
        &[
            (standing, GREEN, "standing"),
            (
                probe.limits().fall_height_fraction * standing,
                RED,
                "fall line ([safety] fall_height_fraction x standing)",
            ),
        ],
    )
    .map_err(e("chest_height.png"))?;
    per_run(
        &dir.join("min_foot_ball.png"),
        "minimum right foot to ball distance per run",
        "m",
        &per.iter().map(|m| m.min_foot_ball_m).collect::<Vec<_>>(),
        &[],
    )
    .map_err(e("min_foot_ball.png"))?;
    per_run(
        &dir.join("ball_travel.png"),
        "ball travel per run",
        "m",
        &per.iter().map(|m| m.ball_travel_m).collect::<Vec<_>>(),
        &[(HIT_DISPLACEMENT_M, RED, "hit threshold (1 cm)")],
    )
    .map_err(e("ball_travel.png"))?;
    Ok(())
}

/// Top view (x forward, y left) of one point's trajectories per panel: the runs (thin,
/// coloured), the reference (thick, black) and the ball (circle).
fn top_view(
    out: &Path,
    size: (u32, u32),
    panels: &[(&str, usize)],
    tracks: &[Track],
    ref_track: &Track,
    ball: [f64; 3],
) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(out, size).into_drawing_area();
    root.fill(&WHITE)?;
    let cells = root.split_evenly((1, panels.len()));
    let ball_r = 0.11;
    for (cell, &(name, which)) in cells.iter().zip(panels) {
        let pts = tracks
            .iter()
            .flatten()
            .chain(ref_track)
            .map(|p| p[which])
            .filter(|p| p[0].is_finite() && p[1].is_finite());
        let (mut x0, mut x1, mut y0, mut y1) = (ball[0] - ball_r, ball[0] + ball_r, ball[1] - ball_r, ball[1] + ball_r);
        for p in pts {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
            y0 = y0.min(p[1]);
            y1 = y1.max(p[1]);
        }
        // Equal scale on both axes (the cell's drawing area is about w x (h - caption)).
        let (w, h) = cell.dim_in_pixel();
        let aspect = f64::from(w.saturating_sub(60).max(1)) / f64::from(h.saturating_sub(90).max(1));
        let pad = 0.03;
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let mut hx = (x1 - x0) / 2.0 + pad;
        let mut hy = (y1 - y0) / 2.0 + pad;
        if hx / hy < aspect {
            hx = hy * aspect;
        } else {
            hy = hx / aspect;
        }
        let mut chart = ChartBuilder::on(cell)
            .caption(
                format!("{name}, top view ({} runs vs reference)", tracks.len()),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(50)
            .build_cartesian_2d((cx - hx)..(cx + hx), (cy - hy)..(cy + hy))?;
        chart
            .configure_mesh()
            .x_desc("x [m] (forward)")
            .y_desc("y [m] (left)")
            .label_style(("sans-serif", 12))
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                ref_track.iter().map(|p| (p[which][0], p[which][1])),
                BLACK.stroke_width(3),
            ))?
            .label("reference (x: t = 0)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(3)));
        if let Some(p) = ref_track.first() {
            chart.draw_series(std::iter::once(Cross::new(
                (p[which][0], p[which][1]),
                6,
                BLACK.stroke_width(2),
            )))?;
        }
        // The runs over the reference, each with its start marked.
        for (i, t) in tracks.iter().enumerate() {
            let c = Palette99::pick(i).mix(0.9);
            let s = chart.draw_series(LineSeries::new(
                t.iter().map(|p| (p[which][0], p[which][1])),
                c.stroke_width(2),
            ))?;
            if i == 0 {
                s.label("runs (o: policy start)")
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
            }
            if let Some(p) = t.first() {
                chart.draw_series(std::iter::once(Circle::new((p[which][0], p[which][1]), 4, c.filled())))?;
            }
        }
        chart
            .draw_series(LineSeries::new(
                (0..=64).map(|k| {
                    let a = k as f64 / 64.0 * std::f64::consts::TAU;
                    (ball[0] + ball_r * a.cos(), ball[1] + ball_r * a.sin())
                }),
                RGBColor(230, 120, 0).stroke_width(2),
            ))?
            .label("ball")
            .legend(|(x, y)| Circle::new((x + 8, y), 5, RGBColor(230, 120, 0).stroke_width(2)));
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 12))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// One value per run (points joined by a line), with labelled horizontal lines.
fn per_run(
    out: &Path,
    title: &str,
    unit: &str,
    values: &[f64],
    lines: &[(f64, RGBColor, &str)],
) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(out, (1000, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let fin = values.iter().copied().filter(|v| v.is_finite());
    let (mut lo, mut hi) = (0.0f64, f64::MIN);
    for v in fin.chain(lines.iter().map(|l| l.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi <= lo {
        hi = lo + 1e-3;
    }
    let pad = (hi - lo) * 0.08;
    let n = values.len();
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title} ({n} runs)"), ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..(n as f64 - 0.5), lo..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("run")
        .y_desc(unit)
        .label_style(("sans-serif", 12))
        .draw()?;
    let pts: Vec<(f64, f64)> = values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, &v)| (i as f64, v))
        .collect();
    chart.draw_series(LineSeries::new(pts.iter().copied(), BLUE.mix(0.4)))?;
    chart
        .draw_series(pts.iter().map(|&p| Circle::new(p, 4, BLUE.filled())))?
        .label("run")
        .legend(|(x, y)| Circle::new((x + 8, y), 4, BLUE.filled()));
    for &(y, c, label) in lines {
        chart
            .draw_series(LineSeries::new([(-0.5, y), (n as f64 - 0.5, y)], c.stroke_width(2)))?
            .label(label)
            .legend(move |(x, yy)| PathElement::new(vec![(x, yy), (x + 16, yy)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 12))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_is_found_by_the_policys_clip() {
        let (video, r) = shipped_reference_for("video-6_freekick").unwrap();
        assert_eq!(r.meta.clip_id, "video-6_freekick");
        assert!(
            video.ends_with("sim/data/motion/6_freekick_ref.json"),
            "{}",
            video.display()
        );
        assert_eq!(
            shipped_reference_for("deepmimic-kick").unwrap().0,
            default_reference_path()
        );
        assert_eq!(shipped_reference_for("").unwrap().0, default_reference_path());
        let e = shipped_reference_for("video-99_nothing").unwrap_err().to_string();
        assert!(e.contains("\"video-99_nothing\"") && e.contains("--reference"), "{e}");
    }
}
