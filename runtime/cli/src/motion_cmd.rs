//! `marta motion ...`: reference motions (thesis 4.3, 4.5; library in `marta_sim::motion`).
//!
//! ```text
//! marta motion retarget --clip deepmimic-kick|<humanoid3d_*.txt>|<joints1_rot_output.json>
//!                       [--method ik|balanced] [--kick-foot auto|left|right]
//!                       [--procedure 1|2] [--scale leg|none|<factor>] [--pelvis-travel 0.5|none]
//!                       [--mirror auto|never|always] [--fps 25] [--skeleton humanoid3d.txt] --out ref.json
//! marta motion plot     --ref ref.json --out plot.png
//! marta motion goals    --ref ref.json [--rate 100] [--out goals.json [--json]]
//! marta motion replay   --ref ref.json [--episodes 50] [--seed 0] [--threads 2] [--json]
//!                       (open-loop through the servo model; --kinematic [--seconds S] [--dt 0.01]
//!                       teleports the robot through the reference instead)
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::bail;
use clap::{Args, Subcommand, ValueEnum};
use marta_sim::model::RobotModel;
use marta_sim::motion::reference::Procedure;
use marta_sim::motion::retarget::{Mirror, Scale};
use marta_sim::motion::{self, deepmimic, soccerkicks, ClipFormat, Keypoint, KeypointClip, ReferenceMotion};
use plotters::prelude::*;
use serde::Serialize;

use crate::load_config;

/// `marta motion ...`
#[derive(Debug, Subcommand)]
pub enum MotionCommand {
    /// Retarget a human kick to Marta (Procedure-2 positions, Procedure-1 angles) and
    /// write the reference motion as JSON.
    Retarget(RetargetArgs),
    /// Draw a reference: top view of the pelvis and ankles (thesis Fig. 27, 33), side
    /// view of the kicking ankle, joint angles against time.
    Plot(PlotArgs),
    /// Play a reference open-loop through the simulator's servo model over seeded
    /// episodes (ramp, clip, ramp back, 2 s hold) and report upright, hit, ball travel,
    /// pose RMSE and the CoM margin; `--kinematic` teleports the robot instead.
    Replay(ReplayArgs),
    /// The open-loop servo goals of a reference (its angles with the gravity feed-forward
    /// at its gain profile), sampled at a fixed rate, as JSON: what the replay writes and
    /// what a residual policy's action prior is fitted to.
    Goals(GoalsArgs),
    /// GIF of one open-loop replay in the simulator (side and top view) next to the
    /// clip's human skeleton.
    Animate(crate::motion_anim::AnimateArgs),
    /// From a video of a human kick to a reference: pose (BlazePose), landmark file, retarget.
    FromVideo(crate::from_video_cmd::FromVideoArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum MethodArg {
    /// Per-joint inverse kinematics of every frame (the DeepMimic reference's method).
    Ik,
    /// The balancing optimisation (support foot fixed, CoM over the pads, servo speeds).
    Balanced,
}

/// Which foot kicks in the human's clip (`marta motion retarget --kick-foot`, `marta motion
/// from-video --kick-foot`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum KickFootArg {
    /// The ankle with the higher peak horizontal speed (`motion::retarget::kicking_foot`).
    Auto,
    /// The left foot: the clip is mirrored into a right-footed reference.
    Left,
    /// The right foot: the clip is used as it is.
    Right,
}

impl KickFootArg {
    /// The kicking foot as the balanced retarget takes it.
    pub(crate) fn foot(self) -> motion::events::KickFoot {
        match self {
            KickFootArg::Auto => motion::events::KickFoot::Auto,
            KickFootArg::Left => motion::events::KickFoot::Given(motion::events::Foot::Left),
            KickFootArg::Right => motion::events::KickFoot::Given(motion::events::Foot::Right),
        }
    }

    /// The per-joint retarget's mirroring for this kicking foot: a left-footed clip is
    /// mirrored into a right-footed reference (`marta motion from-video`, which has no
    /// `--mirror` of its own).
    pub(crate) fn mirror(self) -> Mirror {
        match self {
            KickFootArg::Auto => Mirror::Auto,
            KickFootArg::Left => Mirror::Always,
            KickFootArg::Right => Mirror::Never,
        }
    }
}

/// Where the balanced retarget places the ball (`marta motion retarget --ball`, `marta
/// motion from-video --ball`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum BallArg {
    /// Where the kicking toe is at the human's kick instant.
    KickInstant,
    /// Where the swing's toe moves forward fastest below the ball's centre: a harder
    /// strike, less robust (`BallPlacement::FastestLow`).
    FastestLow,
}

impl BallArg {
    /// The placement as the balanced retarget takes it.
    pub(crate) fn placement(self) -> motion::balance::BallPlacement {
        match self {
            BallArg::KickInstant => motion::balance::BallPlacement::KickInstant,
            BallArg::FastestLow => motion::balance::BallPlacement::FastestLow,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum MirrorArg {
    Auto,
    Never,
    Always,
}

/// The balanced retarget's options (`marta motion retarget`, `marta motion from-video`).
#[derive(Debug, Clone, Args)]
pub(crate) struct BalanceArgs {
    /// Where the ball is placed (`balanced` only; default kick-instant).
    #[arg(long, value_enum)]
    ball: Option<BallArg>,
    /// The joint-speed bound through the strike (lift-off's end to the human's kick
    /// instant), a fraction of each servo's no-load speed in [0.05, 1] (`balanced` only;
    /// default 0.35, the bound of every phase).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.05, 1.0))]
    strike_speed: Option<f64>,
    /// How strongly the arms follow the human's through the swing, in [0, 10] (`balanced`
    /// only; default 0.2; 0: they stay near the neutral pose).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 10.0))]
    arm_weight: Option<f64>,
}

impl BalanceArgs {
    /// The first balanced-only option given, by its flag.
    fn given(&self) -> Option<&'static str> {
        [
            (self.ball.is_some(), "--ball"),
            (self.strike_speed.is_some(), "--strike-speed"),
            (self.arm_weight.is_some(), "--arm-weight"),
        ]
        .into_iter()
        .find_map(|(given, flag)| given.then_some(flag))
    }

    fn options(&self, procedure: Procedure, kick_foot: motion::events::KickFoot) -> motion::balance::BalanceOptions {
        let d = motion::balance::BalanceOptions::default();
        motion::balance::BalanceOptions {
            procedure,
            kick_foot,
            ball: self.ball.map_or(d.ball, BallArg::placement),
            strike_speed_fraction: self.strike_speed.unwrap_or(d.strike_speed_fraction),
            arm_weight: self.arm_weight.unwrap_or(d.arm_weight),
        }
    }
}

/// `marta motion retarget`
#[derive(Debug, Args)]
pub struct RetargetArgs {
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// `deepmimic-kick` (the shipped clip), a DeepMimic motion file, a SoccerKicks
    /// `joints1_rot_output.json` or a landmark file (`marta-landmarks/1`, as `marta motion
    /// from-video` writes; told apart by their content).
    #[arg(long)]
    clip: String,
    /// DeepMimic skeleton of a motion file (default: the shipped humanoid3d.txt).
    #[arg(long)]
    skeleton: Option<PathBuf>,
    /// Frame rate of a SoccerKicks file, frames/s, in [1, 1000].
    #[arg(long, default_value_t = soccerkicks::FPS, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 1000.0))]
    fps: f64,
    /// Clip id recorded in the reference (default: from the clip's name).
    #[arg(long)]
    id: Option<String>,
    /// What the policy imitates, in [1, 2]: 1 = joint angles (IK), 2 = rescaled positions.
    #[arg(long, default_value_t = 1, allow_hyphen_values = true, value_parser = crate::args::int_in(1u8, 2))]
    procedure: u8,
    /// `leg` (Marta's leg length over the human's), `none`, or a factor in [0.1, 10].
    #[arg(long, default_value = "leg", allow_hyphen_values = true, value_parser = scale_arg)]
    scale: String,
    /// Pelvis travel along x from the first to the last frame, m, in [-5, 5], or `none`
    /// (thesis 5.3: 0.5).
    #[arg(long, default_value = "0.5", allow_hyphen_values = true, value_parser = travel_arg)]
    pelvis_travel: String,
    /// Mirror a left-footed kick (auto), never, or always (`ik` only: `balanced`
    /// always mirrors a left-footed kick).
    #[arg(long, value_enum, default_value_t = MirrorArg::Auto)]
    mirror: MirrorArg,
    /// `ik`: per-joint IK (scale, travel and mirror options apply); `balanced`: the
    /// optimisation that Marta can perform open-loop.
    #[arg(long, value_enum, default_value_t = MethodArg::Ik)]
    method: MethodArg,
    /// The kicking foot (`balanced`): found from the motion, or given.
    #[arg(long, value_enum, default_value_t = KickFootArg::Auto)]
    kick_foot: KickFootArg,
    #[command(flatten)]
    balance: BalanceArgs,
    /// Where to write the reference.
    #[arg(long)]
    out: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// `marta motion plot`
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// The robot configuration (the reference is checked against it).
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// The reference motion.
    #[arg(long = "ref")]
    reference: PathBuf,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Image width, px, in [400, 8000].
    #[arg(long, default_value_t = 1400, allow_hyphen_values = true, value_parser = crate::args::int_in(400u32, 8000))]
    width: u32,
    /// Image height, px, in [400, 8000].
    #[arg(long, default_value_t = 1000, allow_hyphen_values = true, value_parser = crate::args::int_in(400u32, 8000))]
    height: u32,
    /// Print what was written as JSON.
    #[arg(long)]
    json: bool,
}

/// `marta motion replay`
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// The reference motion.
    #[arg(long = "ref")]
    reference: PathBuf,
    /// Episodes of the open-loop replay, in [1, 10000] (episode i uses seed + i).
    #[arg(long, default_value_t = 50, allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 10_000))]
    episodes: usize,
    /// Seed of episode 0, in [0, 18446744073709551615].
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, u64::MAX))]
    seed: u64,
    /// Threads of the open-loop replay, in [1, 64].
    #[arg(long, default_value_t = 2, allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 64))]
    threads: usize,
    /// Teleport the robot through the reference (no physics) instead.
    #[arg(long)]
    kinematic: bool,
    /// `--kinematic`: seconds to replay, in [0.01, 600] (default: one cycle; longer spans
    /// loop with the pelvis offset).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.01, 600.0))]
    seconds: Option<f64>,
    /// `--kinematic`: sample period, s, in [0.001, 0.1].
    #[arg(long, default_value_t = 0.01, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.001, 0.1))]
    dt: f64,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Open-loop: first trace one episode (the first seed) to stderr: the CoM beside the
    /// reference's, the torso tilt beside the reference's, the support foot's roll, pitch,
    /// slip and yaw on the ground, the kicking foot's height every 0.1 s, the joints off
    /// the reference and those near their stall torque.
    #[arg(long, conflicts_with = "kinematic")]
    trace: bool,
}

/// `marta motion goals`
#[derive(Debug, Args)]
pub struct GoalsArgs {
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// The reference motion.
    #[arg(long = "ref")]
    reference: PathBuf,
    /// Samples per second, in [1, 1000].
    #[arg(long, default_value_t = 100.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 1000.0))]
    rate: f64,
    /// Write the goals' JSON here instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
    /// With `--out`: print what was written as JSON (without `--out` the goals themselves
    /// are the JSON on stdout).
    #[arg(long)]
    json: bool,
}

/// Run a `marta motion` command.
pub fn run(cmd: MotionCommand) -> anyhow::Result<()> {
    match cmd {
        MotionCommand::Retarget(a) => retarget(a),
        MotionCommand::Plot(a) => plot(&a),
        MotionCommand::Replay(a) => replay(a),
        MotionCommand::Goals(a) => goals(&a),
        MotionCommand::Animate(a) => crate::motion_anim::animate(&a),
        MotionCommand::FromVideo(a) => crate::from_video_cmd::run(a),
    }
}

fn clip_id(path: &Path, format: ClipFormat) -> String {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("clip");
    match format {
        ClipFormat::DeepMimic => format!("deepmimic-{}", stem.trim_start_matches("humanoid3d_")),
        ClipFormat::SoccerKicks => {
            // Rendered/<kind>/<clip>/rot_output/joints1_rot_output.json -> <clip>.
            let parent = path.parent();
            let clip = match parent.and_then(|p| p.file_name()).and_then(|n| n.to_str()) {
                Some("rot_output") => parent
                    .and_then(|p| p.parent())
                    .and_then(|p| p.file_name())
                    .and_then(|n| n.to_str())
                    .unwrap_or(stem),
                _ => stem,
            };
            format!("soccerkicks-{clip}")
        }
    }
}

fn load_clip(a: &RetargetArgs) -> anyhow::Result<KeypointClip> {
    if a.clip == deepmimic::KICK_ID {
        let mut clip = deepmimic::kick_clip();
        if let Some(id) = &a.id {
            clip.id.clone_from(id);
        }
        return Ok(clip);
    }
    let path = Path::new(&a.clip);
    if !path.exists() {
        bail!(
            "--clip {}: no such file (and not \"{}\", the shipped clip)",
            a.clip,
            deepmimic::KICK_ID
        );
    }
    let text = motion::read_text(path)?;
    if text.contains(motion::landmarks::FORMAT) {
        // A landmark file (`marta motion from-video` writes them): the video's clip.
        let mut clip = motion::landmarks::load_clip(path)?;
        if let Some(id) = &a.id {
            clip.id.clone_from(id);
        }
        return Ok(clip);
    }
    let format = motion::detect_format(&text, &a.clip)?;
    let id = a.id.clone().unwrap_or_else(|| clip_id(path, format));
    Ok(match format {
        ClipFormat::DeepMimic => deepmimic::load_clip(path, a.skeleton.as_deref(), &id)?,
        ClipFormat::SoccerKicks => soccerkicks::load_clip(path, a.fps, &id)?,
    })
}

/// clap's check of `--scale` (a usage error, exit 2, naming the option).
fn scale_arg(s: &str) -> Result<String, String> {
    parse_scale(s).map(|_| s.to_string()).map_err(|e| e.to_string())
}

/// clap's check of `--pelvis-travel`.
fn travel_arg(s: &str) -> Result<String, String> {
    parse_travel(s).map(|_| s.to_string()).map_err(|e| e.to_string())
}

fn parse_scale(s: &str) -> anyhow::Result<Scale> {
    Ok(match s {
        "leg" => Scale::LegLength,
        "none" => Scale::Factor(1.0),
        f => Scale::Factor(
            crate::args::f64_in(0.1, 10.0)(f).map_err(|e| anyhow::anyhow!("{f} is not leg or none, and {e}"))?,
        ),
    })
}

fn parse_travel(s: &str) -> anyhow::Result<Option<f64>> {
    Ok(match s {
        "none" => None,
        v => Some(crate::args::f64_in(-5.0, 5.0)(v).map_err(|e| anyhow::anyhow!("{v} is not none, and {e}"))?),
    })
}

/// Retarget `clip` by `method`: per-joint IK with `opts`, or the balancing optimisation
/// (`opts.procedure`, the kicking foot `kick_foot`, the ball placed by `ball`; it mirrors a
/// left-footed kick itself).
pub(crate) fn retarget_with(
    method: MethodArg,
    clip: &KeypointClip,
    cfg: &marta_config::RobotConfig,
    model: &RobotModel,
    opts: &motion::RetargetOptions,
    kick_foot: motion::events::KickFoot,
    balance: &BalanceArgs,
) -> anyhow::Result<ReferenceMotion> {
    Ok(match method {
        MethodArg::Ik => {
            if let Some(flag) = balance.given() {
                return Err(crate::exit::with(
                    crate::exit::Status::Usage,
                    anyhow::anyhow!(
                        "{flag} is an option of the balanced retarget: give --method balanced, or leave {flag} out"
                    ),
                ));
            }
            motion::retarget(clip, cfg, model, opts)?
        }
        MethodArg::Balanced => {
            let o = balance.options(opts.procedure, kick_foot);
            motion::balance::retarget_balanced(clip, cfg, model, &o)?.reference
        }
    })
}

#[derive(Serialize)]
struct RetargetSummary<'a> {
    out: String,
    clip: &'a str,
    source: &'a str,
    procedure: u8,
    frames: usize,
    duration_s: f64,
    retarget: &'a motion::reference::RetargetInfo,
    clamped: Vec<(String, usize, f64)>,
}

fn retarget(a: RetargetArgs) -> anyhow::Result<()> {
    let mut inputs = vec![("--config", a.config.as_path()), ("--clip", Path::new(&a.clip))];
    inputs.extend(a.skeleton.as_deref().map(|s| ("--skeleton", s)));
    crate::args::refuse_overwrite(("--out", &a.out), &inputs)?;
    let cfg = load_config(&a.config)?;
    let model = RobotModel::new(&cfg)?;
    let clip = load_clip(&a)?;
    let opts = motion::RetargetOptions {
        procedure: if a.procedure == 1 {
            Procedure::One
        } else {
            Procedure::Two
        },
        scale: parse_scale(&a.scale)?,
        pelvis_travel_m: parse_travel(&a.pelvis_travel)?,
        mirror: match a.mirror {
            MirrorArg::Auto => Mirror::Auto,
            MirrorArg::Never => Mirror::Never,
            MirrorArg::Always => Mirror::Always,
        },
        ..motion::RetargetOptions::default()
    };
    let r = retarget_with(a.method, &clip, &cfg, &model, &opts, a.kick_foot.foot(), &a.balance)?;
    r.save(&a.out)?;
    let info = &r.meta.retarget;
    let clamped: Vec<(String, usize, f64)> = cfg
        .joint_names()
        .zip(info.clamped_frames.iter().zip(&info.clamp_excess_max_rad))
        .filter(|(_, (n, _))| **n > 0)
        .map(|(name, (n, e))| (name.to_string(), *n, e.to_degrees()))
        .collect();
    if a.json {
        let s = RetargetSummary {
            out: a.out.display().to_string(),
            clip: &r.meta.clip_id,
            source: &r.meta.source,
            procedure: a.procedure,
            frames: r.frames().len(),
            duration_s: r.duration_s(),
            retarget: info,
            clamped,
        };
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "{}: clip \"{}\", {} frames, {:.3} s, procedure {}; {} foot{}, turned {:.1} deg, scale {:.3}, pelvis travel {:.3} m ({}), pelvis {:.3} m high, strike at {:.3} s, ball at ({:.3}, {:.3}, {:.3}) m",
            a.out.display(),
            r.meta.clip_id,
            r.frames().len(),
            r.duration_s(),
            a.procedure,
            info.kicking_foot_in_clip,
            if info.mirrored { " (mirrored to the right)" } else { "" },
            info.yaw_rad.to_degrees(),
            info.scale,
            info.pelvis_travel_m,
            info.travel_mode,
            info.pelvis_height_m,
            info.strike_time_s,
            info.ball_m[0],
            info.ball_m[1],
            info.ball_m[2]
        );
        for (name, n, e) in &clamped {
            println!("  clamped to a limit: {name} in {n} frame(s), by up to {e:.1} deg");
        }
    }
    Ok(())
}

fn replay(a: ReplayArgs) -> anyhow::Result<()> {
    let cfg = Arc::new(load_config(&a.config)?);
    let r = ReferenceMotion::load_checked(&a.reference, &cfg)?;
    if !a.kinematic {
        return open_loop(&a, &r, cfg);
    }
    let rep = motion::replay::replay(&r, cfg, a.dt, a.seconds)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        println!(
            "{}: {} samples over {:.2} s; lowest pad {:.3} m; feet lifted to {:.3} / {:.3} m (left / right); ankles off the reference by up to {:.3} / {:.3} m, off the reference's own kinematics by {:.1e} / {:.1e} m; joints read back within {:.1e} rad",
            rep.clip,
            rep.samples,
            rep.seconds,
            rep.min_pad_z_m,
            rep.foot_max_z_m[0],
            rep.foot_max_z_m[1],
            rep.max_ankle_error_vs_points_m[0],
            rep.max_ankle_error_vs_points_m[1],
            rep.max_ankle_error_vs_fk_m[0],
            rep.max_ankle_error_vs_fk_m[1],
            rep.max_joint_readback_error_rad
        );
    }
    Ok(())
}

fn goals(a: &GoalsArgs) -> anyhow::Result<()> {
    let cfg = load_config(&a.config)?;
    let r = ReferenceMotion::load_checked(&a.reference, &cfg)?;
    let g = motion::replay::servo_goals(&r, &cfg, a.rate)?;
    let text = serde_json::to_string(&g)?;
    let Some(p) = &a.out else {
        println!("{text}");
        return Ok(());
    };
    std::fs::write(p, text + "\n").map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?;
    if a.json {
        let summary = serde_json::json!({
            "out": p.display().to_string(),
            "clip": g.clip,
            "samples": g.t_s.len(),
            "rate_hz": g.rate_hz,
            "duration_s": g.duration_s,
            "max_offset_rad": g.max_offset_rad,
        });
        println!("{summary}");
    } else {
        println!(
            "{}: {} goals of clip \"{}\" at {} Hz over {:.2} s; feed-forward up to {:.2} deg",
            p.display(),
            g.t_s.len(),
            g.clip,
            g.rate_hz,
            g.duration_s,
            g.max_offset_rad.to_degrees()
        );
    }
    Ok(())
}

fn open_loop(a: &ReplayArgs, r: &ReferenceMotion, cfg: Arc<marta_config::RobotConfig>) -> anyhow::Result<()> {
    if a.trace {
        motion::replay::trace_episode(r, &cfg, a.seed, &mut std::io::stderr().lock())?;
    }
    let started = std::time::Instant::now();
    let rep = motion::replay::open_loop(r, cfg, a.episodes, a.seed, a.threads)?;
    let wall = started.elapsed().as_secs_f64();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        println!(
            "{}: open-loop over {} episodes (seeds {}..{}): upright {:.0} %, hit {:.0} %, ball travel {:.3} m, pose RMSE {:.1} deg, min CoM margin {:.1} mm, time scale {:.2}, gain profile {}; {:.1} s of simulation each, {:.1} s wall",
            rep.clip,
            rep.episodes,
            rep.seed,
            rep.seed + rep.episodes as u64 - 1,
            rep.upright_pct,
            rep.hit_pct,
            rep.ball_travel_m,
            rep.pose_rmse_deg,
            rep.min_com_margin_m * 1e3,
            rep.time_scale,
            if rep.gain_profile { "applied" } else { "none (configured gains)" },
            rep.episode_s,
            wall
        );
    }
    Ok(())
}

// ---- plot -----------------------------------------------------------------------------

type Series = Vec<(f64, f64)>;

fn range(vals: impl Iterator<Item = f64>, pad: f64) -> std::ops::Range<f64> {
    let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| (l.min(v), h.max(v)));
    (lo - pad)..(hi + pad)
}

fn plot_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

fn plot(a: &PlotArgs) -> anyhow::Result<()> {
    crate::args::refuse_overwrite(("--out", &a.out), &[("--ref", &a.reference)])?;
    crate::plot::register_font()?;
    let cfg = load_config(&a.config)?;
    let r = ReferenceMotion::load_checked(&a.reference, &cfg)?;
    let d = r.duration_s();
    // Every 10 ms, and never more than MAX_PLOT_SAMPLES samples (the loader bounds the
    // duration; this bounds the memory of a plot whatever it is).
    const MAX_PLOT_SAMPLES: f64 = 100_000.0;
    let n = (d / 0.01).ceil().clamp(1.0, MAX_PLOT_SAMPLES) as usize;
    let step = d / n as f64;
    let samples: Vec<_> = (0..=n).map(|i| r.sample((i as f64 * step).min(d - 1e-9))).collect();
    // (x, y) for the top view, (x, z) for the side view.
    let (xy, xz) = (false, true);
    let track = |k: Keypoint, robot: bool, side: bool| -> Series {
        samples
            .iter()
            .map(|s| {
                let p = if robot {
                    s.robot_points[k.index()]
                } else {
                    s.points[k.index()]
                };
                (p.x, if side { p.z } else { p.y })
            })
            .collect()
    };
    let ball = r.meta.retarget.ball_m;

    let root = BitMapBackend::new(&a.out, (a.width, a.height)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let title = format!(
        "{}  (procedure {}, scale {:.3}, pelvis travel {:.2} m, strike {:.2} s)",
        r.meta.clip_id,
        u8::from(r.meta.procedure),
        r.meta.retarget.scale,
        r.meta.retarget.pelvis_travel_m,
        r.meta.retarget.strike_time_s
    );
    let root = root.titled(&title, ("sans-serif", 22)).map_err(plot_err)?;
    let (top, bottom) = root.split_vertically(a.height * 11 / 20);
    let (left, right) = top.split_horizontally(a.width / 2);

    // Top view (thesis Fig. 27, 33): x along the player-ball line, y to the left.
    let views = [
        (Keypoint::Pelvis, "pelvis", BLUE),
        (Keypoint::LeftAnkle, "left ankle", GREEN),
        (Keypoint::RightAnkle, "right ankle", RED),
    ];
    let all: Vec<(f64, f64)> = views
        .iter()
        .flat_map(|(k, _, _)| track(*k, false, xy).into_iter().chain(track(*k, true, xy)))
        .chain([(ball[0], ball[1])])
        .collect();
    let (xr, yr) = (
        range(all.iter().map(|p| p.0), 0.12),
        range(all.iter().map(|p| p.1), 0.12),
    );
    // Equal scales on both axes.
    let half = 0.5 * (xr.end - xr.start).max(yr.end - yr.start);
    let (cx, cy) = (0.5 * (xr.start + xr.end), 0.5 * (yr.start + yr.end));
    let mut chart = ChartBuilder::on(&left)
        .caption("top view (x: player-ball line, y: left), m", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("x, m")
        .y_desc("y, m")
        .draw()
        .map_err(plot_err)?;
    for (k, name, colour) in views {
        chart
            .draw_series(LineSeries::new(track(k, false, xy), colour.stroke_width(2)))
            .map_err(plot_err)?
            .label(format!("{name} (reference)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        if k != Keypoint::Pelvis {
            chart
                .draw_series(LineSeries::new(track(k, true, xy), colour.mix(0.4).stroke_width(1)))
                .map_err(plot_err)?
                .label(format!("{name} (Marta, IK angles)"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.mix(0.4)));
        }
    }
    chart
        .draw_series(std::iter::once(Circle::new((ball[0], ball[1]), 6, BLACK.filled())))
        .map_err(plot_err)?
        .label("ball")
        .legend(|(x, y)| Circle::new((x + 10, y), 4, BLACK.filled()));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(plot_err)?;

    // Side view of the kicking ankle and the pelvis.
    let side = [
        (Keypoint::Pelvis, "pelvis", BLUE),
        (Keypoint::RightAnkle, "right ankle", RED),
        (Keypoint::RightToe, "right toe", MAGENTA),
    ];
    let all: Vec<(f64, f64)> = side
        .iter()
        .flat_map(|(k, _, _)| track(*k, false, xz).into_iter().chain(track(*k, true, xz)))
        .collect();
    let mut chart = ChartBuilder::on(&right)
        .caption("side view (x-z), m", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(
            range(all.iter().map(|p| p.0), 0.05),
            range(all.iter().map(|p| p.1).chain([0.0]), 0.05),
        )
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("x, m")
        .y_desc("z, m")
        .draw()
        .map_err(plot_err)?;
    for (k, name, colour) in side {
        chart
            .draw_series(LineSeries::new(track(k, false, xz), colour.stroke_width(2)))
            .map_err(plot_err)?
            .label(format!("{name} (reference)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(track(k, true, xz), colour.mix(0.4).stroke_width(1)))
            .map_err(plot_err)?;
    }
    chart
        .draw_series(std::iter::once(Circle::new((ball[0], ball[2]), 6, BLACK.filled())))
        .map_err(plot_err)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(plot_err)?;

    // Joint angles.
    let joints = [
        ("RightPelvisPitch", RED),
        ("RightKneePitch", MAGENTA),
        ("RightAnklePitch", RGBColor(200, 120, 0)),
        ("LeftPelvisPitch", GREEN),
        ("LeftKneePitch", CYAN),
        ("HipPitch", BLUE),
        ("RightLegYaw", RGBColor(120, 60, 160)),
    ];
    let names: Vec<&str> = r.meta.joint_names.iter().map(String::as_str).collect();
    let curves: Vec<(&str, RGBColor, Series)> = joints
        .iter()
        .filter_map(|(name, c)| {
            let j = names.iter().position(|n| n == name)?;
            Some((
                *name,
                *c,
                samples.iter().map(|s| (s.t_s, s.q[j].to_degrees())).collect(),
            ))
        })
        .collect();
    let yr = range(curves.iter().flat_map(|c| c.2.iter().map(|p| p.1)), 5.0);
    // Head room for the legend above the curves.
    let yr = yr.start..(yr.end + 0.45 * (yr.end - yr.start));
    let mut chart = ChartBuilder::on(&bottom)
        .caption("joint angles (IK, clamped to Table 2), deg", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..d, yr.clone())
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc("t, s")
        .y_desc("deg")
        .draw()
        .map_err(plot_err)?;
    for (name, colour, pts) in curves {
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
            .map_err(plot_err)?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    let strike = r.meta.retarget.strike_time_s;
    chart
        .draw_series(LineSeries::new(
            vec![(strike, yr.start), (strike, yr.end)],
            BLACK.stroke_width(1),
        ))
        .map_err(plot_err)?
        .label("strike (kicking ankle's peak speed)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"out": a.out.display().to_string(), "clip": r.meta.clip_id, "samples": samples.len()})
        );
    } else {
        println!("{}: {} ({} samples)", a.out.display(), r.meta.clip_id, samples.len());
    }
    Ok(())
}
