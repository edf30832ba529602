//! The policy contract: what a policy sees, what it commands, and the metadata that
//! ties an exported policy to the robot it was trained for. One place, used by the
//! training environment (through `marta-sim`) and by the on-robot loop.
//!
//! # Actor observation (deployable: only what the real robot measures)
//!
//! | # | field                | size | value, scaling                                                        |
//! |---|----------------------|------|-----------------------------------------------------------------------|
//! | 0 | `joint_pos`          | 25   | (q - centre) / half_range per joint: -1 at min, +1 at max             |
//! | 1 | `joint_vel`          | 25   | q_dot / no-load speed of the joint's servo                             |
//! | 2 | `imu_specific_force` | 3    | accelerometer, IMU axes, / 9.81 (reads +1 on z at rest)               |
//! | 3 | `imu_angular_rate`   | 3    | gyro, IMU axes, rad/s / 2 pi                                          |
//! | 4 | `imu_gravity`        | 3    | unit gravity direction in IMU axes, from the orientation (yaw-free)   |
//! | 5 | `foot_force`         | 14   | pad forces, left then right in `marta.toml` order, / (m g)            |
//! | 6 | `prev_action`        | 25   | the previous action, in [-1, 1]                                       |
//! | 7 | `phase`              | 2    | sin, cos of 2 pi x (time in the reference clip / clip duration)       |
//! | 8 | `ball_offset`        | 3    | the task's setup, `marta.ball_offset_m` ([`BALL_OFFSET_FRAME`]), m    |
//!
//! Joint order is the order of `marta.toml`. The IMU's yaw is not observed (the UM7's
//! magnetometer yaw has no counterpart in simulation).
//!
//! # Action
//!
//! `a` in [-1, 1]^25 (tanh-squashed by the policy), mapped to goal positions
//! `q = centre + half_range * a` (centre and half range of each joint's limits):
//! [`ActionMap`]. The exported ONNX actor outputs `a`; the mapping is applied here.
//!
//! # Metadata (ONNX `metadata_props`)
//!
//! See [`Contract`]: version, observation layout, action mapping, control period,
//! joint order, joint limits, robot hash, reference clip, start pose, and the servo gain
//! schedule (`marta.gain_profile`, the JSON of a [`GainProfile`] in the clip's time).
//! Version 2 adds what a second implementation had to guess: the ball offset and its
//! frame, the phase's origin ([`PHASE_DEFINITION`]: 0 at the first policy step, never
//! wrapping in a deployed kick), the first `prev_action`, the guard ([`GuardSettings`]),
//! the foot-force scale, the robot hash's recipe and the sensor sampling. README.md's
//! "Policy contract" section is the one document of all of it.
//!
//! The gain schedule came after version 1 without a bump: a file without the key means
//! the configured gains of `marta.toml`, which is what every earlier policy was trained
//! and run with, so no existing file changes meaning. A file with the key is checked
//! against the robot on load ([`Contract::differences`]) and its schedule is what the
//! deployed loop writes to the servos. Its phases' D gains (`d_gain`) came later the same
//! way: a phase without them means the configured D, so no schedule written before changes
//! meaning either.

// Safety comparisons are written `!(x <= limit)` so that NaN fails them (DESIGN §7): the
// negation is the point, not a readability slip.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fmt::Write as _;

use marta_config::config::RobotConfig;
use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};

use crate::boundary::SensorFrame;
use crate::gains::GainProfile;
use crate::safety::SafetyConfig;

/// Version of this contract; bumped whenever the layout, scaling, mapping or the meaning
/// of a key changes. Version 2 states what version 1 left to be guessed (the ball
/// offset's value and frame, the phase origin, the first `prev_action`, the guard, the
/// foot-force scale, the robot hash's recipe, the sensor sampling); a version 1 file is
/// refused with the command that upgrades it ([`ContractError::Version`]).
pub const CONTRACT_VERSION: u32 = 2;

/// The oldest contract version [`Contract::from_metadata`] reads (older ones are refused
/// by [`ContractError::Version`]: their meaning is not the one this runtime runs).
pub const MIN_CONTRACT_VERSION: u32 = 2;

/// The command that upgrades an older policy file's metadata (`--restamp`).
pub const RESTAMP_COMMAND: &str = ".venv/bin/marta-export --restamp FILE.onnx";

/// The fastest control rate the runtime runs a policy at, Hz (a period of at least 1 ms):
/// one cycle's bus traffic for 25 servos takes about a millisecond at 1 Mbps (DESIGN §8),
/// so a faster policy could never get fresh joint readings.
pub const MAX_RATE_HZ: f64 = 1000.0;

/// The farthest a policy's ball may lie from the right ankle, per axis
/// (`marta.ball_offset_m`), m: a 1 m robot kicks a ball beside its foot; a value beyond
/// this is a broken file whose `ball_offset` input no training ever saw.
pub const MAX_BALL_OFFSET_M: f64 = 2.0;

/// The longest clip a policy may name (`marta.clip_duration_s`), s: ten minutes, far
/// beyond any kick (the thesis's is 1.24 s), and the bound of `marta eval --seconds`. A
/// longer value is refused on load, so no run's length comes unbounded from a file.
pub const MAX_CLIP_DURATION_S: f64 = 600.0;

/// The longest stand a policy may have trained on after its kick (`marta.trained_stand_s`),
/// s: the bound of `marta run --settle` and `marta eval --settle`, which default to it.
pub const MAX_TRAINED_STAND_S: f64 = 60.0;

/// How far a start pose value may lie outside its joint's limits, rad: the metadata
/// writes poses with 6 decimals, so a pose clamped to a limit may round 5e-7 past it (the
/// guard clamps it back onto the limit).
pub const START_POSE_TOLERANCE_RAD: f64 = 1e-6;

/// The one check of a control rate (Hz) used by every command that runs or checks a
/// policy: finite and in (0, [`MAX_RATE_HZ`]]. NaN fails.
pub fn check_rate_hz(rate_hz: f64) -> Result<(), ContractError> {
    if rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ {
        Ok(())
    } else {
        Err(ContractError::Rate { rate_hz })
    }
}

/// One named block of the observation vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsField {
    /// Field name.
    pub name: &'static str,
    /// Number of values.
    pub size: usize,
}

/// The actor observation layout, in order.
pub const OBS_LAYOUT: [ObsField; 9] = [
    ObsField {
        name: "joint_pos",
        size: JOINT_COUNT,
    },
    ObsField {
        name: "joint_vel",
        size: JOINT_COUNT,
    },
    ObsField {
        name: "imu_specific_force",
        size: 3,
    },
    ObsField {
        name: "imu_angular_rate",
        size: 3,
    },
    ObsField {
        name: "imu_gravity",
        size: 3,
    },
    ObsField {
        name: "foot_force",
        size: 2 * FOOT_SENSOR_COUNT,
    },
    ObsField {
        name: "prev_action",
        size: JOINT_COUNT,
    },
    ObsField { name: "phase", size: 2 },
    ObsField {
        name: "ball_offset",
        size: 3,
    },
];

/// Length of the actor observation: 25 + 25 + 3 + 3 + 3 + 14 + 25 + 2 + 3 = 103.
pub const OBS_SIZE: usize = {
    let mut n = 0;
    let mut i = 0;
    while i < OBS_LAYOUT.len() {
        n += OBS_LAYOUT[i].size;
        i += 1;
    }
    n
};

/// Length of the action.
pub const ACTION_SIZE: usize = JOINT_COUNT;

/// Name of the action mapping (recorded in the metadata).
pub const ACTION_MAPPING: &str = "q = centre + half_range * a, a in [-1, 1], per joint limits";

/// The ball offset of a contract made without a reference motion (the thesis's setup,
/// 5.3: a 0.11 m ball 0.30 m ahead of the right ankle, on the ground; the ankle axis is
/// 0.045 m above the sole), in [`BALL_OFFSET_FRAME`], m. A policy's own offset is its
/// `marta.ball_offset_m` ([`Contract::ball_offset_m`]): `marta policy contract
/// --reference R` sets it from where the reference puts the ball, and training, `marta
/// eval`, `marta run`/`sim` in the simulator and the observation all use that one value.
pub const TASK_BALL_OFFSET_M: [f32; 3] = [0.30, 0.0, 0.065];

/// The frame of `ball_offset` (`marta.ball_offset_frame`).
pub const BALL_OFFSET_FRAME: &str = "ball centre minus the origin of joint RightAnkleRoll, the robot standing in \
its neutral pose (marta.toml neutral_rad) with flat feet on level ground before the run; axes: x the robot's \
forward (pelvis heading), y its left, z up; m";

/// The phase input's definition (`marta.phase`).
pub const PHASE_DEFINITION: &str = "phase = i * control_period_s / clip_duration_s at the i-th policy step of a \
kick (i = 0 at the first, so the first policy step sees phase 0, as training's standing starts do); input as \
sin, cos of 2 pi phase; a deployed kick ends before phase reaches 1 (one pass, never wraps); no clip: phase 0";

/// The first `prev_action` (`marta.first_prev_action`).
pub const FIRST_PREV_ACTION: &str = "the action of the start pose, (q_start - centre) / half_range clamped to \
[-1, 1]; afterwards the policy's last finite action";

/// How the recorded robot hash is made (`marta.robot_hash_recipe`): see [`robot_hash`].
pub const ROBOT_HASH_RECIPE: &str = "FNV-1a 64 (offset 0xcbf29ce484222325, prime 0x100000001b3), as 16 lowercase \
hex digits, of the UTF-8 text made of one item per joint in marta.toml order, each \
NAME|SERVO|MIN|MAX|NEUTRAL|GAINS|VOLTS; (SERVO MX-64 or AX-12; MIN, MAX, NEUTRAL in rad with 6 decimals; GAINS \
Pid { p: P, i: I, d: D } or Compliance { slope: S, margin: M }; VOLTS the joint's bus supply voltage with 3 \
decimals), nothing between items";

/// `marta.sensor_sampling` of a policy trained on what the drivers deliver: each
/// device's latest sample, at its rate (the UM7 at `[imu] rate_hz` of `marta.toml`, each
/// foot board at [`FOOT_BOARD_RATE_HZ`](marta_config::config::FOOT_BOARD_RATE_HZ), 200 Hz,
/// which the host asks of the board); the runtime's drivers and the simulator both deliver
/// this. A latest sample is at most one device period old at the read in simulation; on
/// the robot the drivers mark it stale past
/// [`IMU_STALE_AFTER_MS`](marta_config::config::IMU_STALE_AFTER_MS) /
/// [`FOOT_STALE_AFTER_MS`](marta_config::config::FOOT_STALE_AFTER_MS) (50 ms; the guard
/// faults after `imu_stale_ms` / `foot_stale_ms` of stale samples). The UM7's accelerometer
/// and gyro are its processed (calibrated, unfiltered) values of one instant; its
/// quaternion is the output of its on-board EKF (filtered), which the simulators stand in
/// for with the true orientation plus noise.
pub const SENSOR_SAMPLING_LATEST: &str = "latest";

/// `marta.sensor_sampling` of a policy trained before the simulator sampled like the
/// drivers: the accelerometer and the foot pads averaged over each control period (the
/// shipped policies of contract version 1, re-stamped). Such a file still runs; on the
/// robot it sees latest samples.
pub const SENSOR_SAMPLING_PERIOD_MEAN: &str = "period-mean";

/// The clamp rule of the guard (`marta.guard`'s `clamp`).
pub const GUARD_CLAMP: &str = "every target clamped to its joint's marta.joint_limits_rad";

/// The guard's ramp rule (`marta.guard`'s `ramp`).
pub const GUARD_RAMP: &str = "min-jerk from the present pose to marta.start_pose_rad (marta run --ramp, default \
1 s), stretched until no step exceeds max_step_rad, every target through the guard";

/// The guard's return rule (`marta.guard`'s `recover`).
pub const GUARD_RECOVER: &str = "after the kick, min-jerk to the neutral pose (marta run --recover, default 0.5 s), \
stretched to max_step_rad, through the guard; then standing at the neutral pose";

/// The guard's hold rule (`marta.guard`'s `hold`).
pub const GUARD_HOLD: &str = "on stop, fault or signal: the last safe targets held (marta run --hold, default \
0.5 s), then torque off";

/// The loop's guard as a policy was trained under it (`marta.guard`, JSON): read from
/// the runtime's [`SafetyConfig`] at the contract's control period.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuardSettings {
    /// [`GUARD_CLAMP`].
    pub clamp: String,
    /// Largest target change per control period, per joint in the joint order, rad.
    pub max_step_rad: Vec<f64>,
    /// Torso tilt from vertical (from the IMU's gravity direction) beyond which the robot
    /// is falling: a fault, rad.
    pub fall_tilt_rad: f64,
    /// Consecutive stale cycles tolerated per joint.
    pub max_stale_cycles: u32,
    /// How long the IMU may be stale or non-finite before it is a fault, ms.
    pub imu_stale_ms: f64,
    /// How long a foot board may be stale or non-finite before it is a fault, ms.
    pub foot_stale_ms: f64,
    /// Consecutive NaN/Inf proposals held before a fault (0: the first is a fault).
    pub max_nonfinite_cycles: u32,
    /// Servo hardware-error bits that are a fault.
    pub hw_error_mask: u8,
    /// [`GUARD_RAMP`].
    pub ramp: String,
    /// [`GUARD_RECOVER`].
    pub recover: String,
    /// [`GUARD_HOLD`].
    pub hold: String,
}

impl GuardSettings {
    /// The settings of a safety configuration.
    pub fn of(s: &SafetyConfig) -> Self {
        GuardSettings {
            clamp: GUARD_CLAMP.into(),
            // Rounded as the metadata writes it (9 significant digits of an f32).
            max_step_rad: s.max_step_rad.iter().map(|&v| round_f32(v)).collect(),
            fall_tilt_rad: round_f32(s.fall_tilt_rad),
            max_stale_cycles: s.max_stale_cycles,
            imu_stale_ms: s.imu_stale_ms,
            foot_stale_ms: s.foot_stale_ms,
            max_nonfinite_cycles: s.max_nonfinite_cycles,
            hw_error_mask: s.hw_error_mask,
            ramp: GUARD_RAMP.into(),
            recover: GUARD_RECOVER.into(),
            hold: GUARD_HOLD.into(),
        }
    }
}

/// An f32 setting as the f64 its shortest decimal text reads as (so the JSON is short
/// and round-trips).
fn round_f32(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(f64::NAN)
}

/// The foot-force scale of a robot, N: the `foot_force` inputs are pad forces divided by
/// this, the robot's weight (URDF mass x 9.81 m/s^2).
pub fn foot_force_scale_n(cfg: &RobotConfig) -> f64 {
    (cfg.urdf.total_mass_kg() * 9.81 * 1e6).round() / 1e6
}

/// Standard gravity used for scaling, m/s^2.
const G: f32 = 9.81;

/// The observation layout as the metadata string `name:size,name:size,...`.
pub fn obs_layout_string() -> String {
    let mut s = String::new();
    for (k, f) in OBS_LAYOUT.iter().enumerate() {
        if k > 0 {
            s.push(',');
        }
        let _ = write!(s, "{}:{}", f.name, f.size);
    }
    s
}

/// Offset of a field in the observation vector.
pub fn obs_offset(name: &str) -> Option<usize> {
    let mut off = 0;
    for f in &OBS_LAYOUT {
        if f.name == name {
            return Some(off);
        }
        off += f.size;
    }
    None
}

/// Mapping between normalised actions and joint goal positions.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionMap {
    centre: [f32; JOINT_COUNT],
    half_range: [f32; JOINT_COUNT],
}

impl ActionMap {
    /// The mapping for a robot's joint limits.
    pub fn new(cfg: &RobotConfig) -> Self {
        ActionMap {
            centre: std::array::from_fn(|j| cfg.joints[j].centre_rad() as f32),
            half_range: std::array::from_fn(|j| cfg.joints[j].half_range_rad() as f32),
        }
    }

    /// Goal positions (rad) of an action; `a` is clamped to [-1, 1] first (NaN stays NaN
    /// for the safety layer to see: `f32::clamp` propagates it).
    pub fn to_targets(&self, a: &[f32; ACTION_SIZE], out: &mut [f32; JOINT_COUNT]) {
        for j in 0..JOINT_COUNT {
            out[j] = self.centre[j] + self.half_range[j] * a[j].clamp(-1.0, 1.0);
        }
    }

    /// The action that commands goal positions `q` (rad), clamped to [-1, 1].
    pub fn to_action(&self, q: &[f32; JOINT_COUNT], out: &mut [f32; ACTION_SIZE]) {
        for j in 0..JOINT_COUNT {
            out[j] = ((q[j] - self.centre[j]) / self.half_range[j]).clamp(-1.0, 1.0);
        }
    }
}

/// Builds the actor observation from a sensor frame. One piece of code for training and
/// deployment: the environment in `marta-sim` calls exactly this.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationBuilder {
    centre: [f32; JOINT_COUNT],
    inv_half_range: [f32; JOINT_COUNT],
    inv_speed: [f32; JOINT_COUNT],
    inv_weight: f32,
    ball_offset: [f32; 3],
}

impl ObservationBuilder {
    /// A builder for a robot; `mass_kg` is the robot's mass (the URDF's), and
    /// `ball_offset_m` the ball centre from the right ankle at start.
    pub fn new(cfg: &RobotConfig, ball_offset_m: [f32; 3]) -> Self {
        let mass = cfg.urdf.total_mass_kg() as f32;
        ObservationBuilder {
            centre: std::array::from_fn(|j| cfg.joints[j].centre_rad() as f32),
            inv_half_range: std::array::from_fn(|j| 1.0 / cfg.joints[j].half_range_rad() as f32),
            inv_speed: std::array::from_fn(|j| 1.0 / cfg.joints[j].motor.no_load_speed_rad_s as f32),
            inv_weight: 1.0 / (mass * G),
            ball_offset: ball_offset_m,
        }
    }

    /// Fill `out` from a frame, the previous action and the motion phase in [0, 1).
    /// No allocation.
    pub fn build(&self, frame: &SensorFrame, prev_action: &[f32; ACTION_SIZE], phase: f32, out: &mut [f32; OBS_SIZE]) {
        let mut k = 0;
        let mut push = |v: f32| {
            out[k] = v;
            k += 1;
        };
        for j in 0..JOINT_COUNT {
            push((frame.joints.position_rad[j] - self.centre[j]) * self.inv_half_range[j]);
        }
        for j in 0..JOINT_COUNT {
            push(frame.joints.velocity_rad_s[j] * self.inv_speed[j]);
        }
        for v in frame.imu.specific_force_m_s2 {
            push(v / G);
        }
        for v in frame.imu.angular_rate_rad_s {
            push(v / std::f32::consts::TAU);
        }
        for v in gravity_in_sensor(&frame.imu.orientation_wxyz) {
            push(v);
        }
        for foot in &frame.feet {
            for f in foot.force_n {
                push(f * self.inv_weight);
            }
        }
        for &a in prev_action {
            push(a);
        }
        let angle = std::f32::consts::TAU * phase;
        push(angle.sin());
        push(angle.cos());
        for v in self.ball_offset {
            push(v);
        }
        debug_assert_eq!(k, OBS_SIZE);
    }
}

/// The unit gravity direction (world -z) in the sensor frame of an orientation
/// `q = [w, x, y, z]` (world from sensor): `R^T (0, 0, -1)`.
///
/// An orientation that is not a rotation (a NaN or infinite component, or all zeros)
/// gives NaN on every axis: it never reads as upright, so the policy's observation and
/// the guard's fall check both see that the IMU has no answer.
pub fn gravity_in_sensor(q: &[f32; 4]) -> [f32; 3] {
    let [w, x, y, z] = *q;
    let n = (w * w + x * x + y * y + z * z).sqrt();
    if !(n > 0.0 && n.is_finite()) {
        return [f32::NAN; 3];
    }
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    // Third row of R (world z in sensor coordinates is R^T e_z = third row of R).
    let r20 = 2.0 * (x * z - w * y);
    let r21 = 2.0 * (y * z + w * x);
    let r22 = 1.0 - 2.0 * (x * x + y * y);
    [-r20, -r21, -r22]
}

/// The contract a policy was trained under, as written into its ONNX metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// [`CONTRACT_VERSION`].
    pub version: u32,
    /// [`obs_layout_string`].
    pub obs_layout: String,
    /// [`ACTION_SIZE`].
    pub action_size: usize,
    /// [`ACTION_MAPPING`].
    pub action_mapping: String,
    /// Control period, s.
    pub control_period_s: f64,
    /// Joint names in the joint order.
    pub joint_order: Vec<String>,
    /// Per joint `[min, max]`, rad.
    pub joint_limits_rad: Vec<[f64; 2]>,
    /// [`robot_hash`] of the config.
    pub robot_hash: String,
    /// Reference clip id (`""` for policies without one).
    pub reference_clip: String,
    /// Clip duration, s (the phase runs over it); 0 if none.
    pub clip_duration_s: f64,
    /// Joint goal positions (rad) the loop ramps to before the policy starts.
    pub start_pose_rad: Vec<f64>,
    /// The servo P (and D) gain schedule over the clip the policy was trained with (and the loop
    /// writes); `None` (no key in the file): the configured gains. The robot's own
    /// contract ([`Contract::for_robot`]) states its configured gains here, against which
    /// a policy's schedule is checked.
    pub gain_profile: Option<GainProfile>,
    /// The task's setup: the ball centre from the right ankle in [`BALL_OFFSET_FRAME`], m
    /// (the `ball_offset` input, and where the simulator puts the ball).
    pub ball_offset_m: [f64; 3],
    /// [`BALL_OFFSET_FRAME`].
    pub ball_offset_frame: String,
    /// [`PHASE_DEFINITION`].
    pub phase: String,
    /// [`FIRST_PREV_ACTION`].
    pub first_prev_action: String,
    /// The guard the policy was trained under.
    pub guard: GuardSettings,
    /// [`foot_force_scale_n`] of the robot it was trained on, N.
    pub foot_force_scale_n: f64,
    /// [`ROBOT_HASH_RECIPE`].
    pub robot_hash_recipe: String,
    /// How the IMU and pads were sampled in training: [`SENSOR_SAMPLING_LATEST`] or
    /// [`SENSOR_SAMPLING_PERIOD_MEAN`].
    pub sensor_sampling: String,
    /// The stand the policy trained on after its one pass over the clip, s (episodes of
    /// one kick, then this long standing in the neutral pose with the phase input at 0):
    /// the deployed loop's default settle after a kick. `None` (no key): trained on a
    /// clip that loops over the episode, so at phase 0 it begins the next kick.
    pub trained_stand_s: Option<f64>,
}

/// Metadata keys, without the `onnx.metadata_props.` prefix tract adds.
pub mod keys {
    /// Contract version.
    pub const VERSION: &str = "marta.contract_version";
    /// Observation layout.
    pub const OBS_LAYOUT: &str = "marta.obs_layout";
    /// Action size.
    pub const ACTION_SIZE: &str = "marta.action_size";
    /// Action mapping.
    pub const ACTION_MAPPING: &str = "marta.action_mapping";
    /// Control period.
    pub const CONTROL_PERIOD: &str = "marta.control_period_s";
    /// Joint order.
    pub const JOINT_ORDER: &str = "marta.joint_order";
    /// Joint limits.
    pub const JOINT_LIMITS: &str = "marta.joint_limits_rad";
    /// Robot hash.
    pub const ROBOT_HASH: &str = "marta.robot_hash";
    /// Reference clip.
    pub const REFERENCE_CLIP: &str = "marta.reference_clip";
    /// Clip duration.
    pub const CLIP_DURATION: &str = "marta.clip_duration_s";
    /// Start pose.
    pub const START_POSE: &str = "marta.start_pose_rad";
    /// Servo gain schedule (JSON of a `GainProfile`); absent: the configured gains.
    pub const GAIN_PROFILE: &str = "marta.gain_profile";
    /// Ball offset, `x,y,z` m (version 2).
    pub const BALL_OFFSET: &str = "marta.ball_offset_m";
    /// The ball offset's frame (version 2).
    pub const BALL_OFFSET_FRAME: &str = "marta.ball_offset_frame";
    /// The phase's definition (version 2).
    pub const PHASE: &str = "marta.phase";
    /// The first `prev_action` (version 2).
    pub const FIRST_PREV_ACTION: &str = "marta.first_prev_action";
    /// The guard settings, JSON of a `GuardSettings` (version 2).
    pub const GUARD: &str = "marta.guard";
    /// The foot-force scale, N (version 2).
    pub const FOOT_FORCE_SCALE: &str = "marta.foot_force_scale_n";
    /// The robot hash's recipe (version 2).
    pub const ROBOT_HASH_RECIPE: &str = "marta.robot_hash_recipe";
    /// How the IMU and pads were sampled in training (version 2).
    pub const SENSOR_SAMPLING: &str = "marta.sensor_sampling";
    /// The stand after one pass the policy trained on, s; absent: a looping clip.
    pub const TRAINED_STAND: &str = "marta.trained_stand_s";
    /// Every key, in order.
    pub const ALL: [&str; 21] = [
        VERSION,
        OBS_LAYOUT,
        ACTION_SIZE,
        ACTION_MAPPING,
        CONTROL_PERIOD,
        JOINT_ORDER,
        JOINT_LIMITS,
        ROBOT_HASH,
        REFERENCE_CLIP,
        CLIP_DURATION,
        START_POSE,
        GAIN_PROFILE,
        BALL_OFFSET,
        BALL_OFFSET_FRAME,
        PHASE,
        FIRST_PREV_ACTION,
        GUARD,
        FOOT_FORCE_SCALE,
        ROBOT_HASH_RECIPE,
        SENSOR_SAMPLING,
        TRAINED_STAND,
    ];
}

/// Hash of what a policy depends on in the robot config: joint names and order, servo
/// models, limits, gains, bus supply voltages (torque), neutral pose. Ports, baud rates
/// and IDs do not change a policy's behaviour and are left out. The recipe is
/// [`ROBOT_HASH_RECIPE`] ([`robot_hash_text`] is the hashed text); `marta config` prints
/// it.
pub fn robot_hash(cfg: &RobotConfig) -> String {
    format!(
        "{:016x}",
        marta_config::config::fnv1a64(robot_hash_text(cfg).as_bytes())
    )
}

/// The text [`robot_hash`] hashes ([`ROBOT_HASH_RECIPE`]), written out field by field (not
/// through `Debug`, so a change of a derive cannot change the hash).
pub fn robot_hash_text(cfg: &RobotConfig) -> String {
    use marta_config::config::ServoGains;
    let mut s = String::new();
    for j in &cfg.joints {
        let gains = match j.gains {
            ServoGains::Pid { p, i, d } => format!("Pid {{ p: {p}, i: {i}, d: {d} }}"),
            ServoGains::Compliance { slope, margin } => format!("Compliance {{ slope: {slope}, margin: {margin} }}"),
        };
        let _ = write!(
            s,
            "{}|{}|{:.6}|{:.6}|{:.6}|{gains}|{:.3};",
            j.name, j.servo, j.min_rad, j.max_rad, j.neutral_rad, cfg.buses[j.bus].supply_voltage_v
        );
    }
    s
}

impl Contract {
    /// The contract of a robot config for a control period and reference clip, with the
    /// configured gains as its gain schedule.
    pub fn for_robot(
        cfg: &RobotConfig,
        control_period_s: f64,
        reference_clip: &str,
        clip_duration_s: f64,
        start_pose_rad: &[f64; JOINT_COUNT],
    ) -> Self {
        Contract {
            version: CONTRACT_VERSION,
            obs_layout: obs_layout_string(),
            action_size: ACTION_SIZE,
            action_mapping: ACTION_MAPPING.to_string(),
            control_period_s,
            joint_order: cfg.joints.iter().map(|j| j.name.clone()).collect(),
            joint_limits_rad: cfg.joints.iter().map(|j| [j.min_rad, j.max_rad]).collect(),
            robot_hash: robot_hash(cfg),
            reference_clip: reference_clip.to_string(),
            clip_duration_s,
            start_pose_rad: start_pose_rad.to_vec(),
            gain_profile: Some(GainProfile::constant(cfg)),
            ball_offset_m: TASK_BALL_OFFSET_M.map(round_f32),
            ball_offset_frame: BALL_OFFSET_FRAME.into(),
            phase: PHASE_DEFINITION.into(),
            first_prev_action: FIRST_PREV_ACTION.into(),
            guard: GuardSettings::of(&SafetyConfig::new(cfg, control_period_s)),
            foot_force_scale_n: foot_force_scale_n(cfg),
            robot_hash_recipe: ROBOT_HASH_RECIPE.into(),
            sensor_sampling: SENSOR_SAMPLING_LATEST.into(),
            trained_stand_s: None,
        }
    }

    /// The ball offset as the observation takes it (f32).
    pub fn ball_offset_f32(&self) -> [f32; 3] {
        self.ball_offset_m.map(|v| v as f32)
    }

    /// The schedule the loop runs this (a policy's) contract with on `cfg`'s robot: its
    /// own, or the configured gains when it carries none.
    pub fn gains_for(&self, cfg: &RobotConfig) -> GainProfile {
        self.gain_profile.clone().unwrap_or_else(|| GainProfile::constant(cfg))
    }

    /// The contract the robot `cfg` expects, at `control_period_s`, of a policy file whose
    /// own contract is `file`: the robot's, with the file's reference clip, clip duration
    /// and start pose (the start pose is the policy's to choose, within the limits the
    /// guard enforces).
    pub fn for_policy_file(cfg: &RobotConfig, control_period_s: f64, file: &Contract) -> Self {
        let mut c = Self::for_robot(
            cfg,
            control_period_s,
            &file.reference_clip,
            file.clip_duration_s,
            &cfg.neutral_pose(),
        );
        c.start_pose_rad = file.start_pose_rad.clone();
        // The task's setup and the sampling it trained on are the policy's.
        c.ball_offset_m = file.ball_offset_m;
        c.sensor_sampling = file.sensor_sampling.clone();
        c.trained_stand_s = file.trained_stand_s;
        c
    }

    /// As `(key, value)` strings for ONNX `metadata_props`.
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let limits: Vec<String> = self
            .joint_limits_rad
            .iter()
            .map(|[a, b]| format!("{a:.6}:{b:.6}"))
            .collect();
        let pose: Vec<String> = self.start_pose_rad.iter().map(|v| format!("{v:.6}")).collect();
        let mut md = vec![
            (keys::VERSION.into(), self.version.to_string()),
            (keys::OBS_LAYOUT.into(), self.obs_layout.clone()),
            (keys::ACTION_SIZE.into(), self.action_size.to_string()),
            (keys::ACTION_MAPPING.into(), self.action_mapping.clone()),
            (keys::CONTROL_PERIOD.into(), format!("{}", self.control_period_s)),
            (keys::JOINT_ORDER.into(), self.joint_order.join(",")),
            (keys::JOINT_LIMITS.into(), limits.join(",")),
            (keys::ROBOT_HASH.into(), self.robot_hash.clone()),
            (keys::REFERENCE_CLIP.into(), self.reference_clip.clone()),
            (keys::CLIP_DURATION.into(), format!("{}", self.clip_duration_s)),
            (keys::START_POSE.into(), pose.join(",")),
            (
                keys::BALL_OFFSET.into(),
                self.ball_offset_m.map(|v| format!("{v:.6}")).join(","),
            ),
            (keys::BALL_OFFSET_FRAME.into(), self.ball_offset_frame.clone()),
            (keys::PHASE.into(), self.phase.clone()),
            (keys::FIRST_PREV_ACTION.into(), self.first_prev_action.clone()),
            (
                keys::GUARD.into(),
                serde_json::to_string(&self.guard).expect("guard settings serialise"),
            ),
            (keys::FOOT_FORCE_SCALE.into(), format!("{:.6}", self.foot_force_scale_n)),
            (keys::ROBOT_HASH_RECIPE.into(), self.robot_hash_recipe.clone()),
            (keys::SENSOR_SAMPLING.into(), self.sensor_sampling.clone()),
        ];
        if let Some(g) = &self.gain_profile {
            md.push((
                keys::GAIN_PROFILE.into(),
                serde_json::to_string(g).expect("a gain profile serialises"),
            ));
        }
        if let Some(s) = self.trained_stand_s {
            md.push((keys::TRAINED_STAND.into(), format!("{s}")));
        }
        md
    }

    /// Parse from metadata; `get(key)` returns the value of a key.
    ///
    /// Every number is read strictly, and a value that is not what its key holds is
    /// refused, never read as something else: the version and the action size are whole
    /// numbers (`"1.9"` is not version 1); the control period is finite and at least
    /// `1 / MAX_RATE_HZ` s; the clip duration (absent: 0, no clip) is finite and >= 0
    /// (`"long"` is not 0, NaN is not a duration); the joint limits are finite. The start
    /// pose's values only have to be numbers here: [`Contract::differences`] checks them
    /// against the robot's limits and for finiteness, naming the joint.
    pub fn from_metadata(get: impl Fn(&str) -> Option<String>) -> Result<Self, ContractError> {
        let need = |k: &str| get(k).ok_or_else(|| ContractError::Missing(k.to_string()));
        let invalid = |k: &str, v: &str, why: &str| ContractError::Invalid {
            key: k.to_string(),
            value: v.to_string(),
            why: why.to_string(),
        };
        let whole = |k: &str| -> Result<u64, ContractError> {
            let v = need(k)?;
            v.trim().parse().map_err(|_| invalid(k, &v, "not a whole number"))
        };
        let number = |k: &str, v: &str| -> Result<f64, ContractError> {
            v.trim().parse().map_err(|_| invalid(k, v, "not a number"))
        };
        let finite = |k: &str, v: &str| -> Result<f64, ContractError> {
            let x = number(k, v)?;
            if x.is_finite() {
                Ok(x)
            } else {
                Err(invalid(k, v, "not a finite number"))
            }
        };
        let version = whole(keys::VERSION)?;
        if version < u64::from(MIN_CONTRACT_VERSION) || version > u64::from(CONTRACT_VERSION) {
            return Err(ContractError::Version { version });
        }
        let action_size = whole(keys::ACTION_SIZE)?;
        let period_text = need(keys::CONTROL_PERIOD)?;
        let control_period_s = finite(keys::CONTROL_PERIOD, &period_text)?;
        if !(control_period_s >= 1.0 / MAX_RATE_HZ) {
            return Err(invalid(
                keys::CONTROL_PERIOD,
                &period_text,
                &format!(
                    "the control period must be at least {} s (at most {MAX_RATE_HZ} Hz)",
                    1.0 / MAX_RATE_HZ
                ),
            ));
        }
        let clip_duration_s = match get(keys::CLIP_DURATION) {
            None => 0.0,
            Some(v) => {
                let d = finite(keys::CLIP_DURATION, &v)?;
                if !(d >= 0.0) {
                    return Err(invalid(keys::CLIP_DURATION, &v, "a clip duration is >= 0 s"));
                }
                if !(d <= MAX_CLIP_DURATION_S) {
                    return Err(invalid(
                        keys::CLIP_DURATION,
                        &v,
                        &format!("a clip lasts at most {MAX_CLIP_DURATION_S} s"),
                    ));
                }
                d
            }
        };
        let pose_text = need(keys::START_POSE)?;
        let start_pose_rad = if pose_text.trim().is_empty() {
            Vec::new()
        } else {
            pose_text
                .split(',')
                .map(|x| number(keys::START_POSE, x))
                .collect::<Result<Vec<_>, _>>()?
        };
        let joint_order: Vec<String> = need(keys::JOINT_ORDER)?.split(',').map(str::to_string).collect();
        let limits = need(keys::JOINT_LIMITS)?
            .split(',')
            .filter(|s| !s.is_empty())
            .enumerate()
            .map(|(k, pair)| {
                let mut it = pair.split(':');
                let r = match (it.next(), it.next(), it.next()) {
                    (Some(a), Some(b), None) => {
                        finite(keys::JOINT_LIMITS, a).and_then(|a| finite(keys::JOINT_LIMITS, b).map(|b| [a, b]))
                    }
                    _ => Err(invalid(keys::JOINT_LIMITS, pair, "not a min:max pair")),
                };
                // Say whose limits they are (the k-th joint of the file's joint order).
                r.map_err(|e| match (e, joint_order.get(k)) {
                    (ContractError::Invalid { key, value, why }, Some(joint)) => ContractError::Invalid {
                        key,
                        value,
                        why: format!("{why} (the limits of joint {joint})"),
                    },
                    (e, _) => e,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Contract {
            version: u32::try_from(version).map_err(|_| invalid(keys::VERSION, &version.to_string(), "too large"))?,
            obs_layout: need(keys::OBS_LAYOUT)?,
            action_size: usize::try_from(action_size)
                .map_err(|_| invalid(keys::ACTION_SIZE, &action_size.to_string(), "too large"))?,
            action_mapping: need(keys::ACTION_MAPPING)?,
            control_period_s,
            joint_order,
            joint_limits_rad: limits,
            robot_hash: need(keys::ROBOT_HASH)?,
            reference_clip: get(keys::REFERENCE_CLIP).unwrap_or_default(),
            clip_duration_s,
            start_pose_rad,
            gain_profile: match get(keys::GAIN_PROFILE) {
                None => None,
                Some(v) => Some(serde_json::from_str(&v).map_err(|e| ContractError::Invalid {
                    key: keys::GAIN_PROFILE.to_string(),
                    why: e.to_string(),
                    value: v,
                })?),
            },
            ball_offset_m: {
                let v = need(keys::BALL_OFFSET)?;
                let xs = v
                    .split(',')
                    .map(|x| finite(keys::BALL_OFFSET, x))
                    .collect::<Result<Vec<_>, _>>()?;
                let xyz =
                    <[f64; 3]>::try_from(xs).map_err(|_| invalid(keys::BALL_OFFSET, &v, "not three numbers x,y,z"))?;
                if !xyz.iter().all(|c| c.abs() <= MAX_BALL_OFFSET_M) {
                    return Err(invalid(
                        keys::BALL_OFFSET,
                        &v,
                        &format!("the ball lies at most {MAX_BALL_OFFSET_M} m from the right ankle along each axis"),
                    ));
                }
                xyz
            },
            ball_offset_frame: need(keys::BALL_OFFSET_FRAME)?,
            phase: need(keys::PHASE)?,
            first_prev_action: need(keys::FIRST_PREV_ACTION)?,
            guard: {
                let v = need(keys::GUARD)?;
                serde_json::from_str(&v).map_err(|e| ContractError::Invalid {
                    key: keys::GUARD.to_string(),
                    why: e.to_string(),
                    value: v.clone(),
                })?
            },
            foot_force_scale_n: {
                let v = need(keys::FOOT_FORCE_SCALE)?;
                let x = finite(keys::FOOT_FORCE_SCALE, &v)?;
                if !(x > 0.0) {
                    return Err(invalid(keys::FOOT_FORCE_SCALE, &v, "a force scale is > 0 N"));
                }
                x
            },
            robot_hash_recipe: need(keys::ROBOT_HASH_RECIPE)?,
            sensor_sampling: {
                let v = need(keys::SENSOR_SAMPLING)?;
                if v != SENSOR_SAMPLING_LATEST && v != SENSOR_SAMPLING_PERIOD_MEAN {
                    return Err(invalid(
                        keys::SENSOR_SAMPLING,
                        &v,
                        &format!("neither \"{SENSOR_SAMPLING_LATEST}\" nor \"{SENSOR_SAMPLING_PERIOD_MEAN}\""),
                    ));
                }
                v
            },
            trained_stand_s: match get(keys::TRAINED_STAND) {
                None => None,
                Some(v) => {
                    let x = finite(keys::TRAINED_STAND, &v)?;
                    if !(x >= 0.0) {
                        return Err(invalid(keys::TRAINED_STAND, &v, "a stand is >= 0 s"));
                    }
                    if !(x <= MAX_TRAINED_STAND_S) {
                        return Err(invalid(
                            keys::TRAINED_STAND,
                            &v,
                            &format!("a stand lasts at most {MAX_TRAINED_STAND_S} s"),
                        ));
                    }
                    Some(x)
                }
            },
        })
    }

    /// Every difference between this (the policy's) contract and the one the robot
    /// expects, one human-readable line each; empty when they match.
    pub fn differences(&self, robot: &Contract) -> Vec<String> {
        let mut d = Vec::new();
        if self.version != robot.version {
            d.push(format!(
                "contract version: policy {} vs runtime {}",
                self.version, robot.version
            ));
        }
        if self.obs_layout != robot.obs_layout {
            d.push(format!(
                "observation layout: policy [{}] vs runtime [{}]",
                self.obs_layout, robot.obs_layout
            ));
        }
        if self.action_size != robot.action_size {
            d.push(format!(
                "action size: policy {} vs robot {}",
                self.action_size, robot.action_size
            ));
        }
        if self.action_mapping != robot.action_mapping {
            d.push(format!(
                "action mapping: policy \"{}\" vs runtime \"{}\"",
                self.action_mapping, robot.action_mapping
            ));
        }
        if self.joint_order != robot.joint_order {
            let n = self.joint_order.len().max(robot.joint_order.len());
            let first = (0..n)
                .find(|&k| self.joint_order.get(k) != robot.joint_order.get(k))
                .unwrap_or(0);
            d.push(format!(
                "joint order differs from index {first}: policy {:?} vs robot {:?}",
                self.joint_order.get(first).map(String::as_str).unwrap_or("<none>"),
                robot.joint_order.get(first).map(String::as_str).unwrap_or("<none>")
            ));
        } else {
            for (k, (p, r)) in self.joint_limits_rad.iter().zip(&robot.joint_limits_rad).enumerate() {
                // Written so that NaN fails: a NaN limit is a difference.
                if !((p[0] - r[0]).abs() <= 1e-4 && (p[1] - r[1]).abs() <= 1e-4) {
                    d.push(format!(
                        "joint {} limits: policy [{:.2}, {:.2}] deg vs robot [{:.2}, {:.2}] deg",
                        robot.joint_order[k],
                        p[0].to_degrees(),
                        p[1].to_degrees(),
                        r[0].to_degrees(),
                        r[1].to_degrees()
                    ));
                }
            }
            if self.joint_limits_rad.len() != robot.joint_limits_rad.len() {
                d.push(format!(
                    "joint limits: policy has {}, robot {}",
                    self.joint_limits_rad.len(),
                    robot.joint_limits_rad.len()
                ));
            }
        }
        if !((self.control_period_s - robot.control_period_s).abs() <= 1e-9) {
            d.push(format!(
                "control period: policy {} s ({:.1} Hz) vs run {} s ({:.1} Hz)",
                self.control_period_s,
                1.0 / self.control_period_s,
                robot.control_period_s,
                1.0 / robot.control_period_s
            ));
        }
        for (what, p, r) in [
            ("ball offset frame", &self.ball_offset_frame, &robot.ball_offset_frame),
            ("phase", &self.phase, &robot.phase),
            ("first prev_action", &self.first_prev_action, &robot.first_prev_action),
            ("robot hash recipe", &self.robot_hash_recipe, &robot.robot_hash_recipe),
        ] {
            if p != r {
                d.push(format!("{what}: policy \"{p}\" vs runtime \"{r}\""));
            }
        }
        d.extend(guard_differences(&self.guard, &robot.guard, &robot.joint_order));
        // Written so that NaN fails.
        if !((self.foot_force_scale_n - robot.foot_force_scale_n).abs() <= 1e-3) {
            d.push(format!(
                "foot force scale: policy {:.3} N vs robot {:.3} N (the URDF's mass changed)",
                self.foot_force_scale_n, robot.foot_force_scale_n
            ));
        }
        if d.is_empty() && self.robot_hash != robot.robot_hash {
            d.push(format!(
                "robot hash: policy {} vs robot {} (servo models, gains, neutral pose or supply voltage changed)",
                self.robot_hash, robot.robot_hash
            ));
        }
        if self.start_pose_rad.len() != JOINT_COUNT {
            d.push(format!(
                "start pose: {} values, need {JOINT_COUNT}",
                self.start_pose_rad.len()
            ));
        } else {
            d.extend(start_pose_problems(&self.start_pose_rad, robot));
        }
        if let Some(g) = &self.gain_profile {
            d.extend(self.gain_differences(g, robot));
        }
        d
    }

    /// What is wrong with the policy's gain schedule `g` on the robot of `robot`: values
    /// the servos cannot take, or a phase that starts after the clip.
    fn gain_differences(&self, g: &GainProfile, robot: &Contract) -> Option<String> {
        let Some(configured) = robot.gain_profile.as_ref().and_then(|r| r.phases.first()) else {
            return Some("gain profile: the robot's contract states no configured gains to check it against".into());
        };
        let names: Vec<&str> = robot.joint_order.iter().map(String::as_str).collect();
        if let Err(e) = g.validate_with(&configured.p_gain, &names) {
            return Some(e.to_string());
        }
        let d = self.clip_duration_s;
        if !(d > 0.0) {
            // No clip: nothing to schedule over, so one phase from 0 (the settle and every
            // cycle run it).
            return g.phases.get(1).map(|p| {
                format!(
                    "gain profile phase \"{}\" starts at {} s, but the policy has no clip (clip_duration_s 0): \
                     a policy without a clip has one gain phase, from 0 s",
                    p.name, p.from_s
                )
            });
        }
        g.phases
            .iter()
            .find(|p| !(p.from_s.is_finite() && p.from_s < d))
            .map(|p| {
                format!(
                    "gain profile phase \"{}\" starts at {} s, at or after the clip's end ({d} s)",
                    p.name, p.from_s
                )
            })
    }
}

/// What differs between a policy's guard and the runtime's, one line each. The clamp and
/// the rate limit shape every target the policy's actions become, so a difference there
/// (beyond the metadata's rounding) is refused; so is a different fall threshold or
/// stale/NaN policy, since the policy was trained to stay inside them.
fn guard_differences(p: &GuardSettings, r: &GuardSettings, joints: &[String]) -> Vec<String> {
    let mut d = Vec::new();
    // The ramp, return and hold rules are stated, not compared: they are the deployment's
    // choices (`marta run --ramp/--recover/--hold`), never seen in training.
    if p.clamp != r.clamp {
        d.push(format!(
            "guard clamp: policy \"{}\" vs runtime \"{}\"",
            p.clamp, r.clamp
        ));
    }
    if p.max_step_rad.len() != r.max_step_rad.len() {
        d.push(format!(
            "guard rate limit: policy has {} joints, runtime {}",
            p.max_step_rad.len(),
            r.max_step_rad.len()
        ));
    } else if let Some(k) = (0..p.max_step_rad.len())
        .find(|&k| !((p.max_step_rad[k] - r.max_step_rad[k]).abs() <= 1e-6 * r.max_step_rad[k].abs().max(1.0)))
    {
        d.push(format!(
            "guard rate limit of joint {}: policy {} rad per cycle vs runtime {}",
            joints.get(k).map_or("?", String::as_str),
            p.max_step_rad[k],
            r.max_step_rad[k]
        ));
    }
    if !((p.fall_tilt_rad - r.fall_tilt_rad).abs() <= 1e-6) {
        d.push(format!(
            "guard fall tilt: policy {:.2} deg vs runtime {:.2} deg",
            p.fall_tilt_rad.to_degrees(),
            r.fall_tilt_rad.to_degrees()
        ));
    }
    let counts = |g: &GuardSettings| {
        (
            g.max_stale_cycles,
            g.max_nonfinite_cycles,
            g.hw_error_mask,
            g.imu_stale_ms.to_bits(),
            g.foot_stale_ms.to_bits(),
        )
    };
    if counts(p) != counts(r) {
        d.push(format!(
            "guard fault policy: policy {} stale cycles, {} NaN cycles, error mask {:#04x}, IMU {} ms, feet {} ms vs runtime {}, {}, {:#04x}, {} ms, {} ms",
            p.max_stale_cycles,
            p.max_nonfinite_cycles,
            p.hw_error_mask,
            p.imu_stale_ms,
            p.foot_stale_ms,
            r.max_stale_cycles,
            r.max_nonfinite_cycles,
            r.hw_error_mask,
            r.imu_stale_ms,
            r.foot_stale_ms
        ));
    }
    d
}

/// The start pose's problems against the robot's limits (`robot.joint_limits_rad`, in
/// `robot.joint_order`), one line per joint: a value that is not finite, or outside its
/// joint's limits by more than [`START_POSE_TOLERANCE_RAD`]. The one check of a start pose,
/// so `marta policy check`, `run` and `eval` refuse a file with the same words, before
/// torque is ever enabled.
pub fn start_pose_problems(pose: &[f64], robot: &Contract) -> Vec<String> {
    let mut d = Vec::new();
    for (k, (&q, lim)) in pose.iter().zip(&robot.joint_limits_rad).enumerate() {
        let name = robot.joint_order.get(k).map_or("?", String::as_str);
        let tol = START_POSE_TOLERANCE_RAD;
        if !q.is_finite() {
            d.push(format!("start pose: joint {name} is {q} rad, not a finite angle"));
        } else if !(q >= lim[0] - tol && q <= lim[1] + tol) {
            d.push(format!(
                "start pose: joint {name} at {q:.4} rad ({:.2} deg) is outside its limits [{:.2}, {:.2}] deg",
                q.to_degrees(),
                lim[0].to_degrees(),
                lim[1].to_degrees()
            ));
        }
    }
    d
}

/// A contract could not be read from a policy's metadata, or a rate is not one the
/// runtime runs at.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContractError {
    /// A key is absent.
    #[error("metadata key {0} is missing")]
    Missing(String),
    /// A key has a value that is not what the key holds.
    #[error("metadata key {key} = {value:?} is refused: {why}")]
    Invalid {
        /// The key.
        key: String,
        /// Its value (the offending part of it for lists).
        value: String,
        /// What is wrong with it.
        why: String,
    },
    /// A contract version this runtime does not read (an older one means something else:
    /// re-stamp the file; a newer one needs a newer runtime).
    #[error("{}", version_refusal(*.version))]
    Version {
        /// The file's version.
        version: u64,
    },
    /// A key appears more than once (which one would be meant?).
    #[error("metadata key {0} appears more than once")]
    Duplicate(String),
    /// A control rate outside (0, [`MAX_RATE_HZ`]] (or NaN).
    #[error("control rate {rate_hz} Hz is outside (0, {max}] Hz", max = MAX_RATE_HZ)]
    Rate {
        /// The rate, Hz.
        rate_hz: f64,
    },
}

/// The refusal of a file of contract version `v`, and what to do about it.
fn version_refusal(v: u64) -> String {
    if v < u64::from(CONTRACT_VERSION) {
        format!(
            "contract version {v} is older than this runtime's {CONTRACT_VERSION} (it leaves the ball offset, phase \
             origin, guard and sensor sampling unstated): upgrade it with `{RESTAMP_COMMAND}`"
        )
    } else {
        format!("contract version {v} is newer than this runtime's {CONTRACT_VERSION}: it needs a newer runtime")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> RobotConfig {
        marta_config::load(marta_config::default_config_path()).unwrap()
    }

    #[test]
    fn layout_adds_up() {
        assert_eq!(OBS_SIZE, 103);
        assert_eq!(obs_offset("joint_vel"), Some(25));
        assert_eq!(obs_offset("prev_action"), Some(25 + 25 + 3 + 3 + 3 + 14));
        assert_eq!(obs_offset("nope"), None);
        assert!(obs_layout_string().starts_with("joint_pos:25,joint_vel:25,"));
    }

    #[test]
    fn action_mapping_hits_the_limits_and_round_trips() {
        let c = cfg();
        let m = ActionMap::new(&c);
        let mut q = [0.0; JOINT_COUNT];
        m.to_targets(&[1.0; ACTION_SIZE], &mut q);
        for (j, jc) in c.joints.iter().enumerate() {
            assert!((f64::from(q[j]) - jc.max_rad).abs() < 1e-5, "{}", jc.name);
        }
        m.to_targets(&[-7.0; ACTION_SIZE], &mut q);
        for (j, jc) in c.joints.iter().enumerate() {
            assert!((f64::from(q[j]) - jc.min_rad).abs() < 1e-5, "{}", jc.name);
        }
        let neutral = c.neutral_pose().map(|v| v as f32);
        let mut a = [0.0; ACTION_SIZE];
        m.to_action(&neutral, &mut a);
        m.to_targets(&a, &mut q);
        for j in 0..JOINT_COUNT {
            assert!((q[j] - neutral[j]).abs() < 1e-5);
        }
    }

    #[test]
    fn gravity_direction() {
        assert_eq!(gravity_in_sensor(&[1.0, 0.0, 0.0, 0.0]), [-0.0, -0.0, -1.0]);
        // Pitched 90 deg nose-down about y: world -z is sensor -x... check a known case.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let g = gravity_in_sensor(&[h, 0.0, h, 0.0]); // +90 deg about y
        assert!(
            (g[0] - 1.0).abs() < 1e-6 && g[1].abs() < 1e-6 && g[2].abs() < 1e-6,
            "{g:?}"
        );
    }

    #[test]
    fn observation_of_a_standing_frame() {
        let c = cfg();
        let b = ObservationBuilder::new(&c, [0.3, 0.0, 0.0]);
        let mut f = SensorFrame::default();
        f.imu.specific_force_m_s2 = [0.0, 0.0, 9.81];
        f.joints.position_rad = c.neutral_pose().map(|v| v as f32);
        let mut out = [0.0; OBS_SIZE];
        b.build(&f, &[0.5; ACTION_SIZE], 0.25, &mut out);
        let imu = obs_offset("imu_specific_force").unwrap();
        assert!((out[imu + 2] - 1.0).abs() < 1e-6);
        let g = obs_offset("imu_gravity").unwrap();
        assert!((out[g + 2] + 1.0).abs() < 1e-6);
        let p = obs_offset("phase").unwrap();
        assert!((out[p] - 1.0).abs() < 1e-6 && out[p + 1].abs() < 1e-6);
        assert_eq!(out[obs_offset("ball_offset").unwrap()], 0.3);
        assert_eq!(out[obs_offset("prev_action").unwrap()], 0.5);
    }

    #[test]
    fn metadata_round_trips_and_differences_name_what_differs() {
        let c = cfg();
        let contract = Contract::for_robot(&c, 0.02, "deepmimic-kick", 1.5, &c.neutral_pose());
        let md = contract.to_metadata();
        let back = Contract::from_metadata(|k| md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone())).unwrap();
        assert!(
            back.differences(&contract).is_empty(),
            "{:?}",
            back.differences(&contract)
        );

        let mut swapped = back.clone();
        swapped.joint_order.swap(0, 1);
        let d = swapped.differences(&contract);
        assert!(
            d[0].contains("joint order differs from index 0: policy \"LeftPelvisRoll\" vs robot \"LeftLegYaw\""),
            "{d:?}"
        );

        let mut limits = back.clone();
        limits.joint_limits_rad[3][1] = 1.0;
        let d = limits.differences(&contract);
        assert!(
            d[0].contains("joint LeftKneePitch limits: policy [-87.68, 57.30] deg vs robot [-87.68, 69.20] deg"),
            "{d:?}"
        );

        let mut period = back.clone();
        period.control_period_s = 0.04;
        assert!(period.differences(&contract)[0]
            .contains("control period: policy 0.04 s (25.0 Hz) vs run 0.02 s (50.0 Hz)"));

        let missing = Contract::from_metadata(|k| {
            if k == keys::JOINT_ORDER {
                None
            } else {
                md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone())
            }
        });
        assert_eq!(
            missing.unwrap_err(),
            ContractError::Missing(keys::JOINT_ORDER.to_string())
        );
    }
    /// The metadata of the robot's own contract with `key` set to `value` (`None`: removed).
    fn parsed_with(key: &str, value: Option<&str>) -> Result<Contract, ContractError> {
        let c = cfg();
        let md = Contract::for_robot(&c, 0.01, "kick", 1.5, &c.neutral_pose()).to_metadata();
        Contract::from_metadata(|k| {
            if k == key {
                value.map(str::to_string)
            } else {
                md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone())
            }
        })
    }

    fn refusal(key: &str, value: &str) -> String {
        match parsed_with(key, Some(value)) {
            Ok(c) => {
                let robot = Contract::for_robot(&cfg(), 0.01, "kick", 1.5, &cfg().neutral_pose());
                let d = c.differences(&robot);
                assert!(!d.is_empty(), "{key} = {value:?} was accepted");
                d.join("; ")
            }
            Err(e) => e.to_string(),
        }
    }

    /// Regression (issue 14, defect 6): every one of these was read as something else
    /// (1.9 as 1, "long" as 0, NaN limits as equal, a 0 s period as a policy).
    #[test]
    fn every_number_of_the_metadata_is_read_strictly() {
        let cases = [
            (
                keys::VERSION,
                "1.9",
                "marta.contract_version = \"1.9\" is refused: not a whole number",
            ),
            (
                keys::ACTION_SIZE,
                "25.0",
                "marta.action_size = \"25.0\" is refused: not a whole number",
            ),
            (
                keys::CLIP_DURATION,
                "long",
                "marta.clip_duration_s = \"long\" is refused: not a number",
            ),
            (
                keys::CLIP_DURATION,
                "NaN",
                "marta.clip_duration_s = \"NaN\" is refused: not a finite number",
            ),
            (
                keys::CLIP_DURATION,
                "-1",
                "marta.clip_duration_s = \"-1\" is refused: a clip duration is >= 0 s",
            ),
            (
                keys::CONTROL_PERIOD,
                "NaN",
                "marta.control_period_s = \"NaN\" is refused: not a finite number",
            ),
            (keys::CONTROL_PERIOD, "0", "the control period must be at least 0.001 s"),
            (
                keys::CONTROL_PERIOD,
                "1e-9",
                "the control period must be at least 0.001 s",
            ),
            (
                keys::START_POSE,
                "x",
                "marta.start_pose_rad = \"x\" is refused: not a number",
            ),
        ];
        for (key, value, want) in cases {
            let msg = refusal(key, value);
            assert!(msg.contains(want), "{key} = {value:?}: {msg}");
        }
        // A NaN joint limit is refused, wherever it sits.
        let c = cfg();
        let md = Contract::for_robot(&c, 0.01, "", 0.0, &c.neutral_pose()).to_metadata();
        let limits = md.iter().find(|(k, _)| k == keys::JOINT_LIMITS).unwrap().1.clone();
        let mut pairs: Vec<String> = limits.split(',').map(str::to_string).collect();
        pairs[3] = format!("{}:NaN", pairs[3].split(':').next().unwrap());
        let nan = pairs.join(",");
        let msg = refusal(keys::JOINT_LIMITS, &nan);
        assert!(msg.contains("is refused: not a finite number"), "{msg}");
        assert!(msg.contains("joint LeftKneePitch"), "{msg}");
        // Absent clip duration: no clip.
        assert_eq!(parsed_with(keys::CLIP_DURATION, None).unwrap().clip_duration_s, 0.0);
    }

    /// Regression (issue 14, defect 6): a NaN limit in the policy's contract compared as
    /// "no difference" (`NaN > 1e-4` is false).
    #[test]
    fn a_nan_limit_is_a_difference() {
        let c = cfg();
        let robot = Contract::for_robot(&c, 0.01, "", 0.0, &c.neutral_pose());
        let mut policy = robot.clone();
        policy.joint_limits_rad[3][1] = f64::NAN;
        let d = policy.differences(&robot);
        assert!(
            d.iter()
                .any(|l| l.contains("joint LeftKneePitch limits: policy [-87.68, NaN]")),
            "{d:?}"
        );
    }

    /// Regression (issue 14, defect 1): the start pose was never checked.
    #[test]
    fn a_start_pose_outside_the_limits_or_not_finite_is_a_difference() {
        let c = cfg();
        let robot = Contract::for_robot(&c, 0.01, "", 0.0, &c.neutral_pose());
        let knee = c.joint_index("LeftKneePitch").unwrap();
        for (q, want) in [
            (
                10.0,
                "start pose: joint LeftKneePitch at 10.0000 rad (572.96 deg) is outside its limits [-87.68, 69.20] deg",
            ),
            (
                f64::INFINITY,
                "start pose: joint LeftKneePitch is inf rad, not a finite angle",
            ),
            (
                f64::NAN,
                "start pose: joint LeftKneePitch is NaN rad, not a finite angle",
            ),
        ] {
            let mut policy = robot.clone();
            policy.start_pose_rad[knee] = q;
            let d = policy.differences(&robot);
            assert_eq!(d, vec![want.to_string()]);
        }
        // On the limit, and a metadata rounding past it, is fine.
        let mut policy = robot.clone();
        policy.start_pose_rad[knee] = c.joints[knee].max_rad + 5e-7;
        assert!(policy.differences(&robot).is_empty());
        // "inf" and "NaN" parse as numbers; the check above refuses them.
        let md = policy.to_metadata();
        let mut values: Vec<String> = md
            .iter()
            .find(|(k, _)| k == keys::START_POSE)
            .unwrap()
            .1
            .split(',')
            .map(str::to_string)
            .collect();
        values[knee] = "inf".into();
        let pose = values.join(",");
        let back = parsed_with(keys::START_POSE, Some(&pose)).unwrap();
        assert!(back
            .differences(&robot)
            .iter()
            .any(|l| l.contains("is inf rad, not a finite angle")));
    }

    /// Regression (issue 14, defect 6): `policy check --rate nan` said "ok at NaN Hz".
    #[test]
    fn the_rate_check_refuses_nan_zero_and_absurd_rates() {
        for r in [f64::NAN, 0.0, -50.0, 1e9, f64::INFINITY] {
            let e = check_rate_hz(r).unwrap_err();
            assert!(e.to_string().contains("Hz is outside (0, 1000] Hz"), "{e}");
        }
        for r in [1.0, 25.0, 100.0, 1000.0] {
            check_rate_hz(r).unwrap();
        }
    }

    /// Regression (issue 11, item 4): a version 1 file, whose ball offset, phase origin,
    /// guard and sampling were unstated, was read as if it meant what version 2 states.
    #[test]
    fn an_older_or_newer_contract_version_is_refused_in_one_line_naming_the_fix() {
        let e = parsed_with(keys::VERSION, Some("1")).unwrap_err();
        assert_eq!(e, ContractError::Version { version: 1 });
        let msg = e.to_string();
        assert!(
            msg.starts_with("contract version 1 is older than this runtime's 2")
                && msg.contains("marta-export --restamp FILE.onnx")
                && !msg.contains('\n'),
            "{msg}"
        );
        let msg = parsed_with(keys::VERSION, Some("3")).unwrap_err().to_string();
        assert!(msg.contains("contract version 3 is newer"), "{msg}");
        // A version 2 file without one of the keys version 2 added is refused by name.
        for key in [
            keys::BALL_OFFSET,
            keys::BALL_OFFSET_FRAME,
            keys::PHASE,
            keys::FIRST_PREV_ACTION,
            keys::GUARD,
            keys::FOOT_FORCE_SCALE,
            keys::ROBOT_HASH_RECIPE,
            keys::SENSOR_SAMPLING,
        ] {
            assert_eq!(
                parsed_with(key, None).unwrap_err(),
                ContractError::Missing(key.to_string())
            );
        }
    }

    /// Regression (issue 11, item 4): what a second implementation had to guess is in
    /// the metadata, with the values the runtime uses.
    #[test]
    fn the_metadata_states_the_ball_phase_prev_action_guard_scale_hash_and_sampling() {
        let c = cfg();
        let contract = Contract::for_robot(&c, 0.04, "kick", 1.5, &c.neutral_pose());
        let md = contract.to_metadata();
        let get = |k: &str| md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone()).unwrap();
        assert_eq!(get(keys::VERSION), "2");
        assert_eq!(get(keys::BALL_OFFSET), "0.300000,0.000000,0.065000");
        assert!(get(keys::BALL_OFFSET_FRAME).contains("RightAnkleRoll"));
        assert!(
            get(keys::PHASE).contains("first policy step sees phase 0") && get(keys::PHASE).contains("never wraps")
        );
        assert!(get(keys::FIRST_PREV_ACTION).starts_with("the action of the start pose"));
        assert_eq!(get(keys::SENSOR_SAMPLING), "latest");
        // The guard is the runtime's SafetyConfig at the contract's period.
        let safety = SafetyConfig::new(&c, 0.04);
        let guard: GuardSettings = serde_json::from_str(&get(keys::GUARD)).unwrap();
        for j in 0..JOINT_COUNT {
            assert!(
                (guard.max_step_rad[j] - f64::from(safety.max_step_rad[j])).abs() < 1e-7,
                "{}",
                c.joints[j].name
            );
        }
        assert!((guard.fall_tilt_rad - f64::from(safety.fall_tilt_rad)).abs() < 1e-7);
        assert_eq!(
            (guard.max_stale_cycles, guard.imu_stale_ms, guard.foot_stale_ms),
            (safety.max_stale_cycles, safety.imu_stale_ms, safety.foot_stale_ms)
        );
        // The foot-force scale is what the observation divides by.
        let scale: f64 = get(keys::FOOT_FORCE_SCALE).parse().unwrap();
        let b = ObservationBuilder::new(&c, TASK_BALL_OFFSET_M);
        let mut f = SensorFrame::default();
        f.feet[1].force_n[3] = 10.0;
        let mut out = [0.0; OBS_SIZE];
        b.build(&f, &[0.0; ACTION_SIZE], 0.0, &mut out);
        let k = obs_offset("foot_force").unwrap() + FOOT_SENSOR_COUNT + 3;
        assert!(
            (f64::from(out[k]) - 10.0 / scale).abs() < 1e-6,
            "{} vs {}",
            out[k],
            10.0 / scale
        );
        // Round trip, and every one of them is checked against the robot.
        let back = Contract::from_metadata(|k| md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone())).unwrap();
        assert!(
            back.differences(&contract).is_empty(),
            "{:?}",
            back.differences(&contract)
        );
        assert_eq!(
            (back.ball_offset_m, &back.guard, back.foot_force_scale_n),
            (contract.ball_offset_m, &contract.guard, contract.foot_force_scale_n)
        );
        let mut p = back.clone();
        p.guard.max_step_rad[3] *= 2.0;
        p.guard.fall_tilt_rad = 0.5;
        p.foot_force_scale_n += 1.0;
        p.phase = "phase wraps".into();
        let d = p.differences(&contract).join("; ");
        for want in [
            "guard rate limit of joint LeftKneePitch",
            "guard fall tilt: policy 28.65 deg vs runtime 50.00 deg",
            "foot force scale",
            "phase: policy \"phase wraps\"",
        ] {
            assert!(d.contains(want), "{want}: {d}");
        }
        // The ball offset and the sampling are the policy's own (not the robot's).
        let mut p = back.clone();
        p.ball_offset_m = [0.2, -0.05, 0.06];
        p.sensor_sampling = SENSOR_SAMPLING_PERIOD_MEAN.into();
        assert!(p.differences(&contract).is_empty());
        for (key, value, want) in [
            (keys::BALL_OFFSET, "0.2,0", "not three numbers x,y,z"),
            (keys::BALL_OFFSET, "0.2,0,NaN", "not a finite number"),
            (keys::BALL_OFFSET, "1e30,0,0.065", "at most 2 m"),
            (keys::SENSOR_SAMPLING, "mean", "neither \"latest\" nor \"period-mean\""),
            (keys::FOOT_FORCE_SCALE, "0", "a force scale is > 0 N"),
            (keys::GUARD, "{}", "marta.guard"),
        ] {
            let msg = refusal(key, value);
            assert!(msg.contains(want), "{key} = {value:?}: {msg}");
        }
    }

    /// The robot hash follows its documented recipe: the committed `marta.toml` gives the
    /// hash the shipped policies carry, from the text the recipe describes.
    #[test]
    fn the_robot_hash_follows_its_recipe_and_matches_the_shipped_policies() {
        let c = cfg();
        let text = robot_hash_text(&c);
        assert!(
            text.starts_with("LeftLegYaw|MX-64|-1.284039|2.275909|0.000000|Pid { p: "),
            "{}",
            &text[..80]
        );
        assert_eq!(text.matches(';').count(), JOINT_COUNT);
        assert!(
            text.contains("NeckYaw|AX-12|") && text.contains("|Compliance { slope: "),
            "{text}"
        );
        // FNV-1a 64 written out here, not through fnv1a64.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
        }
        assert_eq!(robot_hash(&c), format!("{h:016x}"));
        assert_eq!(
            robot_hash(&c),
            "beba09aa2d5376fa",
            "policies/kick.onnx carries this hash"
        );
    }

    /// A NaN or zero quaternion never reads as upright.
    /// A policy trained on one-pass episodes says how long it stood after the kick (the
    /// deployed loop's default settle); a file without the key trained on a looping clip;
    /// a stand that is not a duration is refused by key.
    #[test]
    fn the_trained_stand_round_trips_and_is_refused_when_not_a_duration() {
        let c = cfg();
        let mut contract = Contract::for_robot(&c, 0.04, "kick", 1.5, &c.neutral_pose());
        let parse = |md: &[(String, String)]| {
            Contract::from_metadata(|k| md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone()))
        };
        let md = contract.to_metadata();
        assert!(
            md.iter().all(|(k, _)| k != keys::TRAINED_STAND),
            "no key for a looping clip"
        );
        assert_eq!(parse(&md).unwrap().trained_stand_s, None);
        contract.trained_stand_s = Some(2.0);
        let md = contract.to_metadata();
        assert_eq!(parse(&md).unwrap().trained_stand_s, Some(2.0));
        let file = parse(&md).unwrap();
        assert_eq!(Contract::for_policy_file(&c, 0.04, &file).trained_stand_s, Some(2.0));
        for bad in ["NaN", "-1", "long", "inf"] {
            let mut md = md.clone();
            md.iter_mut().find(|(k, _)| k == keys::TRAINED_STAND).unwrap().1 = bad.into();
            let e = parse(&md).unwrap_err().to_string();
            assert!(e.contains(keys::TRAINED_STAND) && e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn gravity_of_a_non_finite_orientation_is_nan() {
        for q in [[f32::NAN, 0.0, 0.0, 0.0], [0.0; 4], [f32::INFINITY, 0.0, 0.0, 0.0]] {
            assert!(gravity_in_sensor(&q).iter().all(|v| v.is_nan()), "{q:?}");
        }
    }

    #[test]
    fn gain_profile_round_trips_and_is_checked_against_the_robot() {
        let c = cfg();
        let robot = Contract::for_robot(&c, 0.02, "kick", 1.5, &c.neutral_pose());
        assert_eq!(robot.gain_profile, Some(GainProfile::constant(&c)));
        let mut policy = robot.clone();
        let mut stiff = GainProfile::constant(&c).phases[0].clone();
        stiff.name = "single_support".into();
        stiff.from_s = 0.5;
        let knee = c.joint_index("RightKneePitch").unwrap();
        stiff.p_gain[knee] = 254;
        policy.gain_profile.as_mut().unwrap().phases.push(stiff);
        let md = policy.to_metadata();
        let get = |md: &[(String, String)], k: &str| md.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        let back = Contract::from_metadata(|k| get(&md, k)).unwrap();
        assert_eq!(back.gain_profile, policy.gain_profile);
        assert!(back.differences(&robot).is_empty(), "{:?}", back.differences(&robot));
        assert_eq!(back.gains_for(&c).at(0.6).p_gain[knee], 254);

        // A file from before gain schedules: no key, the configured gains.
        let old = Contract::from_metadata(|k| if k == keys::GAIN_PROFILE { None } else { get(&md, k) }).unwrap();
        assert_eq!(old.gain_profile, None);
        assert!(old.differences(&robot).is_empty());
        assert_eq!(old.gains_for(&c), GainProfile::constant(&c));

        // Values the servos cannot take, and a phase after the clip, are refused by name.
        let mut bad = back.clone();
        let head = c.joint_index("HeadPitch").unwrap();
        bad.gain_profile.as_mut().unwrap().phases[1].p_gain[head] = 10;
        let d = bad.differences(&robot);
        assert!(
            d.len() == 1 && d[0].contains("HeadPitch") && d[0].contains("single_support"),
            "{d:?}"
        );
        let mut late = back.clone();
        late.gain_profile.as_mut().unwrap().phases[1].from_s = 1.5;
        let d = late.differences(&robot);
        assert!(d.len() == 1 && d[0].contains("clip's end"), "{d:?}");

        // Malformed JSON: a metadata error naming the key.
        let e = Contract::from_metadata(|k| {
            if k == keys::GAIN_PROFILE {
                Some("{\"phases\": 3}".into())
            } else {
                get(&md, k)
            }
        })
        .unwrap_err();
        assert!(e.to_string().contains(keys::GAIN_PROFILE), "{e}");
    }
}
