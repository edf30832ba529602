//! What `marta eval` measures of a [`SimRobot`] (thesis Table 4), with the same
//! definitions as the training environment ([`crate::env`]) and the deployed loop's guard:
//! tilt, fall and upright are the runtime's [`Posture`], its thresholds the `[safety]`
//! table of `marta.toml`; the foot-ball distance is over the right foot's links (the
//! children of `RightAnkleRoll` and `RightFingersPitch`).

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use marta_runtime::safety::{tilt_rad_f64, Posture, SafetyLimits};
use nalgebra::{Isometry3, Point3};

use crate::model::RobotModel;
use crate::motion::keypoints::{Keypoint, MartaPoints};
use crate::{SimError, SimRobot};

/// The robot's true state at one instant, as `marta eval` records it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Simulated time, s.
    pub t_s: f64,
    /// Pelvis (link 0) origin, world, m.
    pub pelvis: [f64; 3],
    /// Ankle key points ([`Keypoint::LeftAnkle`], [`Keypoint::RightAnkle`]), `[left, right]`, world, m.
    pub ankles: [[f64; 3]; 2],
    /// Torso link origin height, m.
    pub torso_z_m: f64,
    /// Torso tilt from vertical, rad: the runtime's [`tilt_rad_f64`] of the IMU's true
    /// orientation (what the guard sees, without noise).
    pub tilt_rad: f64,
    /// Lowest fall link height over its standing height.
    pub min_fall_ratio: f64,
    /// Right foot to ball distance, m (infinite without a ball).
    pub foot_ball_m: f64,
    /// Ball centre, world, m (`None` without a ball).
    pub ball: Option<[f64; 3]>,
    /// True joint angles, rad, joint order.
    pub q: [f64; JOINT_COUNT],
}

impl Snapshot {
    /// The posture to judge by the `[safety]` thresholds.
    pub fn posture(&self) -> Posture {
        Posture {
            tilt_rad: self.tilt_rad,
            min_height_fraction: self.min_fall_ratio,
        }
    }
}

/// Measures [`Snapshot`]s of a robot built from one model.
#[derive(Debug, Clone)]
pub struct EvalProbe {
    torso: usize,
    right_foot: [usize; 2],
    ankles: [(usize, Point3<f64>); 2],
    /// `(link, standing height)` of each fall link.
    fall: Vec<(usize, f64)>,
    torso_standing_z: f64,
    limits: SafetyLimits,
    /// The IMU's link and its mounting in it.
    imu: (usize, Isometry3<f64>),
}

impl EvalProbe {
    /// Find the links and the standing heights (at the neutral pose) of `model`.
    pub fn new(cfg: &RobotConfig, model: &RobotModel) -> Result<Self, SimError> {
        let torso = model
            .link_index("torso")
            .ok_or_else(|| SimError::Model("the model has no link \"torso\"".into()))?;
        let right_foot = model.right_foot_links()?;
        let points = MartaPoints::new(model).map_err(|e| SimError::Model(e.to_string()))?;
        let ankles = [
            points.at[Keypoint::LeftAnkle.index()],
            points.at[Keypoint::RightAnkle.index()],
        ];
        let q = cfg.neutral_pose();
        let stand = model.forward_kinematics(&model.standing_root(&q), &q);
        let fall = model.fall_heights(&q);
        Ok(EvalProbe {
            torso,
            right_foot,
            ankles,
            fall,
            torso_standing_z: stand[torso].translation.z,
            limits: cfg.safety,
            imu: model.imu,
        })
    }

    /// The `[safety]` thresholds of the robot's config.
    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// THE definition of "upright" at the end of an episode (after its hold,
    /// `[safety] upright_hold_s`): [`Posture::upright`] by the config's thresholds (torso
    /// tilt < 20 deg, every fall link >= 0.8 of its standing height). NaN is not upright.
    pub fn is_upright(&self, s: &Snapshot) -> bool {
        s.posture().upright(&self.limits)
    }

    /// Fallen ([`Posture::fallen`]: a fall link below 0.6 of its standing height).
    pub fn has_fallen(&self, s: &Snapshot) -> bool {
        s.posture().fallen(&self.limits)
    }

    /// Torso link height standing at the neutral pose, m.
    pub fn torso_standing_height_m(&self) -> f64 {
        self.torso_standing_z
    }

    /// Standing height of the fall links, `(link name, m)`.
    pub fn fall_heights<'m>(&self, model: &'m RobotModel) -> Vec<(&'m str, f64)> {
        self.fall
            .iter()
            .map(|&(l, h)| (model.links[l].name.as_str(), h))
            .collect()
    }

    /// Right foot to ball distance, m (min over the foot's links; infinite without a ball).
    pub fn foot_ball_distance(&self, robot: &SimRobot) -> f64 {
        self.right_foot
            .iter()
            .filter_map(|&l| robot.ball_distance(l))
            .fold(f64::INFINITY, f64::min)
    }

    /// The state now.
    pub fn snapshot(&self, robot: &SimRobot) -> Snapshot {
        self.snapshot_of(&LinkState {
            t_s: robot.time_s(),
            pose: &|l| robot.link_pose(l),
            foot_ball_m: self.foot_ball_distance(robot),
            ball: robot.ball_pose().map(|b| b.translation.vector),
            q: std::array::from_fn(|j| robot.joint_state(j).angle),
        })
    }

    /// The state of any engine's robot from its links' world poses (the model's link
    /// order), with the same definitions as [`EvalProbe::snapshot`]: the engine gives the
    /// geometry, the probe the metrics.
    pub fn snapshot_of(&self, s: &LinkState) -> Snapshot {
        let xyz = |p: Point3<f64>| [p.x, p.y, p.z];
        let torso = (s.pose)(self.torso);
        let q = (s.pose)(self.imu.0).rotation * self.imu.1.rotation;
        let ankle = |(l, p): (usize, Point3<f64>)| xyz((s.pose)(l) * p);
        Snapshot {
            t_s: s.t_s,
            pelvis: xyz(Point3::from((s.pose)(0).translation.vector)),
            ankles: [ankle(self.ankles[0]), ankle(self.ankles[1])],
            torso_z_m: torso.translation.z,
            tilt_rad: tilt_rad_f64(&[q.w, q.i, q.j, q.k]),
            min_fall_ratio: self
                .fall
                .iter()
                .map(|&(l, h)| (s.pose)(l).translation.z / h)
                .fold(f64::INFINITY, f64::min),
            foot_ball_m: s.foot_ball_m,
            ball: s.ball.map(|b| [b.x, b.y, b.z]),
            q: s.q,
        }
    }
}

/// What an engine tells of its robot at one instant, for [`EvalProbe::snapshot_of`].
pub struct LinkState<'a> {
    /// Simulated time, s.
    pub t_s: f64,
    /// World pose of link `l` (the model's link order).
    pub pose: &'a dyn Fn(usize) -> Isometry3<f64>,
    /// Right foot to ball distance, m (infinite without a ball).
    pub foot_ball_m: f64,
    /// Ball centre, world, m.
    pub ball: Option<nalgebra::Vector3<f64>>,
    /// True joint angles, rad, joint order.
    pub q: [f64; JOINT_COUNT],
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::SimConfig;

    #[test]
    fn standing_robot_is_upright_and_clear_of_the_ball() {
        let cfg = Arc::new(marta_config::load(marta_config::default_config_path()).unwrap());
        let robot = SimRobot::new(cfg.clone(), SimConfig::default()).unwrap();
        let probe = EvalProbe::new(&cfg, robot.model()).unwrap();
        let s = probe.snapshot(&robot);
        assert!(s.tilt_rad < 1e-6, "{}", s.tilt_rad);
        assert!((s.min_fall_ratio - 1.0).abs() < 0.01, "{}", s.min_fall_ratio);
        assert!(s.foot_ball_m > 0.0 && s.foot_ball_m.is_finite(), "{}", s.foot_ball_m);
        assert!((s.torso_z_m - probe.torso_standing_height_m()).abs() < 0.002);
        assert!(s.ankles[0][1] > s.ankles[1][1], "left ankle is at +y");
        assert!(probe.is_upright(&s));
    }

    #[test]
    fn upright_is_strict_and_fails_on_nan() {
        let cfg = Arc::new(marta_config::load(marta_config::default_config_path()).unwrap());
        let robot = SimRobot::new(cfg.clone(), SimConfig::default()).unwrap();
        let probe = EvalProbe::new(&cfg, robot.model()).unwrap();
        let s = probe.snapshot(&robot);
        let tilted = Snapshot {
            tilt_rad: 20.1f64.to_radians(),
            ..s
        };
        assert!(!probe.is_upright(&tilted));
        let low = Snapshot {
            min_fall_ratio: 0.79,
            ..s
        };
        assert!(!probe.is_upright(&low));
        // Below the old 45 deg / 0.6 definition of `marta eval`, still not upright here.
        let leaning = Snapshot {
            tilt_rad: 30f64.to_radians(),
            min_fall_ratio: 0.7,
            ..s
        };
        assert!(!probe.is_upright(&leaning));
        assert!(!probe.is_upright(&Snapshot {
            tilt_rad: f64::NAN,
            ..s
        }));
        assert!(!probe.is_upright(&Snapshot {
            min_fall_ratio: f64::NAN,
            ..s
        }));
    }
}
