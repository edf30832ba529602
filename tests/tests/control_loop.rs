//! The control loop against the simulated robot: it keeps Marta standing with a
//! hold-still policy without allocating, holds on NaN and stops, stops safely on a fall,
//! and a dry run never enables torque.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use marta_runtime::boundary::{JointTargets, Robot, SensorFrame};
use marta_runtime::contract::{Contract, ObservationBuilder, TASK_BALL_OFFSET_M};
use marta_runtime::control::{ControlLoop, EndedBy, LoopConfig, LoopReport};
use marta_runtime::policy::Policy;
use marta_runtime::recorder::{read_log, LogHeader, Recorder};
use marta_runtime::safety::{flags, Guard, SafetyConfig};
use marta_sim::{SimConfig, SimError, SimRobot};

// ---- a global allocator that counts allocations made on a thread while it is armed ----

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static LAST_SIZE: AtomicU64 = AtomicU64::new(0);
static LAST_AT: AtomicU64 = AtomicU64::new(0);
static SLEEPS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            LAST_SIZE.store(layout.size() as u64, Ordering::Relaxed);
            LAST_AT.store(SLEEPS.load(Ordering::Relaxed), Ordering::Relaxed);
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The simulated robot, with the allocation counter disarmed inside its own calls (the
/// simulator is not the runtime) and armed in the loop's code after `warmup` cycles.
/// It can also push the robot at a given cycle and records torque commands.
struct Probe {
    sim: SimRobot,
    sleeps: u64,
    warmup: u64,
    push_at: Option<u64>,
    enables: Vec<bool>,
    writes: u64,
    gain_writes: u64,
    last_gains: Option<[u8; marta_config::JOINT_COUNT]>,
    peak_gains: [u8; marta_config::JOINT_COUNT],
    counting: bool,
}

impl Probe {
    fn new(sim: SimRobot, warmup: u64) -> Self {
        Probe {
            sim,
            sleeps: 0,
            warmup,
            push_at: None,
            enables: Vec::new(),
            writes: 0,
            gain_writes: 0,
            last_gains: None,
            peak_gains: [0; marta_config::JOINT_COUNT],
            counting: false,
        }
    }
    fn inside<T>(&mut self, f: impl FnOnce(&mut SimRobot) -> T) -> T {
        ARMED.with(|a| a.set(false));
        let out = f(&mut self.sim);
        ARMED.with(|a| a.set(self.counting));
        out
    }
}

impl Robot for Probe {
    type Error = SimError;
    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), SimError> {
        self.inside(|s| s.read(frame))
    }
    fn write(&mut self, t: &JointTargets) -> Result<(), SimError> {
        self.writes += 1;
        self.inside(|s| s.write(t))
    }
    fn write_gains(&mut self, g: &marta_runtime::gains::PositionGains) -> Result<(), SimError> {
        self.gain_writes += 1;
        self.last_gains = Some(g.p);
        for (peak, &v) in self.peak_gains.iter_mut().zip(&g.p) {
            *peak = (*peak).max(v);
        }
        self.inside(|s| s.write_gains(g))
    }
    fn enable(&mut self, on: bool) -> Result<(), SimError> {
        ARMED.with(|a| a.set(false));
        self.counting = false;
        self.enables.push(on);
        self.sim.enable(on)
    }
    fn now_ns(&self) -> u64 {
        self.sim.now_ns()
    }
    fn sleep_until_ns(&mut self, deadline: u64) -> Result<(), SimError> {
        self.sleeps += 1;
        SLEEPS.store(self.sleeps, Ordering::Relaxed);
        if self.sleeps == self.warmup {
            self.counting = true;
        }
        if Some(self.sleeps) == self.push_at {
            let torso = self.sim.model().link_index("torso").unwrap();
            self.inside(|s| s.apply_impulse(torso, nalgebra::Vector3::new(-6.0, 0.0, 0.0)));
        }
        self.inside(|s| s.sleep_until_ns(deadline))
    }
}

fn policy_file(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../runtime/tests/policies")
        .join(name)
}

struct Run {
    report: LoopReport,
    probe: Probe,
    log: Option<PathBuf>,
    pelvis0: nalgebra::Isometry3<f64>,
    _dir: tempfile::TempDir,
}

fn run(policy: &str, seconds: f64, dry_run: bool, push_at: Option<u64>, warmup: u64) -> Run {
    run_file(policy_file(policy), seconds, dry_run, push_at, warmup)
}

/// Run the loop on a policy file at the file's own rate, clip and start pose (the robot
/// config's contract for them): from standing, a 0.5 s ramp, `seconds` of policy, 0.3 s hold.
fn run_file(path: PathBuf, seconds: f64, dry_run: bool, push_at: Option<u64>, warmup: u64) -> Run {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let file = marta_runtime::policy::read_contract(&path, &bytes).unwrap();
    let period = file.control_period_s;
    let contract = Contract::for_policy_file(&cfg, period, &file);
    let mut policy = Policy::from_bytes(&path, &bytes, &contract).unwrap();
    // A dry run hangs the robot from its pelvis, as `marta run --dry-run` does.
    let sim_cfg = SimConfig {
        hang_pelvis: dry_run,
        ..SimConfig::default()
    };
    let sim = SimRobot::new(Arc::new(cfg.clone()), sim_cfg).unwrap();
    let pelvis0 = sim.link_pose(0);
    let mut probe = Probe::new(sim, warmup);
    probe.push_at = push_at;
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("run.log");
    let header = LogHeader::new(&cfg, period, "test".into());
    let mut rec = Recorder::create(&log, &header).unwrap();
    let start = cfg.neutral_pose().map(|v| v as f32);
    let guard = Guard::new(&cfg, SafetyConfig::new(&cfg, period), &start);
    let builder = ObservationBuilder::new(&cfg, TASK_BALL_OFFSET_M);
    let lc = LoopConfig {
        period_ns: (period * 1e9).round() as u64,
        // An episode: the ramp, `seconds` of policy (at most one pass over the clip),
        // the hold.
        duration_ns: 0,
        kicks: 1,
        kick_ns: (seconds * 1e9) as u64,
        recover_s: 0.0,
        settle_s: 0.0,
        stand_pose: marta_runtime::control::StandPose::Neutral,
        stand_s: 0.0,
        stand_after: false,
        ramp_s: 0.5,
        hold_s: 0.3,
        dry_run,
        clip_duration_s: file.clip_duration_s,
        wall_clock: false,
    };
    let stop = AtomicBool::new(false);
    let report = ControlLoop::new(&cfg, &mut policy, builder, guard, Some(&mut rec), lc)
        .run(&mut probe, &stop)
        .unwrap();
    ARMED.with(|a| a.set(false));
    rec.finish().unwrap();
    Run {
        report,
        pelvis0,
        probe,
        log: Some(log),
        _dir: dir,
    }
}

#[test]
fn a_hold_policy_keeps_marta_standing_without_allocating_per_cycle() {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let r = run("hold.onnx", 10.0, false, None, 200);
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert_eq!(r.report.cycles, 1000);
    assert_eq!(r.report.ended_by, EndedBy::Completed);
    assert!(r.report.faults.is_empty(), "{:?}", r.report.faults);
    assert_eq!(r.report.policy_backend, "native");
    let z = r.probe.sim.link_pose(0).translation.z;
    assert!(z > 0.5, "pelvis at {z} m: fell");
    assert_eq!(
        allocations,
        0,
        "{allocations} allocations in {} cycles after warm-up (the last: {} bytes, in cycle {})",
        r.report.cycles + r.report.hold_cycles - 150,
        LAST_SIZE.load(Ordering::Relaxed),
        LAST_AT.load(Ordering::Relaxed)
    );
    assert!(r.report.torque_off_at_end);
    assert_eq!(r.probe.enables, vec![true, false]);
    let log = read_log(r.log.as_ref().unwrap()).unwrap();
    assert_eq!(
        log.records.len() as u64,
        r.report.ramp_cycles + r.report.cycles + r.report.hold_cycles
    );
}

/// The shipped kick (a residual graph: MLP plus the reference prior) through one clip
/// at its 25 Hz, after a 10-cycle warm-up: no allocation in the loop either.
#[test]
fn the_shipped_kick_runs_its_clip_without_allocating_per_cycle() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../policies/kick.onnx");
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let r = run_file(path, 1.53, false, None, 10);
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert_eq!(r.report.policy_backend, "native");
    assert!(r.report.cycles >= 38, "{} policy cycles", r.report.cycles);
    assert_eq!(
        allocations,
        0,
        "{allocations} allocations in {} cycles after warm-up (the last: {} bytes, in cycle {})",
        r.report.ramp_cycles + r.report.cycles + r.report.hold_cycles - 10,
        LAST_SIZE.load(Ordering::Relaxed),
        LAST_AT.load(Ordering::Relaxed)
    );
}

/// A policy whose contract carries a gain schedule (`stiff_hold.onnx`: the legs at P = 160
/// from 0.4 s to 1.0 s of its 1.5 s clip): the loop writes the configured gains for the
/// ramp, each change of the schedule over the one pass of the clip (a deployed kick never
/// wraps), and ends on the configured gains for the hold; the simulated servos run the
/// stiff phase; no allocation.
#[test]
fn the_contracts_gain_schedule_is_written_on_each_change_only() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let configured = marta_runtime::gains::configured_p_gains(&cfg);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    // Asked for 3 s of policy: the kick is one pass over the 1.5 s clip all the same.
    let r = run("stiff_hold.onnx", 3.0, false, None, 10);
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert_eq!(r.report.ended_by, EndedBy::Completed);
    // Ramp: configured. The clip: 0.4 s stiff, 1.0 s configured. Hold: configured, already
    // written. (Had the phase wrapped, 1.9 s and 2.5 s would have written twice more.)
    assert_eq!(r.report.gain_writes, 3);
    assert_eq!(r.probe.gain_writes, 3);
    assert_eq!(r.probe.last_gains, Some(configured));
    let knee = cfg.joint_index("LeftKneePitch").unwrap();
    let toe = cfg.joint_index("LeftFingersPitch").unwrap();
    assert_eq!((r.probe.peak_gains[knee], r.probe.peak_gains[toe]), (160, 32));
    assert_eq!(
        r.probe.sim.servo(knee).p_gain(),
        Some(64),
        "back to the configured gain"
    );
    assert!(r.probe.sim.link_pose(0).translation.z > 0.5, "fell");
    assert_eq!(allocations, 0, "{allocations} allocations after warm-up");
    // An old file (no schedule) runs the configured gains: one write, at the start.
    let r = run("hold.onnx", 1.0, false, None, u64::MAX);
    assert_eq!((r.report.gain_writes, r.probe.last_gains), (1, Some(configured)));
    // A dry run writes no gains either.
    let r = run("stiff_hold.onnx", 1.0, true, None, u64::MAX);
    assert_eq!((r.report.gain_writes, r.probe.gain_writes), (0, 0));
}

/// A policy that answers NaN on the robot (0 / 0 at the task's ball offset; finite on the
/// load-time checks' random observations) is held at the last safe targets, and that is a
/// fault: hold, then torque off (regression, issue 14: it was held to the end of the run,
/// which reported no fault). The file that runs on tract must do the same: tract's Tanh
/// turned the NaN into -1 on every joint, and the robot was driven to its lower limits.
#[test]
fn a_nan_policy_is_held_at_the_last_safe_targets_and_is_a_fault() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    for (name, backend) in [("nan_on_robot.onnx", "native"), ("nan_on_robot_tract.onnx", "tract")] {
        let r = run(name, 3.0, false, None, u64::MAX);
        assert_eq!(r.report.policy_backend, backend);
        assert_eq!(r.report.ended_by, EndedBy::Fault, "{name}: {:?}", r.report);
        assert_eq!(r.report.cycles, 1, "{name}");
        assert_eq!(r.report.nonfinite_cycles, 1, "{name}");
        assert!(
            r.report.faults[0].starts_with("policy: the action was NaN/Inf"),
            "{:?}",
            r.report.faults
        );
        assert!(r.report.hold_cycles > 0);
        assert_eq!(r.probe.enables, vec![true, false]);
        assert!(r.probe.sim.link_pose(0).translation.z > 0.5, "{name}: fell");
        let log = read_log(r.log.unwrap()).unwrap();
        let held: Vec<_> = log
            .records
            .iter()
            .filter(|x| x.flags & (flags::NONFINITE | flags::HOLD) != 0)
            .collect();
        assert!(!held.is_empty());
        for rec in held {
            for (j, jc) in cfg.joints.iter().enumerate() {
                assert!(
                    (f64::from(rec.target_rad[j]) - jc.neutral_rad).abs() < 1e-5,
                    "{name}: {} held at {}",
                    jc.name,
                    rec.target_rad[j]
                );
            }
        }
    }
}

#[test]
fn a_fall_stops_the_policy_holds_then_turns_torque_off() {
    let r = run("hold.onnx", 10.0, false, Some(120), u64::MAX);
    assert_eq!(r.report.ended_by, EndedBy::Fault, "{:?}", r.report);
    assert!(
        r.report.faults[0].starts_with("fall: torso tilted"),
        "{:?}",
        r.report.faults
    );
    assert!(r.report.cycles < 1000);
    assert!(r.report.hold_cycles > 0);
    assert_eq!(r.probe.enables.last(), Some(&false));
    assert!(!r.probe.sim.servo(0).torque_on);
}

#[test]
fn a_dry_run_never_enables_torque_nor_writes() {
    // Regression (issue 11): torque off, the simulated robot fell after 2 cycles. Hung
    // from its pelvis it stays where it was, the whole run.
    let r = run("hold.onnx", 3.0, true, None, u64::MAX);
    assert_eq!(r.report.ended_by, EndedBy::Completed, "{:?}", r.report.faults);
    let p1 = r.probe.sim.link_pose(0);
    let moved = (p1.translation.vector - r.pelvis0.translation.vector).norm();
    assert!(moved < 1e-9, "the pelvis moved {moved} m");
    assert!(p1.rotation.angle_to(&r.pelvis0.rotation) < 1e-9);
    assert!(r.probe.enables.is_empty(), "{:?}", r.probe.enables);
    assert_eq!(r.probe.writes, 0);
    assert!(!r.report.torque_enabled);
    assert!(r.report.cycles > 0);
    let log = read_log(r.log.unwrap()).unwrap();
    assert!(log.records.iter().all(|x| x.flags & flags::DRY_RUN != 0));
}
