//! [`SimRobot`]: Marta, the ground and the ball in a rapier3d world, behind the
//! runtime's hardware boundary.
//!
//! * Simulated time: [`Robot::sleep_until_ns`] advances the physics in fixed steps of
//!   [`SimConfig::physics_dt_s`] (finer than any control period).
//! * Servos: one [`Servo`] per joint drives a `ForceBased` rapier motor each physics
//!   step (torque-speed line of the datasheet, see [`crate::servo`]).
//! * Sensors, sampled as the drivers deliver them (the policy contract's
//!   `marta.sensor_sampling = "latest"`): each device samples at its own configured rate,
//!   the UM7 at `[imu] rate_hz` of `marta.toml`, each foot board at
//!   [`FOOT_BOARD_RATE_HZ`](marta_config::config::FOOT_BOARD_RATE_HZ), the first sample
//!   at the first physics step after a reset and then one at each device period; a `read`
//!   returns each device's latest sample, never a mean over the control period (the
//!   UM7 and foot-board drivers hand the loop the last frame they decoded). An IMU sample
//!   holds the specific force (the finite-differenced velocity of the sensor point over
//!   that physics step, plus gravity), the angular rate and the orientation at that step,
//!   noise and bias drawn with the sample; a foot sample holds each pad collider's normal
//!   contact force over that step (rapier reports impulses: force = impulse / dt), noise
//!   drawn with the sample. Encoders are read at `read` (quantised to ticks); the loads are
//!   the motor torque averaged since the last read.
//! * Deterministic: same config and seed give the same trajectory bit for bit (one
//!   thread, rapier's `enhanced-determinism`, noise from a seeded PCG).
//! * Reset rebuilds the world (removing multibody links has crashed rapier before).
//!
//! Joint kind: impulse joints by default. Measured on Marta (26 bodies, standing, 1 ms
//! step, `marta bench sim --joint-kind ...`): impulse joints are several times faster
//! than multibody joints and hold the stance; see `JointKind` and the bench.

use std::sync::Arc;
use std::time::{Duration, Instant};

use marta_config::config::RobotConfig;
use marta_config::config::FOOT_BOARD_RATE_HZ;
use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};
use marta_runtime::boundary::{DeviceStatus, JointTargets, Robot, SensorFrame, SimTruth};
use marta_runtime::contract::TASK_BALL_OFFSET_M;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;
use rapier3d::prelude::*;

use crate::convert::{pose_from_rapier, pose_to_rapier, rot_from_rapier, vec_from_rapier, vec_to_rapier};
use crate::model::{BodyGroup, RobotModel, Shape, PAD_HALF_SIDE_M, PAD_THICKNESS_M};
use crate::randomize::Randomization;
use crate::servo::Servo;
use crate::SimError;

/// Standard gravity, m/s^2.
pub const GRAVITY: f64 = 9.81;
/// Soccer ball (size 5) mass, kg (Law 2 of the Laws of the Game: 410-450 g; the top of
/// the range).
pub const BALL_MASS_KG: f64 = 0.45;
/// Soccer ball radius, m.
pub const BALL_RADIUS_M: f64 = 0.11;
/// The ball's moment of inertia over `m R^2`: a size-5 ball is a thin inflated shell
/// (carcass and bladder), `I = 2/3 m R^2` (a solid sphere's 2/5 rolls differently).
pub const BALL_INERTIA_RATIO: f64 = 2.0 / 3.0;
/// Below this horizontal speed the rolling resistance fades linearly to zero (m/s), so a
/// ball at rest is not pushed back and forth by a force that always opposes its motion.
pub const ROLLING_RESISTANCE_FADE_M_S: f64 = 0.01;

/// The ball on the pitch Marta plays on: artificial turf, calibrated to the football-turf
/// standards' ball tests (the values of [`BallModel::TURF`]).
///
/// * **Rolling resistance** (rapier has no rolling friction): while the ball touches the
///   ground, a force `c_rr m g` opposes its horizontal velocity, applied each physics step
///   ([`SimRobot::step`]); nothing acts in the air. On a rolling thin shell it decelerates
///   the ball at `a = c_rr g / (1 + 2/3)`, so a ball rolled at `v` stops after
///   `v^2 (5/3) / (2 c_rr g)`.
/// * **Calibration of `c_rr`**: the ball-roll test of the FIFA Quality Programme for
///   Football Turf (FIFA test method 03, EN 12234): a ball released down a 45 deg ramp of
///   two rods 105 mm apart from a drop height of 1 m rolls out on the turf
///   (<https://labosport.com/fi/ball-roll-ramp/>); the standard asks for a roll of 5 to 12 m
///   (<https://www.tiloom.com/en/tests-on-sporting-grounds-ball-rolling/>, UNE-EN 12234).
///   The launch speed, lossless: rolling on the rods (contact radius
///   `sqrt(R^2 - 0.0525^2) = 0.0967 m`) from 1 m gives 3.24 m/s, and the spin re-matching
///   the turf (angular momentum about the contact point kept) 3.42 m/s. The middle of the
///   range, 8.5 m, then means `a = 3.42^2 / (2 * 8.5) = 0.69 m/s^2`, `c_rr = 0.117`; the
///   range's ends give 0.083 (12 m) and 0.199 (5 m), the `[randomize]` range. **A ball
///   rolled at 1 m/s goes 0.73 m** (0.43 to 1.02 m over the standard's range); the
///   previous model (a velocity damping of 0.3/s, in the air too) rolled it 3.3 m.
/// * **Restitution**: FIFA's vertical rebound test drops the ball from 2 m on the turf;
///   FIFA Quality Pro asks for a rebound of 0.60-0.85 m, FIFA Quality up to 1.0 m
///   (<https://www.grass-artificial.cc/?p=1609>): `e = sqrt(h / 2 m)` = 0.55-0.65 (0.71),
///   0.60 in the middle. rapier combines the two colliders' coefficients; the ball's
///   restitution is combined by `Max`, so it is the ball-turf (and ball-foot) value itself
///   (before, averaged with the ground's 0, it was 0.3).
/// * **Spin**: the thin shell's inertia ([`BALL_INERTIA_RATIO`]); the ball-turf friction
///   is the pitch's coefficient times [`BallModel::friction`] (rapier's `Multiply` rule of
///   the ground), so a skidding ball picks up rolling spin within a few centimetres.
/// * **Air**: no damping (drag on a size-5 ball at 3 m/s is ~0.03 N, under 1 % of its
///   weight).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallModel {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Restitution (ball-turf, ball-robot).
    pub restitution: f64,
    /// Rolling-resistance coefficient: the resisting force over the weight.
    pub rolling_resistance: f64,
    /// The ball's own friction coefficient (times the pitch's on the ground; averaged
    /// with the robot's 1.0 on the feet). Estimate.
    pub friction: f64,
}

impl BallModel {
    /// A size-5 ball on artificial turf (see the type's documentation).
    pub const TURF: BallModel = BallModel {
        mass_kg: BALL_MASS_KG,
        restitution: 0.60,
        rolling_resistance: 0.117,
        friction: 0.6,
    };

    /// How far this ball rolled at `speed_m_s` goes on flat ground, m (pure rolling, the
    /// thin shell's inertia).
    pub fn roll_distance_m(&self, speed_m_s: f64) -> f64 {
        speed_m_s * speed_m_s * (1.0 + BALL_INERTIA_RATIO) / (2.0 * self.rolling_resistance * GRAVITY)
    }
}

/// How the robot's joints are modelled in rapier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointKind {
    /// Impulse joints (maximal coordinates, constraints solved with the contacts).
    /// The default: measured faster on Marta, see the module doc.
    #[default]
    Impulse,
    /// Multibody joints (reduced coordinates, exact joints).
    Multibody,
}

/// IMU noise model (UM7, estimates from its datasheet's noise densities).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuNoise {
    /// White noise on each accelerometer axis, m/s^2 (1 sigma, per sample).
    pub accel_std_m_s2: f64,
    /// White noise on each gyro axis, rad/s.
    pub gyro_std_rad_s: f64,
    /// Constant bias per episode, drawn once per axis, m/s^2 (1 sigma).
    pub accel_bias_std_m_s2: f64,
    /// Constant gyro bias per episode, rad/s (1 sigma).
    pub gyro_bias_std_rad_s: f64,
    /// Orientation noise, rad (small rotation about a random axis, 1 sigma).
    pub orientation_std_rad: f64,
}

impl ImuNoise {
    /// No noise at all.
    pub const NONE: ImuNoise = ImuNoise {
        accel_std_m_s2: 0.0,
        gyro_std_rad_s: 0.0,
        accel_bias_std_m_s2: 0.0,
        gyro_bias_std_rad_s: 0.0,
        orientation_std_rad: 0.0,
    };
}

impl Default for ImuNoise {
    fn default() -> Self {
        ImuNoise {
            accel_std_m_s2: 0.03,
            gyro_std_rad_s: 0.003,
            accel_bias_std_m_s2: 0.0,
            gyro_bias_std_rad_s: 0.0,
            orientation_std_rad: 0.002,
        }
    }
}

/// Settings of the simulation (the robot itself comes from `marta.toml`).
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Physics step, s.
    pub physics_dt_s: f64,
    /// Joint kind.
    pub joint_kind: JointKind,
    /// Apply each `write` one call later (one control cycle of command latency).
    pub command_latency: bool,
    /// Seed of every random draw (noise, biases).
    pub seed: u64,
    /// IMU noise.
    pub imu_noise: ImuNoise,
    /// White noise on each pad force, N (1 sigma).
    pub foot_noise_std_n: f64,
    /// The pitch's friction coefficient: the robot's on the ground (rapier's `Multiply`
    /// rule of the ground collider, every robot collider at 1.0).
    pub ground_friction: f64,
    /// Put the ball on the pitch.
    pub ball: bool,
    /// The ball and its interaction with the pitch.
    pub ball_model: BallModel,
    /// This episode's domain randomisation ([`crate::randomize`]): applied when the
    /// world is built (its values replace the servos', links', friction, latency, IMU and
    /// ball values above). `None`: the nominal robot.
    pub randomization: Option<Randomization>,
    /// Where the ball starts: the policy contract's ball offset (ball centre minus the
    /// right ankle standing in the neutral pose, world axes; see
    /// [`marta_runtime::contract::BALL_OFFSET_FRAME`]), m. Training takes it from the
    /// reference ([`ball_offset_at`]), `marta eval` and `marta run` from the policy's
    /// `marta.ball_offset_m`. Default: the contract's [`TASK_BALL_OFFSET_M`].
    pub ball_offset_m: [f64; 3],
    /// Multiplies every servo's stall torque (1 = datasheet).
    pub torque_scale: f64,
    /// rapier solver iterations (TGS substeps) per step.
    pub solver_iterations: usize,
    /// rapier PGS iterations inside each substep.
    pub internal_iterations: usize,
    /// `sleep_until_ns` also waits for the wall clock (real-time mode).
    pub real_time: bool,
    /// Hang the robot from its pelvis: the pelvis and the IMU's link (the torso) are
    /// fixed bodies at their start poses, the limbs hang from them (nothing falls: a dry
    /// run on a stand).
    pub hang_pelvis: bool,
    /// A horizontal push on the torso (`marta eval --push`).
    pub push: Option<Push>,
    /// What every MX-64's D register acts on ([`crate::servo::DTermReading`]).
    pub d_reading: crate::servo::DTermReading,
}

/// A horizontal impulse on the torso's centre of mass, applied at the start of the physics
/// step that begins at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Push {
    /// When, s of simulated time.
    pub t_s: f64,
    /// Impulse, N s.
    pub impulse_n_s: f64,
    /// Direction in the world's xy plane, rad from +x toward +y.
    pub direction_rad: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            physics_dt_s: 0.001,
            joint_kind: JointKind::Impulse,
            command_latency: false,
            seed: 0,
            imu_noise: ImuNoise::default(),
            foot_noise_std_n: 0.05,
            ground_friction: 0.9,
            ball: true,
            ball_model: BallModel::TURF,
            randomization: None,
            ball_offset_m: TASK_BALL_OFFSET_M.map(f64::from),
            torque_scale: 1.0,
            // One TGS substep with 8 PGS iterations: measured on Marta standing (1 ms
            // step) 16.6k steps/s with motor torque within 6 % of the servo model, against
            // 11.3k steps/s for rapier's default 4 x 1 (`marta bench sim`).
            solver_iterations: 1,
            internal_iterations: 8,
            real_time: false,
            hang_pelvis: false,
            push: None,
            d_reading: crate::servo::DTermReading::default(),
        }
    }
}

impl SimConfig {
    /// A noiseless configuration (tests that compare against exact physics).
    pub fn noiseless() -> Self {
        SimConfig {
            imu_noise: ImuNoise::NONE,
            foot_noise_std_n: 0.0,
            ..SimConfig::default()
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum JointHandle {
    Impulse(ImpulseJointHandle),
    Multibody(MultibodyJointHandle),
}

/// Motor torque sums since the last `read` (the loads).
#[derive(Debug, Clone, Default)]
struct Accumulators {
    steps: u32,
    torque: [f64; JOINT_COUNT],
}

/// The IMU's latest sample (noise and bias included).
#[derive(Debug, Clone, Copy)]
struct ImuSample {
    specific_force: Vector3<f64>,
    angular_rate: Vector3<f64>,
    orientation: UnitQuaternion<f64>,
}

/// Each device's latest sample and when the next one is due.
#[derive(Debug, Clone)]
struct Samples {
    imu: ImuSample,
    /// Pad forces, N, left then right (noise included, never below 0).
    pads: [[f64; FOOT_SENSOR_COUNT]; 2],
    /// Samples taken since the reset, per device.
    imu_count: u64,
    foot_count: u64,
    /// Physics steps at the last sample of each device (for tests).
    imu_step: u64,
    foot_step: u64,
}

/// When the `k`-th sample (from 0) of a device at `rate_hz` is due, ns after the reset.
fn sample_due_ns(k: u64, rate_hz: u32) -> u64 {
    k.saturating_mul(1_000_000_000) / u64::from(rate_hz.max(1))
}

/// True (noise-free) state of one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointState {
    /// Angle, rad.
    pub angle: f64,
    /// Velocity, rad/s.
    pub velocity: f64,
    /// Motor torque over the last physics step, N m (from the solver's motor impulse).
    pub torque: f64,
}

/// Marta in a rapier world.
pub struct SimRobot {
    cfg: Arc<RobotConfig>,
    model: Arc<RobotModel>,
    sim: SimConfig,
    world: PhysicsWorld,
    bodies: Vec<RigidBodyHandle>,
    joints: Vec<JointHandle>,
    pads: [[ColliderHandle; FOOT_SENSOR_COUNT]; 2],
    ball: Option<RigidBodyHandle>,
    /// The ground's and the ball's colliders (the rolling resistance acts while they touch).
    ground: ColliderHandle,
    ball_collider: ColliderHandle,
    /// The rolling resistance's force on the ball, N (`c_rr m g`).
    rolling_resistance_n: f64,
    servos: Vec<Servo>,
    pending: Option<JointTargets>,
    rng: Pcg64Mcg,
    accel_bias: Vector3<f64>,
    gyro_bias: Vector3<f64>,
    acc: Accumulators,
    samples: Samples,
    imu_prev_vel: Vector3<f64>,
    last_torque: [f64; JOINT_COUNT],
    steps: u64,
    dt_ns: u64,
    wall_anchor: Option<Instant>,
    /// Fault injection: this joint's readings are stale (a servo that stopped answering).
    stale_joint: Option<usize>,
}

impl std::fmt::Debug for SimRobot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimRobot")
            .field("time_s", &self.time_s())
            .field("joint_kind", &self.sim.joint_kind)
            .finish_non_exhaustive()
    }
}

fn groups(group: BodyGroup) -> InteractionGroups {
    let (ground, ball, left, right, upper) = (
        Group::GROUP_1,
        Group::GROUP_2,
        Group::GROUP_3,
        Group::GROUP_4,
        Group::GROUP_5,
    );
    let (member, filter) = match group {
        BodyGroup::LeftLeg => (left, ground | ball | right),
        BodyGroup::RightLeg => (right, ground | ball | left),
        BodyGroup::Upper => (upper, ground | ball),
    };
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

impl SimRobot {
    /// Build the world with the robot standing in its neutral pose, torque off.
    pub fn new(cfg: Arc<RobotConfig>, sim: SimConfig) -> Result<Self, SimError> {
        let model = Arc::new(RobotModel::new(&cfg)?);
        Self::with_model(cfg, model, sim)
    }

    /// Build from an already-built model (cheap: share one model between worlds).
    pub fn with_model(cfg: Arc<RobotConfig>, model: Arc<RobotModel>, sim: SimConfig) -> Result<Self, SimError> {
        if !(sim.physics_dt_s > 0.0 && sim.physics_dt_s <= 0.02) {
            return Err(SimError::Model(format!(
                "physics_dt_s {} is outside (0, 0.02] s",
                sim.physics_dt_s
            )));
        }
        let q = cfg.neutral_pose();
        let mut robot = SimRobot {
            servos: make_servos(&cfg, &sim),
            cfg,
            model,
            dt_ns: (sim.physics_dt_s * 1e9).round() as u64,
            world: PhysicsWorld::default(),
            bodies: Vec::new(),
            joints: Vec::new(),
            pads: [[ColliderHandle::invalid(); FOOT_SENSOR_COUNT]; 2],
            ball: None,
            ground: ColliderHandle::invalid(),
            ball_collider: ColliderHandle::invalid(),
            rolling_resistance_n: 0.0,
            pending: None,
            rng: Pcg64Mcg::seed_from_u64(sim.seed),
            accel_bias: Vector3::zeros(),
            gyro_bias: Vector3::zeros(),
            acc: Accumulators::default(),
            samples: Samples::at_rest(),
            imu_prev_vel: Vector3::zeros(),
            last_torque: [0.0; JOINT_COUNT],
            steps: 0,
            wall_anchor: None,
            stale_joint: None,
            sim,
        };
        let root = robot.model.standing_root(&q) * Isometry3::translation(0.0, 0.0, 0.0005);
        robot.build(&root, &q);
        Ok(robot)
    }

    /// Rebuild the world from scratch at the neutral pose, with a new seed; time restarts at 0.
    pub fn reset(&mut self, seed: u64) {
        let q = self.cfg.neutral_pose();
        let root = self.model.standing_root(&q) * Isometry3::translation(0.0, 0.0, 0.0005);
        self.reset_to(seed, &root, &q);
    }

    /// Rebuild the world with the robot at root pose `root` and joint angles `q`
    /// (at rest), goals at `q`, torque as it was.
    pub fn reset_to(&mut self, seed: u64, root: &Isometry3<f64>, q: &[f64; JOINT_COUNT]) {
        self.sim.seed = seed;
        self.rng = Pcg64Mcg::seed_from_u64(seed);
        self.steps = 0;
        self.pending = None;
        self.acc = Accumulators::default();
        self.last_torque = [0.0; JOINT_COUNT];
        self.wall_anchor = None;
        let torque = self.servos.first().is_some_and(|s| s.torque_on);
        self.servos = make_servos(&self.cfg, &self.sim);
        self.build(root, q);
        for (s, &qi) in self.servos.iter_mut().zip(q) {
            s.set_goal_rad(qi);
            s.torque_on = torque;
        }
    }

    fn build(&mut self, root: &Isometry3<f64>, q: &[f64; JOINT_COUNT]) {
        let sim = &self.sim;
        let mut world = PhysicsWorld {
            gravity: Vector::new(0.0, 0.0, -GRAVITY as f32),
            ..PhysicsWorld::default()
        };
        world.integration_parameters.dt = sim.physics_dt_s as f32;
        world.integration_parameters.num_solver_iterations = sim.solver_iterations.max(1);
        world.integration_parameters.num_internal_pgs_iterations = sim.internal_iterations.max(1);

        let draw = sim.randomization.as_ref();
        // Ground: a thick fixed slab with its top face at z = 0. Its friction multiplies
        // the other collider's: the robot's colliders are at 1.0, so the feet's coefficient
        // is the pitch's.
        let ground_friction = draw.map_or(sim.ground_friction, |d| d.ground_friction);
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        let ground_collider = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(50.0, 50.0, 0.5)
                .translation(Vector::new(0.0, 0.0, -0.5))
                .friction(ground_friction as f32)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .collision_groups(InteractionGroups::new(
                    Group::GROUP_1,
                    Group::ALL,
                    InteractionTestMode::And,
                )),
            ground,
            &mut world.bodies,
        );

        let poses = self.model.forward_kinematics(root, q);
        let mut bodies = Vec::with_capacity(self.model.links.len());
        for (l, (link, pose)) in self.model.links.iter().zip(&poses).enumerate() {
            // Randomised: the link's own mass and inertia scaled, each servo's armature
            // share scaled.
            let (mass, inertia) = match draw {
                Some(d) => {
                    let s = d.link_mass_scale.get(l).copied().unwrap_or(1.0);
                    let armature: nalgebra::Matrix3<f64> = link.armature.iter().map(|(_, a)| a).sum();
                    let scaled: nalgebra::Matrix3<f64> =
                        link.armature.iter().map(|(j, a)| a * d.armature_scale[*j]).sum();
                    (link.mass * s, (link.inertia - armature) * s + scaled)
                }
                None => (link.mass, link.inertia),
            };
            let eig = inertia.symmetric_eigen();
            let frame = UnitQuaternion::from_matrix(&eig.eigenvectors);
            let mprops = MassProperties::with_principal_inertia_frame(
                vec_to_rapier(&link.com.coords),
                mass as f32,
                vec_to_rapier(&eig.eigenvalues),
                crate::convert::rot_to_rapier(&frame),
            );
            // Hung: the pelvis (link 0) and the IMU's link (the torso, joined to the
            // pelvis by the three hip joints) are fixed, as on a stand holding the trunk;
            // the limbs hang from them.
            let trunk = bodies.is_empty() || bodies.len() == self.model.imu.0;
            let builder = if sim.hang_pelvis && trunk {
                RigidBodyBuilder::fixed()
            } else {
                RigidBodyBuilder::dynamic()
            };
            let h = world.bodies.insert(
                builder
                    .pose(pose_to_rapier(pose))
                    .additional_mass_properties(mprops)
                    .can_sleep(false),
            );
            for c in &link.colliders {
                let (builder, origin) = match c.shape {
                    Shape::Cuboid(h) => (ColliderBuilder::cuboid(h.x as f32, h.y as f32, h.z as f32), c.origin),
                    Shape::Ball(r) => (ColliderBuilder::ball(r as f32), c.origin),
                    // rapier's cylinder runs along its local y; the URDF's along z.
                    Shape::Cylinder { radius, half_length } => (
                        ColliderBuilder::cylinder(half_length as f32, radius as f32),
                        c.origin * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
                    ),
                };
                world.colliders.insert_with_parent(
                    builder
                        .position(pose_to_rapier(&origin))
                        .density(0.0)
                        .friction(1.0)
                        .collision_groups(groups(link.group)),
                    h,
                    &mut world.bodies,
                );
            }
            bodies.push(h);
        }

        // Pressure pads: small boxes whose bottom face is the sole plane.
        for side in 0..2 {
            for s in 0..FOOT_SENSOR_COUNT {
                let pad = &self.model.pads[side][s];
                let centre = Vector3::new(pad.centre.x, pad.centre.y, pad.centre.z + 0.5 * PAD_THICKNESS_M);
                self.pads[side][s] = world.colliders.insert_with_parent(
                    ColliderBuilder::cuboid(
                        PAD_HALF_SIDE_M as f32,
                        PAD_HALF_SIDE_M as f32,
                        (0.5 * PAD_THICKNESS_M) as f32,
                    )
                    .translation(vec_to_rapier(&centre))
                    .density(0.0)
                    .friction(1.0)
                    .collision_groups(groups(self.model.links[pad.link].group)),
                    bodies[pad.link],
                    &mut world.bodies,
                );
            }
        }

        let mut joints = Vec::with_capacity(self.model.joints.len());
        for j in &self.model.joints {
            let jc = &self.cfg.joints[j.order];
            // Joint frames: x along the axis, the same basis on both sides so that the
            // angle rapier limits is the URDF joint angle.
            let basis = UnitQuaternion::rotation_between(&Vector3::x(), &j.axis)
                .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI));
            let frame1 = Isometry3::from_parts(j.origin.translation, j.origin.rotation * basis);
            let frame2 = Isometry3::from_parts(nalgebra::Translation3::identity(), basis);
            let joint = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
                .local_frame1(pose_to_rapier(&frame1))
                .local_frame2(pose_to_rapier(&frame2))
                .limits(JointAxis::AngX, [jc.min_rad as f32, jc.max_rad as f32])
                .motor_model(JointAxis::AngX, MotorModel::ForceBased)
                .contacts_enabled(false)
                .build();
            let (parent, child) = (bodies[j.parent], bodies[j.child]);
            let handle = match sim.joint_kind {
                JointKind::Impulse => JointHandle::Impulse(world.impulse_joints.insert(parent, child, joint, true)),
                JointKind::Multibody => JointHandle::Multibody(
                    world
                        .multibody_joints
                        .insert(parent, child, joint, true)
                        .expect("a tree of revolute joints is a valid multibody"),
                ),
            };
            joints.push(handle);
        }

        let mut ball_model = sim.ball_model;
        if let Some(d) = draw {
            ball_model.mass_kg = d.ball_mass_kg;
            ball_model.restitution = d.ball_restitution;
            ball_model.rolling_resistance = d.ball_rolling_resistance;
        }
        let ball = sim.ball.then(|| {
            // The contract's frame: from the right ankle standing in the neutral pose
            // (wherever this reset puts the robot), lifted as the robot is (0.5 mm).
            let [x, y, z] = sim.ball_offset_m;
            let at = ball_at_offset(&self.model, &self.cfg, [x, y, z + 0.0005]);
            // No damping: the rolling resistance acts on the ground only (`step`).
            let b = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(vec_to_rapier(&at))
                    .can_sleep(false),
            );
            let inertia = (BALL_INERTIA_RATIO * ball_model.mass_kg * BALL_RADIUS_M * BALL_RADIUS_M) as f32;
            let c = world.colliders.insert_with_parent(
                ColliderBuilder::ball(BALL_RADIUS_M as f32)
                    .mass_properties(MassProperties::new(
                        Vector::ZERO,
                        ball_model.mass_kg as f32,
                        Vector::splat(inertia),
                    ))
                    .friction(ball_model.friction as f32)
                    .restitution(ball_model.restitution as f32)
                    .restitution_combine_rule(CoefficientCombineRule::Max)
                    .collision_groups(InteractionGroups::new(
                        Group::GROUP_2,
                        Group::ALL,
                        InteractionTestMode::And,
                    )),
                b,
                &mut world.bodies,
            );
            (b, c)
        });

        self.world = world;
        self.bodies = bodies;
        self.joints = joints;
        self.ball = ball.map(|(b, _)| b);
        self.ground = ground_collider;
        self.ball_collider = ball.map_or(ColliderHandle::invalid(), |(_, c)| c);
        self.rolling_resistance_n = ball_model.rolling_resistance * ball_model.mass_kg * GRAVITY;
        let n = Normal3(&mut self.rng);
        let (ab, gb) = (
            self.sim.imu_noise.accel_bias_std_m_s2,
            self.sim.imu_noise.gyro_bias_std_rad_s,
        );
        let (a, g) = n.pair();
        self.accel_bias = a * ab;
        self.gyro_bias = g * gb;
        if let Some(d) = &self.sim.randomization {
            self.accel_bias = Vector3::from(d.imu_accel_bias_m_s2);
            self.gyro_bias = Vector3::from(d.imu_gyro_bias_rad_s);
        }
        self.imu_prev_vel = self.imu_point_velocity();
        let r = self.imu_orientation();
        self.samples = Samples::at_rest();
        self.samples.imu.orientation = r;
        self.samples.imu.specific_force = r.inverse() * self.samples.imu.specific_force + self.accel_bias;
    }

    /// The robot configuration.
    pub fn config(&self) -> &RobotConfig {
        &self.cfg
    }

    /// The kinematic model.
    pub fn model(&self) -> &Arc<RobotModel> {
        &self.model
    }

    /// The simulation settings.
    pub fn sim_config(&self) -> &SimConfig {
        &self.sim
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.sim.physics_dt_s
    }

    /// Physics steps taken since the last reset.
    pub fn physics_steps(&self) -> u64 {
        self.steps
    }

    /// World pose of a link (index into [`RobotModel::links`]).
    pub fn link_pose(&self, link: usize) -> Isometry3<f64> {
        pose_from_rapier(self.world.bodies[self.bodies[link]].position())
    }

    /// World linear velocity of a link's CoM, m/s.
    pub fn link_velocity(&self, link: usize) -> Vector3<f64> {
        vec_from_rapier(self.world.bodies[self.bodies[link]].linvel())
    }

    /// World angular velocity of a link, rad/s.
    pub fn link_angvel(&self, link: usize) -> Vector3<f64> {
        vec_from_rapier(self.world.bodies[self.bodies[link]].angvel())
    }

    /// Set every link's velocity (linear of its CoM and angular, world frame), e.g. to
    /// start from a moving reference state. `linvel` and `angvel` are per link.
    pub fn set_link_velocities(&mut self, linvel: &[Vector3<f64>], angvel: &[Vector3<f64>]) {
        for ((h, v), w) in self.bodies.iter().zip(linvel).zip(angvel) {
            let b = &mut self.world.bodies[*h];
            b.set_linvel(vec_to_rapier(v), true);
            b.set_angvel(vec_to_rapier(w), true);
        }
        self.imu_prev_vel = self.imu_point_velocity();
    }

    /// Distance between a link's colliders and the ball, m (0 when touching); `None`
    /// without a ball or colliders on the link.
    pub fn ball_distance(&self, link: usize) -> Option<f64> {
        let ball = &self.world.bodies[self.ball?];
        let bc = &self.world.colliders[*ball.colliders().first()?];
        self.world.bodies[self.bodies[link]]
            .colliders()
            .iter()
            .filter_map(|&h| {
                let c = &self.world.colliders[h];
                rapier3d::parry::query::distance(c.position(), c.shape(), bc.position(), bc.shape()).ok()
            })
            .map(|d| f64::from(d.distance))
            .reduce(f64::min)
    }

    /// The pairs of links, one of each leg, whose colliders push on each other (a contact
    /// the last step's solver applied an impulse to), as `(left leg link, right leg
    /// link)`: the swing leg striking the support leg.
    pub fn leg_contacts(&self) -> Vec<(usize, usize)> {
        let link_of = |c: ColliderHandle| -> Option<usize> {
            let parent = self.world.colliders.get(c)?.parent()?;
            self.bodies.iter().position(|&b| b == parent)
        };
        let mut out = Vec::new();
        for pair in self.world.narrow_phase.contact_pairs() {
            // Pushing: the solver applied an impulse (speculative contacts within the
            // prediction distance have none).
            if !pair.has_any_active_contact() || pair.total_impulse_magnitude() <= 0.0 {
                continue;
            }
            let (Some(a), Some(b)) = (link_of(pair.collider1), link_of(pair.collider2)) else {
                continue;
            };
            let ga = self.model.links[a].group;
            let gb = self.model.links[b].group;
            match (ga, gb) {
                (BodyGroup::LeftLeg, BodyGroup::RightLeg) => out.push((a, b)),
                (BodyGroup::RightLeg, BodyGroup::LeftLeg) => out.push((b, a)),
                _ => {}
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }

    /// Change [`SimConfig::ball_offset_m`] (where the ball starts) for the next reset.
    pub fn set_ball_offset(&mut self, offset_m: [f64; 3]) {
        self.sim.ball_offset_m = offset_m;
    }

    /// World poses of all links.
    pub fn link_poses(&self) -> Vec<Isometry3<f64>> {
        (0..self.bodies.len()).map(|l| self.link_pose(l)).collect()
    }

    /// Whole-robot centre of mass, m (world).
    pub fn com(&self) -> Point3<f64> {
        self.model.com(&self.link_poses())
    }

    /// Ball pose, if there is a ball.
    pub fn ball_pose(&self) -> Option<Isometry3<f64>> {
        self.ball.map(|b| pose_from_rapier(self.world.bodies[b].position()))
    }

    /// Ball linear velocity, m/s.
    pub fn ball_velocity(&self) -> Option<Vector3<f64>> {
        self.ball.map(|b| vec_from_rapier(self.world.bodies[b].linvel()))
    }

    /// The servo of joint `j` (joint order).
    pub fn servo(&self, j: usize) -> &Servo {
        &self.servos[j]
    }

    /// Mutable servo of joint `j` (joint order), e.g. to change its torque limit.
    pub fn servo_mut(&mut self, j: usize) -> &mut Servo {
        &mut self.servos[j]
    }

    /// True state of joint `j` (joint order).
    pub fn joint_state(&self, j: usize) -> JointState {
        let spec = &self.model.joints[self.model.by_order[j]];
        let p = &self.world.bodies[self.bodies[spec.parent]];
        let c = &self.world.bodies[self.bodies[spec.child]];
        let r_parent = rot_from_rapier(*p.rotation()) * spec.origin.rotation;
        let r_child = rot_from_rapier(*c.rotation());
        let rel = r_parent.inverse() * r_child;
        let axis = spec.axis.into_inner();
        let v = rel.quaternion().imag();
        let mut angle = 2.0 * v.dot(&axis).atan2(rel.quaternion().w);
        if angle > std::f64::consts::PI {
            angle -= std::f64::consts::TAU;
        } else if angle < -std::f64::consts::PI {
            angle += std::f64::consts::TAU;
        }
        let w_axis = r_child * axis;
        let velocity = (vec_from_rapier(c.angvel()) - vec_from_rapier(p.angvel())).dot(&w_axis);
        JointState {
            angle,
            velocity,
            torque: self.last_torque[j],
        }
    }

    fn imu_point_velocity(&self) -> Vector3<f64> {
        let (link, mount) = &self.model.imu;
        let b = &self.world.bodies[self.bodies[*link]];
        let p = pose_from_rapier(b.position()) * Point3::from(mount.translation.vector);
        vec_from_rapier(b.velocity_at_point(vec_to_rapier(&p.coords)))
    }

    /// Advance the physics by one step of [`SimConfig::physics_dt_s`].
    pub fn step(&mut self) -> Result<(), SimError> {
        let dt = self.sim.physics_dt_s;
        for j in 0..JOINT_COUNT {
            let angle = self.joint_state(j).angle;
            let cmd = self.servos[j].command(angle, dt);
            let data = self.joint_data_mut(j);
            data.set_motor_velocity(JointAxis::AngX, cmd.target_vel as f32, cmd.damping as f32);
            data.set_motor_max_force(JointAxis::AngX, cmd.max_torque as f32);
        }
        self.apply_rolling_resistance(dt);
        if let Some(p) = self.sim.push {
            if self.steps == (p.t_s / dt).round() as u64 {
                if let Some(torso) = self.model.link_index("torso") {
                    let j = Vector3::new(p.direction_rad.cos(), p.direction_rad.sin(), 0.0) * p.impulse_n_s;
                    self.apply_impulse(torso, j);
                }
            }
        }
        self.world.step();
        self.steps += 1;

        // Motor torques from the solver's impulses. rapier writes back the motor impulse
        // of the last of its `num_solver_iterations` substeps (each dt / n long), applied
        // to the first body: the torque on the child is minus that, times n / dt.
        let substeps = self.world.integration_parameters.num_solver_iterations as f64;
        for j in 0..JOINT_COUNT {
            let impulse = self.joint_data(j).motors[JointAxis::AngX as usize].impulse;
            self.last_torque[j] = -f64::from(impulse) * substeps / dt;
            self.acc.torque[j] += self.last_torque[j];
        }
        // IMU: finite-differenced acceleration of the sensor point over this step.
        let v = self.imu_point_velocity();
        let accel = (v - self.imu_prev_vel) / dt;
        self.imu_prev_vel = v;
        self.acc.steps += 1;
        let now = self.now_ns();
        if now >= sample_due_ns(self.samples.imu_count, self.cfg.imu.rate_hz) {
            self.sample_imu(accel);
        }
        if now >= sample_due_ns(self.samples.foot_count, FOOT_BOARD_RATE_HZ) {
            self.sample_feet(dt);
        }

        let root = self.world.bodies[self.bodies[0]].position();
        if !(root.translation.is_finite() && root.rotation.is_finite()) {
            return Err(SimError::Diverged {
                time_s: self.time_s(),
                what: "pelvis pose".into(),
            });
        }
        Ok(())
    }

    /// The pitch's rolling resistance on the ball ([`BallModel`]): while the ball touches
    /// the ground (the narrow phase's contact of the last step), an impulse of
    /// `c_rr m g dt` against its horizontal velocity, faded out below
    /// [`ROLLING_RESISTANCE_FADE_M_S`]. Nothing in the air.
    fn apply_rolling_resistance(&mut self, dt: f64) {
        let Some(b) = self.ball else { return };
        let touching = self
            .world
            .narrow_phase
            .contact_pair(self.ground, self.ball_collider)
            .is_some_and(|p| p.has_any_active_contact());
        if !touching {
            return;
        }
        let body = &mut self.world.bodies[b];
        let v = vec_from_rapier(body.linvel());
        let horizontal = Vector3::new(v.x, v.y, 0.0);
        let speed = horizontal.norm();
        // At rest (or a non-finite speed, which the divergence check reports): no force.
        if speed == 0.0 || !speed.is_finite() {
            return;
        }
        let fade = (speed / ROLLING_RESISTANCE_FADE_M_S).min(1.0);
        let impulse = -horizontal / speed * (self.rolling_resistance_n * fade * dt);
        body.apply_impulse(vec_to_rapier(&impulse), true);
    }

    /// Put the ball at `position` (world, m) with linear velocity `linvel` (m/s) and
    /// angular velocity `angvel` (rad/s), e.g. to roll or throw it in a test. No-op
    /// without a ball.
    pub fn set_ball_state(&mut self, position: Vector3<f64>, linvel: Vector3<f64>, angvel: Vector3<f64>) {
        if let Some(b) = self.ball {
            let body = &mut self.world.bodies[b];
            body.set_translation(vec_to_rapier(&position), true);
            body.set_linvel(vec_to_rapier(&linvel), true);
            body.set_angvel(vec_to_rapier(&angvel), true);
        }
    }

    /// The mass rapier gives link `l`'s body, kg (the model's, times this episode's draw;
    /// rapier computes it in the first physics step, 0 before).
    pub fn link_mass_kg(&self, l: usize) -> f64 {
        f64::from(self.world.bodies[self.bodies[l]].mass())
    }

    /// The ball's mass in the world, kg (`None` without a ball; 0 before the first step).
    pub fn ball_mass_kg(&self) -> Option<f64> {
        self.ball.map(|b| f64::from(self.world.bodies[b].mass()))
    }

    /// Ball angular velocity, rad/s (world).
    pub fn ball_angvel(&self) -> Option<Vector3<f64>> {
        self.ball.map(|b| vec_from_rapier(self.world.bodies[b].angvel()))
    }

    /// Whether actions are applied one call late: this episode's draw when randomised,
    /// else [`SimConfig::command_latency`].
    pub fn command_latency(&self) -> bool {
        self.sim
            .randomization
            .as_ref()
            .map_or(self.sim.command_latency, |d| d.command_latency)
    }

    /// Change [`SimConfig::randomization`] (this episode's world) for the next reset.
    pub fn set_randomization(&mut self, draw: Option<Randomization>) {
        self.sim.randomization = draw;
    }

    fn joint_data_mut(&mut self, j: usize) -> &mut GenericJoint {
        match self.joints[self.model.by_order[j]] {
            JointHandle::Impulse(h) => &mut self.world.impulse_joints.get_mut(h, false).expect("joint exists").data,
            JointHandle::Multibody(h) => {
                let (mb, link) = self.world.multibody_joints.get_mut(h).expect("joint exists");
                &mut mb.link_mut(link).expect("link exists").joint.data
            }
        }
    }

    fn joint_data(&self, j: usize) -> &GenericJoint {
        match self.joints[self.model.by_order[j]] {
            JointHandle::Impulse(h) => &self.world.impulse_joints.get(h).expect("joint exists").data,
            JointHandle::Multibody(h) => {
                let (mb, link) = self.world.multibody_joints.get(h).expect("joint exists");
                &mb.link(link).expect("link exists").joint.data
            }
        }
    }

    /// Apply an angular impulse (N m s, world frame) to a link, e.g. to push a joint
    /// against its mechanical stop or to disturb the robot.
    pub fn apply_torque_impulse(&mut self, link: usize, impulse: Vector3<f64>) {
        self.world.bodies[self.bodies[link]].apply_torque_impulse(vec_to_rapier(&impulse), true);
    }

    /// Apply a linear impulse (N s, world frame) at a link's centre of mass.
    pub fn apply_impulse(&mut self, link: usize, impulse: Vector3<f64>) {
        self.world.bodies[self.bodies[link]].apply_impulse(vec_to_rapier(&impulse), true);
    }

    /// Take an IMU sample: `accel` is the sensor point's acceleration over the last
    /// physics step (world), the rest is read now. Noise and bias with the sample.
    fn sample_imu(&mut self, accel: Vector3<f64>) {
        let mut noise = self.sim.imu_noise;
        if let Some(d) = &self.sim.randomization {
            noise.accel_std_m_s2 *= d.imu_noise_scale;
            noise.gyro_std_rad_s *= d.imu_noise_scale;
            noise.orientation_std_rad *= d.imu_noise_scale;
        }
        let r = self.imu_orientation();
        let f_world = accel + Vector3::new(0.0, 0.0, GRAVITY);
        let (link, _) = self.model.imu;
        let w_world = vec_from_rapier(self.world.bodies[self.bodies[link]].angvel());
        let (na, ng) = Normal3(&mut self.rng).pair();
        let no = Normal3(&mut self.rng).one();
        self.samples.imu = ImuSample {
            specific_force: r.inverse() * f_world + self.accel_bias + na * noise.accel_std_m_s2,
            angular_rate: r.inverse() * w_world + self.gyro_bias + ng * noise.gyro_std_rad_s,
            orientation: r * UnitQuaternion::from_scaled_axis(no * noise.orientation_std_rad),
        };
        self.samples.imu_count += 1;
        self.samples.imu_step = self.steps;
    }

    /// Take a foot-board sample (both boards): each pad's normal force over the last
    /// physics step of length `dt`, with noise, never below 0.
    fn sample_feet(&mut self, dt: f64) {
        for side in 0..2 {
            for s in 0..FOOT_SENSOR_COUNT {
                let impulse: f32 = self
                    .world
                    .narrow_phase
                    .contact_pairs_with(self.pads[side][s])
                    .map(|pair| pair.total_impulse_magnitude())
                    .sum();
                let force = f64::from(impulse) / dt;
                let noisy: f64 = force + self.sim.foot_noise_std_n * self.rng.sample::<f64, _>(StandardNormal);
                self.samples.pads[side][s] = noisy.max(0.0);
            }
        }
        self.samples.foot_count += 1;
        self.samples.foot_step = self.steps;
    }

    /// The physics step (since the reset) of the IMU's and the foot boards' latest
    /// samples, and how many each has taken.
    pub fn sample_steps(&self) -> ([u64; 2], [u64; 2]) {
        (
            [self.samples.imu_step, self.samples.foot_step],
            [self.samples.imu_count, self.samples.foot_count],
        )
    }

    /// Fault injection: joint `j`'s readings are stale from the next read on (a servo that
    /// stopped answering); `None` heals it.
    pub fn set_stale_joint(&mut self, j: Option<usize>) {
        self.stale_joint = j;
    }

    /// Measured IMU orientation without noise: world from sensor.
    pub fn imu_orientation(&self) -> UnitQuaternion<f64> {
        let (link, mount) = &self.model.imu;
        self.link_pose(*link).rotation * mount.rotation
    }
}

impl Samples {
    /// Before a device's first sample: at rest (1 g up in world axes, no pad force); the
    /// caller turns it into the IMU's axes.
    fn at_rest() -> Self {
        Samples {
            imu: ImuSample {
                specific_force: Vector3::new(0.0, 0.0, GRAVITY),
                angular_rate: Vector3::zeros(),
                orientation: UnitQuaternion::identity(),
            },
            pads: [[0.0; FOOT_SENSOR_COUNT]; 2],
            imu_count: 0,
            foot_count: 0,
            imu_step: 0,
            foot_step: 0,
        }
    }
}

/// The right ankle (the origin of joint RightAnkleRoll) with the robot standing in its
/// neutral pose ([`RobotModel::standing_root`]), world, m: the origin of the contract's
/// ball offset.
pub fn right_ankle_standing(model: &RobotModel, cfg: &RobotConfig) -> Vector3<f64> {
    let q = cfg.neutral_pose();
    let poses = model.forward_kinematics(&model.standing_root(&q), &q);
    model
        .joints
        .iter()
        .find(|j| j.name == "RightAnkleRoll")
        .map(|j| poses[j.child].translation.vector)
        .unwrap_or_else(Vector3::zeros)
}

/// The contract's ball offset of a ball resting on the ground at world `(x, y)` (e.g.
/// where a reference motion has it), m.
pub fn ball_offset_at(model: &RobotModel, cfg: &RobotConfig, [x, y]: [f64; 2]) -> [f64; 3] {
    let a = right_ankle_standing(model, cfg);
    [x - a.x, y - a.y, BALL_RADIUS_M - a.z]
}

/// The ball centre, world, m, of the contract's ball offset `offset` (from the right ankle
/// standing in the neutral pose): the inverse of [`ball_offset_at`].
pub fn ball_at_offset(model: &RobotModel, cfg: &RobotConfig, offset: [f64; 3]) -> Vector3<f64> {
    right_ankle_standing(model, cfg) + Vector3::from(offset)
}

/// The servos of `cfg` for the settings `sim`: stall torque times
/// [`SimConfig::torque_scale`], and this episode's draw of stall torque, no-load speed and
/// gain scales when randomised.
fn make_servos(cfg: &RobotConfig, sim: &SimConfig) -> Vec<Servo> {
    cfg.joints
        .iter()
        .enumerate()
        .map(|(j, jc)| {
            let mut s = Servo::new(jc);
            s.torque_scale = sim.torque_scale;
            s.d_reading = sim.d_reading;
            if let Some(d) = &sim.randomization {
                s.torque_scale *= d.stall_torque_scale[j];
                s.speed_scale = d.no_load_speed_scale[j];
                s.gain_scale = d.gain_scale[j];
            }
            s
        })
        .collect()
}

/// Draws standard-normal 3-vectors.
struct Normal3<'a>(&'a mut Pcg64Mcg);

impl Normal3<'_> {
    fn one(&mut self) -> Vector3<f64> {
        Vector3::new(
            self.0.sample(StandardNormal),
            self.0.sample(StandardNormal),
            self.0.sample(StandardNormal),
        )
    }

    fn pair(mut self) -> (Vector3<f64>, Vector3<f64>) {
        (self.one(), self.one())
    }
}

impl Robot for SimRobot {
    type Error = SimError;

    /// The root link's (link 0) and the ball's world poses and the ball's velocity.
    fn sim_truth(&self) -> Option<SimTruth> {
        let pose = |p: &Isometry3<f64>| {
            let (t, q) = (p.translation.vector, p.rotation);
            [t.x, t.y, t.z, q.w, q.i, q.j, q.k].map(|v| v as f32)
        };
        Some(SimTruth {
            root: pose(&self.link_pose(0)),
            ball: self.ball_pose().as_ref().map(pose),
            ball_velocity_m_s: self
                .ball_velocity()
                .map_or([0.0; 3], |v| [v.x, v.y, v.z].map(|c| c as f32)),
            ball_radius_m: if self.ball.is_some() { BALL_RADIUS_M as f32 } else { 0.0 },
        })
    }

    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), SimError> {
        frame.timestamp_ns = self.now_ns();
        let n = f64::from(self.acc.steps.max(1));
        for j in 0..JOINT_COUNT {
            let st = self.joint_state(j);
            let servo = &self.servos[j];
            frame.joints.position_rad[j] = servo.encoder_rad(st.angle) as f32;
            // Present speed register resolution: MX-64 0.114 rpm, AX-12 0.111 rpm.
            let unit = match servo.joint().servo {
                marta_config::servo::ServoModel::Mx64 => 0.114,
                marta_config::servo::ServoModel::Ax12 => 0.111,
            } * std::f64::consts::TAU
                / 60.0;
            frame.joints.velocity_rad_s[j] = ((st.velocity / unit).round() * unit) as f32;
            frame.joints.load_nm[j] = if self.acc.steps > 0 {
                (self.acc.torque[j] / n) as f32
            } else {
                st.torque as f32
            };
            frame.joints.torque_on[j] = servo.torque_on;
            frame.joints.status[j] = DeviceStatus {
                stale: self.stale_joint == Some(j),
                ..DeviceStatus::default()
            };
        }

        // IMU and feet: each device's latest sample.
        let ImuSample {
            specific_force: f,
            angular_rate: w,
            orientation: q,
        } = self.samples.imu;
        frame.imu.specific_force_m_s2 = [f.x as f32, f.y as f32, f.z as f32];
        frame.imu.angular_rate_rad_s = [w.x as f32, w.y as f32, w.z as f32];
        frame.imu.orientation_wxyz = [q.w as f32, q.i as f32, q.j as f32, q.k as f32];
        frame.imu.status = DeviceStatus::default();
        for side in 0..2 {
            for s in 0..FOOT_SENSOR_COUNT {
                frame.feet[side].force_n[s] = self.samples.pads[side][s] as f32;
            }
            frame.feet[side].status = DeviceStatus::default();
        }
        self.acc = Accumulators::default();
        Ok(())
    }

    fn write(&mut self, targets: &JointTargets) -> Result<(), SimError> {
        let apply = if self.command_latency() {
            self.pending.replace(*targets)
        } else {
            Some(*targets)
        };
        if let Some(t) = apply {
            for (s, &g) in self.servos.iter_mut().zip(&t.position_rad) {
                s.set_goal_rad(f64::from(g));
            }
        }
        Ok(())
    }

    fn enable(&mut self, on: bool) -> Result<(), SimError> {
        for s in &mut self.servos {
            s.torque_on = on;
        }
        Ok(())
    }

    /// Applied at once (a register write takes effect on the servo's next tick; the
    /// goals' optional one-cycle latency models the loop's write order, not the servo).
    fn write_gains(&mut self, gains: &marta_runtime::gains::PositionGains) -> Result<(), SimError> {
        // All or nothing: check every value before changing any servo.
        for (j, s) in self.servos.iter().enumerate().filter(|(_, s)| s.p_gain().is_some()) {
            if let Some(bad) = marta_runtime::gains::mx_gain_problem(gains.p[j], gains.d[j]) {
                return Err(SimError::InvalidGain {
                    joint: s.joint().name.clone(),
                    gain: bad.gain,
                    value: bad.value,
                    why: bad.why,
                });
            }
        }
        for (j, s) in self.servos.iter_mut().enumerate() {
            // false for a compliance servo (AX-12): skipped.
            s.set_p_gain(gains.p[j]);
            s.set_d_gain(gains.d[j]);
        }
        Ok(())
    }

    fn now_ns(&self) -> u64 {
        self.steps * self.dt_ns
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) -> Result<(), SimError> {
        // Step while the step's midpoint is before the deadline (periods that are not
        // a multiple of the physics step round to the nearest step).
        while self.now_ns() + self.dt_ns / 2 < deadline_ns {
            self.step()?;
        }
        if self.sim.real_time {
            // Anchor the wall clock at the first sleep, so set-up time does not make the
            // first cycles rush to catch up.
            let start = *self
                .wall_anchor
                .get_or_insert_with(|| Instant::now() - Duration::from_nanos(self.steps * self.dt_ns));
            let wall = start + Duration::from_nanos(deadline_ns);
            let now = Instant::now();
            if wall > now {
                std::thread::sleep(wall - now);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use marta_runtime::boundary::{FaultKind, RobotError};
    use marta_runtime::gains::PositionGains;

    /// Regression (issue 11, item 4): the IMU's specific force and the pad forces were
    /// means over the control period, while the UM7 and foot-board drivers deliver each
    /// device's latest sample. A robot read every 40 ms must see exactly what a robot read
    /// at every physics step sees at that instant (the held latest samples), and the held
    /// values may change only at the devices' sample instants (150 Hz, 200 Hz).
    #[test]
    fn sensors_are_each_devices_latest_sample_at_its_rate_not_a_period_mean() {
        let cfg = Arc::new(marta_config::load(marta_config::default_config_path()).unwrap());
        // Torque off: the robot slumps, so the accelerations and pad forces change fast.
        let mut slow = SimRobot::new(cfg.clone(), SimConfig::noiseless()).unwrap();
        let mut fast = SimRobot::new(cfg.clone(), SimConfig::noiseless()).unwrap();
        let (mut fs, mut ff) = (SensorFrame::default(), SensorFrame::default());
        let period_ns = 40_000_000;
        let mut changes = [0usize; 2];
        let (mut last_imu, mut last_feet) = (None, None);
        let mut compared = 0;
        for step in 1..=400u64 {
            fast.sleep_until_ns(step * 1_000_000).unwrap();
            fast.read(&mut ff).unwrap();
            let imu = ff.imu.specific_force_m_s2;
            let feet = ff.feet.map(|f| f.force_n);
            changes[0] += usize::from(last_imu.is_some_and(|l| l != imu));
            changes[1] += usize::from(last_feet.is_some_and(|l| l != feet));
            (last_imu, last_feet) = (Some(imu), Some(feet));
            if (step * 1_000_000) % period_ns == 0 {
                slow.sleep_until_ns(step * 1_000_000).unwrap();
                slow.read(&mut fs).unwrap();
                assert_eq!(
                    fs.imu.specific_force_m_s2, imu,
                    "IMU at {step} ms: a period mean, not the latest sample"
                );
                assert_eq!(
                    fs.imu.angular_rate_rad_s, ff.imu.angular_rate_rad_s,
                    "gyro at {step} ms"
                );
                assert_eq!(
                    fs.imu.orientation_wxyz, ff.imu.orientation_wxyz,
                    "orientation at {step} ms"
                );
                assert_eq!(fs.feet.map(|f| f.force_n), feet, "pads at {step} ms: a period mean");
                compared += 1;
            }
        }
        assert_eq!(compared, 10);
        // 0.4 s: the UM7 samples at 0, 6.7, ..., 400 ms (150 Hz), the boards every 5 ms; a held
        // value changes at most at each sample (a mean of one step changed every step).
        let (_, counts) = fast.sample_steps();
        assert_eq!(counts, [61, 81], "samples taken (the first at the first step)");
        assert!(
            changes[0] <= 60 && changes[0] >= 40,
            "IMU changed {} times in 0.4 s",
            changes[0]
        );
        assert!(changes[1] <= 80, "pads changed {} times in 0.4 s", changes[1]);
    }

    #[test]
    fn a_p_gain_write_stiffens_the_servos_and_a_bad_one_changes_nothing() {
        let cfg = Arc::new(marta_config::load(marta_config::default_config_path()).unwrap());
        let mut r = SimRobot::new(cfg.clone(), SimConfig::noiseless()).unwrap();
        // The left arm held forward, near horizontal: gravity loads the shoulder.
        let shoulder = cfg.joint_index("LeftShoulderPitch").unwrap();
        let mut goal = JointTargets::from_pose(&cfg.neutral_pose());
        goal.position_rad[shoulder] = 80f32.to_radians();
        // Twice: the first may be held for the configured command latency.
        r.write(&goal).unwrap();
        r.write(&goal).unwrap();
        r.enable(true).unwrap();
        let sag = |r: &SimRobot| (r.joint_state(shoulder).angle - r.servo(shoulder).goal_rad()).abs();
        r.sleep_until_ns(1_500_000_000).unwrap();
        let soft = sag(&r);
        let mut p = PositionGains::configured(&cfg);
        assert_eq!(p.p[shoulder], 32);
        p.p[shoulder] = 254;
        r.write_gains(&p).unwrap();
        r.sleep_until_ns(2_500_000_000).unwrap();
        let stiff = sag(&r);
        eprintln!(
            "left shoulder held at 80 deg: sags {:.3} deg at P = 32, {:.3} deg at P = 254",
            soft.to_degrees(),
            stiff.to_degrees()
        );
        assert!(
            stiff < 0.3 * soft,
            "the shoulder sags {:.3} deg at P = 254, {:.3} deg at P = 32",
            stiff.to_degrees(),
            soft.to_degrees()
        );
        let knee = cfg.joint_index("LeftKneePitch").unwrap();
        let neck = cfg.joint_index("NeckYaw").unwrap();
        assert_eq!(r.servo(shoulder).p_gain(), Some(254));
        // An AX-12 entry is skipped (no P or D gain).
        p.p[neck] = 99;
        p.d[neck] = 99;
        r.write_gains(&p).unwrap();
        assert_eq!((r.servo(neck).p_gain(), r.servo(neck).d_gain()), (None, None));
        // D reaches the servo with P.
        p.d[knee] = 128;
        r.write_gains(&p).unwrap();
        assert_eq!(r.servo(knee).d_gain(), Some(128));
        // D 255 on an MX-64: refused by name.
        p.d[knee] = 255;
        let e = r.write_gains(&p).unwrap_err();
        assert!(
            e.to_string().contains("LeftKneePitch") && e.to_string().contains("D gain 255"),
            "{e}"
        );
        p.d[knee] = 0;
        // 0 on an MX-64: refused by name, nothing changed (not even the valid entries).
        p.p[knee] = 0;
        p.p[0] = 100;
        let e = r.write_gains(&p).unwrap_err();
        assert!(
            e.to_string().contains("LeftKneePitch") && e.to_string().contains("P gain 0"),
            "{e}"
        );
        assert_eq!(e.kind(), FaultKind::Config);
        assert_eq!((r.servo(knee).p_gain(), r.servo(0).p_gain()), (Some(64), Some(64)));
    }
}
