//! The simulated robot behind the virtual devices: a [`SimRobot`] stepped in real time on
//! its own thread.
//!
//! ```text
//!   virtual servos/IMU/feet -- Commands (goals, torque on/limit, P gain) ---> physics
//!   (their own threads)     <--- Snapshot (joint states, IMU, pads, posture) ---- thread
//! ```
//!
//! Two small mutexes, each held only to copy a few hundred bytes, so a device answering
//! a read never waits for a physics step. The physics thread applies the commands, steps
//! until simulated time catches up with the wall clock, refreshes the snapshot (joint
//! states every step, IMU and pads every [`SENSOR_EVERY`] steps through
//! [`Robot::read`]), and sleeps to the next step. If it falls more than
//! [`MAX_LAG`] behind (an overloaded machine) it skips ahead and counts the skip in
//! [`Snapshot::lag_skips`].
//!
//! With `hold_until_torque_on` the robot hangs as on a gantry: time stands still until
//! every servo has had its torque switched on once (or [`World::release`]), so a host
//! that scans and provisions first does not find it collapsed on the floor.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use marta_runtime::boundary::{Robot, SensorFrame};
use nalgebra::Point3;

use crate::robot::JointState;
use crate::{SimConfig, SimError, SimRobot};

/// Physics steps between two refreshes of the IMU and pad readings (2 ms at 1 ms steps).
pub const SENSOR_EVERY: u64 = 2;

/// Largest lag behind the wall clock before the physics skips ahead.
pub const MAX_LAG: Duration = Duration::from_millis(200);

/// What the devices read.
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// Simulated time, s.
    pub time_s: f64,
    /// True joint states (the devices quantise them as encoders do).
    pub joints: [JointState; JOINT_COUNT],
    /// The last IMU and pad readings ([`Robot::read`] of the simulator).
    pub sensors: SensorFrame,
    /// Chest (IMU point) height, m.
    pub chest_height_m: f64,
    /// Chest height when the world was built, m.
    pub chest_height_start_m: f64,
    /// Torso tilt from vertical, deg.
    pub tilt_deg: f64,
    /// Whether time runs (see the module doc).
    pub released: bool,
    /// Times the physics fell behind by more than [`MAX_LAG`] and skipped ahead.
    pub lag_skips: u32,
    /// Physics steps taken.
    pub steps: u64,
    /// The simulation failed (diverged); time has stopped.
    pub failed: bool,
    /// The P gain each simulated servo runs with (1.0 register units; 0: none, AX-12).
    pub p_gain: [u8; JOINT_COUNT],
    /// The D gain each simulated servo runs with (1.0 register units; 0: none, AX-12).
    pub d_gain: [u8; JOINT_COUNT],
}

/// The live view's upright: tilt below this, deg (a coarse check of the streamed state; an
/// episode's upright is [`crate::eval_support::EvalProbe::is_upright`]).
pub const LIVE_UPRIGHT_MAX_TILT_DEG: f64 = 30.0;
/// The live view's upright: chest above this fraction of its start height.
pub const LIVE_UPRIGHT_MIN_HEIGHT_FRACTION: f64 = 0.7;

impl Snapshot {
    /// Upright in the live view: tilt below [`LIVE_UPRIGHT_MAX_TILT_DEG`] and chest above
    /// [`LIVE_UPRIGHT_MIN_HEIGHT_FRACTION`] of its start height.
    pub fn upright(&self) -> bool {
        self.tilt_deg < LIVE_UPRIGHT_MAX_TILT_DEG
            && self.chest_height_m > LIVE_UPRIGHT_MIN_HEIGHT_FRACTION * self.chest_height_start_m
    }
}

/// What the devices command.
#[derive(Debug, Clone, Copy)]
pub struct Commands {
    /// Goal per joint, rad, when one was written since the last step.
    pub goal_rad: [Option<f64>; JOINT_COUNT],
    /// Torque enabled.
    pub torque_on: [bool; JOINT_COUNT],
    /// Torque limit, fraction of stall torque.
    pub torque_limit: [f64; JOINT_COUNT],
    /// P gain per joint (1.0 register units), when one was written since the last step.
    pub p_gain: [Option<u8>; JOINT_COUNT],
    /// D gain per joint (1.0 register units), when one was written since the last step.
    pub d_gain: [Option<u8>; JOINT_COUNT],
}

/// The state shared between the physics thread and the devices.
#[derive(Debug)]
pub struct Shared {
    snapshot: Mutex<Snapshot>,
    commands: Mutex<Commands>,
    quit: AtomicBool,
    release: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    /// A copy of the latest snapshot.
    pub fn snapshot(&self) -> Snapshot {
        *lock(&self.snapshot)
    }

    /// Change the commands.
    pub fn command(&self, f: impl FnOnce(&mut Commands)) {
        f(&mut lock(&self.commands));
    }

    /// The commands as they are.
    pub fn commands(&self) -> Commands {
        *lock(&self.commands)
    }
}

/// The physics thread.
#[derive(Debug)]
pub struct World {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

fn p_gains(robot: &SimRobot) -> [u8; JOINT_COUNT] {
    std::array::from_fn(|j| robot.servo(j).p_gain().unwrap_or(0))
}

fn d_gains(robot: &SimRobot) -> [u8; JOINT_COUNT] {
    std::array::from_fn(|j| robot.servo(j).d_gain().unwrap_or(0))
}

fn chest_height(robot: &SimRobot) -> f64 {
    let (link, mount) = robot.model().imu;
    (robot.link_pose(link) * Point3::from(mount.translation.vector)).z
}

fn tilt_deg(robot: &SimRobot) -> f64 {
    let q = robot.imu_orientation();
    marta_runtime::safety::tilt_rad_f64(&[q.w, q.i, q.j, q.k]).to_degrees()
}

impl World {
    /// Build the simulated robot (standing at its neutral pose, torque off) and start
    /// stepping it.
    pub fn start(cfg: Arc<RobotConfig>, sim: SimConfig, hold_until_torque_on: bool) -> Result<Self, SimError> {
        let mut robot = SimRobot::new(cfg, sim)?;
        let mut sensors = SensorFrame::default();
        robot.read(&mut sensors)?;
        let chest0 = chest_height(&robot);
        let snapshot = Snapshot {
            time_s: 0.0,
            joints: std::array::from_fn(|j| robot.joint_state(j)),
            sensors,
            chest_height_m: chest0,
            chest_height_start_m: chest0,
            tilt_deg: tilt_deg(&robot),
            released: !hold_until_torque_on,
            lag_skips: 0,
            steps: 0,
            failed: false,
            p_gain: p_gains(&robot),
            d_gain: d_gains(&robot),
        };
        let commands = Commands {
            goal_rad: [None; JOINT_COUNT],
            torque_on: [false; JOINT_COUNT],
            torque_limit: [1.0; JOINT_COUNT],
            p_gain: [None; JOINT_COUNT],
            d_gain: [None; JOINT_COUNT],
        };
        let shared = Arc::new(Shared {
            snapshot: Mutex::new(snapshot),
            commands: Mutex::new(commands),
            quit: AtomicBool::new(false),
            release: AtomicBool::new(!hold_until_torque_on),
        });
        let sh = shared.clone();
        let thread = std::thread::Builder::new()
            .name("marta-sim-physics".into())
            .spawn(move || run(robot, &sh))
            .map_err(|e| SimError::Model(format!("cannot start the physics thread: {e}")))?;
        Ok(Self {
            shared,
            thread: Some(thread),
        })
    }

    /// The shared state.
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// Let time run without waiting for the torque.
    pub fn release(&self) {
        self.shared.release.store(true, Ordering::Relaxed);
    }

    /// Stop the thread.
    pub fn stop(&mut self) {
        self.shared.quit.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for World {
    fn drop(&mut self) {
        self.stop();
    }
}

fn run(mut robot: SimRobot, shared: &Shared) {
    let dt = robot.sim_config().physics_dt_s;
    let mut ever_on = [false; JOINT_COUNT];
    let mut origin: Option<(Instant, u64)> = None;
    let mut sensors = SensorFrame::default();
    let mut lag_skips = 0u32;
    let mut failed = false;
    let chest0 = chest_height(&robot);
    while !shared.quit.load(Ordering::Relaxed) {
        // Commands in.
        let c = {
            let mut c = lock(&shared.commands);
            let copy = *c;
            c.goal_rad = [None; JOINT_COUNT];
            c.p_gain = [None; JOINT_COUNT];
            c.d_gain = [None; JOINT_COUNT];
            copy
        };
        for (j, seen) in ever_on.iter_mut().enumerate() {
            let s = robot.servo_mut(j);
            if let Some(g) = c.goal_rad[j] {
                s.set_goal_rad(g);
            }
            if let Some(p) = c.p_gain[j] {
                // false on an AX-12 (no P gain): its devices never send one.
                s.set_p_gain(p);
            }
            if let Some(d) = c.d_gain[j] {
                s.set_d_gain(d);
            }
            s.torque_on = c.torque_on[j];
            s.torque_limit = c.torque_limit[j].clamp(0.0, 1.0);
            *seen |= c.torque_on[j];
        }
        if ever_on.iter().all(|&on| on) {
            shared.release.store(true, Ordering::Relaxed);
        }
        let released = shared.release.load(Ordering::Relaxed) && !failed;
        if released {
            let now = Instant::now();
            let (t0, s0) = *origin.get_or_insert((now, robot.physics_steps()));
            let target = s0 + (now.duration_since(t0).as_secs_f64() / dt) as u64;
            let mut n = 0;
            while robot.physics_steps() < target && n < 10 {
                if robot.step().is_err() {
                    failed = true;
                    break;
                }
                if robot.physics_steps().is_multiple_of(SENSOR_EVERY) && robot.read(&mut sensors).is_err() {
                    failed = true;
                    break;
                }
                n += 1;
            }
            let behind = target.saturating_sub(robot.physics_steps()) as f64 * dt;
            if behind > MAX_LAG.as_secs_f64() {
                lag_skips += 1;
                origin = Some((Instant::now(), robot.physics_steps()));
            }
        }
        {
            let mut s = lock(&shared.snapshot);
            s.time_s = robot.time_s();
            for (j, js) in s.joints.iter_mut().enumerate() {
                *js = robot.joint_state(j);
            }
            if released {
                s.sensors = sensors;
            }
            s.chest_height_m = chest_height(&robot);
            s.chest_height_start_m = chest0;
            s.tilt_deg = tilt_deg(&robot);
            s.released = released;
            s.lag_skips = lag_skips;
            s.steps = robot.physics_steps();
            s.failed = failed;
            s.p_gain = p_gains(&robot);
            s.d_gain = d_gains(&robot);
        }
        // To the next step (or a short nap while held).
        match origin {
            Some((t0, s0)) if released => {
                let next = t0 + Duration::from_secs_f64((robot.physics_steps() + 1 - s0) as f64 * dt);
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                }
            }
            _ => std::thread::sleep(Duration::from_millis(2)),
        }
    }
}
