//! The control loop: one file, top to bottom.
//!
//! ```text
//! start:   read present pose (every joint valid, else no torque) -> torque on
//! ramp:    min-jerk to the policy's start pose, every target through the guard
//! cycle k: sleep until t0 + k T (absolute) -> read -> observe -> infer -> guard -> write -> record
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

// Safety comparisons are written `!(x <= limit)` so that NaN fails them (DESIGN §7): the
// negation is the point, not a readability slip.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use serde::Serialize;

use crate::boundary::{JointTargets, Robot, SensorFrame};
use crate::contract::{ActionMap, ObservationBuilder, ACTION_SIZE, OBS_SIZE};
use crate::policy::{Policy, PolicyError};
use crate::recorder::{Record, Recorder};
use crate::safety::{flags, min_jerk, Guard};

/// Settings of one run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Control period, ns.
    pub period_ns: u64,
    /// Length of the policy phase (after the ramp), ns; 0 runs until stopped.
    pub duration_ns: u64,
    /// Min-jerk ramp from the present pose to the start pose, s; stretched when the guard's
    /// rate limit needs longer (see [`ramp_cycles`]).
    pub ramp_s: f64,
    /// Hold after a stop or fault before torque goes off, s.
    pub hold_s: f64,
    /// Never enable torque, never write targets.
    pub dry_run: bool,
    /// The reference clip's duration, s (the phase input wraps over it); 0: phase 0.
    pub clip_duration_s: f64,
    /// The robot's clock is the wall clock (hardware, real-time simulation): period
    /// jitter is measured. In fast simulation it is not meaningful and not reported.
    pub wall_clock: bool,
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

    /// Percentiles (bin upper edges; samples beyond the last bin count as the max).
    pub fn percentiles(&self) -> Percentiles {
        let at = |q: f64| -> f64 {
            if self.n == 0 {
                return 0.0;
            }
            let rank = ((q * self.n as f64).ceil() as u64).max(1);
            let mut acc = 0u64;
            for (us, &c) in self.bins.iter().enumerate() {
                acc += u64::from(c);
                if acc >= rank {
                    return (us + 1) as f64;
                }
            }
            self.max_ns as f64 / 1000.0
        };
        Percentiles {
            p50_us: at(0.5),
            p99_us: at(0.99),
            max_us: self.max_ns as f64 / 1000.0,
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
    /// Policy cycles.
    pub cycles: u64,
    /// Ramp cycles before the policy.
    pub ramp_cycles: u64,
    /// Hold cycles after it.
    pub hold_cycles: u64,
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
    /// `"duration"`, `"signal"`, `"fault"` or `"error"`.
    pub ended_by: &'static str,
    /// Torque was enabled at some point.
    pub torque_enabled: bool,
    /// Torque was turned off at the end (always attempted, after the hold).
    pub torque_off_at_end: bool,
    /// Records the recorder dropped (ring full).
    pub log_dropped: u64,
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
    builder: ObservationBuilder,
    map: ActionMap,
    guard: Guard,
    lc: LoopConfig,
    frame: SensorFrame,
    obs: [f32; OBS_SIZE],
    action: [f32; ACTION_SIZE],
    prev_action: [f32; ACTION_SIZE],
    proposed: [f32; JOINT_COUNT],
    hist: [Histogram; 6],
    compute: Histogram,
    jitter: Histogram,
    report: LoopReport,
    wall_t0: Instant,
    last_wake: Option<Instant>,
    prev_k: u64,
    robot_t0: u64,
    k: u64,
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
        ControlLoop {
            map: ActionMap::new(cfg),
            cfg,
            policy,
            recorder,
            builder,
            guard,
            lc,
            frame: SensorFrame::default(),
            obs: [0.0; OBS_SIZE],
            action: [0.0; ACTION_SIZE],
            prev_action: [0.0; ACTION_SIZE],
            proposed: [0.0; JOINT_COUNT],
            hist: std::array::from_fn(|_| Histogram::new()),
            compute: Histogram::new(),
            jitter: Histogram::new(),
            report: LoopReport {
                cycles: 0,
                ramp_cycles: 0,
                hold_cycles: 0,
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
                ended_by: "",
                torque_enabled: false,
                torque_off_at_end: false,
                log_dropped: 0,
            },
            wall_t0: Instant::now(),
            last_wake: None,
            prev_k: 0,
            robot_t0: 0,
            k: 0,
        }
    }

    /// Run: ramp, policy until the duration, a stop request or a fault, then hold and
    /// torque off. The safe stop is attempted even when the robot fails.
    pub fn run<R: Robot>(mut self, robot: &mut R, stop: &AtomicBool) -> Result<LoopReport, LoopError<R::Error>> {
        let result = self.run_inner(robot, stop);
        // Safe stop, whatever happened: hold, then torque off.
        let hold = self.hold(robot);
        if !self.lc.dry_run {
            match robot.enable(false) {
                Ok(()) => self.report.torque_off_at_end = true,
                Err(e) => self.report.faults.push(format!("torque off failed: {e}")),
            }
        }
        self.finish_report();
        result.and(hold).map(|()| self.report)
    }

    fn run_inner<R: Robot>(&mut self, robot: &mut R, stop: &AtomicBool) -> Result<(), LoopError<R::Error>> {
        let period = self.lc.period_ns;
        robot.read(&mut self.frame).map_err(LoopError::Robot)?;
        self.robot_t0 = robot.now_ns();
        self.wall_t0 = Instant::now();
        // Nothing to ramp from without a valid pose: torque stays off.
        if let Some(fault) = self.guard.check_start(&self.frame) {
            self.report.faults.push(fault.describe(self.cfg));
            self.report.ended_by = "fault";
            return Ok(());
        }
        if !self.lc.dry_run {
            robot.enable(true).map_err(LoopError::Robot)?;
            self.report.torque_enabled = true;
        }

        if !self.ramp(robot, stop)? {
            return Ok(());
        }
        let start = &self.policy.contract().start_pose_rad;
        let q1 = self
            .guard
            .clamp_to_limits(&std::array::from_fn(|j| start.get(j).copied().unwrap_or(0.0) as f32));
        self.map.to_action(&q1, &mut self.prev_action);

        // The policy.
        let cycles = if self.lc.duration_ns == 0 {
            u64::MAX
        } else {
            self.lc.duration_ns.div_ceil(period)
        };
        let t_policy0 = self.k;
        while self.report.cycles < cycles {
            if stop.load(Ordering::Relaxed) {
                self.report.ended_by = "signal";
                return Ok(());
            }
            let lateness = self.wait_next(robot)?;
            let mut t = [0u32; 6];

            // read
            let t0 = Instant::now();
            robot.read(&mut self.frame).map_err(LoopError::Robot)?;
            t[0] = ns_since(t0);

            // observe
            let t1 = Instant::now();
            let phase = self.phase(self.k - t_policy0);
            self.builder.build(&self.frame, &self.prev_action, phase, &mut self.obs);
            t[1] = ns_since(t1);

            // infer
            let t2 = Instant::now();
            self.policy.infer(&self.obs, &mut self.action)?;
            t[2] = ns_since(t2);

            // guard
            let t3 = Instant::now();
            self.map.to_targets(&self.action, &mut self.proposed);
            let out = self.guard.guard(&self.proposed, &self.frame);
            self.proposed = out.targets;
            t[3] = ns_since(t3);

            // write
            let t4 = Instant::now();
            self.write_targets(robot)?;
            t[4] = ns_since(t4);

            // record
            let t5 = Instant::now();
            let mut f = out.flags | self.dry_flag();
            if robot.now_ns() > self.deadline(self.k + 1) {
                self.report.overruns += 1;
                f |= flags::OVERRUN;
            }
            if self.action.iter().all(|v| v.is_finite()) {
                self.prev_action = self.action;
            }
            self.log(f, t, phase, lateness);
            t[5] = ns_since(t5);

            for (h, &v) in self.hist.iter_mut().zip(&t) {
                h.add(u64::from(v));
            }
            self.compute
                .add(u64::from(t[1]) + u64::from(t[2]) + u64::from(t[3]) + u64::from(t[5]));
            self.report.cycles += 1;
            self.count(f);
            if let Some(fault) = out.fault {
                self.report.faults.push(fault.describe(self.cfg));
                self.report.ended_by = "fault";
                return Ok(());
            }
        }
        self.report.ended_by = "duration";
        Ok(())
    }

    /// Ramp from the measured pose to the policy's start pose (clamped to the limits): a
    /// min-jerk profile over [`ramp_cycles`] cycles, then the start pose itself until the
    /// guard's targets are on it. Every target passes [`Guard::guard`] (clamp, rate limit,
    /// faults). Returns `false` when the run must end (signal or fault).
    #[allow(clippy::needless_range_loop)] // j indexes three parallel per-joint arrays
    fn ramp<R: Robot>(&mut self, robot: &mut R, stop: &AtomicBool) -> Result<bool, LoopError<R::Error>> {
        let start = &self.policy.contract().start_pose_rad;
        let q1 = self
            .guard
            .clamp_to_limits(&std::array::from_fn(|j| start.get(j).copied().unwrap_or(0.0) as f32));
        self.guard.set_last_safe(&self.frame.joints.position_rad);
        let q0 = *self.guard.last_safe();
        let step = self.guard.config().max_step_rad;
        let requested = (self.lc.ramp_s * 1e9 / self.lc.period_ns as f64).round() as u64;
        let n = ramp_cycles(&q0, &q1, &step, requested);
        // After the profile: cycles the guard may still need to land on the start pose
        // (float rounding of the profile), bounded.
        let settle = ramp_cycles(&q0, &q1, &step, 0) + 2;
        let mut r = 0u64;
        while !(r >= n && *self.guard.last_safe() == q1) && r < n.saturating_add(settle) {
            if stop.load(Ordering::Relaxed) {
                self.report.ended_by = "signal";
                return Ok(false);
            }
            r += 1;
            self.wait_next(robot)?;
            robot.read(&mut self.frame).map_err(LoopError::Robot)?;
            if r >= n {
                self.proposed = q1;
            } else {
                let s = min_jerk(r as f64 / n as f64) as f32;
                for j in 0..JOINT_COUNT {
                    self.proposed[j] = q0[j] + (q1[j] - q0[j]) * s;
                }
            }
            let out = self.guard.guard(&self.proposed, &self.frame);
            self.proposed = out.targets;
            self.write_targets(robot)?;
            self.report.ramp_cycles += 1;
            let f = out.flags | flags::RAMP | self.dry_flag();
            self.count(f);
            self.log(f, [0; 6], 0.0, 0);
            if let Some(fault) = out.fault {
                self.report.faults.push(fault.describe(self.cfg));
                self.report.ended_by = "fault";
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// Hold the last safe targets for `hold_s` (faults are not re-checked: this is the
    /// safe behaviour itself).
    fn hold<R: Robot>(&mut self, robot: &mut R) -> Result<(), LoopError<R::Error>> {
        self.proposed = *self.guard.last_safe();
        let n = (self.lc.hold_s * 1e9 / self.lc.period_ns as f64).round() as u64;
        for _ in 0..n {
            self.wait_next(robot)?;
            robot.read(&mut self.frame).map_err(LoopError::Robot)?;
            self.write_targets(robot)?;
            self.report.hold_cycles += 1;
            self.log(flags::HOLD | self.dry_flag(), [0; 6], 0.0, 0);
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
        robot
            .write(&JointTargets {
                position_rad: self.proposed,
            })
            .map_err(LoopError::Robot)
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

    fn phase(&self, k_policy: u64) -> f32 {
        if !(self.lc.clip_duration_s > 0.0) {
            return 0.0;
        }
        let t = k_policy as f64 * self.lc.period_ns as f64 * 1e-9;
        (t / self.lc.clip_duration_s).fract() as f32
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

    fn log(&mut self, f: u32, timings_ns: [u32; 6], phase: f32, lateness_ns: u64) {
        let Some(rec) = self.recorder.as_deref_mut() else {
            return;
        };
        let fr = &self.frame;
        let mut imu = [0.0; 10];
        imu[..3].copy_from_slice(&fr.imu.specific_force_m_s2);
        imu[3..6].copy_from_slice(&fr.imu.angular_rate_rad_s);
        imu[6..].copy_from_slice(&fr.imu.orientation_wxyz);
        let mut feet = [0.0; 14];
        feet[..7].copy_from_slice(&fr.feet[0].force_n);
        feet[7..].copy_from_slice(&fr.feet[1].force_n);
        rec.record(&Record {
            cycle: self.k,
            t_ns: fr.timestamp_ns,
            lateness_ns,
            flags: f,
            timings_ns,
            phase,
            position_rad: fr.joints.position_rad,
            velocity_rad_s: fr.joints.velocity_rad_s,
            load_nm: fr.joints.load_nm,
            target_rad: self.proposed,
            action: self.action,
            obs: self.obs,
            imu,
            feet_n: feet,
        });
    }

    fn finish_report(&mut self) {
        let p = |h: &Histogram| h.percentiles();
        self.report.phases = PhaseTimings {
            read: p(&self.hist[0]),
            observe: p(&self.hist[1]),
            infer: p(&self.hist[2]),
            guard: p(&self.hist[3]),
            write: p(&self.hist[4]),
            record: p(&self.hist[5]),
        };
        self.report.compute = p(&self.compute);
        self.report.period_jitter = self.lc.wall_clock.then(|| p(&self.jitter));
        self.report.log_dropped = self.recorder.as_ref().map_or(0, |r| r.dropped());
        if self.report.ended_by.is_empty() {
            self.report.ended_by = "error";
        }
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
    use crate::boundary::{DeviceStatus, FaultKind, RobotError};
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
        fn enable(&mut self, on: bool) -> Result<(), Never> {
            self.enables.push(on);
            Ok(())
        }
        fn now_ns(&self) -> u64 {
            self.t_ns
        }
        fn sleep_until_ns(&mut self, d: u64) -> Result<(), Never> {
            self.t_ns = self.t_ns.max(d);
            Ok(())
        }
    }

    fn hold_policy() -> (RobotConfig, Policy) {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/policies/hold.onnx");
        let bytes = std::fs::read(&path).unwrap();
        let file = crate::policy::read_contract(&path, &bytes).unwrap();
        let expected = crate::contract::Contract::for_policy_file(&cfg, 0.01, &file);
        let policy = Policy::from_bytes(&path, &bytes, &expected).unwrap();
        (cfg, policy)
    }

    fn run_on(tape: &mut Tape, cfg: &RobotConfig, policy: &mut Policy, ramp_s: f64) -> LoopReport {
        run_for(tape, cfg, policy, ramp_s, 0.05)
    }

    fn run_for(tape: &mut Tape, cfg: &RobotConfig, policy: &mut Policy, ramp_s: f64, seconds: f64) -> LoopReport {
        let guard = Guard::new(cfg, SafetyConfig::new(cfg, 0.01), &tape.pose);
        let lc = LoopConfig {
            period_ns: 10_000_000,
            duration_ns: (seconds * 1e9) as u64,
            ramp_s,
            hold_s: 0.05,
            dry_run: false,
            clip_duration_s: 0.0,
            wall_clock: false,
        };
        let builder = ObservationBuilder::new(cfg, crate::contract::TASK_BALL_OFFSET_M);
        ControlLoop::new(cfg, policy, builder, guard, None, lc)
            .run(tape, &AtomicBool::new(false))
            .unwrap()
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
            let mut tape = Tape {
                t_ns: 0,
                pose: far,
                writes: Vec::new(),
                enables: Vec::new(),
                dead_joint: None,
                imu_dies_at_ns: None,
            };
            let report = run_on(&mut tape, &cfg, &mut policy, ramp_s);
            assert_eq!(report.ended_by, "duration", "ramp {ramp_s}: {:?}", report.faults);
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
            t_ns: 0,
            pose: cfg.neutral_pose().map(|v| v as f32),
            writes: Vec::new(),
            enables: Vec::new(),
            dead_joint: Some(3),
            imu_dies_at_ns: None,
        };
        let report = run_on(&mut tape, &cfg, &mut policy, 0.5);
        assert_eq!(report.ended_by, "fault");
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
            t_ns: 0,
            pose: cfg.neutral_pose().map(|v| v as f32),
            writes: Vec::new(),
            enables: Vec::new(),
            dead_joint: None,
            imu_dies_at_ns: Some(2_000_000_000),
        };
        let report = run_for(&mut tape, &cfg, &mut policy, 0.5, 10.0);
        assert_eq!(report.ended_by, "fault", "{:?}", report.faults);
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
}
