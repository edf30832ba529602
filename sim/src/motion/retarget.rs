//! Procedure-2 (thesis 4.5.2 and the set-up of 5.3) and the whole pipeline from a
//! [`KeypointClip`] to a [`ReferenceMotion`].
//!
//! ```text
//! 1 kicking foot  the ankle with the higher peak horizontal speed; its peak is the strike.
//!                 A left-footed clip is mirrored (y -> -y, left <-> right): Marta kicks
//!                 with the right foot, the ball 0.30 m ahead of her right ankle (5.3).
//! 2 line of play  rotate about z so that the kicking ankle's travel from frame 0 to the
//!                 strike is +x (the player-ball line; 5.3 "rotation correction").
//! 3 scale         uniform, Marta's leg length / the human's (pelvis to ankle along the
//!                 leg: thigh + shin + the pelvis-hip drop), so a straight human leg is
//!                 as long as Marta's; "the robot height (1 m)" of 5.3 follows.
//! 4 travel        pelvis x goes from 0 at the first frame to 0.5 m at the last (5.3,
//!                 Fig. 27): each frame is shifted in x by the change of its pelvis x
//!                 offset (rigid, limbs keep their length). A clip without forward travel
//!                 of its own (< 5 cm, e.g. root-relative HMMR joints) gets a linear
//!                 drift instead.
//! 5 IK            Procedure-1 angles (super::ik), clamped to Table 2.
//! 6 align         pelvis over the world origin at frame 0 (x, y), and at the height at
//!                 which Marta, in the first frame's pose and pelvis orientation, stands
//!                 with her lowest pad on the ground: "the pelvis of the reference is
//!                 aligned with the robot" (4.5.2).
//! ```

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::ik::Ik;
use super::keypoints::{Keypoint, KeypointClip};
use super::reference::{Procedure, ReferenceFrame, ReferenceMeta, ReferenceMotion, RetargetInfo};
use super::MotionError;
use crate::model::RobotModel;
use crate::robot::BALL_RADIUS_M;

/// How to scale the human to Marta.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// Marta's leg length over the human's (the default).
    LegLength,
    /// A fixed factor (1 = no scaling, as the thesis's EXP-01/02).
    Factor(f64),
}

/// Whether to mirror the clip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mirror {
    /// Mirror when the clip kicks with the left foot (the default).
    Auto,
    /// Never.
    Never,
    /// Always.
    Always,
}

/// Options of [`retarget`].
#[derive(Debug, Clone, PartialEq)]
pub struct RetargetOptions {
    /// What the policy imitates (recorded; both angles and positions are always made).
    pub procedure: Procedure,
    /// Scaling.
    pub scale: Scale,
    /// Pelvis travel along x from the first to the last frame, m (thesis 5.3: 0.5);
    /// `None` keeps the clip's own (scaled) travel.
    pub pelvis_travel_m: Option<f64>,
    /// Mirroring.
    pub mirror: Mirror,
    /// Ball centre ahead (+x) of the right ankle at frame 0, m (thesis 5.3: 0.30).
    pub ball_ahead_m: f64,
}

impl Default for RetargetOptions {
    fn default() -> Self {
        RetargetOptions {
            procedure: Procedure::One,
            scale: Scale::LegLength,
            pelvis_travel_m: Some(0.5),
            mirror: Mirror::Auto,
            ball_ahead_m: 0.30,
        }
    }
}

/// Below this the clip has no travel of its own (see the module doc, step 4), m.
pub const MIN_TRAVEL_M: f64 = 0.05;

/// Horizontal speed of a key point at each frame (central differences), m/s.
fn horizontal_speed(clip: &KeypointClip, k: Keypoint) -> Vec<f64> {
    let n = clip.len();
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let d = clip.point(b, k) - clip.point(a, k);
            d.xy().norm() / (clip.times_s[b] - clip.times_s[a])
        })
        .collect()
}

fn argmax(v: &[f64]) -> (usize, f64) {
    v.iter().copied().enumerate().fold(
        (0, f64::NEG_INFINITY),
        |acc, (i, x)| if x > acc.1 { (i, x) } else { acc },
    )
}

/// Which foot kicks and when: `(right?, strike frame)`.
pub fn kicking_foot(clip: &KeypointClip) -> (bool, usize) {
    let (l, ls) = argmax(&horizontal_speed(clip, Keypoint::LeftAnkle));
    let (r, rs) = argmax(&horizontal_speed(clip, Keypoint::RightAnkle));
    if rs >= ls {
        (true, r)
    } else {
        (false, l)
    }
}

/// Retarget a clip to Marta: Procedure-2 positions and Procedure-1 angles (module doc).
pub fn retarget(
    clip: &KeypointClip,
    cfg: &RobotConfig,
    model: &RobotModel,
    opts: &RetargetOptions,
) -> Result<ReferenceMotion, MotionError> {
    clip.validate()?;
    let fail = |m: String| MotionError::Retarget {
        clip: clip.id.clone(),
        message: m,
    };
    let ik = Ik::new(cfg, model)?;
    let mut c = clip.clone();
    let n = c.len();

    // 1. Kicking foot; mirror a left-footed kick.
    let (right, _) = kicking_foot(&c);
    let mirrored = match opts.mirror {
        Mirror::Auto => !right,
        Mirror::Never => false,
        Mirror::Always => true,
    };
    if mirrored {
        c.mirror();
    }
    let (_, strike) = kicking_foot(&c);

    // 2. Line of play: the kicking (now right) ankle's travel to the strike, else the
    //    pelvis's travel, else the way the pelvis faces.
    let p0 = c.point(0, Keypoint::Pelvis);
    let foot = c.point(strike, Keypoint::RightAnkle) - c.point(0, Keypoint::RightAnkle);
    let pelvis = c.point(n - 1, Keypoint::Pelvis) - p0;
    let (dir, line_of_play) = if foot.xy().norm() > 0.01 {
        (foot, "kicking_foot")
    } else if pelvis.xy().norm() > 0.01 {
        (pelvis, "pelvis")
    } else {
        let r = super::ik::pelvis_rotation(&c.frames[0]).ok_or_else(|| fail("frame 0: degenerate hips".into()))?;
        (r * Vector3::x(), "facing")
    };
    let yaw = -dir.y.atan2(dir.x);
    let to_origin = Isometry3::from_parts(Translation3::new(-p0.x, -p0.y, 0.0), UnitQuaternion::identity());
    let turn = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    c.transform(&(turn * to_origin));

    // 3. Scale (about the origin: the pelvis is over it at frame 0).
    let human_leg = super::events::leg_length(&c);
    let zero = ik
        .marta_points()
        .at_pose(model, &Isometry3::identity(), &[0.0; JOINT_COUNT]);
    let robot_leg = zero[Keypoint::Pelvis.index()].z
        - 0.5 * (zero[Keypoint::LeftAnkle.index()].z + zero[Keypoint::RightAnkle.index()].z);
    if human_leg.is_nan() || human_leg <= 1e-3 {
        return Err(fail(format!("the human leg length is {human_leg} m")));
    }
    let scale = match opts.scale {
        Scale::LegLength => robot_leg / human_leg,
        Scale::Factor(f) if f > 0.0 && f.is_finite() => f,
        Scale::Factor(f) => return Err(fail(format!("scale {f} is not positive"))),
    };
    for frame in &mut c.frames {
        for p in frame.iter_mut() {
            *p = Point3::from(p.coords * scale);
        }
    }

    // 4. Pelvis travel along x.
    let x0 = c.point(0, Keypoint::Pelvis).x;
    let travel = c.point(n - 1, Keypoint::Pelvis).x - x0;
    let duration = c.duration_s();
    let (travel_mode, final_travel) = match opts.pelvis_travel_m {
        None => ("none", travel),
        Some(target) if !target.is_finite() => return Err(fail(format!("pelvis travel {target} m"))),
        Some(target) => {
            // Scale the clip's own forward travel; a clip that does not travel forward
            // (or goes backwards) gets the linear drift instead.
            let scaled = travel >= MIN_TRAVEL_M;
            for f in 0..n {
                let off = c.point(f, Keypoint::Pelvis).x - x0;
                let dx = if scaled {
                    off * (target / travel) - off
                } else {
                    (target - travel) * c.times_s[f] / duration
                };
                for p in c.frames[f].iter_mut() {
                    p.x += dx;
                }
            }
            (if scaled { "scaled" } else { "ramp" }, target)
        }
    };

    // 5. IK. The ground: the lowest an ankle gets in the clip.
    let ground_z = c
        .frames
        .iter()
        .flat_map(|f| [f[Keypoint::LeftAnkle.index()].z, f[Keypoint::RightAnkle.index()].z])
        .fold(f64::INFINITY, f64::min);
    let mut sols = Vec::with_capacity(n);
    for f in 0..n {
        sols.push(ik.solve(&c.frames[f], &c.measured, ground_z, &format!("{}: frame {f}", c.id))?);
    }

    // 6. Vertical alignment: Marta in the first pose, pelvis as the reference's, on the ground.
    let s0 = &sols[0];
    let probe = Isometry3::from_parts(Translation3::identity(), s0.root.rotation);
    let lowest = model.lowest_pad_z(&model.forward_kinematics(&probe, &s0.q));
    let dz = -lowest - c.point(0, Keypoint::Pelvis).z;
    let lift = Vector3::new(0.0, 0.0, dz);

    let marta = ik.marta_points();
    let mut frames = Vec::with_capacity(n);
    for (f, sol) in sols.iter().enumerate() {
        let points = c.frames[f].map(|p| p + lift);
        let root = Isometry3::from_parts(
            Translation3::from(points[Keypoint::Pelvis.index()].coords),
            sol.root.rotation,
        );
        let poses = model.forward_kinematics(&root, &sol.q);
        frames.push(ReferenceFrame {
            t_s: c.times_s[f],
            root,
            q: sol.q,
            points,
            robot_points: marta.points(&poses),
            com: model.com(&poses),
        });
    }

    let ankle0 = frames[0].robot_points[Keypoint::RightAnkle.index()];
    let mut clamped_frames = vec![0; JOINT_COUNT];
    let mut excess = vec![0.0_f64; JOINT_COUNT];
    for s in &sols {
        for j in 0..JOINT_COUNT {
            if s.clamped(j) {
                clamped_frames[j] += 1;
                excess[j] = excess[j].max((s.unclamped[j] - s.q[j]).abs());
            }
        }
    }
    let info = RetargetInfo {
        kicking_foot_in_clip: if right { "right" } else { "left" }.into(),
        mirrored,
        yaw_rad: yaw,
        line_of_play: line_of_play.into(),
        scale,
        human_leg_length_m: human_leg,
        robot_leg_length_m: robot_leg,
        scaled_pelvis_travel_m: travel,
        pelvis_travel_m: final_travel,
        travel_mode: travel_mode.into(),
        pelvis_height_m: frames[0].root.translation.z,
        strike_time_s: c.times_s[strike],
        ball_m: [ankle0.x + opts.ball_ahead_m, ankle0.y, BALL_RADIUS_M],
        clamped_frames,
        clamp_excess_max_rad: excess,
        balance: None,
    };
    let meta = ReferenceMeta {
        clip_id: clip.id.clone(),
        source: clip.source.clone(),
        procedure: opts.procedure,
        joint_names: cfg.joint_names().map(str::to_string).collect(),
        measured: c.measured,
        robot_config_fnv1a64: marta_runtime::contract::robot_hash(cfg),
        retarget: info,
    };
    ReferenceMotion::new(meta, frames)
}
