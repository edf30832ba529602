//! `marta run`: a policy through the control loop, on the simulator (default) or the robot.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;
use clap::{Args, ValueEnum};
use marta_runtime::contract::ObservationBuilder;
use marta_runtime::control::{ControlLoop, EndedBy, LoopConfig, LoopReport, StandPose};
use marta_runtime::policy::Policy;
use marta_runtime::recorder::{LogHeader, Recorder};
use marta_runtime::rt::{self, RtOptions};
use marta_runtime::safety::{Guard, SafetyConfig};

use crate::load_config;
use crate::policy_cmd::{load_policy, LoadedPolicy};

/// Which robot to run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RobotKind {
    /// The rapier simulator, in-process.
    Sim,
    /// The real robot: the serial ports of --config (Dynamixel buses, UM7, foot boards).
    Hardware,
}

/// `--stand-pose`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StandArg {
    /// The configured neutral pose.
    Neutral,
    /// The policy's start pose (the clip's first frame).
    Start,
}

impl From<StandArg> for StandPose {
    fn from(a: StandArg) -> Self {
        match a {
            StandArg::Neutral => StandPose::Neutral,
            StandArg::Start => StandPose::Start,
        }
    }
}

/// `marta run`
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The robot: the simulator (default), or the hardware of --config.
    #[arg(long, value_enum, default_value_t = RobotKind::Sim)]
    pub robot: RobotKind,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// The ONNX policy.
    #[arg(long)]
    pub policy: PathBuf,
    /// Control rate, Hz, in [1, 1000] (default: the policy's own; a different one is refused).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 1000.0))]
    pub rate: Option<f64>,
    /// Length of the whole run (ramp, kicks, recoveries, standing), s, in [0.01, 86400].
    /// A kick that has begun is always finished and returned to the stand pose, so a
    /// length shorter than the kicks need (each: --ramp, the clip, --settle, --recover;
    /// --stand-s between) is refused. Default: what the kicks need plus 2 s standing; for
    /// a policy without a clip, 10 s.
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.01, 86400.0))]
    pub seconds: Option<f64>,
    /// Stand after the last kick until SIGINT/SIGTERM instead of ending at --seconds.
    #[arg(long, conflicts_with = "seconds")]
    pub forever: bool,
    /// Kicks, in [1, 100]: each a ramp to the start pose and one pass over the clip, then a
    /// return to the neutral stance and a stand.
    #[arg(long, default_value_t = 1, allow_hyphen_values = true, value_parser = crate::args::int_in(1u32, MAX_REPEAT))]
    pub repeat: u32,
    /// Stand between two kicks, s, in [0, 600].
    #[arg(long, default_value_t = 2.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, MAX_STAND_S))]
    pub stand_s: f64,
    /// Min-jerk return to the stand pose after a kick (and its settle), s, in [0, 30]
    /// (stretched to the guard's rate limit). Short by default: of 10 s runs of the shipped
    /// kick on seeds 0-4 a 1 s return stood in none, 0.5 s (about the rate limit's
    /// shortest) in 2 without a settle, 3 with the default 0.5 s settle.
    #[arg(long, default_value_t = 0.5, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, MAX_RECOVER_S))]
    pub recover: f64,
    /// After each kick, run the policy with its phase held at 0 for this long before the
    /// return, s, in [0, 60]. Default: the stand the policy trained on after its kick (its
    /// contract's `marta.trained_stand_s`); for a policy trained on a looping clip (no
    /// such key), 0.5 s: such a kick ends off balance, and of 10 s runs of the first
    /// shipped kick on seeds 0-19, 0.5 s stood in 6, none in 2 (policies/README.md).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 60.0))]
    pub settle: Option<f64>,
    /// The pose a kick returns to and stands in.
    #[arg(long, value_enum, default_value_t = StandArg::Neutral)]
    pub stand_pose: StandArg,
    /// Flight log file.
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Serve the run live to Foxglove (WebSocket, the channels of `marta log export --mcap`)
    /// on HOST:PORT (default 127.0.0.1:8765; port 0 picks a free one). Fed from the flight
    /// recorder's thread, never from the control loop.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove: Option<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Never enable torque, never write targets (in the simulator the robot hangs from its
    /// pelvis).
    #[arg(long)]
    pub dry_run: bool,
    /// Min-jerk ramp to the policy's start pose, s, in [0.2, 60].
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.2, 60.0))]
    pub ramp: f64,
    /// Hold after stop/fault before torque off, s, in [0.1, 60].
    #[arg(long, default_value_t = 0.5, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.1, 60.0))]
    pub hold: f64,
    /// Simulator: run at wall-clock speed (real-time mode).
    #[arg(long)]
    pub real_time: bool,
    /// SCHED_FIFO priority for the loop thread, in [1, 99].
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::int_in(1i32, 99))]
    pub fifo: Option<i32>,
    /// mlockall the process.
    #[arg(long)]
    pub mlockall: bool,
    /// Pin the loop thread to this CPU, in [0, 1023].
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::int_in(0usize, 1023))]
    pub cpu: Option<usize>,
    /// Simulator seed, in [0, 18446744073709551615].
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, u64::MAX))]
    pub seed: u64,
}

/// Summary printed by `marta run --json`.
#[derive(Debug, serde::Serialize)]
struct RunSummary {
    policy: String,
    robot: &'static str,
    rate_hz: f64,
    #[serde(flatten)]
    report: LoopReport,
    inference: marta_runtime::control::Percentiles,
    log: Option<String>,
    log_records: u64,
    /// The live view's address (`--foxglove`).
    foxglove: Option<String>,
    rt_warnings: Vec<String>,
    /// Simulator: upright at the end by the `[safety]` table (torso tilt < 20 deg, every
    /// fall link at >= 0.8 of its standing height).
    upright_at_end: Option<bool>,
    /// Simulator: the torso's tilt from vertical at the end (noiseless IMU), deg.
    tilt_at_end_deg: Option<f64>,
    /// Simulator: how far the pelvis moved from its start, m.
    pelvis_moved_m: Option<f64>,
}

/// Most kicks one run may make.
const MAX_REPEAT: u32 = 100;
/// Longest stand between kicks, s.
const MAX_STAND_S: f64 = 600.0;
/// Longest return to the neutral stance, s.
const MAX_RECOVER_S: f64 = 30.0;
/// `--settle` of a policy trained on a looping clip (its contract has no trained stand).
const LOOPED_POLICY_SETTLE_S: f64 = 0.5;
/// The default `--seconds` stands this long after the last kick's return, s: the hold
/// after which `marta eval` judges upright (`[safety]`'s strict definition).
const DEFAULT_END_STAND_S: f64 = 2.0;
/// The default `--seconds` of a policy without a clip, s.
const CLIPLESS_SECONDS: f64 = 10.0;

/// The run's length, s: `--seconds`, refused when shorter than the kicks need
/// ([`LoopConfig::planned_s`]: a begun kick is always finished, so such a run would
/// overrun it), or by default the kicks plus [`DEFAULT_END_STAND_S`].
fn run_seconds(seconds: Option<f64>, lc: &LoopConfig) -> anyhow::Result<f64> {
    let Some(planned) = lc.planned_s() else {
        return Ok(seconds.unwrap_or(CLIPLESS_SECONDS));
    };
    match seconds {
        None => Ok(planned + DEFAULT_END_STAND_S),
        // A millisecond of slack for the decimal form of the sum.
        Some(s) if s + 1e-3 >= planned => Ok(s),
        Some(s) => {
            let kicks = lc.kicks.max(1);
            let between = if kicks > 1 {
                format!(", and {} s standing between two", lc.stand_s)
            } else {
                String::new()
            };
            Err(crate::exit::usage(format!(
                    "--seconds {s} ends inside the kick: a kick that has begun is finished and returned to the stand pose, \
                     and {kicks} kick(s) of this policy need {planned:.2} s (each: --ramp {} s, the clip {:.2} s, --settle {} s, --recover {} s{between}); \
                     give --seconds {:.2} or more, or leave it out",
                    lc.ramp_s,
                    lc.clip_duration_s,
                    lc.settle_s,
                    lc.recover_s,
                    (planned * 100.0).ceil() / 100.0,
            )))
        }
    }
}

/// The process exit status of a run that ended by `e`: non-zero exactly when it ended by
/// a fault or an error.
pub fn exit_failed(e: EndedBy) -> bool {
    e.failed()
}

/// Run `marta run`. A run that ended by a fault or an error (a failed torque off
/// included) prints its summary, then exits non-zero with the faults as the message.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    if let Some(log) = &a.log {
        crate::args::refuse_overwrite(("--log", log), &[("--policy", &a.policy), ("--config", &a.config)])?;
    }
    let cfg = load_config(&a.config)?;
    // Refused here, before torque is ever enabled.
    let LoadedPolicy {
        mut policy,
        rate_hz: rate,
        ..
    } = load_policy(&cfg, &a.policy, a.rate)?;

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing the signal handler")?;
    }
    let rt_warnings = rt::apply(&RtOptions {
        fifo_priority: a.fifo,
        lock_memory: a.mlockall,
        cpu: a.cpu,
    });
    for w in &rt_warnings {
        log::warn!("{w}");
    }
    let period_s = 1.0 / rate;
    let mut lc = LoopConfig {
        period_ns: (period_s * 1e9).round() as u64,
        // Set below, from --seconds and what the kicks need.
        duration_ns: 0,
        kicks: a.repeat,
        kick_ns: 0,
        settle_s: a
            .settle
            .unwrap_or(policy.contract().trained_stand_s.unwrap_or(LOOPED_POLICY_SETTLE_S)),
        recover_s: a.recover,
        stand_pose: a.stand_pose.into(),
        stand_s: a.stand_s,
        stand_after: true,
        ramp_s: a.ramp,
        hold_s: a.hold,
        dry_run: a.dry_run,
        clip_duration_s: policy.contract().clip_duration_s,
        wall_clock: a.real_time,
    };
    // 0: stand after the last kick until a signal, only when spelled `--forever`
    // (--seconds is at least 0.01 s).
    if !a.forever {
        lc.duration_ns = (run_seconds(a.seconds, &lc)? * 1e9).round() as u64;
    }
    let source = format!("marta run --policy {} --robot {:?}", a.policy.display(), a.robot);
    let header = LogHeader::new(&cfg, period_s, source);
    let live = match &a.foxglove {
        Some(addr) => {
            let live = crate::foxglove_out::LiveView::start(addr, &cfg, &header)?;
            eprintln!("foxglove: live view on {}", live.url());
            Some(live)
        }
        None => None,
    };
    let mut recorder = match (&a.log, &live) {
        (None, None) => None,
        (log, live) => Some(Recorder::start(
            log.as_deref(),
            &header,
            live.as_ref().map(|l| l.tap()),
        )?),
    };
    let start: [f32; 25] = std::array::from_fn(|j| cfg.neutral_pose()[j] as f32);
    let guard = Guard::new(&cfg, SafetyConfig::new(&cfg, period_s), &start);

    let (report, end) = match a.robot {
        RobotKind::Sim => run_sim(&cfg, &mut policy, guard, recorder.as_mut(), lc, &a, &stop)?,
        RobotKind::Hardware => {
            let lc = LoopConfig { wall_clock: true, ..lc };
            let opts = marta_runtime::drivers::DriverOptions::default();
            let mut robot = marta_runtime::drivers::DynamixelRobot::open(Arc::new(cfg.clone()), opts)?;
            let builder = ObservationBuilder::new(&cfg, policy.contract().ball_offset_f32());
            let report =
                ControlLoop::new(&cfg, &mut policy, builder, guard, recorder.as_mut(), lc).run(&mut robot, &stop)?;
            (report, SimEnd::default())
        }
    };
    let log_records = match recorder {
        Some(r) if a.log.is_some() => r.finish()?,
        Some(r) => r.finish().map(|_| 0)?,
        None => 0,
    };
    let foxglove = live.map(|l| {
        let url = l.url().to_string();
        l.stop();
        url
    });
    let inference = report.phases.infer;
    let not_upright = end_warning(&end);
    let summary = RunSummary {
        policy: a.policy.display().to_string(),
        robot: match a.robot {
            RobotKind::Sim => "sim",
            RobotKind::Hardware => "hardware",
        },
        rate_hz: rate,
        report,
        inference,
        log: a.log.as_ref().map(|p| p.display().to_string()),
        log_records,
        foxglove,
        rt_warnings,
        upright_at_end: end.upright,
        tilt_at_end_deg: end.tilt_deg,
        pelvis_moved_m: end.pelvis_moved_m,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        let r = &summary.report;
        println!(
            "{} kick(s): {} policy cycles at {rate} Hz ({} ramp, {} recover, {} stand, {} hold), ended by {}, {} overruns, compute p50 {:.1} us p99 {:.1} us, inference p99 {:.1} us ({}), faults: {}",
            r.kicks,
            r.cycles,
            r.ramp_cycles,
            r.recover_cycles,
            r.stand_cycles,
            r.hold_cycles,
            r.ended_by,
            r.overruns,
            r.compute.p50_us,
            r.compute.p99_us,
            summary.inference.p99_us,
            r.policy_backend,
            if r.faults.is_empty() { "none".to_string() } else { r.faults.join("; ") }
        );
    }
    let r = &summary.report;
    // A run that ended by a fault or an error says so in its one error line below.
    if let Some(w) = not_upright.filter(|_| !exit_failed(r.ended_by)) {
        log::warn!("{w}");
    }
    if exit_failed(r.ended_by) {
        // Exit status 6 for a fault, 5 for a failure of the robot (or the policy).
        let status = if r.ended_by == EndedBy::Fault {
            crate::exit::Status::Fault
        } else {
            crate::exit::Status::Hardware
        };
        return Err(crate::exit::with(
            status,
            anyhow::anyhow!("the run ended by {}: {}", r.ended_by, r.faults.join("; ")),
        ));
    }
    Ok(())
}

/// The warning for a simulated robot that is not upright when the run ends: a fall that
/// starts in the last cycles (the hold before torque off, where the guard's fall check no
/// longer changes what happens) ends a run `completed` with the robot on the ground. Given
/// only for a run that did not end by a fault or an error (those exit with one error line).
fn end_warning(end: &SimEnd) -> Option<String> {
    (end.upright == Some(false)).then(|| {
        format!(
            "the simulated robot is not upright at the end of the run (torso tilt {:.1} deg, `[safety]`'s upright bounds)",
            end.tilt_deg.unwrap_or(f64::NAN)
        )
    })
}

/// Where the simulated robot ended (all `None` on the hardware).
#[derive(Debug, Default)]
struct SimEnd {
    /// Upright by the `[safety]` table ([`marta_sim::eval_support::EvalProbe::is_upright`]).
    upright: Option<bool>,
    tilt_deg: Option<f64>,
    pelvis_moved_m: Option<f64>,
}

#[cfg(feature = "sim")]
fn run_sim(
    cfg: &marta_config::RobotConfig,
    policy: &mut Policy,
    guard: Guard,
    recorder: Option<&mut Recorder>,
    lc: LoopConfig,
    a: &RunArgs,
    stop: &AtomicBool,
) -> anyhow::Result<(LoopReport, SimEnd)> {
    let sim_cfg = marta_sim::SimConfig {
        seed: a.seed,
        real_time: a.real_time,
        // A dry run never enables torque: on a stand, hung from the pelvis.
        hang_pelvis: lc.dry_run,
        // The ball where the policy's contract puts it.
        ball_offset_m: policy.contract().ball_offset_m,
        ..marta_sim::SimConfig::default()
    };
    let mut robot = marta_sim::SimRobot::new(Arc::new(cfg.clone()), sim_cfg)?;
    let builder = ObservationBuilder::new(cfg, policy.contract().ball_offset_f32());
    let probe = marta_sim::eval_support::EvalProbe::new(cfg, robot.model())?;
    let p0 = robot.link_pose(0).translation.vector;
    let report = ControlLoop::new(cfg, policy, builder, guard, recorder, lc).run(&mut robot, stop)?;
    let p1 = robot.link_pose(0).translation.vector;
    let end = probe.snapshot(&robot);
    Ok((
        report,
        SimEnd {
            upright: Some(probe.is_upright(&end)),
            tilt_deg: Some(end.tilt_rad.to_degrees()),
            pelvis_moved_m: Some((p1 - p0).norm()),
        },
    ))
}

#[cfg(not(feature = "sim"))]
fn run_sim(
    _: &marta_config::RobotConfig,
    _: &mut Policy,
    _: Guard,
    _: Option<&mut Recorder>,
    _: LoopConfig,
    _: &RunArgs,
    _: &AtomicBool,
) -> anyhow::Result<(LoopReport, SimEnd)> {
    anyhow::bail!("this build of marta has no simulator (built without the `sim` feature)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_not_upright_at_the_end_is_warned_of_and_an_upright_or_real_one_is_not() {
        let end = |upright, tilt_deg| SimEnd {
            upright,
            tilt_deg,
            pelvis_moved_m: None,
        };
        let w = end_warning(&end(Some(false), Some(88.38))).expect("a warning");
        assert!(w.contains("not upright") && w.contains("88.4 deg"), "{w}");
        assert_eq!(end_warning(&end(Some(true), Some(0.2))), None);
        // The hardware has no probe of its own pose at the end: nothing to say.
        assert_eq!(end_warning(&end(None, None)), None);
    }

    fn lc(clip_s: f64, kicks: u32) -> LoopConfig {
        LoopConfig {
            period_ns: 10_000_000,
            duration_ns: 0,
            kicks,
            kick_ns: 0,
            settle_s: 2.0,
            recover_s: 0.5,
            stand_pose: StandPose::Neutral,
            stand_s: 1.0,
            stand_after: true,
            ramp_s: 1.0,
            hold_s: 0.5,
            dry_run: false,
            clip_duration_s: clip_s,
            wall_clock: false,
        }
    }

    /// Regression (issue 11, item 2): `--seconds 10` on the 23.2 s video kick ended inside
    /// the kick (hold, torque off, the robot on one leg). A length shorter than the kicks
    /// need is refused with the figures; the default is what they need plus 2 s standing.
    #[test]
    fn a_seconds_shorter_than_the_kicks_is_refused_and_the_default_fits_them() {
        let one = lc(23.2, 1);
        // 1 s ramp + 23.2 s clip + 2 s settle + 0.5 s return.
        assert!((run_seconds(None, &one).unwrap() - (26.7 + DEFAULT_END_STAND_S)).abs() < 1e-9);
        assert_eq!(run_seconds(Some(26.7), &one).unwrap(), 26.7);
        assert_eq!(run_seconds(Some(40.0), &one).unwrap(), 40.0);
        let e = run_seconds(Some(10.0), &one).unwrap_err();
        assert_eq!(crate::exit::Status::of(&e), crate::exit::Status::Usage);
        let msg = e.to_string();
        assert!(
            msg.contains("--seconds 10 ends inside the kick")
                && msg.contains("26.70 s")
                && msg.contains("clip 23.20 s"),
            "{msg}"
        );
        // Two kicks: twice that, and the stand between.
        let two = lc(23.2, 2);
        let e = run_seconds(Some(30.0), &two).unwrap_err().to_string();
        assert!(e.contains("54.40 s") && e.contains("1 s standing between two"), "{e}");
        // Without a clip the policy runs until the run ends: any length, 10 s by default.
        let clipless = lc(0.0, 1);
        assert_eq!(run_seconds(Some(0.2), &clipless).unwrap(), 0.2);
        assert_eq!(run_seconds(None, &clipless).unwrap(), CLIPLESS_SECONDS);
    }

    /// The exit status is non-zero exactly for a fault or an error: every value.
    #[test]
    fn the_exit_status_fails_exactly_for_fault_and_error() {
        for (e, failed) in [
            (EndedBy::Completed, false),
            (EndedBy::Signal, false),
            (EndedBy::Fault, true),
            (EndedBy::Error, true),
        ] {
            assert_eq!(exit_failed(e), failed, "{e}");
        }
    }
}
