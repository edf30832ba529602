//! The kick-imitation environment (thesis 4.6): [`KickEnv`] steps one [`SimRobot`] at the
//! contract's control period, [`VecKickEnv`] steps N of them on threads.
//!
//! * **Actor observation**: the deployable contract, built by the runtime's one
//!   [`ObservationBuilder`] from the simulated sensors (noise, quantisation and all).
//! * **Critic observation**: privileged simulator state ([`CRITIC_LAYOUT`], thesis
//!   4.6.1.2: body-part heights, torso state, CoM, ankles, ball, foot-ball distance,
//!   errors to the reference).
//! * **The cycle**: the runtime's one guarded [`Cycle`], as the deployed loop runs it:
//!   the action `a` in [-1, 1]^25 mapped by the contract's mapping to goal positions,
//!   through the loop's safety [`Guard`] (clamp to limits, rate limit at no-load speed x
//!   period, NaN held), the gains and targets written; after the physics, the read (the
//!   guard's sensor checks, once per frame) and the observation at the clip phase
//!   ([`clip_phase`]). The environment adds reward and reset, nothing else.
//! * **Reward**: [`reward::reward`], six terms, presets EXP-01 ... EXP-04.
//! * **Episodes**: reference-state initialisation (a time drawn uniformly in the clip;
//!   the robot is placed at the reference pose with the reference's joint and root
//!   velocities); early termination when the robot has fallen ([`Posture::fallen`]: a fall
//!   link below `[safety] fall_height_fraction` of its standing height, or
//!   [`EnvConfig::fall_fraction`]), or when the runtime's safety guard faults on the frame
//!   (IMU tilt past `[safety] fall_tilt_deg`: the deployed loop stops there); timeout
//!   [`EnvConfig::timeout_s`]; the clip loops over the episode (thesis 4.6.1). Seeded:
//!   the same seed gives the same episode bit for bit.
//! * **Domain randomisation** ([`EnvConfig::randomize`]): each episode's world (servo
//!   torque, speed and gains, armature, link masses, friction, latency, IMU bias and
//!   noise, ball) drawn from the `[randomize]` table of `marta.toml` and the episode's
//!   simulator seed ([`crate::randomize`]), applied when the reset rebuilds the world.
//! * **Servo gains**: the reference's gain schedule ([`ReferenceMotion::gain_profile`]),
//!   written each step at the clip time of the step's observation (the phase input's
//!   time, wrapping with the clip), through the runtime's [`GainWriter`] as the deployed
//!   loop does, so a policy trains with the stiffness it will run with.

pub mod reward;
mod vec;

use std::sync::Arc;

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use marta_runtime::boundary::Robot;
use marta_runtime::contract::{ObservationBuilder, ACTION_SIZE, OBS_SIZE};
use marta_runtime::cycle::{clip_phase, Cycle};
use marta_runtime::gains::GainWriter;
use marta_runtime::safety::{tilt_rad, Guard, Posture, SafetyConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::model::RobotModel;
use crate::motion::keypoints::{Keypoint, KeypointFrame, MartaPoints, KEYPOINT_COUNT};
use crate::motion::reference::{ReferenceMotion, ReferenceSample};
use crate::randomize::Randomization;
use crate::{SimConfig, SimError, SimRobot};
pub use reward::{BodyState, Compare, GoalState, Preset, RewardSpec, RewardTerms, TERM_COUNT, TERM_NAMES};
pub use vec::{VecBuffers, VecKickEnv};

/// Number of links of Marta's tree (one per joint plus the pelvis).
pub const LINK_COUNT: usize = JOINT_COUNT + 1;

/// The privileged (critic) observation: `(name, size)` in order.
pub const CRITIC_LAYOUT: [(&str, usize); 9] = [
    ("ref_q_error", JOINT_COUNT),
    ("ref_qd", JOINT_COUNT),
    ("torso", 11),
    ("pelvis", 6),
    ("link_heights", LINK_COUNT),
    ("ankle_errors", 6),
    ("com", 6),
    ("ball", 10),
    ("time_left", 1),
];

/// Size of the privileged observation.
pub const CRITIC_SIZE: usize = {
    let mut n = 0;
    let mut i = 0;
    while i < CRITIC_LAYOUT.len() {
        n += CRITIC_LAYOUT[i].1;
        i += 1;
    }
    n
};

/// Ball displacement that counts as a hit, m.
pub const HIT_DISPLACEMENT_M: f64 = 0.01;

/// Settings of an environment.
#[derive(Debug, Clone)]
pub struct EnvConfig {
    /// Reward preset (also sets the control period and torque unless overridden).
    pub preset: Preset,
    /// Control period, s; `None`: the preset's.
    pub control_period_s: Option<f64>,
    /// Torque multiple; `None`: the preset's.
    pub torque_scale: Option<f64>,
    /// Episode timeout, s (thesis: 20).
    pub timeout_s: f64,
    /// Reference-state initialisation: start at a uniformly drawn time of the clip
    /// (otherwise at its start).
    pub rsi: bool,
    /// A fall link below this fraction of its standing height ends the episode; `None`:
    /// the robot config's `[safety] fall_height_fraction`.
    pub fall_fraction: Option<f64>,
    /// Probability that an episode starts instead where the deployed loop starts a policy
    /// whose start pose is the neutral pose: standing at rest in the neutral pose at
    /// phase 0 (the rest of the episodes use RSI). 0: RSI only.
    pub neutral_start_prob: f64,
    /// `None`: the clip loops over the episode (thesis 4.6.1). `Some(s)`: the deployed
    /// kick's episode: one pass over the clip (phase 0 to 1, never wrapping), then `s`
    /// seconds of standing in the neutral pose with the phase input at 0 (as the deployed
    /// loop's settle runs the policy after a kick), then the episode is truncated (or at
    /// `timeout_s`, whichever is first).
    pub stand_after_s: Option<f64>,
    /// Domain randomisation: each episode's world drawn from the robot config's
    /// `[randomize]` table and the episode's simulator seed ([`crate::randomize`]).
    pub randomize: bool,
    /// The reward's ball-travel goal, m ([`RewardSpec::ball_goal_m`]); `None`: the
    /// thesis's goal term.
    pub ball_goal_m: Option<f64>,
    /// The simulator (its seed, torque scale and ball position are set per episode).
    pub sim: SimConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            preset: Preset::Exp01,
            control_period_s: None,
            torque_scale: None,
            timeout_s: 20.0,
            rsi: true,
            fall_fraction: None,
            neutral_start_prob: 0.0,
            stand_after_s: None,
            randomize: false,
            ball_goal_m: None,
            sim: SimConfig::default(),
        }
    }
}

/// Errors building an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The simulator could not be built.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The reference motion does not fit the robot, or a setting is out of range.
    #[error("{0}")]
    Invalid(String),
}

/// What one step returns besides the observations.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// The step's reward (the weighted sum).
    pub reward: f64,
    /// The six terms.
    pub terms: RewardTerms,
    /// A fall link dropped below its height (or the simulation diverged).
    pub terminated: bool,
    /// The timeout was reached.
    pub truncated: bool,
    /// The simulation diverged (counted as a termination).
    pub diverged: bool,
    /// The runtime's safety guard would fault on this step's sensor frame (a fall by
    /// the IMU tilt): the deployed loop would stop here, so the episode terminates.
    pub guard_fault: bool,
    /// Episode time, s (after this step).
    pub time_s: f64,
    /// Reference time, s (the RSI start plus the episode time).
    pub reference_time_s: f64,
    /// The ball has been hit.
    pub hit: bool,
    /// Ball displacement from its start in the ground plane, m.
    pub ball_travel_m: f64,
    /// Smallest distance between the right foot (ankle and toe links) and the ball so
    /// far in the episode, m.
    pub min_foot_ball_m: f64,
    /// Torso tilt from vertical, rad.
    pub tilt_rad: f64,
    /// Lowest fall link height over its standing height.
    pub min_fall_ratio: f64,
}

/// One simulated Marta with the kick task.
pub struct KickEnv {
    cfg: Arc<RobotConfig>,
    model: Arc<RobotModel>,
    reference: Arc<ReferenceMotion>,
    spec: RewardSpec,
    ec: EnvConfig,
    period_s: f64,
    period_ns: u64,
    robot: SimRobot,
    cycle: Cycle,
    safety: SafetyConfig,
    limits: marta_runtime::safety::SafetyLimits,
    points: MartaPoints,
    torso: usize,
    right_foot: [usize; 2],
    fall: Vec<(usize, f64)>,
    rng: Pcg64Mcg,
    t0: f64,
    k: u64,
    /// This episode's length, s: the timeout, or the rest of the clip plus the stand.
    episode_s: f64,
    /// The stand after a one-pass kick: the neutral pose and its standing root.
    stand_q: [f64; JOINT_COUNT],
    stand_root: Isometry3<f64>,
    prev_points: KeypointFrame,
    prev_com: Point3<f64>,
    com_vel: Vector3<f64>,
    ball_start: Point3<f64>,
    info: StepInfo,
    done: bool,
}

impl std::fmt::Debug for KickEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KickEnv")
            .field("preset", &self.spec.preset)
            .field("period_s", &self.period_s)
            .field("t", &self.info.time_s)
            .finish_non_exhaustive()
    }
}

impl KickEnv {
    /// An environment for a robot and a reference motion made for it.
    pub fn new(cfg: Arc<RobotConfig>, reference: Arc<ReferenceMotion>, ec: EnvConfig) -> Result<Self, EnvError> {
        let model = Arc::new(RobotModel::new(&cfg)?);
        Self::with_model(cfg, model, reference, ec)
    }

    /// As [`KickEnv::new`], sharing an already-built model.
    pub fn with_model(
        cfg: Arc<RobotConfig>,
        model: Arc<RobotModel>,
        reference: Arc<ReferenceMotion>,
        ec: EnvConfig,
    ) -> Result<Self, EnvError> {
        reference
            .check_robot(&cfg)
            .map_err(|e| EnvError::Invalid(format!("reference motion: {e}")))?;
        if model.links.len() != LINK_COUNT {
            return Err(EnvError::Invalid(format!(
                "the model has {} links; the environment expects {LINK_COUNT}",
                model.links.len()
            )));
        }
        if let Some(d) = ec.ball_goal_m {
            if !(d > 0.0 && d.is_finite()) {
                return Err(EnvError::Invalid(format!("ball_goal_m {d} must be finite and > 0")));
            }
        }
        let spec = RewardSpec {
            ball_goal_m: ec.ball_goal_m,
            ..ec.preset.spec(&cfg)
        };
        let period_s = ec.control_period_s.unwrap_or(spec.control_period_s);
        let steps = period_s / ec.sim.physics_dt_s;
        if !(period_s > 0.0 && (steps - steps.round()).abs() < 1e-6 && steps.round() >= 1.0) {
            return Err(EnvError::Invalid(format!(
                "control period {period_s} s is not a whole number of physics steps of {} s",
                ec.sim.physics_dt_s
            )));
        }
        if !(ec.timeout_s > 0.0 && ec.timeout_s.is_finite()) {
            return Err(EnvError::Invalid(format!(
                "timeout {} s must be positive",
                ec.timeout_s
            )));
        }
        if !(0.0..=1.0).contains(&ec.neutral_start_prob) {
            return Err(EnvError::Invalid(format!(
                "neutral_start_prob {} must be in [0, 1]",
                ec.neutral_start_prob
            )));
        }
        if let Some(s) = ec.stand_after_s {
            if !(s >= 0.0 && s.is_finite()) {
                return Err(EnvError::Invalid(format!("stand_after_s {s} must be finite and >= 0")));
            }
        }
        if ec.randomize && cfg.randomize.is_none() {
            return Err(EnvError::Invalid(format!(
                "randomize: the robot config {} has no [randomize] table",
                cfg.source.display()
            )));
        }
        if let Some(f) = ec.fall_fraction {
            if !(0.0..1.0).contains(&f) {
                return Err(EnvError::Invalid(format!("fall_fraction {f} must be in [0, 1)")));
            }
        }
        let mut sim = ec.sim.clone();
        sim.torque_scale = ec.torque_scale.unwrap_or(spec.torque_scale);
        // The ball where the reference has it, as the contract's one ball offset: the
        // simulator places it there and the observation states it.
        let [bx, by, _] = reference.meta.retarget.ball_m;
        sim.ball_offset_m = crate::robot::ball_offset_at(&model, &cfg, [bx, by]);
        let ball_offset = sim.ball_offset_m.map(|v| v as f32);
        let robot = SimRobot::with_model(cfg.clone(), model.clone(), sim)?;
        let points = MartaPoints::new(&model).map_err(|e| EnvError::Invalid(e.to_string()))?;
        let link = |name: &str| {
            model
                .link_index(name)
                .ok_or_else(|| EnvError::Invalid(format!("the model has no link \"{name}\"")))
        };
        let child_of = |joint: &str| {
            model
                .joints
                .iter()
                .find(|j| j.name == joint)
                .map(|j| j.child)
                .ok_or_else(|| EnvError::Invalid(format!("the model has no joint \"{joint}\"")))
        };
        let torso = link("torso")?;
        let right_foot = [child_of("RightAnkleRoll")?, child_of("RightFingersPitch")?];
        // Standing heights of the fall links, at the neutral pose.
        let q = cfg.neutral_pose();
        let stand_root = model.standing_root(&q);
        let stand = model.forward_kinematics(&stand_root, &q);
        let fall = model.fall_links.iter().map(|&l| (l, stand[l].translation.z)).collect();
        let safety = SafetyConfig::new(&cfg, period_s);
        let start = q.map(|v| v as f32);
        let mut limits = cfg.safety;
        if let Some(f) = ec.fall_fraction {
            limits.fall_height_fraction = f;
        }
        let mut env = KickEnv {
            cycle: Cycle::new(
                &cfg,
                ObservationBuilder::new(&cfg, ball_offset),
                Guard::new(&cfg, safety.clone(), &start),
                GainWriter::new(reference.gain_profile(&cfg), &cfg),
            ),
            safety,
            limits,
            spec,
            period_ns: (period_s * 1e9).round() as u64,
            period_s,
            robot,
            points,
            torso,
            right_foot,
            fall,
            rng: Pcg64Mcg::seed_from_u64(0),
            t0: 0.0,
            k: 0,
            episode_s: ec.timeout_s,
            stand_q: q,
            stand_root,
            prev_points: [Point3::origin(); KEYPOINT_COUNT],
            prev_com: Point3::origin(),
            com_vel: Vector3::zeros(),
            ball_start: Point3::origin(),
            info: StepInfo::default(),
            done: true,
            cfg,
            model,
            reference,
            ec,
        };
        env.reset(Some(0));
        Ok(env)
    }

    /// The reward specification in use.
    pub fn spec(&self) -> &RewardSpec {
        &self.spec
    }

    /// The control period, s.
    pub fn control_period_s(&self) -> f64 {
        self.period_s
    }

    /// The settings.
    pub fn config(&self) -> &EnvConfig {
        &self.ec
    }

    /// The reference motion.
    pub fn reference(&self) -> &ReferenceMotion {
        &self.reference
    }

    /// The simulated robot (e.g. for plots and tests).
    pub fn robot(&self) -> &SimRobot {
        &self.robot
    }

    /// The simulated robot, mutable (disturbances, torque off in tests).
    pub fn robot_mut(&mut self) -> &mut SimRobot {
        &mut self.robot
    }

    /// This episode's domain randomisation draw (`None` unless [`EnvConfig::randomize`]).
    pub fn randomization(&self) -> Option<&Randomization> {
        self.robot.sim_config().randomization.as_ref()
    }

    /// The last step's information.
    pub fn last_info(&self) -> &StepInfo {
        &self.info
    }

    /// The episode has ended (terminated or truncated); `step` needs a `reset` first.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Start an episode. `Some(seed)` reseeds the environment (same seed, same episode);
    /// `None` continues its random stream. Fills the first observations.
    pub fn reset_into(&mut self, seed: Option<u64>, actor: &mut [f32; OBS_SIZE], critic: &mut [f32; CRITIC_SIZE]) {
        self.reset(seed);
        self.observe_now(actor, critic);
    }

    /// Observations of the present state (after a reset, or again after the end).
    fn observe_now(&mut self, actor: &mut [f32; OBS_SIZE], critic: &mut [f32; CRITIC_SIZE]) {
        let poses = self.robot.link_poses();
        let reference = self.target_state(self.t0 + self.k as f64 * self.period_s, &poses);
        let pts = self.points.points(&poses);
        self.observe(&poses, &pts, &reference, actor, critic);
    }

    fn reset(&mut self, seed: Option<u64>) {
        if let Some(s) = seed {
            self.rng = Pcg64Mcg::seed_from_u64(s);
        }
        let duration = self.reference.duration_s();
        let neutral = self.ec.neutral_start_prob > 0.0 && self.rng.random_bool(self.ec.neutral_start_prob);
        self.t0 = if self.ec.rsi && !neutral {
            self.rng.random_range(0.0..duration)
        } else {
            0.0
        };
        self.episode_s = match self.ec.stand_after_s {
            Some(s) => (duration - self.t0 + s).min(self.ec.timeout_s),
            None => self.ec.timeout_s,
        };
        let sim_seed = self.rng.next_u64();
        // This episode's world (before the rebuild below applies it).
        let draw = self
            .cfg
            .randomize
            .as_ref()
            .filter(|_| self.ec.randomize)
            .map(|r| Randomization::sample(r, sim_seed, self.model.links.len()));
        self.robot.set_randomization(draw);
        let q = if neutral {
            let q = self.cfg.neutral_pose();
            let root = self.model.standing_root(&q) * Isometry3::translation(0.0, 0.0, 0.0005);
            self.robot.reset_to(sim_seed, &root, &q);
            q
        } else {
            let s = self.reference.sample(self.t0);
            let (root, q) = self.grounded(&s);
            self.robot.reset_to(sim_seed, &root, &q);
            let (lin, ang) = self.link_velocities(&root, &q, &s);
            self.robot.set_link_velocities(&lin, &ang);
            q
        };
        self.robot.enable(true).expect("the simulator's enable cannot fail");
        // reset_to rebuilt the servos at the configured gains: a new cycle state (guard at
        // the pose, previous action the pose's, the gains to be written again).
        let qf = q.map(|v| v as f32);
        self.cycle.reset(Guard::new(&self.cfg, self.safety.clone(), &qf), &qf);
        self.apply_gains(self.t0);
        self.cycle
            .read(&mut self.robot)
            .expect("the simulator's read cannot fail");
        let poses = self.robot.link_poses();
        self.prev_points = self.points.points(&poses);
        self.prev_com = self.model.com(&poses);
        self.com_vel = Vector3::zeros();
        self.ball_start = self
            .robot
            .ball_pose()
            .map(|b| Point3::from(b.translation.vector))
            .unwrap_or_else(Point3::origin);
        self.k = 0;
        self.done = false;
        self.info = StepInfo {
            reference_time_s: self.t0,
            min_foot_ball_m: self.foot_ball_distance(),
            min_fall_ratio: self.fall_ratio(&poses),
            tilt_rad: f64::from(tilt_rad(&self.cycle.frame().imu.orientation_wxyz)),
            ..StepInfo::default()
        };
    }

    /// The reference pose at a sample, moved vertically so the lowest pad touches the
    /// ground (the clip's heights are the human's, rescaled).
    fn grounded(&self, s: &ReferenceSample) -> (Isometry3<f64>, [f64; JOINT_COUNT]) {
        let q: [f64; JOINT_COUNT] =
            std::array::from_fn(|j| s.q[j].clamp(self.cfg.joints[j].min_rad, self.cfg.joints[j].max_rad));
        let poses = self.model.forward_kinematics(&s.root, &q);
        let dz = 0.0005 - self.model.lowest_pad_z(&poses);
        (Translation3::new(0.0, 0.0, dz) * s.root, q)
    }

    /// Per-link velocities (CoM linear, angular) of the reference's motion at a pose, by
    /// differencing the forward kinematics over a short time.
    fn link_velocities(
        &self,
        root: &Isometry3<f64>,
        q: &[f64; JOINT_COUNT],
        s: &ReferenceSample,
    ) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        const H: f64 = 1e-4;
        let root1 = Isometry3::from_parts(
            Translation3::from(root.translation.vector + s.root_linvel * H),
            UnitQuaternion::from_scaled_axis(s.root_angvel * H) * root.rotation,
        );
        let q1: [f64; JOINT_COUNT] = std::array::from_fn(|j| q[j] + s.qd[j] * H);
        let p0 = self.model.forward_kinematics(root, q);
        let p1 = self.model.forward_kinematics(&root1, &q1);
        let mut lin = Vec::with_capacity(p0.len());
        let mut ang = Vec::with_capacity(p0.len());
        for ((a, b), link) in p0.iter().zip(&p1).zip(&self.model.links) {
            lin.push(((b * link.com) - (a * link.com)) / H);
            ang.push((b.rotation * a.rotation.inverse()).scaled_axis() / H);
        }
        (lin, ang)
    }

    /// Step with action `a` (in [-1, 1], the contract's). After the episode ended the
    /// step does nothing and returns the last information again: call `reset_into`.
    pub fn step_into(
        &mut self,
        a: &[f32; ACTION_SIZE],
        actor: &mut [f32; OBS_SIZE],
        critic: &mut [f32; CRITIC_SIZE],
    ) -> StepInfo {
        if self.done {
            self.observe_now(actor, critic);
            return self.info;
        }
        // The cycle's guard and write (its read and observe ended the last step).
        self.cycle.set_action(a);
        self.cycle.guard_action();
        self.apply_gains(self.t0 + self.k as f64 * self.period_s);
        self.cycle
            .write_targets(&mut self.robot)
            .expect("the simulator's write cannot fail");
        let deadline = (self.k + 1) * self.period_ns;
        let stepped = self.robot.sleep_until_ns(deadline);
        self.k += 1;
        let t = self.k as f64 * self.period_s;
        self.info.time_s = t;
        self.info.reference_time_s = self.t0 + t;
        if stepped.is_err() {
            // The world exploded: end the episode with no reward (never a panic).
            self.info.diverged = true;
            self.info.terminated = true;
            self.info.reward = 0.0;
            self.info.terms = RewardTerms::default();
            self.done = true;
            actor.fill(0.0);
            critic.fill(0.0);
            return self.info;
        }
        // The cycle's read: the frame, and the guard's checks on it (once per frame).
        let sensed = self
            .cycle
            .read(&mut self.robot)
            .expect("the simulator's read cannot fail");

        let poses = self.robot.link_poses();
        let (robot_state, com) = self.body_state(&poses);
        let reference = self.target_state(self.t0 + t, &poses);
        let ball = self.robot.ball_pose().map(|b| Point3::from(b.translation.vector));
        if let Some(b) = ball {
            let d = b - self.ball_start;
            self.info.ball_travel_m = d.xy().norm();
            self.info.hit |= d.norm() > HIT_DISPLACEMENT_M;
        }
        self.info.min_foot_ball_m = self.info.min_foot_ball_m.min(self.foot_ball_distance());
        let goal = GoalState {
            ball_start: self.ball_start,
            hit: self.info.hit,
            ball_travel_m: self.info.ball_travel_m,
        };
        let terms = reward::reward(&self.spec, &robot_state, &reference, &goal);
        self.info.terms = terms;
        self.info.reward = terms.total;
        self.info.min_fall_ratio = self.fall_ratio(&poses);
        self.info.tilt_rad = f64::from(tilt_rad(&self.cycle.frame().imu.orientation_wxyz));
        // The deployed loop's guard faults on this frame: its run ends there.
        self.info.guard_fault = sensed.fault.is_some();
        let posture = Posture {
            tilt_rad: self.info.tilt_rad,
            min_height_fraction: self.info.min_fall_ratio,
        };
        self.info.terminated = posture.fallen(&self.limits) || self.info.guard_fault;
        self.info.truncated = !self.info.terminated && t >= self.episode_s - 1e-9;
        self.done = self.info.terminated || self.info.truncated;
        self.prev_points = robot_state.points;
        self.prev_com = com;
        self.com_vel = robot_state.com_vel;
        self.observe(&poses, &robot_state.points, &reference, actor, critic);
        self.info
    }

    fn fall_ratio(&self, poses: &[Isometry3<f64>]) -> f64 {
        self.fall
            .iter()
            .map(|&(l, h)| poses[l].translation.z / h)
            .fold(f64::INFINITY, f64::min)
    }

    fn foot_ball_distance(&self) -> f64 {
        self.right_foot
            .iter()
            .filter_map(|&l| self.robot.ball_distance(l))
            .fold(f64::INFINITY, f64::min)
    }

    /// The robot's true kinematic state (velocities of points and CoM differenced over
    /// the control period), and its CoM.
    fn body_state(&self, poses: &[Isometry3<f64>]) -> (BodyState, Point3<f64>) {
        let points = self.points.points(poses);
        let inv = 1.0 / self.period_s;
        let com = self.model.com(poses);
        let js: [_; JOINT_COUNT] = std::array::from_fn(|j| self.robot.joint_state(j));
        let state = BodyState {
            q: js.map(|s| s.angle),
            qd: js.map(|s| s.velocity),
            root: poses[0],
            root_linvel: self.robot.link_velocity(0),
            root_angvel: self.robot.link_angvel(0),
            chest: poses[self.torso].rotation,
            point_vels: std::array::from_fn(|i| (points[i] - self.prev_points[i]) * inv),
            points,
            com_vel: (com - self.prev_com) * inv,
        };
        (state, com)
    }

    /// Write the gain schedule's phase at reference time `t_ref` (its clip time, as the
    /// phase input takes it), if it changed.
    fn apply_gains(&mut self, t_ref: f64) {
        let clip_t = self.clip_time(t_ref);
        self.cycle
            .write_gains(&mut self.robot, Some(clip_t))
            .expect("the gain profile was checked against the robot (check_robot)");
    }

    /// The gain schedule's writes so far (one per reset, one per change of phase).
    pub fn gain_writes(&self) -> u64 {
        self.cycle.gain_writes()
    }

    /// Time into the clip's present pass at reference time `t_ref`, s: the reference
    /// loops, or in a one-pass episode ([`EnvConfig::stand_after_s`]) the clip's end from
    /// then on (its phase input is then 0, [`clip_phase`]).
    fn clip_time(&self, t_ref: f64) -> f64 {
        let d = self.reference.duration_s();
        match self.ec.stand_after_s {
            Some(_) => t_ref.clamp(0.0, d),
            None => self.reference.phase(t_ref) * d,
        }
    }

    /// The state the reward and the critic compare the robot with at reference time
    /// `t_ref`: the reference's, or after a one-pass kick the stand ([`Self::stand_state`]).
    fn target_state(&self, t_ref: f64, poses: &[Isometry3<f64>]) -> BodyState {
        match self.ec.stand_after_s {
            Some(_) if t_ref >= self.reference.duration_s() => self.stand_state(poses),
            _ => self.reference_state(t_ref),
        }
    }

    /// Standing still in the neutral pose where the robot is: its pelvis's ground position
    /// and heading, the neutral pose's height and lean, every velocity zero.
    pub fn stand_state(&self, poses: &[Isometry3<f64>]) -> BodyState {
        let pelvis = poses[0];
        let (_, _, yaw) = pelvis.rotation.euler_angles();
        let base = self.stand_root;
        let root = Isometry3::from_parts(
            Translation3::new(pelvis.translation.x, pelvis.translation.y, base.translation.z),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw) * base.rotation,
        );
        let links = self.model.forward_kinematics(&root, &self.stand_q);
        BodyState {
            q: self.stand_q,
            qd: [0.0; JOINT_COUNT],
            root,
            root_linvel: Vector3::zeros(),
            root_angvel: Vector3::zeros(),
            chest: links[self.torso].rotation,
            points: self.points.points(&links),
            point_vels: [Vector3::zeros(); KEYPOINT_COUNT],
            com_vel: Vector3::zeros(),
        }
    }

    /// The guarded cycle (its last frame, observation, action and targets).
    pub fn cycle(&self) -> &Cycle {
        &self.cycle
    }

    /// The reference's state at reference time `t`.
    pub fn reference_state(&self, t: f64) -> BodyState {
        reference_state(&self.model, &self.reference, self.spec.compare, self.torso, t)
    }

    /// Write the actor (contract) and critic (privileged) observations, from the link
    /// poses and key points of this state and the reference state the reward used.
    fn observe(
        &mut self,
        poses: &[Isometry3<f64>],
        pts: &KeypointFrame,
        reference: &BodyState,
        actor: &mut [f32; OBS_SIZE],
        critic: &mut [f32; CRITIC_SIZE],
    ) {
        let t_ref = self.t0 + self.k as f64 * self.period_s;
        let d = self.reference.duration_s();
        // The phase of the time into this pass (looping), or 0 once a one-pass kick has
        // ended (as the deployed loop's settle).
        let phase = clip_phase(self.clip_time(t_ref), d).unwrap_or(0.0);
        *actor = *self.cycle.observe(phase);

        let mut k = 0;
        let mut push = |v: f64| {
            critic[k] = v as f32;
            k += 1;
        };
        for j in 0..JOINT_COUNT {
            push(reference.q[j] - self.robot.joint_state(j).angle);
        }
        for j in 0..JOINT_COUNT {
            push(reference.qd[j] / 10.0);
        }
        let torso = poses[self.torso];
        push(torso.translation.z);
        let mut tq = *torso.rotation.quaternion();
        if tq.w < 0.0 {
            tq = -tq;
        }
        for v in [tq.w, tq.i, tq.j, tq.k] {
            push(v);
        }
        for v in self.robot.link_velocity(self.torso).iter() {
            push(*v);
        }
        for v in self.robot.link_angvel(self.torso).iter() {
            push(v / std::f64::consts::TAU);
        }
        let pelvis = poses[0].translation.vector;
        for v in (pelvis - reference.root.translation.vector).iter() {
            push(*v);
        }
        for v in self.robot.link_velocity(0).iter() {
            push(*v);
        }
        for p in poses {
            push(p.translation.z);
        }
        for kp in [Keypoint::LeftAnkle, Keypoint::RightAnkle] {
            for v in (pts[kp.index()] - reference.points[kp.index()]).iter() {
                push(*v);
            }
        }
        let com = self.model.com(poses);
        for v in (com.coords - pelvis).iter() {
            push(*v);
        }
        // Zero at the start of an episode (the reference's velocities are not measured).
        for v in self.com_vel.iter() {
            push(*v);
        }
        let toe = pts[Keypoint::RightToe.index()];
        let (bp, bv) = match (self.robot.ball_pose(), self.robot.ball_velocity()) {
            (Some(p), Some(v)) => (Point3::from(p.translation.vector), v),
            _ => (self.ball_start, Vector3::zeros()),
        };
        for v in (bp - toe).iter() {
            push(*v);
        }
        for v in bv.iter() {
            push(*v);
        }
        push(self.info.min_foot_ball_m.min(1.0));
        push(f64::from(u8::from(self.info.hit)));
        push(self.ball_start.x - toe.x);
        push(self.ball_start.y - toe.y);
        push(1.0 - (self.k as f64 * self.period_s / self.episode_s).min(1.0));
        debug_assert_eq!(k, CRITIC_SIZE);
    }
}

/// The reference's [`BodyState`] at time `t`: angles and velocities of the clip, the chest
/// from its forward kinematics, key points per `compare` (Marta's own for angles, the
/// rescaled human's for positions) and their velocities by a 1 ms difference.
pub fn reference_state(
    model: &RobotModel,
    reference: &ReferenceMotion,
    compare: Compare,
    torso: usize,
    t: f64,
) -> BodyState {
    const H: f64 = 1e-3;
    let s = reference.sample(t);
    let (ta, tb) = if t >= H { (t - H, t) } else { (t, t + H) };
    let (sa, sb) = (reference.sample(ta), reference.sample(tb));
    let pick = |x: &ReferenceSample| -> KeypointFrame {
        match compare {
            Compare::Angles => x.robot_points,
            Compare::Positions => x.points,
        }
    };
    let (pa, pb) = (pick(&sa), pick(&sb));
    let chest = model.forward_kinematics(&s.root, &s.q)[torso].rotation;
    BodyState {
        q: s.q,
        qd: s.qd,
        root: s.root,
        root_linvel: s.root_linvel,
        root_angvel: s.root_angvel,
        chest,
        points: pick(&s),
        point_vels: std::array::from_fn(|i| (pb[i] - pa[i]) / (tb - ta)),
        com_vel: s.com_vel,
    }
}
