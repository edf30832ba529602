//! The control loop: the lifecycle of a deployed run around the one guarded cycle
//! ([`crate::cycle::Cycle`], which the training environment runs too).
//!
//! ```text
//! start:   read present pose (every joint valid, else no torque) -> torque on
//! ramp:    min-jerk to the policy's start pose, every target through the guard
//! kick k:  sleep until t0 + k T (absolute) -> read -> observe -> infer -> guard -> write -> record
//! settle:  the policy on at phase 0 (the clip's standing start) for `settle_s`
//! recover: min-jerk back to the stand pose, through the guard; stand there, guarded
//! stop:    (duration, signal or fault) -> hold the last safe targets -> torque off -> log flushed
//! ```
//!
//! Every target written passes [`Guard::guard`]: the ramp's are clamped to the limits and
//! rate limited like the policy's, and the hold repeats the last targets that passed.
//!
//! Everything the cycle needs is allocated before the first cycle: the cycle itself
//! allocates nothing (frames, observation, action, histograms and the recorder's ring
//! are preallocated; the policy runs on the allocation-free native evaluator when it can) and
//! does no I/O beyond the [`Robot`] trait and the recorder's ring. Deadlines are absolute
//! on the robot's clock, so there is no drift; a cycle that ends after the next deadline
//! is an overrun, counted and flagged in the log, and the loop goes on at the next
//! deadline still ahead.
//!
//! Servo gains: the policy's contract carries a gain schedule over the clip (or none: the
//! configured gains). Each policy cycle writes, just before the targets, the phase in
//! force at the cycle's clip time (the time the phase input is taken at, wrapping with
//! it, as the training environment does); the ramp and the hold run the configured gains.
//! A [`GainWriter`] writes only on a change ([`Robot::write_gains`]), so a run makes one
//! write at the start plus one per phase change ([`LoopReport::gain_writes`]).

// Safety comparisons are written `!(x <= limit)` so that NaN fails them (DESIGN §7): the
// negation is the point, not a readability slip.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use serde::Serialize;

use crate::boundary::Robot;
use crate::contract::ObservationBuilder;
use crate::cycle::{clip_phase, step, Cycle};
use crate::gains::GainWriter;
use crate::policy::{Policy, PolicyError};
use crate::recorder::Recorder;
use crate::safety::{flags, min_jerk, Fault, Guard};

/// Settings of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Control period, ns.
    pub period_ns: u64,
    /// Length of the whole run from its first cycle (ramp, kicks, recoveries, stands), ns;
    /// 0 runs until stopped (or, with `stand_after` false, until the last kick ends). The
    /// hold after it is not counted. With a clip it never ends a kick that has begun: the
    /// kick, its settle and its return to the stand pose are finished first (a robot on
    /// one leg must not be left there to hold and lose torque; [`LoopConfig::planned_s`]
    /// is what the kicks need). A signal still ends the run at once.
    pub duration_ns: u64,
    /// Kicks (each: ramp to the start pose, one pass over the clip; between two, a
    /// recovery to the neutral stance and a stand of `stand_s`). 0 counts as 1.
    pub kicks: u32,
    /// Caps one kick's policy phase, ns; 0: one pass over the clip (a policy without a
    /// clip then runs until the run ends).
    pub kick_ns: u64,
    /// After each kick, the policy keeps running with its phase held at 0 (the clip's
    /// start, standing) for this long before the recovery, s; 0: straight to the recovery.
    pub settle_s: f64,
    /// Min-jerk return to the stand pose after a kick, s; stretched when the guard's
    /// rate limit needs longer.
    pub recover_s: f64,
    /// The pose a kick recovers to and stands in.
    pub stand_pose: StandPose,
    /// Stand between two kicks, s.
    pub stand_s: f64,
    /// After the last kick: recover and stand until the run ends (the deployed kick).
    /// `false`: stop right after it (an evaluation episode: ramp, one kick, hold).
    pub stand_after: bool,
    /// Min-jerk ramp from the present pose to the start pose, s; stretched when the guard's
    /// rate limit needs longer (see [`ramp_cycles`]).
    pub ramp_s: f64,
    /// Hold after a stop or fault before torque goes off, s.
    pub hold_s: f64,
    /// Never enable torque, never write targets.
    pub dry_run: bool,
    /// The reference clip's duration, s: a kick is one pass over it, the phase input going
    /// from 0 up to (never reaching) 1; 0: phase 0.
    pub clip_duration_s: f64,
    /// The robot's clock is the wall clock (hardware, real-time simulation): period
    /// jitter is measured. In fast simulation it is not meaningful and not reported.
    pub wall_clock: bool,
}

impl LoopConfig {
    /// The nominal length of the run's kicks, s: per kick its ramp, one pass over the clip,
    /// its settle and its return, with `stand_s` between two kicks (ramps and returns the
    /// rate limit stretches take longer). `None` for a policy without a clip (its kick
    /// lasts until the run ends) or a run that ends with its kick (`stand_after` false).
    pub fn planned_s(&self) -> Option<f64> {
        if !(self.clip_duration_s > 0.0) || !self.stand_after {
            return None;
        }
        let kicks = f64::from(self.kicks.max(1));
        let kick = self.ramp_s + self.clip_duration_s + self.settle_s + self.recover_s;
        Some(kicks * kick + (kicks - 1.0) * self.stand_s)
    }
}

/// The pose a deployed kick returns to and stands in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StandPose {
    /// The configured neutral pose (`neutral_deg` of `marta.toml`).
    #[default]
    Neutral,
    /// The policy's start pose (the clip's first frame, where its kick began).
    Start,
}

/// The named phases of a run, in order (the flight log flags each cycle with its phase's
/// flag, see [`Lifecycle::flag`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Lifecycle {
    /// Read the present pose (every joint valid, else no torque), torque on.
    Start,
    /// Min-jerk to the policy's start pose, through the guard.
    Ramp,
    /// The policy, one pass over the clip.
    Kick,
    /// The policy with its phase held at 0 (the clip's standing start), after a kick.
    Settle,
    /// Min-jerk back to the neutral stance, through the guard.
    Recover,
    /// The neutral stance held, through the guard (faults still checked).
    Stand,
    /// The safe stop's hold of the last safe targets.
    Hold,
    /// Torque off.
    Stop,
}

impl Lifecycle {
    /// The flight-log flag of the phase's cycles (0 for the phases without cycles).
    pub fn flag(self) -> u32 {
        match self {
            Lifecycle::Ramp => flags::RAMP,
            Lifecycle::Kick => flags::KICK,
            Lifecycle::Settle => flags::SETTLE,
            Lifecycle::Recover => flags::RECOVER,
            Lifecycle::Stand => flags::STAND,
            Lifecycle::Hold => flags::HOLD,
            Lifecycle::Start | Lifecycle::Stop => 0,
        }
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndedBy {
    /// It ran its course: the duration, or the last kick of an episode.
    Completed,
    /// A stop request (SIGINT/SIGTERM).
    Signal,
    /// The guard raised a fault.
    Fault,
    /// The robot or the policy failed, or torque could not be turned off.
    Error,
}

impl EndedBy {
    /// The run failed: the process exit status is non-zero exactly then.
    pub fn failed(self) -> bool {
        matches!(self, EndedBy::Fault | EndedBy::Error)
    }

    /// The value in a report.
    pub fn as_str(self) -> &'static str {
        match self {
            EndedBy::Completed => "completed",
            EndedBy::Signal => "signal",
            EndedBy::Fault => "fault",
            EndedBy::Error => "error",
        }
    }
}

impl std::fmt::Display for EndedBy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The fault that ended a run, structured: the device where it has one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultDetail {
    /// `fall`, `comm`, `hardware`, `imu`, `foot`, `nonfinite` or `no_pose`.
    pub kind: &'static str,
    /// The lifecycle phase it was raised in.
    pub phase: Lifecycle,
    /// The joint, where the fault is a servo's.
    pub joint: Option<String>,
    /// The joint's bus.
    pub bus: Option<String>,
    /// The joint's servo ID on that bus.
    pub servo_id: Option<u8>,
    /// The report's line for it.
    pub text: String,
}

impl FaultDetail {
    /// From a guard fault.
    pub fn new(fault: &Fault, cfg: &RobotConfig, phase: Lifecycle) -> Self {
        let (kind, joint) = match *fault {
            Fault::Fall { .. } => ("fall", None),
            Fault::Comm { joint, .. } => ("comm", Some(joint)),
            Fault::Hardware { joint, .. } => ("hardware", Some(joint)),
            Fault::Imu { .. } => ("imu", None),
            Fault::Foot { .. } => ("foot", None),
            Fault::NonFinite { .. } => ("nonfinite", None),
            Fault::NoPose { joint } => ("no_pose", Some(joint)),
        };
        let j = joint.and_then(|j| cfg.joints.get(j));
        FaultDetail {
            kind,
            phase,
            joint: j.map(|j| j.name.clone()),
            bus: j.and_then(|j| cfg.buses.get(j.bus)).map(|b| b.name.clone()),
            servo_id: j.map(|j| j.id),
            text: fault.describe(cfg),
        }
    }
}

/// Percentiles of a timing, us.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median, us.
    pub p50_us: f64,
    /// 99th percentile, us.
    pub p99_us: f64,
    /// Largest, us.
    pub max_us: f64,
    /// Samples.
    pub n: u64,
}

/// A preallocated histogram of durations with 1 us bins up to [`Histogram::BINS`] us.
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u32>,
    overflow: u64,
    max_ns: u64,
    n: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    /// Bins of 1 us.
    pub const BINS: usize = 20_000;

    /// Empty.
    pub fn new() -> Self {
        Histogram {
            bins: vec![0; Self::BINS],
            overflow: 0,
            max_ns: 0,
            n: 0,
        }
    }

    /// Add a sample, ns. No allocation.
    pub fn add(&mut self, ns: u64) {
        let us = (ns / 1000) as usize;
        match self.bins.get_mut(us) {
            Some(b) => *b += 1,
            None => self.overflow += 1,
        }
        self.max_ns = self.max_ns.max(ns);
        self.n += 1;
    }

    /// Percentiles (bin upper edges, clamped to the largest sample: a percentile never
    /// exceeds the max; samples beyond the last bin count as the max).
    pub fn percentiles(&self) -> Percentiles {
        let max_us = self.max_ns as f64 / 1000.0;
        let at = |q: f64| -> f64 {
            if self.n == 0 {
                return 0.0;
            }
            let rank = ((q * self.n as f64).ceil() as u64).max(1);
            let mut acc = 0u64;
            for (us, &c) in self.bins.iter().enumerate() {
                acc += u64::from(c);
                if acc >= rank {
                    return ((us + 1) as f64).min(max_us);
                }
            }
            max_us
        };
        Percentiles {
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us,
            n: self.n,
        }
    }

    /// The samples' count per 1-us bin (for plots).
    pub fn bins(&self) -> &[u32] {
        &self.bins
    }
}

/// Per-phase timings.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PhaseTimings {
    /// read.
    pub read: Percentiles,
    /// observe.
    pub observe: Percentiles,
    /// infer.
    pub infer: Percentiles,
    /// guard.
    pub guard: Percentiles,
    /// write.
    pub write: Percentiles,
    /// record.
    pub record: Percentiles,
}

/// What happened in a run.
#[derive(Debug, Clone, Serialize)]
pub struct LoopReport {
    /// Policy cycles ([`Lifecycle::Kick`], all kicks).
    pub cycles: u64,
    /// [`Lifecycle::Ramp`] cycles (to the start pose, before each kick).
    pub ramp_cycles: u64,
    /// [`Lifecycle::Settle`] cycles (the policy at phase 0 after a kick).
    pub settle_cycles: u64,
    /// [`Lifecycle::Recover`] cycles (back to the stand pose after a kick).
    pub recover_cycles: u64,
    /// [`Lifecycle::Stand`] cycles (the neutral stance, guarded).
    pub stand_cycles: u64,
    /// [`Lifecycle::Hold`] cycles (the safe stop's hold of the last safe targets).
    pub hold_cycles: u64,
    /// Kicks completed (their pass over the clip ended).
    pub kicks: u32,
    /// Cycles that ended after the next deadline.
    pub overruns: u64,
    /// Deadlines skipped because a cycle ran past them.
    pub skipped_deadlines: u64,
    /// Period jitter: |measured period - nominal period| between consecutive cycle
    /// starts (wall clock), when the robot runs on the wall clock.
    pub period_jitter: Option<Percentiles>,
    /// Per phase.
    pub phases: PhaseTimings,
    /// observe + infer + guard + record: the cycle's compute, without the bus.
    pub compute: Percentiles,
    /// The policy backend (`native` or `tract`).
    pub policy_backend: String,
    /// Faults, one line each.
    pub faults: Vec<String>,
    /// Cycles whose proposal had NaN/Inf (held).
    pub nonfinite_cycles: u64,
    /// Cycles with a clamped target.
    pub clamped_cycles: u64,
    /// Cycles with a rate-limited target.
    pub rate_limited_cycles: u64,
    /// Cycles with a stale joint.
    pub stale_cycles: u64,
    /// Cycles with the IMU stale or not finite (no fall check possible).
    pub imu_stale_cycles: u64,
    /// Cycles with a foot board stale or not finite.
    pub foot_stale_cycles: u64,
    /// Why the run ended.
    pub ended_by: EndedBy,
    /// The fault that ended it (the first one), with its device where it has one.
    pub fault: Option<FaultDetail>,
    /// Torque was enabled at some point.
    pub torque_enabled: bool,
    /// Torque was turned off at the end (always attempted, after the hold).
    pub torque_off_at_end: bool,
    /// Records the recorder dropped (ring full).
    pub log_dropped: u64,
    /// P gain writes ([`Robot::write_gains`]): the configured gains at the start, each
    /// change of the policy's gain schedule, the configured gains again for the hold.
    pub gain_writes: u64,
}

/// Why a run ended in an error (after the safe stop was attempted).
#[derive(Debug, thiserror::Error)]
pub enum LoopError<E: std::error::Error + 'static> {
    /// The robot failed.
    #[error("robot: {0}")]
    Robot(#[source] E),
    /// The policy failed to run.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Everything a run needs, built before the first cycle.
pub struct ControlLoop<'a> {
    cfg: &'a RobotConfig,
    policy: &'a mut Policy,
    recorder: Option<&'a mut Recorder>,
    cycle: Cycle,
    lc: LoopConfig,
    proposed: [f32; JOINT_COUNT],
    hist: [Histogram; step::COUNT],
    compute: Histogram,
    jitter: Histogram,
    report: LoopReport,
    wall_t0: Instant,
    last_wake: Option<Instant>,
    prev_k: u64,
    robot_t0: u64,
    k: u64,
    lifecycle: Lifecycle,
    ended: Option<EndedBy>,
}

fn ns_since(t: Instant) -> u32 {
    t.elapsed().as_nanos().min(u128::from(u32::MAX)) as u32
}

impl<'a> ControlLoop<'a> {
    /// Prepare a run.
    pub fn new(
        cfg: &'a RobotConfig,
        policy: &'a mut Policy,
        builder: ObservationBuilder,
        guard: Guard,
        recorder: Option<&'a mut Recorder>,
        lc: LoopConfig,
    ) -> Self {
        let backend = policy.backend().to_string();
        let gains = GainWriter::new(policy.contract().gains_for(cfg), cfg);
        ControlLoop {
            cycle: Cycle::new(cfg, builder, guard, gains),
            cfg,
            policy,
            recorder,
            lc,
            proposed: [0.0; JOINT_COUNT],
            hist: std::array::from_fn(|_| Histogram::new()),
            compute: Histogram::new(),
            jitter: Histogram::new(),
            report: LoopReport {
                cycles: 0,
                ramp_cycles: 0,
                settle_cycles: 0,
                recover_cycles: 0,
                stand_cycles: 0,
                hold_cycles: 0,
                kicks: 0,
                overruns: 0,
                skipped_deadlines: 0,
                period_jitter: None,
                phases: PhaseTimings::default(),
                compute: Percentiles::default(),
                policy_backend: backend,
                faults: Vec::new(),
                nonfinite_cycles: 0,
                clamped_cycles: 0,
                rate_limited_cycles: 0,
                stale_cycles: 0,
                imu_stale_cycles: 0,
                foot_stale_cycles: 0,
                ended_by: EndedBy::Error,
                fault: None,
                torque_enabled: false,
                torque_off_at_end: false,
                log_dropped: 0,
                gain_writes: 0,
            },
            wall_t0: Instant::now(),
            last_wake: None,
            prev_k: 0,
            robot_t0: 0,
            k: 0,
            lifecycle: Lifecycle::Start,
            ended: None,
        }
    }

    /// Run the lifecycle: [`Lifecycle::Start`] (torque on from a valid pose), then per kick
    /// a [`Lifecycle::Ramp`] to the start pose, one [`Lifecycle::Kick`] (one pass over the
    /// clip) and, unless it was the last kick of an episode that stops after it
    /// (`stand_after` false), a [`Lifecycle::Settle`] (`settle_s` of the policy at phase 0),
    /// a [`Lifecycle::Recover`] to the stand pose and a [`Lifecycle::Stand`]; it ends at the duration, a stop request or a fault, then
    /// [`Lifecycle::Hold`] and [`Lifecycle::Stop`] (torque off). The safe stop is attempted
    /// even when the robot fails.
    pub fn run<R: Robot>(mut self, robot: &mut R, stop: &AtomicBool) -> Result<LoopReport, LoopError<R::Error>> {
        let result = self.run_inner(robot, stop);
        // Safe stop, whatever happened: hold, then torque off.
        let hold = self.hold(robot);
        self.lifecycle = Lifecycle::Stop;
        if !self.lc.dry_run {
            match robot.enable(false) {
                Ok(()) => self.report.torque_off_at_end = true,
                Err(e) => {
                    self.report.faults.push(format!("torque off failed: {e}"));
                    // A run whose torque could not be turned off did not end well.
                    if matches!(self.ended, Some(EndedBy::Completed | EndedBy::Signal)) {
                        self.ended = Some(EndedBy::Error);
                    }
                }
            }
        }
        self.finish_report();
        result.and(hold).map(|()| self.report)
    }

    fn run_inner<R: Robot>(&mut self, robot: &mut R, stop: &AtomicBool) -> Result<(), LoopError<R::Error>> {
        self.lifecycle = Lifecycle::Start;
        self.cycle.read(robot).map_err(LoopError::Robot)?;
        self.robot_t0 = robot.now_ns();
        self.wall_t0 = Instant::now();
        // Nothing to ramp from without a valid pose: torque stays off.
        if let Some(fault) = self.cycle.guard().check_start(self.cycle.frame()) {
            self.fault(fault);
            return Ok(());
        }
        if !self.lc.dry_run {
            robot.enable(true).map_err(LoopError::Robot)?;
            self.report.torque_enabled = true;
        }
        // The ramp starts from the measured pose; later moves from the last safe targets.
        let measured = self.cycle.frame().joints.position_rad;
        self.cycle.guard_mut().set_last_safe(&measured);
        let start = self.start_pose();
        let stand: [f32; JOINT_COUNT] = match self.lc.stand_pose {
            StandPose::Neutral => self
                .cycle
                .guard()
                .clamp_to_limits(&self.cfg.neutral_pose().map(|v| v as f32)),
            StandPose::Start => start,
        };
        let kicks = self.lc.kicks.max(1);
        for kick in 0..kicks {
            if !self.move_to(robot, stop, &start, self.lc.ramp_s, Lifecycle::Ramp)? {
                return Ok(());
            }
            if !self.kick(robot, stop)? {
                return Ok(());
            }
            self.report.kicks += 1;
            let last = kick + 1 == kicks;
            if last && !self.lc.stand_after {
                // An episode that ends with its kick still settles (the stand a one-pass
                // policy trained on) before the hold.
                if self.lc.settle_s > 0.0 && !self.settle(robot, stop)? {
                    return Ok(());
                }
                break;
            }
            if !self.settle(robot, stop)? {
                return Ok(());
            }
            if !self.move_to(robot, stop, &stand, self.lc.recover_s, Lifecycle::Recover)? {
                return Ok(());
            }
            let stand_cycles = if last {
                u64::MAX
            } else {
                self.cycles_of(self.lc.stand_s)
            };
            if !self.stand(robot, stop, &stand, stand_cycles)? {
                return Ok(());
            }
        }
        self.ended = Some(EndedBy::Completed);
        Ok(())
    }

    /// The policy's start pose, clamped to the limits.
    fn start_pose(&self) -> [f32; JOINT_COUNT] {
        let start = &self.policy.contract().start_pose_rad;
        self.cycle
            .guard()
            .clamp_to_limits(&std::array::from_fn(|j| start.get(j).copied().unwrap_or(0.0) as f32))
    }

    /// Cycles in `s` seconds (0 for NaN or negative).
    fn cycles_of(&self, s: f64) -> u64 {
        let n = (s * 1e9 / self.lc.period_ns as f64).round();
        if n > 0.0 {
            n as u64
        } else {
            0
        }
    }

    /// Before a cycle: whether the run must end now (a stop request, or the run's
    /// duration reached outside a kick that has begun, see [`LoopConfig::duration_ns`]),
    /// with `ended` set.
    fn must_end(&mut self, stop: &AtomicBool) -> bool {
        if stop.load(Ordering::Relaxed) {
            self.ended = Some(EndedBy::Signal);
            return true;
        }
        let in_kick = self.lc.clip_duration_s > 0.0
            && matches!(self.lifecycle, Lifecycle::Kick | Lifecycle::Settle | Lifecycle::Recover);
        let total = self.lc.duration_ns.div_ceil(self.lc.period_ns);
        if self.lc.duration_ns > 0 && self.k >= total && !in_kick {
            self.ended = Some(EndedBy::Completed);
            return true;
        }
        false
    }

    fn fault(&mut self, fault: Fault) {
        if self.report.fault.is_none() {
            self.report.fault = Some(FaultDetail::new(&fault, self.cfg, self.lifecycle));
        }
        self.report.faults.push(fault.describe(self.cfg));
        self.ended = Some(EndedBy::Fault);
    }

    /// One kick: the policy over one pass of the clip, phase [`clip_phase`] of `i T` for
    /// policy cycle `i = 0, 1, ...` (the first step sees phase 0, like training's standing
    /// starts) while the clip lasts: it never wraps. `kick_ns` > 0 caps its length; a
    /// policy without a clip runs until the run ends. Returns `false` when the run must
    /// end.
    fn kick<R: Robot>(&mut self, robot: &mut R, stop: &AtomicBool) -> Result<bool, LoopError<R::Error>> {
        self.lifecycle = Lifecycle::Kick;
        let start = self.start_pose();
        self.cycle.start_kick(&start);
        let period_s = self.lc.period_ns as f64 * 1e-9;
        let cap = if self.lc.kick_ns > 0 {
            self.lc.kick_ns.div_ceil(self.lc.period_ns)
        } else {
            u64::MAX
        };
        let mut i = 0u64;
        loop {
            // Time into the clip of this policy step, s.
            let clip_t_s = i as f64 * period_s;
            let Some(phase) = clip_phase(clip_t_s, self.lc.clip_duration_s) else {
                return Ok(true);
            };
            if i >= cap {
                return Ok(true);
            }
            if self.must_end(stop) {
                return Ok(false);
            }
            if !self.policy_cycle(robot, phase, clip_t_s)? {
                return Ok(false);
            }
            i += 1;
        }
    }

    /// Settle after a kick: the policy for `settle_s` with its phase held at 0 (the clip's
    /// start is standing), its gains those of the clip's start. Returns `false` when the
    /// run must end.
    fn settle<R: Robot>(&mut self, robot: &mut R, stop: &AtomicBool) -> Result<bool, LoopError<R::Error>> {
        self.lifecycle = Lifecycle::Settle;
        for _ in 0..self.cycles_of(self.lc.settle_s) {
            if self.must_end(stop) || !self.policy_cycle(robot, 0.0, 0.0)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// One policy cycle ([`Lifecycle::Kick`] or [`Lifecycle::Settle`]) through the
    /// [`Cycle`]: wait for the deadline, read, observe at `phase`, infer, guard, write
    /// (the gains at `clip_t_s`), record, with per-phase timings. Returns `false` on a
    /// fault.
    fn policy_cycle<R: Robot>(
        &mut self,
        robot: &mut R,
        phase: f32,
        clip_t_s: f64,
    ) -> Result<bool, LoopError<R::Error>> {
        let lateness = self.wait_next(robot)?;
        // The weights into cache before the sensor read, off the read-to-write path.
        self.policy.prefetch();
        let mut t = [0u32; step::COUNT];

        // read (and the guard's sensor checks on the frame)
        let t0 = Instant::now();
        self.cycle.read(robot).map_err(LoopError::Robot)?;
        t[step::READ] = ns_since(t0);

        // observe
        let t1 = Instant::now();
        self.cycle.observe(phase);
        t[step::OBSERVE] = ns_since(t1);

        // infer
        let t2 = Instant::now();
        self.cycle.infer(self.policy)?;
        t[step::INFER] = ns_since(t2);

        // guard
        let t3 = Instant::now();
        let out = self.cycle.guard_action();
        t[step::GUARD] = ns_since(t3);

        // write
        let t4 = Instant::now();
        self.write_gains(robot, Some(clip_t_s))?;
        self.write_targets(robot)?;
        t[step::WRITE] = ns_since(t4);

        // record
        let t5 = Instant::now();
        let mut f = out.flags | self.lifecycle.flag() | self.dry_flag();
        if robot.now_ns() > self.deadline(self.k + 1) {
            self.report.overruns += 1;
            f |= flags::OVERRUN;
        }
        self.log(f, t, phase, lateness);
        t[step::RECORD] = ns_since(t5);

        for (h, &v) in self.hist.iter_mut().zip(&t) {
            h.add(u64::from(v));
        }
        self.compute.add(
            u64::from(t[step::OBSERVE])
                + u64::from(t[step::INFER])
                + u64::from(t[step::GUARD])
                + u64::from(t[step::RECORD]),
        );
        match self.lifecycle {
            Lifecycle::Settle => self.report.settle_cycles += 1,
            _ => self.report.cycles += 1,
        }
        self.count(f);
        if let Some(fault) = out.fault {
            self.fault(fault);
            return Ok(false);
        }
        Ok(true)
    }

    /// A guarded move from the last safe targets to `q1` (within the limits): a min-jerk
    /// profile over [`ramp_cycles`] cycles (`seconds`, stretched when the guard's rate
    /// limit needs longer), then `q1` itself until the guard's targets are on it. Every
    /// target passes [`Guard::guard`] (clamp, rate limit, faults). The ramp to the start
    /// pose and the recovery to the neutral stance. Returns `false` when the run must end
    /// (duration, signal or fault).
    #[allow(clippy::needless_range_loop)] // j indexes three parallel per-joint arrays
    fn move_to<R: Robot>(
        &mut self,
        robot: &mut R,
        stop: &AtomicBool,
        q1: &[f32; JOINT_COUNT],
        seconds: f64,
        phase: Lifecycle,
    ) -> Result<bool, LoopError<R::Error>> {
        self.lifecycle = phase;
        let q0 = *self.cycle.guard().last_safe();
        let step = self.cycle.guard().config().max_step_rad;
        let n = ramp_cycles(&q0, q1, &step, self.cycles_of(seconds));
        // After the profile: cycles the guard may still need to land on the target
        // (float rounding of the profile), bounded.
        let settle = ramp_cycles(&q0, q1, &step, 0) + 2;
        let mut r = 0u64;
        while !(r >= n && self.cycle.guard().last_safe() == q1) && r < n.saturating_add(settle) {
            if self.must_end(stop) {
                return Ok(false);
            }
            r += 1;
            if r >= n {
                self.proposed = *q1;
            } else {
                let s = min_jerk(r as f64 / n as f64) as f32;
                for j in 0..JOINT_COUNT {
                    self.proposed[j] = q0[j] + (q1[j] - q0[j]) * s;
                }
            }
            if !self.guarded_cycle(robot)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// Stand: hold `q` (the neutral stance) for `cycles` cycles, or until the run ends,
    /// every cycle through the guard (a fall while standing is a fault).
    fn stand<R: Robot>(
        &mut self,
        robot: &mut R,
        stop: &AtomicBool,
        q: &[f32; JOINT_COUNT],
        cycles: u64,
    ) -> Result<bool, LoopError<R::Error>> {
        self.lifecycle = Lifecycle::Stand;
        let mut r = 0u64;
        while r < cycles {
            if self.must_end(stop) {
                return Ok(false);
            }
            r += 1;
            self.proposed = *q;
            if !self.guarded_cycle(robot)? {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// One cycle of a scripted phase (ramp, recover, stand): wait, read, guard
    /// `self.proposed`, write, record. Returns `false` on a fault.
    fn guarded_cycle<R: Robot>(&mut self, robot: &mut R) -> Result<bool, LoopError<R::Error>> {
        self.wait_next(robot)?;
        self.cycle.read(robot).map_err(LoopError::Robot)?;
        let out = self.cycle.guard_target(&self.proposed);
        // Outside the kick the configured gains apply (written once, on a change).
        self.write_gains(robot, None)?;
        self.write_targets(robot)?;
        match self.lifecycle {
            Lifecycle::Ramp => self.report.ramp_cycles += 1,
            Lifecycle::Recover => self.report.recover_cycles += 1,
            _ => self.report.stand_cycles += 1,
        }
        let f = out.flags | self.lifecycle.flag() | self.dry_flag();
        self.count(f);
        self.log(f, [0; step::COUNT], 0.0, 0);
        if let Some(fault) = out.fault {
            self.fault(fault);
            return Ok(false);
        }
        Ok(true)
    }

    /// Hold the last safe targets for `hold_s` (faults are not re-checked: this is the
    /// safe behaviour itself).
    fn hold<R: Robot>(&mut self, robot: &mut R) -> Result<(), LoopError<R::Error>> {
        self.lifecycle = Lifecycle::Hold;
        self.cycle.hold();
        let n = self.cycles_of(self.lc.hold_s);
        for _ in 0..n {
            self.wait_next(robot)?;
            // The frame is logged; its checks are not acted on (this is the safe stop).
            self.cycle.read(robot).map_err(LoopError::Robot)?;
            self.write_gains(robot, None)?;
            self.write_targets(robot)?;
            self.report.hold_cycles += 1;
            self.log(flags::HOLD | self.dry_flag(), [0; step::COUNT], 0.0, 0);
        }
        Ok(())
    }

    fn dry_flag(&self) -> u32 {
        if self.lc.dry_run {
            flags::DRY_RUN
        } else {
            0
        }
    }

    fn write_targets<R: Robot>(&mut self, robot: &mut R) -> Result<(), LoopError<R::Error>> {
        // Nothing is written with torque off (a dry run, or a start refused).
        if self.lc.dry_run || !self.report.torque_enabled {
            return Ok(());
        }
        self.cycle.write_targets(robot).map_err(LoopError::Robot)
    }

    /// The gains for clip time `clip_t_s` (`None`: the configured gains), written only
    /// when they change.
    fn write_gains<R: Robot>(&mut self, robot: &mut R, clip_t_s: Option<f64>) -> Result<(), LoopError<R::Error>> {
        if self.lc.dry_run {
            return Ok(());
        }
        self.cycle.write_gains(robot, clip_t_s).map_err(LoopError::Robot)?;
        self.report.gain_writes = self.cycle.gain_writes();
        Ok(())
    }

    fn deadline(&self, k: u64) -> u64 {
        self.robot_t0 + k * self.lc.period_ns
    }

    /// Sleep until the next deadline still ahead; returns the wall-clock lateness of
    /// the wake-up, ns.
    fn wait_next<R: Robot>(&mut self, robot: &mut R) -> Result<u64, LoopError<R::Error>> {
        self.k += 1;
        let now = robot.now_ns();
        if now > self.deadline(self.k) {
            // Behind: skip to the next deadline ahead (absolute, no drift).
            let behind = (now - self.robot_t0) / self.lc.period_ns + 1;
            self.report.skipped_deadlines += behind.saturating_sub(self.k);
            self.k = self.k.max(behind);
        }
        let skipped = self.k;
        robot.sleep_until_ns(self.deadline(self.k)).map_err(LoopError::Robot)?;
        if self.lc.wall_clock {
            let now = Instant::now();
            if let Some(prev) = self.last_wake.replace(now) {
                // One period since the last wake, unless deadlines were skipped.
                let periods = skipped.saturating_sub(self.prev_k).max(1);
                let nominal = self.lc.period_ns * periods;
                let measured = now.duration_since(prev).as_nanos() as u64;
                self.jitter.add(measured.abs_diff(nominal));
            }
            self.prev_k = skipped;
            let wall_deadline = self.wall_t0 + Duration::from_nanos(self.deadline(self.k) - self.robot_t0);
            return Ok(now.saturating_duration_since(wall_deadline).as_nanos() as u64);
        }
        Ok(0)
    }

    fn count(&mut self, f: u32) {
        let r = &mut self.report;
        r.nonfinite_cycles += u64::from(f & flags::NONFINITE != 0);
        r.clamped_cycles += u64::from(f & flags::CLAMPED != 0);
        r.rate_limited_cycles += u64::from(f & flags::RATE_LIMITED != 0);
        r.stale_cycles += u64::from(f & flags::STALE != 0);
        r.imu_stale_cycles += u64::from(f & flags::IMU_STALE != 0);
        r.foot_stale_cycles += u64::from(f & flags::FOOT_STALE != 0);
    }

    fn log(&mut self, f: u32, timings_ns: [u32; step::COUNT], phase: f32, lateness_ns: u64) {
        if let Some(rec) = self.recorder.as_deref_mut() {
            self.cycle.record(rec, self.k, f, timings_ns, phase, lateness_ns);
        }
    }

    fn finish_report(&mut self) {
        let p = |h: &Histogram| h.percentiles();
        self.report.phases = PhaseTimings {
            read: p(&self.hist[step::READ]),
            observe: p(&self.hist[step::OBSERVE]),
            infer: p(&self.hist[step::INFER]),
            guard: p(&self.hist[step::GUARD]),
            write: p(&self.hist[step::WRITE]),
            record: p(&self.hist[step::RECORD]),
        };
        self.report.compute = p(&self.compute);
        self.report.period_jitter = self.lc.wall_clock.then(|| p(&self.jitter));
        self.report.log_dropped = self.recorder.as_ref().map_or(0, |r| r.dropped());
        self.report.ended_by = self.ended.unwrap_or(EndedBy::Error);
    }

    /// The cycle-time histogram so far (observe..record compute), for plots.
    pub fn compute_histogram(&self) -> &Histogram {
        &self.compute
    }
}

/// Cycles of a min-jerk ramp from `q0` to `q1` (rad) whose every step is within the
/// guard's per-cycle limit `max_step` (rad): the `requested` cycles, or more when they are
/// too few. A min-jerk profile's steepest step is 15/8 of its mean step (its derivative
/// `30 s^2 (1 - s)^2` peaks at 1.875 at `s = 1/2`), so `n >= 1.875 |dq| / max_step` per
/// joint. A joint whose limit is 0 (frozen) does not count.
#[allow(clippy::needless_range_loop)] // j indexes three parallel per-joint arrays
pub fn ramp_cycles(
    q0: &[f32; JOINT_COUNT],
    q1: &[f32; JOINT_COUNT],
    max_step: &[f32; JOINT_COUNT],
    requested: u64,
) -> u64 {
    let mut n = requested;
    for j in 0..JOINT_COUNT {
        let d = f64::from((q1[j] - q0[j]).abs());
        let step = f64::from(max_step[j]);
        if step > 0.0 && d.is_finite() {
            n = n.max((1.875 * d / step).ceil() as u64);
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boundary::{DeviceStatus, FaultKind, JointTargets, RobotError, SensorFrame};
    use crate::safety::SafetyConfig;

    #[derive(Debug, thiserror::Error)]
    #[error("the test robot never fails")]
    struct Never;

    impl RobotError for Never {
        fn kind(&self) -> FaultKind {
            FaultKind::Io
        }
    }

    /// A robot whose servos track every target exactly and that records every write:
    /// the test double the ramp's step bound is checked on.
    struct Tape {
        t_ns: u64,
        pose: [f32; JOINT_COUNT],
        writes: Vec<[f32; JOINT_COUNT]>,
        enables: Vec<bool>,
        /// Joint readings stale from the start (a servo that never answers).
        dead_joint: Option<usize>,
        /// The IMU goes silent at this time, ns (stale, its last values kept).
        imu_dies_at_ns: Option<u64>,
        /// A stop request (SIGINT) raised at this time, ns.
        stop_at_ns: Option<(u64, std::sync::Arc<AtomicBool>)>,
    }

    impl Robot for Tape {
        type Error = Never;
        fn read(&mut self, f: &mut SensorFrame) -> Result<(), Never> {
            f.timestamp_ns = self.t_ns;
            f.joints.position_rad = self.pose;
            f.joints.velocity_rad_s = [0.0; JOINT_COUNT];
            f.joints.status = [DeviceStatus::default(); JOINT_COUNT];
            if let Some(j) = self.dead_joint {
                f.joints.status[j].stale = true;
            }
            f.imu.specific_force_m_s2 = [0.0, 0.0, 9.81];
            f.imu.orientation_wxyz = [1.0, 0.0, 0.0, 0.0];
            f.imu.status = DeviceStatus {
                stale: self.imu_dies_at_ns.is_some_and(|t| self.t_ns >= t),
                ..DeviceStatus::default()
            };
            for foot in &mut f.feet {
                foot.force_n = [5.0; marta_config::FOOT_SENSOR_COUNT];
                foot.status = DeviceStatus::default();
            }
            Ok(())
        }
        fn write(&mut self, t: &JointTargets) -> Result<(), Never> {
            self.writes.push(t.position_rad);
            self.pose = t.position_rad;
            Ok(())
        }
        fn write_gains(&mut self, _g: &crate::gains::PositionGains) -> Result<(), Never> {
            Ok(())
        }
        fn enable(&mut self, on: bool) -> Result<(), Never> {
            self.enables.push(on);
            Ok(())
        }
        fn now_ns(&self) -> u64 {
            self.t_ns
        }
        fn sleep_until_ns(&mut self, d: u64) -> Result<(), Never> {
            self.t_ns = self.t_ns.max(d);
            if let Some((t, stop)) = &self.stop_at_ns {
                if self.t_ns >= *t {
                    stop.store(true, Ordering::Relaxed);
                }
            }
            Ok(())
        }
    }

    fn hold_policy() -> (RobotConfig, Policy) {
        named_policy("hold.onnx")
    }

    fn named_policy(name: &str) -> (RobotConfig, Policy) {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/policies")
            .join(name);
        let bytes = std::fs::read(&path).unwrap();
        let file = crate::policy::read_contract(&path, &bytes).unwrap();
        let expected = crate::contract::Contract::for_policy_file(&cfg, 0.01, &file);
        let policy = Policy::from_bytes(&path, &bytes, &expected).unwrap();
        (cfg, policy)
    }

    fn run_on(tape: &mut Tape, cfg: &RobotConfig, policy: &mut Policy, ramp_s: f64) -> LoopReport {
        run_for(tape, cfg, policy, ramp_s, 0.05)
    }

    /// An episode: ramp, `seconds` of policy (no clip), hold.
    fn run_for(tape: &mut Tape, cfg: &RobotConfig, policy: &mut Policy, ramp_s: f64, seconds: f64) -> LoopReport {
        let lc = LoopConfig {
            period_ns: 10_000_000,
            duration_ns: 0,
            kicks: 1,
            kick_ns: (seconds * 1e9) as u64,
            recover_s: 0.0,
            settle_s: 0.0,
            stand_pose: StandPose::Neutral,
            stand_s: 0.0,
            stand_after: false,
            ramp_s,
            hold_s: 0.05,
            dry_run: false,
            clip_duration_s: 0.0,
            wall_clock: false,
        };
        run_lc(tape, cfg, policy, lc, None)
    }

    fn run_lc(
        tape: &mut Tape,
        cfg: &RobotConfig,
        policy: &mut Policy,
        lc: LoopConfig,
        recorder: Option<&mut Recorder>,
    ) -> LoopReport {
        let guard = Guard::new(cfg, SafetyConfig::new(cfg, 0.01), &tape.pose);
        let builder = ObservationBuilder::new(cfg, crate::contract::TASK_BALL_OFFSET_M);
        ControlLoop::new(cfg, policy, builder, guard, recorder, lc)
            .run(tape, &AtomicBool::new(false))
            .unwrap()
    }

    fn tape_at(pose: [f32; JOINT_COUNT]) -> Tape {
        Tape {
            t_ns: 0,
            pose,
            writes: Vec::new(),
            enables: Vec::new(),
            dead_joint: None,
            imu_dies_at_ns: None,
            stop_at_ns: None,
        }
    }

    /// The deployed kick with a 1.5 s clip: `kicks` kicks, 0.5 s ramp, 0.3 s recovery, 0.5 s
    /// stands, `seconds` in all.
    fn deployed(kicks: u32, seconds: f64) -> LoopConfig {
        LoopConfig {
            period_ns: 10_000_000,
            duration_ns: (seconds * 1e9) as u64,
            kicks,
            kick_ns: 0,
            recover_s: 0.3,
            settle_s: 0.0,
            stand_pose: StandPose::Neutral,
            stand_s: 0.5,
            stand_after: true,
            ramp_s: 0.5,
            hold_s: 0.05,
            dry_run: false,
            clip_duration_s: 1.5,
            wall_clock: false,
        }
    }

    /// The lifecycle phase of each logged cycle, and the logged clip phase.
    fn logged(lc: LoopConfig, policy: &str) -> (LoopReport, Vec<(u32, f32)>, Tape) {
        let (cfg, mut policy) = named_policy(policy);
        let mut tape = tape_at(cfg.neutral_pose().map(|v| v as f32));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.log");
        let header = crate::recorder::LogHeader::new(&cfg, 0.01, "test".into());
        let mut rec = Recorder::create(&path, &header).unwrap();
        let report = run_lc(&mut tape, &cfg, &mut policy, lc, Some(&mut rec));
        rec.finish().unwrap();
        let log = crate::recorder::read_log(&path).unwrap();
        let phases = [
            flags::RAMP,
            flags::KICK,
            flags::SETTLE,
            flags::RECOVER,
            flags::STAND,
            flags::HOLD,
        ];
        let rows = log
            .records
            .iter()
            .map(|r| {
                let f = phases.iter().copied().filter(|f| r.flags & f != 0).collect::<Vec<_>>();
                assert_eq!(f.len(), 1, "cycle {}: one lifecycle flag, got {:#x}", r.cycle, r.flags);
                (f[0], r.phase)
            })
            .collect();
        (report, rows, tape)
    }

    /// Runs of equal lifecycle flags, in order, with their lengths.
    fn segments(rows: &[(u32, f32)]) -> Vec<(u32, usize)> {
        let mut out: Vec<(u32, usize)> = Vec::new();
        for &(f, _) in rows {
            match out.last_mut() {
                Some((g, n)) if *g == f => *n += 1,
                _ => out.push((f, 1)),
            }
        }
        out
    }

    /// Regression (issue 11, item 2): the phase wrapped over the clip (`fract`), so the
    /// deployed policy kicked again and again, and its first step saw phase T/clip where
    /// training's standing starts see 0. One kick: the phase starts at 0, grows by T/clip
    /// each cycle, stays below 1 and covers the clip; then the return and the stand.
    #[test]
    fn one_kick_runs_its_phase_from_zero_once_without_wrapping() {
        let (report, rows, _) = logged(deployed(1, 4.0), "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        assert_eq!(report.kicks, 1);
        let kick: Vec<f32> = rows.iter().filter(|r| r.0 == flags::KICK).map(|r| r.1).collect();
        assert_eq!(kick.len() as u64, report.cycles);
        assert_eq!(kick[0], 0.0, "the first policy step sees phase 0");
        let dphase = 0.01 / 1.5;
        for (i, w) in kick.windows(2).enumerate() {
            assert!(
                (w[1] - w[0] - dphase as f32).abs() < 1e-5,
                "step {i}: {} -> {}",
                w[0],
                w[1]
            );
        }
        let last = *kick.last().unwrap();
        assert!(
            last < 1.0 && f64::from(last) + dphase >= 1.0 - 1e-5,
            "one whole pass: last {last}"
        );
        let seg: Vec<u32> = segments(&rows).iter().map(|s| s.0).collect();
        assert_eq!(
            seg,
            [flags::RAMP, flags::KICK, flags::RECOVER, flags::STAND, flags::HOLD],
            "ramp, one kick, recover, stand, hold"
        );
        // 4 s in all before the hold.
        assert_eq!(
            report.ramp_cycles + report.cycles + report.recover_cycles + report.stand_cycles,
            400
        );
    }

    /// `settle_s`: after the kick, the policy runs on at phase 0 (the clip's standing
    /// start) for `settle_s`, then the recovery and the stand; its cycles are flagged
    /// SETTLE and counted apart from the kick's.
    #[test]
    fn a_settle_runs_the_policy_at_phase_zero_between_the_kick_and_the_recovery() {
        let lc = LoopConfig {
            settle_s: 0.3,
            ..deployed(1, 4.0)
        };
        let (report, rows, _) = logged(lc, "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        let seg = segments(&rows);
        let kinds: Vec<u32> = seg.iter().map(|s| s.0).collect();
        use flags::{HOLD, KICK, RAMP, RECOVER, SETTLE, STAND};
        assert_eq!(kinds, [RAMP, KICK, SETTLE, RECOVER, STAND, HOLD]);
        assert_eq!(seg[1].1, 150, "one pass over the 1.5 s clip");
        assert_eq!(seg[2].1, 30, "0.3 s of settle");
        assert_eq!(report.settle_cycles, 30);
        assert_eq!(report.cycles, 150, "the kick's cycles alone");
        assert!(
            rows.iter().filter(|r| r.0 == SETTLE).all(|r| r.1 == 0.0),
            "phase held at 0"
        );
    }

    /// An episode that ends with its kick (`stand_after` false, as `marta eval` runs one)
    /// still settles for `settle_s` before its hold: the stand a one-pass policy trained on.
    #[test]
    fn an_episode_that_ends_with_its_kick_settles_before_the_hold() {
        let lc = LoopConfig {
            settle_s: 0.2,
            stand_after: false,
            duration_ns: 0,
            ..deployed(1, 4.0)
        };
        let (report, rows, _) = logged(lc.clone(), "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        let seg = segments(&rows);
        let kinds: Vec<u32> = seg.iter().map(|s| s.0).collect();
        use flags::{HOLD, KICK, RAMP, SETTLE};
        assert_eq!(kinds, [RAMP, KICK, SETTLE, HOLD]);
        assert_eq!(seg[2].1, 20, "0.2 s of settle");
        // Without a settle, straight from the kick to the hold, as before.
        let (_, rows, _) = logged(LoopConfig { settle_s: 0.0, ..lc }, "hold.onnx");
        let kinds: Vec<u32> = segments(&rows).iter().map(|s| s.0).collect();
        assert_eq!(kinds, [RAMP, KICK, HOLD]);
    }

    /// Regression (issue 11, item 2): a `--seconds` that ran out inside the kick ended it
    /// there (hold 0.5 s, torque off), leaving a robot on one leg to fall. A kick that has
    /// begun is finished, settled and returned to the stand pose before the duration ends
    /// the run: with 1.0 s for a 0.5 s ramp and a 1.5 s clip, the whole clip runs, the
    /// return lands on the neutral stance, and only then the hold.
    #[test]
    fn a_duration_that_ends_inside_a_kick_finishes_it_and_returns_to_stand_first() {
        let lc = LoopConfig {
            settle_s: 0.2,
            ..deployed(1, 1.0)
        };
        assert_eq!(lc.planned_s(), Some(0.5 + 1.5 + 0.2 + 0.3));
        let (report, rows, tape) = logged(lc, "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        let seg = segments(&rows);
        let kinds: Vec<u32> = seg.iter().map(|s| s.0).collect();
        use flags::{HOLD, KICK, RAMP, RECOVER, SETTLE};
        assert_eq!(kinds, [RAMP, KICK, SETTLE, RECOVER, HOLD]);
        assert_eq!(seg[1].1, 150, "the whole 1.5 s clip");
        assert_eq!(seg[2].1, 20, "its 0.2 s settle");
        assert_eq!(report.stand_cycles, 0, "the duration ends the run at the stand");
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        let neutral = cfg.neutral_pose().map(|v| v as f32);
        let clamped = Guard::new(&cfg, SafetyConfig::new(&cfg, 0.01), &neutral).clamp_to_limits(&neutral);
        assert_eq!(*tape.writes.last().unwrap(), clamped, "held on the neutral stance");
        // Without a clip the policy's phase lasts until the run ends: the duration ends it.
        let lc = LoopConfig {
            clip_duration_s: 0.0,
            ..deployed(1, 1.0)
        };
        assert_eq!(lc.planned_s(), None);
        let (report, rows, _) = logged(lc, "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        let kinds: Vec<u32> = segments(&rows).iter().map(|s| s.0).collect();
        assert_eq!(kinds, [RAMP, KICK, HOLD]);
        assert_eq!(report.ramp_cycles + report.cycles, 100);
    }

    /// A stop request inside a kick still ends the run at once (the operator's stop):
    /// hold the last safe targets, torque off, `ended_by: signal`.
    #[test]
    fn a_signal_inside_a_kick_ends_the_run_at_once() {
        let (cfg, mut policy) = hold_policy();
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let mut tape = Tape {
            stop_at_ns: Some((1_000_000_000, stop.clone())),
            ..tape_at(cfg.neutral_pose().map(|v| v as f32))
        };
        let guard = Guard::new(&cfg, SafetyConfig::new(&cfg, 0.01), &tape.pose);
        let builder = ObservationBuilder::new(&cfg, crate::contract::TASK_BALL_OFFSET_M);
        let report = ControlLoop::new(&cfg, &mut policy, builder, guard, None, deployed(1, 10.0))
            .run(&mut tape, &stop)
            .unwrap();
        assert_eq!(report.ended_by, EndedBy::Signal, "{:?}", report.faults);
        assert!(report.ramp_cycles >= 50, "{}", report.ramp_cycles);
        assert!(
            report.cycles > 0 && report.cycles < 150,
            "ended inside the kick: {}",
            report.cycles
        );
        assert_eq!(report.recover_cycles + report.stand_cycles, 0);
        assert_eq!(report.hold_cycles, 5);
        assert_eq!(tape.enables, [true, false], "torque on, then off");
    }

    /// `kicks: 2`: two kicks, each from a ramp, with a recovery and a stand between.
    #[test]
    fn two_kicks_kick_twice_with_a_stand_between() {
        let (report, rows, _) = logged(deployed(2, 8.0), "hold.onnx");
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        assert_eq!(report.kicks, 2);
        let seg = segments(&rows);
        let kinds: Vec<u32> = seg.iter().map(|s| s.0).collect();
        use flags::{HOLD, KICK, RAMP, RECOVER, STAND};
        assert_eq!(kinds, [RAMP, KICK, RECOVER, STAND, RAMP, KICK, RECOVER, STAND, HOLD]);
        assert_eq!(seg[1].1, 150);
        assert_eq!(seg[5].1, 150);
        assert_eq!(seg[3].1, 50, "the stand between is stand_s");
        let second: Vec<f32> = rows.iter().filter(|r| r.0 == KICK).skip(150).map(|r| r.1).collect();
        assert_eq!(second[0], 0.0, "the second kick starts at phase 0 too");
    }

    /// The return to the neutral stance goes through the guard: after a policy that
    /// leaves the joints anywhere (a random MLP), every recovery and stand target is
    /// within the limits and one guard step from the one before, and the stand is on
    /// the neutral pose.
    #[test]
    fn every_recovery_target_passes_the_guard() {
        let (cfg, mut policy) = named_policy("mlp_2x512.onnx");
        let step = SafetyConfig::new(&cfg, 0.01).max_step_rad;
        let neutral = cfg.neutral_pose().map(|v| v as f32);
        let mut tape = tape_at(neutral);
        let lc = LoopConfig {
            recover_s: 0.0,
            settle_s: 0.0,
            stand_pose: StandPose::Neutral,
            ..deployed(1, 5.0)
        };
        let report = run_lc(&mut tape, &cfg, &mut policy, lc, None);
        assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
        let k0 = (report.ramp_cycles + report.cycles) as usize;
        let k1 = k0 + report.recover_cycles as usize;
        let moved = (0..JOINT_COUNT)
            .map(|j| (tape.writes[k0 - 1][j] - neutral[j]).abs())
            .fold(0.0, f32::max);
        assert!(moved > 0.2, "the kick left the joints away from neutral ({moved} rad)");
        assert!(report.recover_cycles > 1, "stretched to the rate limit");
        for k in k0..tape.writes.len() {
            let (w, prev) = (tape.writes[k], tape.writes[k - 1]);
            for (j, jc) in cfg.joints.iter().enumerate() {
                let d = (w[j] - prev[j]).abs();
                assert!(d <= step[j] * (1.0 + 1e-6), "write {k}: {} moved {d} rad", jc.name);
                assert!(w[j] >= jc.min_rad as f32 && w[j] <= jc.max_rad as f32, "{}", jc.name);
            }
        }
        let clamped = Guard::new(&cfg, SafetyConfig::new(&cfg, 0.01), &neutral).clamp_to_limits(&neutral);
        assert_eq!(tape.writes[k1 - 1], clamped, "the recovery ends on the neutral stance");
        assert!(tape.writes[k1..].iter().all(|w| *w == clamped), "standing holds it");
    }

    /// A servo fault names its bus and servo ID in the structured field.
    #[test]
    fn a_servo_fault_carries_its_bus_and_servo_id() {
        let (cfg, mut policy) = hold_policy();
        let mut tape = tape_at(cfg.neutral_pose().map(|v| v as f32));
        tape.dead_joint = Some(3);
        let report = run_on(&mut tape, &cfg, &mut policy, 0.5);
        assert_eq!(report.ended_by, EndedBy::Fault);
        let f = report.fault.expect("the fault");
        let j = &cfg.joints[3];
        assert_eq!(f.kind, "no_pose");
        assert_eq!(f.phase, Lifecycle::Start);
        assert_eq!(f.joint.as_deref(), Some(j.name.as_str()));
        assert_eq!(f.bus.as_deref(), Some(cfg.buses[j.bus].name.as_str()));
        assert_eq!(f.servo_id, Some(j.id));
        assert_eq!(f.text, report.faults[0]);
    }

    /// Regression (issue 14, defect 1): the ramp set its targets straight, around the
    /// guard, so `--ramp 0.01` made a 1 rad step in one 10 ms cycle (the guard's limit is
    /// 0.082 rad). From the farthest pose in the limits (every joint at the limit away
    /// from its start angle), at any ramp length, no written target may move more than the
    /// guard's step from the one before (nor from the measured pose), nor leave the limits,
    /// and the ramp must end on the start pose.
    #[test]
    fn every_ramp_target_passes_the_guard_at_any_ramp_length() {
        let (cfg, mut policy) = hold_policy();
        let step = SafetyConfig::new(&cfg, 0.01).max_step_rad;
        let start: [f32; JOINT_COUNT] = std::array::from_fn(|j| policy.contract().start_pose_rad[j] as f32);
        let far: [f32; JOINT_COUNT] = std::array::from_fn(|j| {
            let jc = &cfg.joints[j];
            let (lo, hi) = (jc.min_rad as f32, jc.max_rad as f32);
            if start[j] - lo > hi - start[j] {
                lo
            } else {
                hi
            }
        });
        for ramp_s in [0.0, 0.01, 0.1, 0.5, 3.0, f64::NAN] {
            let mut tape = tape_at(far);
            let report = run_on(&mut tape, &cfg, &mut policy, ramp_s);
            assert_eq!(
                report.ended_by,
                EndedBy::Completed,
                "ramp {ramp_s}: {:?}",
                report.faults
            );
            assert!(report.faults.is_empty(), "{:?}", report.faults);
            let mut prev = far;
            for (k, w) in tape.writes.iter().enumerate() {
                for (j, jc) in cfg.joints.iter().enumerate() {
                    let d = (w[j] - prev[j]).abs();
                    assert!(
                        d <= step[j] * (1.0 + 1e-6),
                        "ramp {ramp_s} s, write {k}: {} moved {d} rad (limit {})",
                        jc.name,
                        step[j]
                    );
                    assert!(w[j] >= jc.min_rad as f32 && w[j] <= jc.max_rad as f32, "{}", jc.name);
                }
                prev = *w;
            }
            let last_ramp = tape.writes[report.ramp_cycles as usize - 1];
            assert_eq!(last_ramp, start, "ramp {ramp_s}: the ramp ends on the start pose");
            // Not stretched when long enough: 3 s at 100 Hz is 300 cycles.
            if ramp_s == 3.0 {
                assert_eq!(report.ramp_cycles, 300);
            }
        }
    }

    /// Without a valid measured pose there is nothing to ramp from: torque stays off and
    /// nothing is written.
    #[test]
    fn a_joint_without_a_reading_at_start_keeps_torque_off() {
        let (cfg, mut policy) = hold_policy();
        let mut tape = Tape {
            dead_joint: Some(3),
            ..tape_at(cfg.neutral_pose().map(|v| v as f32))
        };
        let report = run_on(&mut tape, &cfg, &mut policy, 0.5);
        assert_eq!(report.ended_by, EndedBy::Fault);
        assert!(
            report.faults[0].starts_with("start: joint LeftKneePitch"),
            "{:?}",
            report.faults
        );
        assert!(tape.writes.is_empty());
        assert_eq!(tape.enables, vec![false], "only the final torque off");
        assert!(!report.torque_enabled);
    }

    /// Regression (issue 14, defect 2): an IMU silenced 2 s into a run left the policy
    /// running on frozen values to the end, with no fault and exit 0 (the fall check was
    /// skipped while the IMU was stale). Through the loop: a fault 100 ms after it went
    /// silent (SafetyConfig::imu_stale_ms), then hold and torque off.
    #[test]
    fn an_imu_that_goes_silent_mid_run_is_a_fault_after_imu_stale_ms() {
        let (cfg, mut policy) = hold_policy();
        let mut tape = Tape {
            imu_dies_at_ns: Some(2_000_000_000),
            ..tape_at(cfg.neutral_pose().map(|v| v as f32))
        };
        let report = run_for(&mut tape, &cfg, &mut policy, 0.5, 10.0);
        assert_eq!(report.ended_by, EndedBy::Fault, "{:?}", report.faults);
        assert!(
            report.faults[0].starts_with("imu: stale for 110 ms"),
            "{:?}",
            report.faults
        );
        // Silent from t = 2.0 s (the read of cycle 200); the fault 11 cycles later.
        assert_eq!(report.ramp_cycles + report.cycles, 211);
        assert_eq!(report.imu_stale_cycles, 12);
        assert!(report.hold_cycles > 0);
        assert_eq!(tape.enables, vec![true, false]);
    }

    #[test]
    fn ramp_cycles_stretch_to_the_rate_limit() {
        let q0 = [0.0; JOINT_COUNT];
        let mut q1 = [0.0; JOINT_COUNT];
        q1[5] = 1.0;
        let step = [0.1; JOINT_COUNT];
        // 1.875 * 1.0 / 0.1 = 18.75 -> 19 cycles, unless more were asked for.
        assert_eq!(ramp_cycles(&q0, &q1, &step, 1), 19);
        assert_eq!(ramp_cycles(&q0, &q1, &step, 100), 100);
        assert_eq!(ramp_cycles(&q0, &q0, &step, 0), 0);
        // The profile's steepest step at 19 cycles is within the limit.
        let worst = (1..=19)
            .map(|r| min_jerk(r as f64 / 19.0) - min_jerk((r - 1) as f64 / 19.0))
            .fold(0.0, f64::max);
        assert!(worst <= 0.1, "{worst}");
    }

    #[test]
    fn histogram_percentiles() {
        let mut h = Histogram::new();
        for us in 1..=100u64 {
            h.add(us * 1000 - 500);
        }
        let p = h.percentiles();
        assert_eq!(p.p50_us, 50.0);
        assert_eq!(p.p99_us, 99.0);
        assert!((p.max_us - 99.5).abs() < 1e-9);
        h.add(1_000_000_000);
        assert_eq!(h.percentiles().max_us, 1_000_000.0);
    }

    /// A bin's upper edge is past every sample in it: the percentiles are clamped to the
    /// max (issue 13: observe p99 2.0 us with a max of 1.21 us).
    #[test]
    fn histogram_percentiles_never_exceed_the_max() {
        let mut h = Histogram::new();
        for ns in [800, 900, 1000, 1210] {
            h.add(ns);
        }
        let p = h.percentiles();
        assert!((p.max_us - 1.21).abs() < 1e-9, "{p:?}");
        assert!(p.p99_us <= p.max_us && p.p50_us <= p.p99_us, "{p:?}");
        assert_eq!(p.p99_us, p.max_us);
        assert_eq!(p.p50_us, 1.0);
    }
}
