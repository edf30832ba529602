//! The kick-imitation reward (thesis 4.6.1.4, Eq. 25-45) and the four experiment presets
//! of thesis 5.3 (EXP-01 ... EXP-04).
//!
//! Each term is `exp(-S * error)`, so it is 1 when the robot is at the reference and falls
//! as the error grows; the total is the weighted sum `sum_i W_i R_i`. The function
//! [`reward`] is pure: it compares two [`BodyState`]s (the robot's and the reference's)
//! and a [`GoalState`], so the terms can be tested without physics.
//!
//! Where the thesis is silent the choice is stated here:
//! * Joint groups (Procedure-1 pose and velocity): `Root` = the waist (`HipYaw`,
//!   `HipPitch`, `HipRoll`, thesis 4.6.1.3 "the hip's spherical joint as three revolute
//!   joints"); `UpperLeg` = `*PelvisPitch`; `LegYawRoll` = `*LegYaw`, `*PelvisRoll`
//!   (zero in EXP-01/02, "Leg Yaw, Leg Roll ... set to zero"); `Knee`; `Shoulder` =
//!   `*ShoulderPitch`, `*ShoulderRoll`; `Elbow`; the thesis's `Goal: 0.2` joint weight is
//!   given to the kicking (right) foot's `AnklePitch`, `AnkleRoll`, `FingersPitch`; the
//!   support foot, neck and head are 0. The chest (torso link) orientation is its own
//!   pose term with the `Chest` weight ("Also, the Chest orientation is evaluated").
//! * Key points (Procedure-2): `Root` = pelvis, `Chest`, `UpperLeg` = hips, knees,
//!   shoulders, elbows with the same weights, `Goal` = the right toe; ankles, left toe and
//!   wrists are 0 (the ankles have the end-effector term).
//! * "Unlimited torque" (EXP-02..04, CoppeliaSim's maximum) is 10x the stall torque here.
//! * The goal error is the squared distance from the right toe key point to the ball's
//!   start centre; after the ball has moved (a hit) the goal term is 1 to the episode end.
//! * Not in the thesis, off in every preset: [`RewardSpec::ball_goal_m`] adds to the goal
//!   term after the hit the ball's travel over that distance (at most 1), so that the
//!   reward pays how far the ball goes, each step the robot is still up after the kick.

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::motion::keypoints::{Keypoint, KeypointFrame, KEYPOINT_COUNT};

/// Number of reward terms.
pub const TERM_COUNT: usize = 6;

/// Names of the terms, in the order of [`RewardTerms::values`] (and of `info`).
pub const TERM_NAMES: [&str; TERM_COUNT] = ["pose", "root", "vel", "ee", "com", "goal"];

/// Which quantity the pose and velocity terms compare (thesis 4.5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compare {
    /// Procedure-1: joint angles (and angular velocities).
    Angles,
    /// Procedure-2: key-point positions (and linear velocities).
    Positions,
}

/// A named experiment of thesis 5.3.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// Imitating angles, real torque, 40 ms.
    Exp01,
    /// Imitating angles, unlimited torque, 40 ms.
    Exp02,
    /// Imitating positions, unlimited torque, 100 ms, neck/head/chest/root out of the pose.
    Exp03,
    /// Imitating positions, unlimited torque, 50 ms, neck/head out of the pose.
    Exp04,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 4] = [Preset::Exp01, Preset::Exp02, Preset::Exp03, Preset::Exp04];

    /// The thesis's name, `EXP-01` ...
    pub fn name(self) -> &'static str {
        match self {
            Preset::Exp01 => "EXP-01",
            Preset::Exp02 => "EXP-02",
            Preset::Exp03 => "EXP-03",
            Preset::Exp04 => "EXP-04",
        }
    }

    /// Parse `EXP-01`, `exp01`, `EXP_01`, `1` ...
    pub fn parse(s: &str) -> Option<Preset> {
        let digits: String = s.chars().filter(|c| c.is_ascii_digit()).collect();
        let rest: String = s
            .chars()
            .filter(|c| !c.is_ascii_digit() && *c != '-' && *c != '_')
            .collect();
        if !(rest.is_empty() || rest.eq_ignore_ascii_case("exp")) {
            return None;
        }
        match digits.parse::<u32>().ok()? {
            1 => Some(Preset::Exp01),
            2 => Some(Preset::Exp02),
            3 => Some(Preset::Exp03),
            4 => Some(Preset::Exp04),
            _ => None,
        }
    }

    /// The preset's reward, control period and torque.
    pub fn spec(self, cfg: &RobotConfig) -> RewardSpec {
        // Thesis 5.3.1, identical in 5.3.2-5.3.4 except where stated.
        let weights = TermWeights {
            pose: 0.5,
            root: 0.2,
            vel: 0.05,
            ee: 0.15,
            com: 0.1,
            goal: 0.3,
        };
        let scales = TermWeights {
            pose: 2.0,
            root: 5.0,
            vel: 0.1,
            ee: 40.0,
            com: 10.0,
            goal: 4.0,
        };
        let g = GroupWeights {
            root: 0.1,
            chest: 0.1,
            shoulder: 0.04,
            elbow: 0.04,
            upper_leg: 0.2,
            knee: 0.1,
            goal: 0.2,
            leg_yaw_roll: 0.0,
            neck_head: 0.0,
        };
        let (compare, period, torque_scale, g) = match self {
            Preset::Exp01 => (Compare::Angles, 0.040, 1.0, g),
            Preset::Exp02 => (Compare::Angles, 0.040, UNLIMITED_TORQUE_SCALE, g),
            Preset::Exp03 => (
                Compare::Positions,
                0.100,
                UNLIMITED_TORQUE_SCALE,
                GroupWeights {
                    root: 0.0,
                    chest: 0.0,
                    ..g
                },
            ),
            Preset::Exp04 => (Compare::Positions, 0.050, UNLIMITED_TORQUE_SCALE, g),
        };
        RewardSpec {
            preset: self,
            compare,
            control_period_s: period,
            torque_scale,
            weights,
            scales,
            joint_weights: std::array::from_fn(|j| g.of_joint(&cfg.joints[j].name)),
            chest_weight: g.chest,
            point_weights: std::array::from_fn(|i| g.of_point(Keypoint::ALL[i])),
            ball_goal_m: None,
        }
    }
}

/// "Unlimited" motor torque (EXP-02..04) as a multiple of the stall torque.
pub const UNLIMITED_TORQUE_SCALE: f64 = 10.0;

/// One value per term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TermWeights {
    /// Pose.
    pub pose: f64,
    /// Root.
    pub root: f64,
    /// Pose velocity.
    pub vel: f64,
    /// End effector (ankles).
    pub ee: f64,
    /// CoM velocity.
    pub com: f64,
    /// Goal.
    pub goal: f64,
}

impl TermWeights {
    /// In [`TERM_NAMES`] order.
    pub fn values(&self) -> [f64; TERM_COUNT] {
        [self.pose, self.root, self.vel, self.ee, self.com, self.goal]
    }
}

/// The thesis's `J_wn` weights by body group.
#[derive(Debug, Clone, Copy, PartialEq)]
struct GroupWeights {
    root: f64,
    chest: f64,
    shoulder: f64,
    elbow: f64,
    upper_leg: f64,
    knee: f64,
    goal: f64,
    leg_yaw_roll: f64,
    neck_head: f64,
}

impl GroupWeights {
    fn of_joint(&self, name: &str) -> f64 {
        let kicking = name.starts_with("Right");
        let suffix = name.trim_start_matches("Left").trim_start_matches("Right");
        match suffix {
            "HipYaw" | "HipPitch" | "HipRoll" => self.root,
            "LegYaw" | "PelvisRoll" => self.leg_yaw_roll,
            "PelvisPitch" => self.upper_leg,
            "KneePitch" => self.knee,
            "AnklePitch" | "AnkleRoll" | "FingersPitch" if kicking => self.goal,
            "ShoulderPitch" | "ShoulderRoll" => self.shoulder,
            "ElbowPitch" => self.elbow,
            "NeckYaw" | "HeadPitch" => self.neck_head,
            _ => 0.0,
        }
    }

    fn of_point(&self, k: Keypoint) -> f64 {
        use Keypoint::*;
        match k {
            Pelvis => self.root,
            Chest => self.chest,
            LeftHip | RightHip => self.upper_leg,
            LeftKnee | RightKnee => self.knee,
            LeftShoulder | RightShoulder => self.shoulder,
            LeftElbow | RightElbow => self.elbow,
            RightToe => self.goal,
            Neck | Head => self.neck_head,
            LeftAnkle | RightAnkle | LeftToe | LeftWrist | RightWrist => 0.0,
        }
    }
}

/// Everything the reward needs of one preset.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardSpec {
    /// The preset it came from.
    pub preset: Preset,
    /// Angles (Procedure-1) or positions (Procedure-2).
    pub compare: Compare,
    /// The experiment's control period, s.
    pub control_period_s: f64,
    /// Multiplies every servo's stall torque.
    pub torque_scale: f64,
    /// `W` of Eq. 25-30.
    pub weights: TermWeights,
    /// `S` of Eq. 35-45.
    pub scales: TermWeights,
    /// `J_wn` per joint (joint order), Procedure-1.
    pub joint_weights: [f64; JOINT_COUNT],
    /// Weight of the chest orientation error, Procedure-1.
    pub chest_weight: f64,
    /// `J_wn` per key point, Procedure-2.
    pub point_weights: [f64; KEYPOINT_COUNT],
    /// `None` (every preset): the thesis's goal term, 1 after the hit. `Some(d)`: after the
    /// hit the goal term is `1 + min(travel / d, 1)`, the ball's horizontal travel from its
    /// start over `d` m, so the term keeps rising until the ball has gone `d` (it never
    /// falls below the thesis's 1, so touching the ball is never worse than not).
    pub ball_goal_m: Option<f64>,
}

/// The kinematic state the reward compares, for the robot or for the reference.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyState {
    /// Joint angles, rad (joint order).
    pub q: [f64; JOINT_COUNT],
    /// Joint velocities, rad/s.
    pub qd: [f64; JOINT_COUNT],
    /// Pelvis pose (world).
    pub root: Isometry3<f64>,
    /// Pelvis linear velocity, m/s.
    pub root_linvel: Vector3<f64>,
    /// Pelvis angular velocity, rad/s.
    pub root_angvel: Vector3<f64>,
    /// Chest (torso link) orientation, world.
    pub chest: UnitQuaternion<f64>,
    /// Key points (world), for Procedure-2's pose and the end-effector term.
    pub points: KeypointFrame,
    /// Key-point linear velocities, m/s.
    pub point_vels: [Vector3<f64>; KEYPOINT_COUNT],
    /// Centre-of-mass velocity, m/s.
    pub com_vel: Vector3<f64>,
}

/// The task's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalState {
    /// The ball's centre at the episode start (world).
    pub ball_start: nalgebra::Point3<f64>,
    /// The ball has been hit (moved) in this episode.
    pub hit: bool,
    /// The ball's horizontal distance from its start, m.
    pub ball_travel_m: f64,
}

/// One step's reward, per term.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RewardTerms {
    /// `R_Pose`.
    pub pose: f64,
    /// `R_Root`.
    pub root: f64,
    /// `R_Vel`.
    pub vel: f64,
    /// `R_EE`.
    pub ee: f64,
    /// `R_CoM`.
    pub com: f64,
    /// `R_Goal`.
    pub goal: f64,
    /// `sum W_i R_i`.
    pub total: f64,
}

impl RewardTerms {
    /// The six terms in [`TERM_NAMES`] order.
    pub fn values(&self) -> [f64; TERM_COUNT] {
        [self.pose, self.root, self.vel, self.ee, self.com, self.goal]
    }
}

/// Squared rotation angle between two orientations (the thesis's `q1 (-) q2`).
fn angle2(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).powi(2)
}

/// The reward of the robot's state against the reference's (thesis Eq. 25-45).
pub fn reward(spec: &RewardSpec, robot: &BodyState, reference: &BodyState, goal: &GoalState) -> RewardTerms {
    let s = &spec.scales;
    let (pose_err, vel_err) = match spec.compare {
        Compare::Angles => {
            let mut pe = spec.chest_weight * angle2(&reference.chest, &robot.chest);
            let mut ve = 0.0;
            for j in 0..JOINT_COUNT {
                let w = spec.joint_weights[j];
                pe += w * (reference.q[j] - robot.q[j]).powi(2);
                ve += w * (reference.qd[j] - robot.qd[j]).powi(2);
            }
            (pe, ve)
        }
        Compare::Positions => {
            let mut pe = 0.0;
            let mut ve = 0.0;
            for i in 0..KEYPOINT_COUNT {
                let w = spec.point_weights[i];
                pe += w * (reference.points[i] - robot.points[i]).norm_squared();
                ve += w * (reference.point_vels[i] - robot.point_vels[i]).norm_squared();
            }
            (pe, ve)
        }
    };
    // Eq. 31-34.
    let root_err = 0.1 * angle2(&reference.root.rotation, &robot.root.rotation)
        + 0.01 * (reference.root_angvel - robot.root_angvel).norm_squared()
        + 0.001 * (reference.root_linvel - robot.root_linvel).norm_squared()
        + (reference.root.translation.vector - robot.root.translation.vector).norm_squared();
    // Eq. 40: both ankles.
    let ee_err: f64 = [Keypoint::LeftAnkle, Keypoint::RightAnkle]
        .iter()
        .map(|k| (reference.points[k.index()] - robot.points[k.index()]).norm_squared())
        .sum();
    // Eq. 42.
    let com_err = (reference.com_vel - robot.com_vel).norm_squared();
    // Eq. 44-45 (and the optional travel, [`RewardSpec::ball_goal_m`]).
    let goal_r = if goal.hit {
        1.0 + spec
            .ball_goal_m
            .map_or(0.0, |d| (goal.ball_travel_m / d).clamp(0.0, 1.0))
    } else {
        let toe = robot.points[Keypoint::RightToe.index()];
        (-s.goal * (goal.ball_start - toe).norm_squared()).exp()
    };
    let mut t = RewardTerms {
        pose: (-s.pose * pose_err).exp(),
        root: (-s.root * root_err).exp(),
        vel: (-s.vel * vel_err).exp(),
        ee: (-s.ee * ee_err).exp(),
        com: (-s.com * com_err).exp(),
        goal: goal_r,
        total: 0.0,
    };
    t.total = spec.weights.values().iter().zip(t.values()).map(|(w, r)| w * r).sum();
    t
}
