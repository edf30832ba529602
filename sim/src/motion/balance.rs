//! Retargeting as an optimisation (issue 10, item 3): a human kick made into a motion
//! Marta can perform open-loop, with both Procedure-1 (angles) and Procedure-2 (positions)
//! targets in the usual [`ReferenceMotion`] format.
//!
//! ```text
//! 1 events    super::events: kicking foot (mirrored to the right if left-footed), the
//!             support foot's contact, lift-off, kick instant, landing
//! 2 scale     Marta's leg length / the human's; the line of play (+x) is the kicking
//!             ankle's horizontal travel from lift-off to the kick
//! 3 anchor    Marta's support (left) foot stays where it stands in the neutral stance,
//!             flat, for the whole reference: the human's kicking foot is placed relative
//!             to the human's support ankle, scaled, on Marta's support ankle. This is the
//!             root translation: Marta's pelvis follows from the fixed foot and the
//!             balance terms, not from the human's (hip-centred) root. The kicking foot's
//!             offset is blended linearly from "lifts off where it stood" to "lands where
//!             it stood", and bent by a strike offset (peak at the kick instant, zero at
//!             lift-off and landing) that keeps the ball clear of both standing feet
//! 4 phases    shift-in (SHIFT_S, both feet down, the CoM moves over the support pads),
//!             preload (PRELOAD_S, held there), lift-off (HANDOVER_S: the kicking foot
//!             rises straight up, then moves to the swing's first pose), swing (the
//!             human's lift-off..landing, single support), set-down (the lift-off
//!             reversed), shift-out (back to the stance CoM), settle; a robot cannot
//!             shift its weight as a human does, by falling
//! 5 solve     per frame, damped Gauss-Newton (Levenberg-Marquardt) over the 25 joints, the
//!             floating base following from the support foot held exactly on its stance
//!             pose (the chain rooted at the support foot), Jacobians by central
//!             differences of RobotModel's forward kinematics, warm-started from the
//!             previous frame, joint limits held by projection (JOINT_MARGIN_RAD inside
//!             Table 2), residuals (weights below):
//!               support foot: 4 sole points on their stance positions (position + flat)
//!               kicking foot: on its stance points (double support) or ankle + toe on the
//!                             retargeted human's (swing), pads above the ground
//!               CoM: ground projection inside the support pads' rectangle shrunk by the
//!                    margin (hinge), held on the rectangle's centre in single support;
//!                    on a min-jerk path from the stance CoM in the shifts
//!               torques: every joint's static torque (the replay's feed-forward's
//!                    model) under TORQUE_FRACTION of its stall torque (hinge)
//!               self-collision: every swing-leg capsule at least LEG_CLEARANCE_M from
//!                    every support-leg capsule (capsules contain the URDF's boxes)
//!               limb directions: torso, arms, the swing thigh, shin and foot as the human's
//!               pelvis upright and yawed as the human's; smoothness to the previous frame;
//!               a weak pull to the neutral pose (the null space: arms' roll, neck, toes)
//! 6 speed     every interval is slowed by the factor its fastest joint exceeds
//!             SPEED_FRACTION of the servo's no-load speed by (>= 1; the strike, from the
//!             lift-off's end to the kick instant, BalanceOptions::strike_speed_fraction
//!             instead), that factor spread over RETIME_WINDOW_S either side (a running
//!             maximum) so the playback speed changes gradually; time_scale records the
//!             swing's overall stretch (the solution is per source frame, so only the
//!             times change)
//! 7 ball      where Marta's kicking toe is at the kick instant (BallPlacement::
//!             KickInstant, the default) or, BallPlacement::FastestLow, where the solved
//!             swing's toe moves forward fastest while low enough to meet the ball below
//!             its centre (STRIKE_TOE_MAX_Z_M), the ball clear of both standing feet and
//!             touched by nothing before (the kick instant where no frame qualifies): the
//!             centre on the ground (one radius up), along the toe's horizontal velocity,
//!             the toe BALL_PENETRATION_M inside (or as deep as its height allows): the
//!             foot goes through it. Only the ball's place depends on this, not the motion
//! 8 gains     every MX servo at MAX_P_GAIN (the support leg's above all) from the start
//!             of the weight shift to the end of the shift back, the configured gains in
//!             the SETTLE_S of still frames after it (both feet down, the CoM over the
//!             stance); the replay adds a gravity feed-forward to the servo goals
//!             (super::replay::gravity_feed_forward)
//! ```
//!
//! One set of parameters (the constants below) for every clip; nothing is tuned per clip.

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use marta_runtime::gains::{configured_p_gains, GainPhase, GainProfile, MAX_P_GAIN};
use marta_runtime::safety::min_jerk;
use nalgebra::{DMatrix, DVector, Isometry3, Point3, UnitQuaternion, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::events::{self, ClipEvents, KickFoot};
use super::keypoints::{Keypoint, KeypointClip, KeypointFrame, MartaPoints};
use super::reference::{Procedure, ReferenceFrame, ReferenceMeta, ReferenceMotion, RetargetInfo};
use super::MotionError;
use crate::model::{BodyGroup, RobotModel, Shape, PAD_HALF_SIDE_M};
use crate::robot::BALL_RADIUS_M;

/// The D gain of every MX servo through a balanced kick's clip (1.0 register units, Kd = D
/// x 4 / 1000 PWM counts per tick/s). Measured open-loop on 6_freekick, 50 seeds, with D
/// on every MX-64 at all times: D = 0 54 % upright, 64 76 %, 128 84 %. In the clip only
/// (this schedule), seeds 0-49: D = 128 80 %, 160 98 %, 192 98 % (seeds 1000-1049: 100 %),
/// 224 98 %, 254 58 % (`sim/data/motion/README.md`). 192 is the middle of the plateau, so
/// a servo whose gain is 20 % off (the `[randomize]` range) stays on it.
pub const KICK_D_GAIN: u8 = 192;

/// Margin of the CoM's ground projection inside the support pads' rectangle, m.
pub const COM_MARGIN_M: f64 = 0.012;
/// Joint speeds are kept under this fraction of each servo's no-load speed (the
/// torque-speed line leaves (1 - f) of the stall torque at that speed).
pub const SPEED_FRACTION: f64 = 0.35;
/// Duration of the weight shift onto the support foot, and of the shift back, s.
pub const SHIFT_S: f64 = 2.0;
/// Still frames at the end (both feet down, servos relaxed), s.
pub const SETTLE_S: f64 = 0.4;
/// The preload: after the shift-in the CoM is held over the support pads with both feet
/// down for this long, s, before the kicking foot lifts.
pub const PRELOAD_S: f64 = 0.5;
/// The lift-off (and the set-down) as phases of their own, s: the kicking foot rises
/// straight up off its stance place in the first half, moves to the swing's first pose
/// in the second (reversed for the set-down).
pub const HANDOVER_S: f64 = 1.0;
/// How far above [`SWING_FLOOR_M`] the lift-off raises the kicking foot, m.
pub const HANDOVER_LIFT_M: f64 = 0.01;
/// The time scaling's stretch is spread over this much time either side of where a
/// joint needs it, s.
pub const RETIME_WINDOW_S: f64 = 0.1;
/// Static joint torques are held under this fraction of each servo's stall torque
/// (measured open-loop: the support knee at stall bends and the robot falls forward and
/// outward over the support foot within 0.5 s of lift-off).
pub const TORQUE_FRACTION: f64 = 0.5;
/// Largest joint step between two solved swing frames, rad (5 degrees): a larger step
/// is solved in sub-steps (at most [`MAX_SUBSTEPS`]), the human's points interpolated.
pub const MAX_STEP_RAD: f64 = 0.0873;
/// Most sub-steps one swing interval is solved in.
pub const MAX_SUBSTEPS: usize = 12;
/// Frame period of the inserted (shift) phases, s.
pub const SHIFT_DT_S: f64 = 0.02;
/// Smallest distance between a swing-leg capsule and a support-leg capsule, m.
pub const LEG_CLEARANCE_M: f64 = 0.02;
/// How far the kicking toe goes into the ball at the kick instant, m: the toe is aimed
/// through the ball, not at its surface, so that it meets the ball before the swing's
/// fastest moment. Measured open-loop, 10 seeds per clip, at 0.02 -> 0.05: ball travel
/// 6_freekick 0.11 -> 0.16 m (50 seeds, upright 98 % both), 18_freekick 0.07 -> 0.12,
/// 19_freekick 0.09 -> 0.26, 25_freekick1 0.04 -> 0.08, 11_freekick 0.06 -> 0.13 m
/// (upright 90 -> 80 %, the others unchanged at 100 %; `sim/data/motion/README.md`).
pub const BALL_PENETRATION_M: f64 = 0.05;
/// [`BallPlacement::FastestLow`]: highest the kicking toe may be where the ball is placed
/// on the swing's path, m: the foot meets the ball below its centre (0.11 m). Measured
/// open-loop, 10 seeds, against the human's kick instant (where the solved toe of
/// 6_freekick is 0.138 m high and slow): ball travel 6_freekick 0.155 -> 0.51 m,
/// 25_freekick1 0.08 -> 0.47 m, 11_freekick 0.13 -> 0.47 m, upright 100 %, 100 %,
/// 80 -> 70 %; 18_freekick and 19_freekick have no such point (their toes are higher when
/// they move forward) and keep the kick instant (`sim/data/motion/README.md`).
pub const STRIKE_TOE_MAX_Z_M: f64 = 0.075;
/// The swing's toe may already be inside the placed ball in this much time before the
/// contact frame (the approach), s; nothing else may touch it before.
pub const STRIKE_APPROACH_S: f64 = 0.3;
/// Smallest gap between the ball and either standing foot, m.
pub const BALL_CLEARANCE_M: f64 = 0.015;
/// Highest the kicking toe may be at the kick instant (the ball lies on the ground), m.
pub const KICK_TOE_MAX_Z_M: f64 = 0.05;
/// The swing foot's pads stay this high above the ground, m.
pub const SWING_FLOOR_M: f64 = 0.02;
/// The torso follows the human's lean up to this tilt, rad (10 degrees): a human leans
/// far back through a kick on a large foot; Marta's support area is 6.8 cm wide.
pub const TORSO_MAX_TILT_RAD: f64 = 0.1745;
/// The pelvis follows the human's yaw up to this, rad (15 degrees).
pub const PELVIS_MAX_YAW_RAD: f64 = 0.2618;
/// Joint angles stay this far inside Table 2's limits, rad (1 degree).
pub const JOINT_MARGIN_RAD: f64 = 0.0175;

// Residual weights (per m, per unit vector, per rad).
const W_FOOT: f64 = 5000.0;
const W_COM_HINGE: f64 = 4000.0;
const W_COM_PULL: f64 = 150.0;
/// Single support: the CoM held on the pads' centre (a looser pull lets the swing carry it
/// 2 cm across the 6.8 cm wide foot, measured open-loop).
const W_COM_SINGLE: f64 = 1500.0;
const W_KICK: f64 = 20.0;
const W_FLOOR: f64 = 300.0;
const W_CLEAR: f64 = 20000.0;
const W_TORQUE: f64 = 300.0;
const W_HANDOVER: f64 = 300.0;
const W_DIR: f64 = 0.6;
const W_TORSO: f64 = 50.0;
const W_UPRIGHT: f64 = 20.0;
const W_YAW: f64 = 0.5;
const W_SMOOTH: f64 = 1.5;
const W_TOE: f64 = 8.0;
const W_STRIKE: f64 = 200.0;
const W_LEVEL: f64 = 2.0;
const W_POSTURE: f64 = 0.05;
/// The pull to the neutral pose at the end of the shift back.
const W_NEUTRAL: f64 = 50.0;
const W_TOES: f64 = 5.0;
const LM_ITERATIONS: usize = 100;
const NV: usize = JOINT_COUNT + 6;

/// The default weight of the human's arm directions in the swing ([`BalanceOptions::
/// arm_weight`]), per unit vector.
pub const ARM_WEIGHT: f64 = 0.2;

/// Options of [`retarget_balanced`].
#[derive(Debug, Clone, PartialEq)]
pub struct BalanceOptions {
    /// What the policy imitates (both are always made).
    pub procedure: Procedure,
    /// Which foot kicks.
    pub kick_foot: KickFoot,
    /// Where the ball is placed on the swing.
    pub ball: BallPlacement,
    /// The joint-speed bound through the strike (from the lift-off's end to the human's
    /// kick instant), a fraction of each servo's no-load speed in (0, 1]; every other
    /// phase, the follow-through included, keeps [`SPEED_FRACTION`]. Higher: a faster
    /// strike, less torque left at the servos' speed (the torque-speed line).
    pub strike_speed_fraction: f64,
    /// How strongly Marta's arms follow the human's through the swing (the weight of the
    /// upper and lower arm directions, >= 0; 0: the arms stay near the neutral pose).
    /// The arms counter the swing leg; how much they should is measured, not known:
    /// 6_freekick open-loop with `--ball fastest-low`, seeds 0-19, strike bound 0.45:
    /// 0.05 -> 85 % upright, 0.1 -> 100 %, 0.15 -> 100 %, 0.2 -> 10 %, 0.4 -> 20 %; at the
    /// bound 0.35: 0 -> 0 %, 0.1 -> 100 %, 0.2 -> 98 % (50 seeds), 0.4 -> 20 %.
    pub arm_weight: f64,
}

impl Default for BalanceOptions {
    fn default() -> Self {
        BalanceOptions {
            procedure: Procedure::One,
            kick_foot: KickFoot::Auto,
            ball: BallPlacement::KickInstant,
            strike_speed_fraction: SPEED_FRACTION,
            arm_weight: ARM_WEIGHT,
        }
    }
}

/// Where a balanced reference places its ball (module doc, 7). Only the ball's place and
/// the strike time depend on it, not the motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BallPlacement {
    /// Where the kicking toe is at the human's kick instant (the kicking ankle's peak
    /// speed), [`BALL_PENETRATION_M`] inside (or as deep as the toe's height allows).
    #[default]
    KickInstant,
    /// Where the swing's toe moves forward fastest while below [`STRIKE_TOE_MAX_Z_M`]
    /// (`fastest_low_contact`); the kick instant where no frame qualifies. A harder strike,
    /// and a less robust one: 6_freekick through the deployed cycle, ball 0.155 -> 0.53 m,
    /// upright 100 % both, randomised 86 -> 62 % (`policies/experiments/video-strike-prior`).
    FastestLow,
}

/// What the optimisation did and held, for the record (in the reference file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BalanceInfo {
    /// The clip's events (after mirroring).
    pub events: ClipEvents,
    /// Source clip span used, s: lift-off to landing.
    pub source_window_s: [f64; 2],
    /// End of the shift-in, of the swing and of the shift back (the servos relax) in the
    /// reference's time, s.
    pub phase_ends_s: [f64; 3],
    /// The swing is played this many times slower than the human (>= 1).
    pub time_scale: f64,
    /// The weight shifts are slowed by this factor (>= 1; 1 unless a shift of
    /// [`SHIFT_S`] is too fast for a servo).
    pub shift_time_scale: f64,
    /// The joint-speed bound: this fraction of the no-load speed.
    pub speed_fraction: f64,
    /// The joint-speed bound through the strike (`BalanceOptions::
    /// strike_speed_fraction`; files written before it had [`SPEED_FRACTION`] there too).
    #[serde(default = "default_speed_fraction")]
    pub strike_speed_fraction: f64,
    /// The arms' weight (`BalanceOptions::arm_weight`; [`ARM_WEIGHT`] in files written
    /// before it).
    #[serde(default = "default_arm_weight")]
    pub arm_weight: f64,
    /// Largest joint speed over its bound after time scaling (<= 1).
    pub max_speed_ratio: f64,
    /// The CoM margin asked for, m.
    pub com_margin_m: f64,
    /// Support area (pads' rectangle, support foot at its stance pose): x0, x1, y0, y1, m.
    pub support_area_m: [f64; 4],
    /// Per frame: the CoM's ground projection's distance inside the support area's edge
    /// (single support: the support pads; double support: the box around both feet's
    /// pads), m; negative = outside.
    pub com_margin_per_frame_m: Vec<f64>,
    /// Smallest swing-to-support leg capsule distance over the swing, m.
    pub min_leg_clearance_m: f64,
    /// Largest distance of a support-foot sole point from its stance position, m.
    pub support_foot_max_slip_m: f64,
    /// Largest tilt of the support foot from flat, deg.
    pub support_foot_max_tilt_deg: f64,
    /// Smallest distance from the kicking toe to the ball's surface over the swing
    /// (negative: inside the ball), m.
    pub kick_toe_ball_min_m: f64,
    /// The lift-off and the set-down phases (single support, the legs brought from their
    /// standing distance to [`LEG_CLEARANCE_M`] and back), each `[start, end]`, s.
    #[serde(default)]
    pub handover_s: [[f64; 2]; 2],
    /// The legs' capsule distance standing (negative: the capsules overlap), m.
    #[serde(default)]
    pub stance_leg_clearance_m: f64,
}

/// A capsule approximating one collision box of a leg link: a segment along the box's
/// longest axis, with the radius of the box's cross-section's half diagonal, so that it
/// contains the box.
#[derive(Debug, Clone, Copy)]
struct Capsule {
    link: usize,
    a: Point3<f64>,
    b: Point3<f64>,
    radius: f64,
}

fn capsules(model: &RobotModel, group: BodyGroup) -> Vec<Capsule> {
    let mut out = Vec::new();
    for (l, link) in model.links.iter().enumerate() {
        if link.group != group {
            continue;
        }
        for c in &link.colliders {
            if let Shape::Cuboid(h) = c.shape {
                let axis = if h.x >= h.y && h.x >= h.z {
                    0
                } else if h.y >= h.z {
                    1
                } else {
                    2
                };
                let mut e = Vector3::zeros();
                e[axis] = h[axis];
                let others: Vec<f64> = (0..3).filter(|&i| i != axis).map(|i| h[i]).collect();
                let radius = others[0].hypot(others[1]);
                out.push(Capsule {
                    link: l,
                    a: c.origin * Point3::from(-e),
                    b: c.origin * Point3::from(e),
                    radius,
                });
            }
        }
    }
    out
}

/// Distance between segments `p1 q1` and `p2 q2` (Ericson, Real-Time Collision Detection 5.1.9).
pub fn segment_distance(p1: &Point3<f64>, q1: &Point3<f64>, p2: &Point3<f64>, q2: &Point3<f64>) -> f64 {
    let d1 = q1 - p1;
    let d2 = q2 - p2;
    let r = p1 - p2;
    let a = d1.dot(&d1);
    let e = d2.dot(&d2);
    let f = d2.dot(&r);
    let (s, t);
    if a <= 1e-12 && e <= 1e-12 {
        return r.norm();
    }
    if a <= 1e-12 {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= 1e-12 {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > 1e-12 {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    ((p1 + d1 * s) - (p2 + d2 * t)).norm()
}

/// Robot-side facts the solver needs, read from the configuration and the model.
#[derive(Debug, Clone)]
pub struct Rig {
    model: RobotModel,
    points: MartaPoints,
    limits: [(f64, f64); JOINT_COUNT],
    neutral: [f64; JOINT_COUNT],
    /// Foot links `[left, right]` (children of the ankle roll joints).
    feet: [usize; 2],
    /// Sole points of each foot (its pads' centres, on the foot and toe links).
    sole: [Vec<(usize, Point3<f64>)>; 2],
    toes: [usize; 2],
    left_caps: Vec<Capsule>,
    right_caps: Vec<Capsule>,
    /// Stance: root, link poses, CoM.
    stance_root: Isometry3<f64>,
    stance: Vec<Isometry3<f64>>,
    /// Support pads' rectangle per foot at the stance, world: x0, x1, y0, y1.
    pad_rect: [[f64; 4]; 2],
    no_load: [f64; JOINT_COUNT],
    /// Stall torque of each joint's servo, N m.
    stall: [f64; JOINT_COUNT],
}

impl Rig {
    /// Read everything from the configuration and the model.
    pub fn new(cfg: &RobotConfig, model: &RobotModel) -> Result<Self, MotionError> {
        let m = |e: crate::SimError| MotionError::Model(e.to_string());
        let feet = [
            model.joint_child("LeftAnkleRoll").map_err(m)?,
            model.joint_child("RightAnkleRoll").map_err(m)?,
        ];
        let toes = [
            model.joint_child("LeftFingersPitch").map_err(m)?,
            model.joint_child("RightFingersPitch").map_err(m)?,
        ];
        let neutral = cfg.neutral_pose();
        let stance_root = model.standing_root(&neutral);
        let stance = model.forward_kinematics(&stance_root, &neutral);
        let sole: [Vec<(usize, Point3<f64>)>; 2] =
            std::array::from_fn(|s| model.pads[s].iter().map(|p| (p.link, p.centre)).collect());
        if sole
            .iter()
            .any(|v| v.iter().filter(|(l, _)| *l == feet[0] || *l == feet[1]).count() < 3)
        {
            return Err(MotionError::Model("a foot link carries fewer than 3 pads".into()));
        }
        let pad_rect = std::array::from_fn(|s| {
            let mut r = [f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY];
            for p in &model.pads[s] {
                let w = stance[p.link] * p.centre;
                r[0] = r[0].min(w.x - PAD_HALF_SIDE_M);
                r[1] = r[1].max(w.x + PAD_HALF_SIDE_M);
                r[2] = r[2].min(w.y - PAD_HALF_SIDE_M);
                r[3] = r[3].max(w.y + PAD_HALF_SIDE_M);
            }
            r
        });
        Ok(Rig {
            points: MartaPoints::new(model)?,
            limits: std::array::from_fn(|i| {
                (
                    cfg.joints[i].min_rad + JOINT_MARGIN_RAD,
                    cfg.joints[i].max_rad - JOINT_MARGIN_RAD,
                )
            }),
            neutral,
            feet,
            sole,
            toes,
            left_caps: capsules(model, BodyGroup::LeftLeg),
            right_caps: capsules(model, BodyGroup::RightLeg),
            stance_root,
            stance,
            pad_rect,
            no_load: std::array::from_fn(|i| cfg.joints[i].motor.no_load_speed_rad_s),
            stall: std::array::from_fn(|i| cfg.joints[i].motor.stall_torque_nm),
            model: model.clone(),
        })
    }

    /// The support (left) foot's pads' rectangle at the stance, world: x0, x1, y0, y1, m.
    pub fn support_area(&self) -> [f64; 4] {
        self.pad_rect[0]
    }

    /// The box around both feet's pads at the stance: x0, x1, y0, y1, m.
    pub fn double_support_area(&self) -> [f64; 4] {
        let [a, b] = self.pad_rect;
        [a[0].min(b[0]), a[1].max(b[1]), a[2].min(b[2]), a[3].max(b[3])]
    }

    /// Smallest distance between the left and the right leg's capsules, m.
    pub fn leg_clearance(&self, poses: &[Isometry3<f64>]) -> f64 {
        let mut d = f64::INFINITY;
        for b in &self.left_caps {
            let (pb, qb) = (poses[b.link] * b.a, poses[b.link] * b.b);
            for a in &self.right_caps {
                let (pa, qa) = (poses[a.link] * a.a, poses[a.link] * a.b);
                d = d.min(segment_distance(&pa, &qa, &pb, &qb) - a.radius - b.radius);
            }
        }
        d
    }

    /// The ball at `b` at least [`BALL_CLEARANCE_M`] from both feet's capsules in the
    /// stance (where the robot stands before the kick, and the support foot all along).
    fn ball_clear_of_stance(&self, b: &Point3<f64>) -> bool {
        self.left_caps.iter().chain(&self.right_caps).all(|c| {
            let (a, e) = (self.stance[c.link] * c.a, self.stance[c.link] * c.b);
            segment_distance(&a, &e, b, b) - c.radius - BALL_RADIUS_M >= BALL_CLEARANCE_M
        })
    }

    /// Largest distance of a foot's sole points from their stance positions, m, and its
    /// tilt from flat, rad.
    pub fn foot_offset(&self, poses: &[Isometry3<f64>], side: usize) -> (f64, f64) {
        let l = self.feet[side];
        let slip = self.sole[side]
            .iter()
            .map(|(k, p)| (poses[*k] * p - self.stance[*k] * p).norm())
            .fold(0.0, f64::max);
        let up = poses[l].rotation * Vector3::z();
        (slip, up.z.clamp(-1.0, 1.0).acos())
    }

    /// Distance of a point's ground projection inside a rectangle's edge (negative outside).
    pub fn margin(rect: &[f64; 4], p: &Point3<f64>) -> f64 {
        (p.x - rect[0]).min(rect[1] - p.x).min(p.y - rect[2]).min(rect[3] - p.y)
    }

    /// The pose of a state: the joints from `x`, the floating base from the support foot,
    /// which is exactly on its stance pose (the chain is rooted at the support foot; the
    /// base part of `x` is not used).
    fn pose(&self, x: &[f64; NV]) -> (Isometry3<f64>, [f64; JOINT_COUNT]) {
        let q: [f64; JOINT_COUNT] = std::array::from_fn(|j| x[j]);
        let rel = self.model.forward_kinematics(&Isometry3::identity(), &q);
        let l = self.feet[0];
        (self.stance[l] * rel[l].inverse(), q)
    }

    fn project(&self, x: &mut [f64; NV]) {
        for (v, (lo, hi)) in x.iter_mut().zip(&self.limits) {
            *v = v.clamp(*lo, *hi);
        }
    }

    fn state(root: &Isometry3<f64>, q: &[f64; JOINT_COUNT]) -> [f64; NV] {
        let mut x = [0.0; NV];
        x[..JOINT_COUNT].copy_from_slice(q);
        x[JOINT_COUNT..JOINT_COUNT + 3].copy_from_slice(root.translation.vector.as_slice());
        x[JOINT_COUNT + 3..].copy_from_slice(root.rotation.scaled_axis().as_slice());
        x
    }
}

/// What one frame asks for.
#[derive(Debug, Clone)]
struct Targets {
    /// Both feet on their stance points (else the kicking foot follows `kick`).
    double: bool,
    /// Kicking ankle and toe targets, world (single support).
    kick: Option<(Point3<f64>, Point3<f64>)>,
    /// The kicking foot's sole points on their stance positions raised by this offset, and
    /// the weight (single support, near the ground: the foot's whole pose, flat, not only
    /// its ankle and toe, so that it lands as it will stand).
    kick_sole: Option<(Vector3<f64>, f64)>,
    /// Weight of the toe target (heavier at the kick instant).
    toe_weight: f64,
    /// The kicking foot's pads stay this high above the ground (single support), m.
    floor: f64,
    /// Weight of the kicking ankle's target.
    kick_weight: f64,
    /// Smallest swing-to-support leg distance asked for, m.
    clear_m: f64,
    /// CoM ground-projection target and its weight; the hinge rectangle.
    com: Vector2<f64>,
    com_weight: f64,
    rect: [f64; 4],
    /// Limb directions `(from, to, human direction, weight)`.
    dirs: Vec<(Keypoint, Keypoint, Vector3<f64>, f64)>,
    /// Pelvis yaw target, rad.
    yaw: f64,
    clearance: bool,
    prev: [f64; NV],
    /// Weight of the pull to the neutral pose (per rad).
    posture: f64,
}

const TORSO_DIRS: [(Keypoint, Keypoint); 1] = [(Keypoint::Pelvis, Keypoint::Neck)];
const ARM_DIRS: [(Keypoint, Keypoint); 4] = [
    (Keypoint::LeftShoulder, Keypoint::LeftElbow),
    (Keypoint::LeftElbow, Keypoint::LeftWrist),
    (Keypoint::RightShoulder, Keypoint::RightElbow),
    (Keypoint::RightElbow, Keypoint::RightWrist),
];
const SWING_DIRS: [(Keypoint, Keypoint); 3] = [
    (Keypoint::RightHip, Keypoint::RightKnee),
    (Keypoint::RightKnee, Keypoint::RightAnkle),
    (Keypoint::RightAnkle, Keypoint::RightToe),
];

impl Rig {
    fn residuals(&self, t: &Targets, x: &[f64; NV], out: &mut Vec<f64>) {
        out.clear();
        let (root, q) = self.pose(x);
        let poses = self.model.forward_kinematics(&root, &q);
        let kp = self.points.points(&poses);
        // Feet.
        for side in 0..2 {
            if side == 1 && !t.double {
                continue;
            }
            for (l, p) in &self.sole[side] {
                let d = poses[*l] * p - self.stance[*l] * p;
                out.extend(d.iter().map(|v| W_FOOT * v));
            }
        }
        if let Some((ankle, toe)) = t.kick {
            for (k, target, w) in [
                (Keypoint::RightAnkle, ankle, t.kick_weight),
                (Keypoint::RightToe, toe, t.toe_weight),
            ] {
                let d = kp[k.index()] - target;
                out.extend(d.iter().map(|v| w * v));
            }
            if let Some((up, w)) = t.kick_sole {
                for (l, p) in &self.sole[1] {
                    let d = poses[*l] * p - (self.stance[*l] * p + up);
                    out.extend(d.iter().map(|v| w * v));
                }
            }
            // The swing foot's lateral axis level (the ankle roll is free otherwise).
            out.push(W_LEVEL * (poses[self.feet[1]].rotation * Vector3::y()).z);
            for p in &self.model.pads[1] {
                let z = (poses[p.link] * p.centre).z;
                out.push(W_FLOOR * (t.floor - z).max(0.0));
            }
        }
        // CoM.
        let com = self.model.com(&poses);
        let r = &t.rect;
        let m = COM_MARGIN_M;
        out.push(W_COM_HINGE * ((r[0] + m) - com.x).max(0.0));
        out.push(W_COM_HINGE * (com.x - (r[1] - m)).max(0.0));
        out.push(W_COM_HINGE * ((r[2] + m) - com.y).max(0.0));
        out.push(W_COM_HINGE * (com.y - (r[3] - m)).max(0.0));
        out.push(t.com_weight * (com.x - t.com.x));
        out.push(t.com_weight * (com.y - t.com.y));
        // Static joint torques (the support's share of the weight as the replay's
        // feed-forward has it) inside TORQUE_FRACTION of each servo's stall torque.
        let share = if t.double {
            super::replay::right_foot_share(&self.model, &poses)
        } else {
            0.0
        };
        let tau = super::replay::static_joint_torques(&self.model, &poses, share);
        let frac = TORQUE_FRACTION;
        for (j, tj) in tau.iter().enumerate() {
            if self.stall[j] > 0.0 {
                out.push(W_TORQUE * (tj.abs() / self.stall[j] - frac).max(0.0));
            }
        }
        // Self-collision.
        if t.clearance {
            let d = self.leg_clearance(&poses);
            out.push(W_CLEAR * (t.clear_m - d).max(0.0));
        }
        // Directions.
        for (a, b, h, w) in &t.dirs {
            let v = (kp[b.index()] - kp[a.index()]).normalize();
            out.extend((v - h).iter().map(|e| w * e));
        }
        // Pelvis upright and yawed.
        let up = root.rotation * Vector3::z();
        out.push(W_UPRIGHT * up.x);
        out.push(W_UPRIGHT * up.y);
        let fwd = root.rotation * Vector3::x();
        let yaw = fwd.y.atan2(fwd.x);
        let dy = (yaw - t.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        out.push(W_YAW * dy);
        // Smoothness, posture, toes flat.
        out.extend(x.iter().zip(&t.prev).map(|(a, b)| W_SMOOTH * (a - b)));
        out.extend(x.iter().zip(&self.neutral).map(|(a, b)| t.posture * (a - b)));
        for &toe in &self.toes {
            let j = self.model.links[toe].parent_joint.map(|i| self.model.joints[i].order);
            if let Some(j) = j {
                out.push(W_TOES * (x[j] - self.neutral[j]));
            }
        }
    }

    /// Damped Gauss-Newton from `x0`.
    fn solve(&self, t: &Targets, x0: &[f64; NV]) -> [f64; NV] {
        let mut x = *x0;
        self.project(&mut x);
        let mut r = Vec::new();
        self.residuals(t, &x, &mut r);
        let mut cost: f64 = r.iter().map(|v| v * v).sum();
        let mut lambda = 1e-3;
        let h = 1e-6;
        for _ in 0..LM_ITERATIONS {
            let m = r.len();
            // Central differences, the columns on every core (each column is computed
            // alone, so the result does not depend on the threads).
            let columns: Vec<Vec<f64>> = (0..NV)
                .into_par_iter()
                .map(|k| {
                    let (mut rp, mut rm) = (Vec::with_capacity(m), Vec::with_capacity(m));
                    let mut xp = x;
                    let mut xm = x;
                    xp[k] += h;
                    xm[k] -= h;
                    self.residuals(t, &xp, &mut rp);
                    self.residuals(t, &xm, &mut rm);
                    rp.iter().zip(&rm).map(|(p, q)| (p - q) / (2.0 * h)).collect()
                })
                .collect();
            let jac = DMatrix::from_vec(m, NV, columns.concat());
            let rv = DVector::from_column_slice(&r);
            let g = jac.transpose() * &rv;
            let hess = jac.transpose() * &jac;
            let mut improved = false;
            for _ in 0..12 {
                let mut a = hess.clone();
                for k in 0..NV {
                    a[(k, k)] += lambda * (1.0 + hess[(k, k)]);
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let step = chol.solve(&(-&g));
                let mut xn = x;
                for k in 0..NV {
                    xn[k] += step[k];
                }
                self.project(&mut xn);
                let mut rn = Vec::new();
                self.residuals(t, &xn, &mut rn);
                let cn: f64 = rn.iter().map(|v| v * v).sum();
                if cn < cost {
                    let gain = cost - cn;
                    x = xn;
                    r = rn;
                    cost = cn;
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = gain > 1e-12 * (1.0 + cost);
                    break;
                }
                lambda *= 8.0;
            }
            if !improved {
                break;
            }
        }
        x
    }
}

impl Rig {
    /// Solve one interval of a phase whose targets `at(u, prev)` move with `u` from the
    /// state `x` (u = 0) to u = 1: in one step, or, where that moves some joint by more
    /// than [`MAX_STEP_RAD`] (a fast moment of the human's, a pose estimate's jump, a
    /// constraint taking over), in up to [`MAX_SUBSTEPS`] sub-steps of `u`, each solved
    /// from the last, where that spreads the step (no sub-step over half of it). Played as
    /// a straight line in joint space, the poses inside a big step were never balanced;
    /// the sub-steps' are. Returns each step's `u`, its end as a fraction of the interval's
    /// time, and its state.
    fn solve_interval(&self, at: &dyn Fn(f64, [f64; NV]) -> Targets, x: &[f64; NV]) -> Vec<(f64, f64, [f64; NV])> {
        let x1 = self.solve(&at(1.0, *x), x);
        let step = joint_step(&x1, x);
        let n = ((step / MAX_STEP_RAD).ceil() as usize).clamp(1, MAX_SUBSTEPS);
        if n == 1 {
            return vec![(1.0, 1.0, x1)];
        }
        // Each sub-step's state and its largest joint step from the last.
        let mut xk = *x;
        let (steps, lens): (Vec<(f64, [f64; NV])>, Vec<f64>) = (1..=n)
            .map(|k| {
                let u = k as f64 / n as f64;
                let xn = self.solve(&at(u, xk), &xk);
                let l = joint_step(&xn, &xk);
                xk = xn;
                ((u, xn), l)
            })
            .unzip();
        // A jump the sub-steps do not spread (the solution switches branch at one u) is
        // no smoother in a shorter slot: keep the one step.
        if lens.iter().copied().fold(0.0, f64::max) > 0.5 * step {
            return vec![(1.0, 1.0, x1)];
        }
        // Each sub-step gets the interval's time in proportion to its largest joint
        // step, so that the joints move at an even pace through it (what the time
        // scaling then slows is the interval's motion, not an artefact of the split).
        // Every sub-step keeps a thousandth of an even share, so that the times increase
        // strictly even where one does not move.
        let floor = 1e-3 * lens.iter().sum::<f64>() / n as f64;
        let total: f64 = lens.iter().map(|l| l + floor).sum();
        let mut acc = 0.0;
        steps
            .into_iter()
            .zip(lens)
            .map(|((u, xs), l)| {
                acc += l + floor;
                let tu = if total > 0.0 { (acc / total).min(1.0) } else { u };
                (u, tu, xs)
            })
            .collect()
    }
}

/// Largest joint-angle difference between two states, rad (the floating base not
/// counted).
fn joint_step(a: &[f64; NV], b: &[f64; NV]) -> f64 {
    (0..JOINT_COUNT).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max)
}

/// One frame of a balanced reference while it is built.
#[derive(Debug, Clone)]
struct Frame {
    /// Time, s (unscaled until [`retime`]).
    t: f64,
    /// The solved state.
    x: [f64; NV],
    /// The key points shown for the human (retargeted; Marta's own in inserted phases).
    pts: KeypointFrame,
    /// Both feet down.
    double: bool,
    /// 0 shift-in and preload, 1 single support, 2 shift back and settle.
    seg: usize,
    /// The source clip frame (swing frames).
    source: Option<usize>,
}

impl Rig {
    /// A frame of state `x`: Marta's key points, with the kicking ankle and toe replaced
    /// by `kick` (their targets) where given.
    fn frame(&self, t: f64, x: [f64; NV], kick: Option<(Point3<f64>, Point3<f64>)>, double: bool, seg: usize) -> Frame {
        let (root, q) = self.pose(&x);
        let mut pts = self.points.points(&self.model.forward_kinematics(&root, &q));
        if let Some((a, o)) = kick {
            pts[Keypoint::RightAnkle.index()] = a;
            pts[Keypoint::RightToe.index()] = o;
        }
        Frame {
            t,
            x,
            pts,
            double,
            seg,
            source: None,
        }
    }
}

fn default_speed_fraction() -> f64 {
    SPEED_FRACTION
}

fn default_arm_weight() -> f64 {
    ARM_WEIGHT
}

/// Joint speed over its bound over the interval ending at frame `i`, between two states
/// `dt` seconds apart.
type SpeedRatio<'a> = &'a dyn Fn(usize, &[f64; NV], &[f64; NV], f64) -> f64;

/// Retime `frames` in place so that no joint exceeds its speed bound: every interval is
/// stretched by its own ratio `ratio(i, prev, next, dt)` (`i` the interval's last frame;
/// joint speed over its bound, 1 if under), and that stretch is spread over
/// [`RETIME_WINDOW_S`] either side (a running maximum over the unscaled time) so that the
/// playback speed changes gradually, never from one frame to the next. A fast moment (the
/// strike, a quick set-down) is slowed where it happens; the rest keeps its timing. Returns
/// each segment's stretch (its new length over its old, >= 1).
fn retime(frames: &mut [Frame], ratio: SpeedRatio<'_>) -> Result<[f64; 3], String> {
    let n = frames.len();
    let dt: Vec<f64> = (0..n)
        .map(|i| if i == 0 { 0.0 } else { frames[i].t - frames[i - 1].t })
        .collect();
    if dt
        .iter()
        .skip(1)
        .any(|d| d.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater))
    {
        return Err("frame times do not increase".into());
    }
    let raw: Vec<f64> = (0..n)
        .map(|i| {
            if i == 0 {
                1.0
            } else {
                ratio(i, &frames[i - 1].x, &frames[i].x, dt[i]).max(1.0)
            }
        })
        .collect();
    if !raw.iter().all(|r| r.is_finite()) {
        return Err("non-finite joint speed".into());
    }
    let t0: Vec<f64> = frames.iter().map(|f| f.t).collect();
    let mut lo = 0;
    let mut hi = 0;
    let mut stretch = vec![1.0; n];
    // Running maximum over the window (O(n * w), w a few tens of frames).
    for i in 1..n {
        while t0[lo] < t0[i] - RETIME_WINDOW_S {
            lo += 1;
        }
        while hi + 1 < n && t0[hi + 1] <= t0[i] + RETIME_WINDOW_S {
            hi += 1;
        }
        stretch[i] = raw[lo.max(1)..=hi.max(1)].iter().copied().fold(raw[i], f64::max);
    }
    let (mut old, mut new) = ([0.0_f64; 3], [0.0_f64; 3]);
    let mut t = 0.0;
    for i in 0..n {
        let d = dt[i] * stretch[i];
        t += d;
        frames[i].t = t;
        old[frames[i].seg] += dt[i];
        new[frames[i].seg] += d;
    }
    Ok(std::array::from_fn(
        |s| if old[s] > 0.0 { new[s] / old[s] } else { 1.0 },
    ))
}

/// The torso upright (the weight shifts: a robot leaning while it shifts its weight
/// tips over the support foot's edge, measured).
fn upright_torso(w: f64) -> Vec<(Keypoint, Keypoint, Vector3<f64>, f64)> {
    vec![(Keypoint::Pelvis, Keypoint::Neck, Vector3::z(), w)]
}

/// `v` tilted at most `max` from the vertical (same azimuth).
fn limit_tilt(v: &Vector3<f64>, max: f64) -> Vector3<f64> {
    let tilt = v.z.clamp(-1.0, 1.0).acos();
    if tilt <= max {
        return *v;
    }
    let h = v.xy();
    let h = if h.norm() > 1e-9 { h / h.norm() } else { Vector2::x() };
    Vector3::new(h.x * max.sin(), h.y * max.sin(), max.cos())
}

fn unit(v: Vector3<f64>) -> Vector3<f64> {
    v.try_normalize(1e-9).unwrap_or_else(Vector3::z)
}

/// A balanced reference and the servo gain profile it is to be played with.
#[derive(Debug, Clone, PartialEq)]
pub struct Balanced {
    /// The reference, carrying `gains` (its file's `"gains"`).
    pub reference: ReferenceMotion,
    /// Its gain profile ([`kick_gains`]).
    pub gains: GainProfile,
}

/// Retarget a clip to Marta by optimisation (module doc).
pub fn retarget_balanced(
    clip: &KeypointClip,
    cfg: &RobotConfig,
    model: &RobotModel,
    opts: &BalanceOptions,
) -> Result<Balanced, MotionError> {
    let rig = Rig::new(cfg, model)?;
    let mut c = clip.clone();
    let ev = events::detect(&mut c, opts.kick_foot)?;
    let fail = |m: String| MotionError::Retarget {
        clip: clip.id.clone(),
        message: m,
    };
    let f = opts.strike_speed_fraction;
    if !(f > 0.0 && f <= 1.0) {
        return Err(fail(format!("strike speed fraction {f}: not in (0, 1]")));
    }
    let w = opts.arm_weight;
    if !(w.is_finite() && w >= 0.0) {
        return Err(fail(format!("arm weight {w}: not a finite number >= 0")));
    }
    let (lift, kick, land) = (ev.lift_frame, ev.kick_frame, ev.land_frame);

    // Scale and line of play.
    let stance_kp = rig.points.points(&rig.stance);
    let robot_leg = stance_kp[Keypoint::Pelvis.index()].z
        - 0.5 * (stance_kp[Keypoint::LeftAnkle.index()].z + stance_kp[Keypoint::RightAnkle.index()].z);
    let scale = robot_leg / ev.leg_length_m;
    let travel = c.point(kick, Keypoint::RightAnkle) - c.point(lift, Keypoint::RightAnkle);
    let (dir, line) = if travel.xy().norm() > 0.02 * ev.leg_length_m {
        (travel, "kicking_foot")
    } else {
        let r = super::ik::pelvis_rotation(&c.frames[kick])
            .ok_or_else(|| fail(format!("frame {kick}: degenerate hips")))?;
        (r * Vector3::x(), "facing")
    };
    let yaw = dir.y.atan2(dir.x);
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw);

    // Human points relative to the support ankle, turned and scaled, on Marta's support ankle.
    let sup0 = stance_kp[Keypoint::LeftAnkle.index()];
    let place = |f: usize| -> KeypointFrame {
        let a = c.point(f, Keypoint::LeftAnkle);
        c.frames[f].map(|p| sup0 + turn * (p - a) * scale)
    };
    let kick_stance = (
        stance_kp[Keypoint::RightAnkle.index()],
        stance_kp[Keypoint::RightToe.index()],
    );
    let placed_lift = place(lift);
    let placed_land = place(land);
    let off_lift = [
        kick_stance.0 - placed_lift[Keypoint::RightAnkle.index()],
        kick_stance.1 - placed_lift[Keypoint::RightToe.index()],
    ];
    let off_land = [
        kick_stance.0 - placed_land[Keypoint::RightAnkle.index()],
        kick_stance.1 - placed_land[Keypoint::RightToe.index()],
    ];
    let (t_lift, t_kick, t_land) = (c.times_s[lift], c.times_s[kick], c.times_s[land]);
    // Offsets of the ankle (0) and the toe (1).
    let blend = |t: f64, i: usize| -> Vector3<f64> {
        let s = if t_land > t_lift {
            (t - t_lift) / (t_land - t_lift)
        } else {
            0.0
        };
        off_lift[i] * (1.0 - s) + off_land[i] * s
    };
    // Strike offset: the ball clear of both standing feet.
    let raw_toe = place(kick)[Keypoint::RightToe.index()] + blend(t_kick, 1);
    let strike = strike_offset(&rig, &raw_toe);
    let bump = |t: f64| -> f64 {
        if t <= t_kick {
            if t_kick > t_lift {
                min_jerk((t - t_lift) / (t_kick - t_lift))
            } else {
                1.0
            }
        } else if t_land > t_kick {
            1.0 - min_jerk((t - t_kick) / (t_land - t_kick))
        } else {
            1.0
        }
    };
    let human_dirs = |kp: &KeypointFrame, pairs: &[(Keypoint, Keypoint)], w: f64| {
        pairs
            .iter()
            .map(|&(a, b)| (a, b, unit(kp[b.index()] - kp[a.index()]), w))
            .collect::<Vec<_>>()
    };
    let human_yaw = |f: usize| -> f64 {
        super::ik::pelvis_rotation(&c.frames[f])
            .map(|r| {
                let v = turn * (r * Vector3::x());
                v.y.atan2(v.x)
            })
            .unwrap_or(0.0)
    };

    let stance_com = rig.model.com(&rig.stance);
    let stance_clear = rig.leg_clearance(&rig.stance).min(LEG_CLEARANCE_M);
    let sup = rig.support_area();
    let sup_target = Vector2::new(0.5 * (sup[0] + sup[1]), 0.5 * (sup[2] + sup[3]));
    let both = rig.double_support_area();
    let mut x = Rig::state(&rig.stance_root, &rig.neutral);

    // Every frame: (time, state, points shown, both feet down, segment). Segments:
    // 0 shift-in and preload, 1 lift-off, swing and set-down (single support),
    // 2 shift back and settle. Times here are the unscaled ones (inserted phases at
    // SHIFT_DT_S, the swing at the human's frame times); retime() slows them after.
    let mut out: Vec<Frame> = Vec::new();
    let dbl = |com: Vector2<f64>, prev: [f64; NV]| Targets {
        double: true,
        kick: None,
        kick_sole: None,
        toe_weight: 0.0,
        floor: 0.0,
        kick_weight: 0.0,
        clear_m: 0.0,
        com,
        com_weight: W_COM_PULL * 4.0,
        rect: both,
        dirs: upright_torso(W_TORSO),
        yaw: 0.0,
        clearance: false,
        prev,
        posture: W_POSTURE,
    };
    let frames_of = |s: f64| ((s / SHIFT_DT_S).round() as usize).max(1);
    // Shift-in: the CoM on a min-jerk path from the stance to the support pads' target,
    // then held there (the preload: the servos and the body settle on the support leg
    // with the kicking foot still down).
    let n_shift = frames_of(SHIFT_S);
    for k in 0..=n_shift + frames_of(PRELOAD_S) {
        let s = min_jerk((k as f64 / n_shift as f64).min(1.0));
        let com = stance_com.coords.xy() * (1.0 - s) + sup_target * s;
        x = rig.solve(&dbl(com, x), &x);
        out.push(rig.frame(k as f64 * SHIFT_DT_S, x, None, true, 0));
    }
    // The swing's targets at source frame f (u = 1) or between frames f - 1 (u = 0) and
    // f (the sub-steps of a fast moment, see MAX_STEP_RAD): the human's placed points,
    // time and yaw interpolated.
    let swing_targets = |f: usize, u: f64, prev: [f64; NV]| -> (Targets, KeypointFrame) {
        let f0 = if u < 1.0 { f.saturating_sub(1) } else { f };
        let (p0, p1) = (place(f0), place(f));
        let placed: KeypointFrame = std::array::from_fn(|i| p0[i] + (p1[i] - p0[i]) * u);
        let t = c.times_s[f0] + (c.times_s[f] - c.times_s[f0]) * u;
        let (y0, y1) = (human_yaw(f0), human_yaw(f));
        let dy = (y1 - y0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        let yaw = y0 + dy * u;
        let ankle = placed[Keypoint::RightAnkle.index()] + blend(t, 0) + strike * bump(t);
        let toe = placed[Keypoint::RightToe.index()] + blend(t, 1) + strike * bump(t);
        let mut dirs = human_dirs(&placed, &TORSO_DIRS, W_TORSO);
        for d in dirs.iter_mut() {
            d.2 = limit_tilt(&d.2, TORSO_MAX_TILT_RAD);
        }
        dirs.extend(human_dirs(&placed, &ARM_DIRS, opts.arm_weight));
        dirs.extend(human_dirs(&placed, &SWING_DIRS, W_DIR));
        let mut pts = placed;
        pts[Keypoint::RightAnkle.index()] = ankle;
        pts[Keypoint::RightToe.index()] = toe;
        let t = Targets {
            double: false,
            kick: Some((ankle, toe)),
            kick_sole: None,
            toe_weight: if f == kick && u >= 1.0 { W_STRIKE } else { W_TOE },
            floor: SWING_FLOOR_M,
            kick_weight: W_KICK,
            clear_m: LEG_CLEARANCE_M,
            com: sup_target,
            com_weight: W_COM_SINGLE,
            rect: sup,
            dirs,
            yaw: yaw.clamp(-PELVIS_MAX_YAW_RAD, PELVIS_MAX_YAW_RAD),
            clearance: true,
            prev,
            posture: W_POSTURE,
        };
        (t, pts)
    };
    // Lift-off (and, reversed, the set-down): single support, the kicking foot unloaded
    // and raised straight up off its stance place to SWING_FLOOR_M, then moved to the
    // swing's first (last) targets, the human's limb directions faded in (out): the foot
    // leaves the ground vertically, not dragged sideways while it still carries weight.
    let handover = |toward: &Targets, s: f64, prev: [f64; NV]| -> Targets {
        let up = Vector3::new(0.0, 0.0, SWING_FLOOR_M + HANDOVER_LIFT_M);
        let (a1, t1) = toward.kick.expect("a single-support target");
        let rise = min_jerk((2.0 * s).min(1.0));
        let over = min_jerk((2.0 * s - 1.0).max(0.0));
        let a0 = kick_stance.0 + up * rise;
        let t0 = kick_stance.1 + up * rise;
        let mut dirs = upright_torso(W_TORSO * (1.0 - over));
        dirs.extend(toward.dirs.iter().map(|d| (d.0, d.1, d.2, d.3 * over)));
        Targets {
            double: false,
            kick: Some((a0 + (a1 - a0) * over, t0 + (t1 - t0) * over)),
            // Near the ground the whole foot (flat, on its stance place raised), fading
            // out as it moves to the swing's pose: it lifts and lands as it stands.
            kick_sole: Some((up * rise, W_HANDOVER * (1.0 - over))),
            // The foot's targets held firmly while it rises, then handed over to the
            // swing's weights: at the end the targets are the swing frame's exactly, so
            // the solution does not jump between the phases.
            toe_weight: W_HANDOVER + (toward.toe_weight - W_HANDOVER) * over,
            floor: SWING_FLOOR_M * rise,
            kick_weight: W_HANDOVER + (toward.kick_weight - W_HANDOVER) * over,
            // Never closer than standing; LEG_CLEARANCE_M by the swing's first pose.
            clear_m: stance_clear + (LEG_CLEARANCE_M - stance_clear) * over,
            com: sup_target,
            com_weight: W_COM_SINGLE,
            rect: sup,
            dirs,
            yaw: toward.yaw * over,
            clearance: true,
            prev,
            posture: W_POSTURE,
        }
    };
    let n_hand = frames_of(HANDOVER_S);
    let (first, _) = swing_targets(lift, 1.0, x);
    let t0 = out.last().map_or(0.0, |o| o.t);
    for k in 1..=n_hand {
        let s_of = |u: f64| (k as f64 - 1.0 + u) / n_hand as f64;
        for (u, tu, xs) in rig.solve_interval(&|u, prev| handover(&first, s_of(u), prev), &x) {
            x = xs;
            let kick_pts = handover(&first, s_of(u), x).kick;
            out.push(rig.frame(t0 + (k as f64 - 1.0 + tu) * SHIFT_DT_S, x, kick_pts, false, 1));
        }
    }
    // Frame indices of the handovers' ends (sub-steps add frames) and of the start of the
    // set-down's straight descent.
    let lift_end = out.len() - 1;
    // Swing.
    let t0 = out.last().map_or(0.0, |o| o.t) + SHIFT_DT_S - c.times_s[lift];
    for f in lift..=land {
        // The first swing frame continues the lift-off's last: no interval to split.
        let steps = if f > lift {
            rig.solve_interval(&|u, prev| swing_targets(f, u, prev).0, &x)
        } else {
            vec![(1.0, 1.0, rig.solve(&swing_targets(f, 1.0, x).0, &x))]
        };
        for (u, tu, xs) in steps {
            x = xs;
            let ts = if f > lift {
                c.times_s[f - 1] + (c.times_s[f] - c.times_s[f - 1]) * tu
            } else {
                c.times_s[f]
            };
            let mut fr = rig.frame(t0 + ts, x, None, false, 1);
            fr.pts = swing_targets(f, u, x).1;
            fr.source = (u >= 1.0).then_some(f);
            out.push(fr);
        }
    }
    let (last, _) = swing_targets(land, 1.0, x);
    let t0 = out.last().map_or(0.0, |o| o.t);
    let down_start = out.len() - 1;
    let mut descent_start = down_start;
    for k in 1..=n_hand {
        if k == n_hand / 2 + 1 {
            descent_start = out.len() - 1;
        }
        let s_of = |u: f64| 1.0 - (k as f64 - 1.0 + u) / n_hand as f64;
        for (u, tu, xs) in rig.solve_interval(&|u, prev| handover(&last, s_of(u), prev), &x) {
            x = xs;
            let kick_pts = handover(&last, s_of(u), x).kick;
            out.push(rig.frame(t0 + (k as f64 - 1.0 + tu) * SHIFT_DT_S, x, kick_pts, false, 1));
        }
    }
    // Shift back: both feet down, the CoM back to the stance and the joints to the
    // neutral pose (the pull to it growing to W_NEUTRAL), so that the reference ends
    // where the robot stands: a twisted stance left over from the swing (a hip yaw of
    // 20-30 degrees, measured) would be unwound with both feet on the ground by whatever
    // returns to standing after it.
    let t0 = out.last().map_or(0.0, |o| o.t);
    let back = |p: f64, prev: [f64; NV]| {
        let s = min_jerk(p.clamp(0.0, 1.0));
        let mut t = dbl(sup_target * (1.0 - s) + stance_com.coords.xy() * s, prev);
        t.posture = W_POSTURE + (W_NEUTRAL - W_POSTURE) * s;
        t
    };
    for k in 1..=n_shift + 1 {
        let p_of = |u: f64| (k as f64 - 2.0 + u) / n_shift as f64;
        for (_, tu, xs) in rig.solve_interval(&|u, prev| back(p_of(u), prev), &x) {
            x = xs;
            out.push(rig.frame(t0 + (k as f64 - 1.0 + tu) * SHIFT_DT_S, x, None, true, 2));
        }
    }
    // Settle: both feet down, the stance CoM, the servos relaxed (see kick_gains).
    let t0 = out.last().map_or(0.0, |o| o.t);
    let n_settle = frames_of(SETTLE_S);
    for k in 1..=n_settle {
        let mut fr = out[out.len() - 1].clone();
        fr.t = t0 + k as f64 * SHIFT_DT_S;
        out.push(fr);
    }

    // Times: each interval slowed by what its fastest joint needs to stay under
    // SPEED_FRACTION of its no-load speed (retime), the strike's intervals (after the
    // lift-off's last frame, up to the human's kick instant) under strike_speed_fraction.
    let kick_index = out
        .iter()
        .position(|o| o.source == Some(kick))
        .expect("the kick frame is a swing frame");
    let ratio = |i: usize, a: &[f64; NV], b: &[f64; NV], dt: f64| -> f64 {
        let f = if i > lift_end && i <= kick_index {
            opts.strike_speed_fraction
        } else {
            SPEED_FRACTION
        };
        (0..JOINT_COUNT)
            .map(|j| (b[j] - a[j]).abs() / dt / (f * rig.no_load[j]))
            .fold(0.0, f64::max)
    };
    let seg_scale = retime(&mut out, &ratio).map_err(fail)?;
    let time_scale = seg_scale[1];
    let n_in = n_shift + frames_of(PRELOAD_S);
    let swing_first = n_in + 1;
    let swing_last = out.iter().rposition(|o| o.seg == 1).expect("single-support frames");
    let swing_range = swing_first..(swing_last + 1);
    let max_speed_ratio = (1..out.len())
        .map(|i| ratio(i, &out[i - 1].x, &out[i].x, out[i].t - out[i - 1].t))
        .fold(0.0, f64::max);
    let out: Vec<(f64, [f64; NV], KeypointFrame, bool)> =
        out.into_iter().map(|o| (o.t, o.x, o.pts, o.double)).collect();
    let t_in_end = out[n_in].0;
    let handover_s = [[t_in_end, out[lift_end].0], [out[down_start].0, out[swing_last].0]];
    let descent_s = out[descent_start].0;

    // Frames, checks.
    let mut frames = Vec::with_capacity(out.len());
    let mut com_margin = Vec::with_capacity(out.len());
    let (mut min_clear, mut slip, mut tilt) = (f64::INFINITY, 0.0_f64, 0.0_f64);
    let mut clamped_frames = vec![0; JOINT_COUNT];
    let mut ball = None;
    for (i, (t_s, xs, pts, double)) in out.iter().enumerate() {
        let (root, q) = rig.pose(xs);
        let poses = rig.model.forward_kinematics(&root, &q);
        let com = rig.model.com(&poses);
        com_margin.push(Rig::margin(if *double { &both } else { &sup }, &com));
        let (sl, ti) = rig.foot_offset(&poses, 0);
        slip = slip.max(sl);
        tilt = tilt.max(ti);
        if !double {
            min_clear = min_clear.min(rig.leg_clearance(&poses));
        }
        for j in 0..JOINT_COUNT {
            if q[j] <= rig.limits[j].0 + 1e-9 || q[j] >= rig.limits[j].1 - 1e-9 {
                clamped_frames[j] += 1;
            }
        }
        let robot_points = rig.points.points(&poses);
        if i == kick_index {
            let toe = robot_points[Keypoint::RightToe.index()];
            let prev = frames
                .last()
                .map_or(toe, |f: &ReferenceFrame| f.robot_points[Keypoint::RightToe.index()]);
            ball = Some(ball_at(&toe, &(toe - prev)));
        }
        frames.push(ReferenceFrame {
            t_s: *t_s,
            root,
            q,
            points: *pts,
            robot_points,
            com,
        });
    }
    let ball = ball.ok_or_else(|| fail("no kick frame".into()))?;
    let (ball, kick_index) = match opts.ball {
        BallPlacement::KickInstant => (ball, kick_index),
        BallPlacement::FastestLow => {
            fastest_low_contact(&rig, &frames, (swing_first + 1)..swing_last).unwrap_or((ball, kick_index))
        }
    };
    let ball_p = Point3::from(ball);
    let toe_ball = frames[swing_range]
        .iter()
        .map(|f| (f.robot_points[Keypoint::RightToe.index()] - ball_p).norm() - BALL_RADIUS_M)
        .fold(f64::INFINITY, f64::min);
    let kick_time = frames[kick_index].t_s;
    let relax_s = frames[frames.len() - 1 - n_settle].t_s;
    let info = RetargetInfo {
        kicking_foot_in_clip: ev.kicking_foot_in_clip.name().into(),
        mirrored: ev.mirrored,
        yaw_rad: -yaw,
        line_of_play: line.into(),
        scale,
        human_leg_length_m: ev.leg_length_m,
        robot_leg_length_m: robot_leg,
        scaled_pelvis_travel_m: 0.0,
        pelvis_travel_m: frames[frames.len() - 1].root.translation.x - frames[0].root.translation.x,
        travel_mode: "anchored".into(),
        pelvis_height_m: frames[0].root.translation.z,
        strike_time_s: kick_time,
        ball_m: ball,
        clamped_frames,
        clamp_excess_max_rad: vec![0.0; JOINT_COUNT],
        balance: Some(BalanceInfo {
            source_window_s: [t_lift, t_land],
            phase_ends_s: [t_in_end, frames[swing_last].t_s, relax_s],
            time_scale,
            shift_time_scale: seg_scale[0].max(seg_scale[2]),
            speed_fraction: SPEED_FRACTION,
            strike_speed_fraction: opts.strike_speed_fraction,
            arm_weight: opts.arm_weight,
            max_speed_ratio,
            com_margin_m: COM_MARGIN_M,
            support_area_m: sup,
            com_margin_per_frame_m: com_margin,
            min_leg_clearance_m: min_clear,
            support_foot_max_slip_m: slip,
            support_foot_max_tilt_deg: tilt.to_degrees(),
            kick_toe_ball_min_m: toe_ball,
            handover_s,
            stance_leg_clearance_m: rig.leg_clearance(&rig.stance),
            events: ev,
        }),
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
    let gains = kick_gains(cfg, model, descent_s, relax_s);
    Ok(Balanced {
        reference: ReferenceMotion::new(meta, frames)?.with_gains(gains.clone())?,
        gains,
    })
}

/// The ball where the kicking toe meets it: centre one radius up, along the foot's
/// horizontal motion `v`, with the toe [`BALL_PENETRATION_M`] inside, or, if the toe is
/// too high or too low for that, the centre right under or over it (as deep as it can be).
fn ball_at(toe: &Point3<f64>, v: &Vector3<f64>) -> [f64; 3] {
    let dir = Vector3::new(v.x, v.y, 0.0)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let r = BALL_RADIUS_M;
    let inside = r - BALL_PENETRATION_M;
    let dz = r - toe.z;
    let d = (inside * inside - dz * dz).max(0.0).sqrt();
    [toe.x + dir.x * d, toe.y + dir.y * d, r]
}

/// The ball on the swing's path (module doc, 7): among `swing`'s frames, the one where the
/// kicking toe moves forward (+x, the line of play) fastest while it is high enough to be
/// [`BALL_PENETRATION_M`] inside a ball lying on the ground and at most
/// [`STRIKE_TOE_MAX_Z_M`] high, with that ball clear of both feet's stance and no
/// earlier frame's knees, ankles or (before the [`STRIKE_APPROACH_S`] approach) kicking
/// toe inside it. Returns the ball's centre and the frame's index, or `None` when no frame
/// qualifies.
fn fastest_low_contact(
    rig: &Rig,
    frames: &[ReferenceFrame],
    swing: std::ops::Range<usize>,
) -> Option<([f64; 3], usize)> {
    let pt = |i: usize, k: Keypoint| frames[i].robot_points[k.index()];
    const TOUCH: [Keypoint; 6] = [
        Keypoint::RightToe,
        Keypoint::RightAnkle,
        Keypoint::RightKnee,
        Keypoint::LeftToe,
        Keypoint::LeftAnkle,
        Keypoint::LeftKnee,
    ];
    let mut best: Option<(f64, [f64; 3], usize)> = None;
    for i in swing.start.max(1)..swing.end.min(frames.len() - 1) {
        let toe = pt(i, Keypoint::RightToe);
        if toe.z > STRIKE_TOE_MAX_Z_M || toe.z < BALL_PENETRATION_M {
            continue;
        }
        let v =
            (pt(i + 1, Keypoint::RightToe) - pt(i - 1, Keypoint::RightToe)) / (frames[i + 1].t_s - frames[i - 1].t_s);
        let forward = v.x;
        if forward <= 0.0 || best.is_some_and(|(f, _, _)| forward <= f) {
            continue;
        }
        let ball = ball_at(&toe, &Vector3::new(v.x, v.y, 0.0));
        let b = Point3::from(ball);
        if !rig.ball_clear_of_stance(&b) {
            continue;
        }
        let approach_from = frames[i].t_s - STRIKE_APPROACH_S;
        let touched = (0..i).any(|j| {
            TOUCH
                .iter()
                .filter(|k| !(**k == Keypoint::RightToe && frames[j].t_s > approach_from))
                .any(|k| (pt(j, *k) - b).norm() < BALL_RADIUS_M + BALL_TOUCH_M)
        });
        if !touched {
            best = Some((forward, ball, i));
        }
    }
    best.map(|(_, ball, i)| (ball, i))
}

/// A key point this close to the ball's surface counts as touching it, m.
const BALL_TOUCH_M: f64 = 0.005;

/// Offset of the kicking toe at the kick instant that keeps the ball (placed by
/// [`ball_at`], moving +x) at least [`BALL_CLEARANCE_M`] from both standing feet's
/// capsules: first forward, then outward (-y), in 5 mm steps up to 0.3 m.
fn strike_offset(rig: &Rig, toe: &Point3<f64>) -> Vector3<f64> {
    let clear = |o: &Vector3<f64>| -> bool {
        let t = toe + o;
        rig.ball_clear_of_stance(&Point3::from(ball_at(&t, &Vector3::x())))
    };
    // The toe low enough to meet a ball lying on the ground, above the floor.
    let z = toe.z.clamp(KICK_TOE_MAX_Z_M - 0.01, KICK_TOE_MAX_Z_M);
    let lift = Vector3::new(0.0, 0.0, z - toe.z);
    for i in 0..60 {
        for k in 0..=i {
            // Prefer forward (k) over outward (i - k).
            let o = lift + Vector3::new(0.005 * k as f64, -0.005 * (i - k) as f64, 0.0);
            if clear(&o) {
                return o;
            }
        }
    }
    lift
}

/// The gain profile of a balanced kick: every MX servo (the support leg's first: at
/// P = 64 a leg is less stiff than gravity, issue 10) at [`MAX_P_GAIN`] from the start
/// of the weight shift; from `landing_s` (the set-down's straight descent) the kicking
/// leg back at its configured P, so that the foot meets the ground compliant instead
/// of pushing the body over the support foot's edge (measured open-loop: at P = 254 the
/// landing foot lifts the robot's kicking side and it rolls out over the support foot in
/// the shift back); every servo at its configured P from `relax_s` on (both feet down,
/// the CoM back over the stance). Through the whole clip every MX servo runs with D =
/// [`KICK_D_GAIN`]: the strike starts a sideways sway of the stiff robot (period ~1 s)
/// that back-EMF alone (D = 0) damps at a ratio of ~0.05, and it grows until the support
/// foot rolls out.
pub fn kick_gains(cfg: &RobotConfig, model: &RobotModel, landing_s: f64, relax_s: f64) -> GainProfile {
    let base = configured_p_gains(cfg);
    let mut stiff = base;
    for p in stiff.iter_mut().filter(|p| **p != 0) {
        *p = MAX_P_GAIN;
    }
    let mut landing = stiff;
    for j in &model.joints {
        if model.links[j.child].group == BodyGroup::RightLeg {
            landing[j.order] = base[j.order];
        }
    }
    let damped = Some(base.map(|p| if p == 0 { 0 } else { KICK_D_GAIN }));
    let mut phases = vec![GainPhase {
        name: "kick_stiff".into(),
        from_s: 0.0,
        p_gain: stiff,
        d_gain: damped,
    }];
    if landing_s < relax_s {
        phases.push(GainPhase {
            name: "landing".into(),
            from_s: landing_s,
            p_gain: landing,
            d_gain: damped,
        });
    }
    phases.push(GainPhase {
        name: "both_feet_down".into(),
        from_s: relax_s,
        p_gain: base,
        d_gain: damped,
    });
    GainProfile { phases }
}
