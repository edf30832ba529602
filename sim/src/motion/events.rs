//! Making sense of a kick clip (issue 10, item 2), for any [`KeypointClip`] source:
//! which foot kicks, when each foot is on the ground, the kick instant, the ball.
//!
//! ```text
//! ground        the 5th percentile of the lower ankle's height over the clip
//! contact       a foot is down where its ankle is within CONTACT_HEIGHT_LEGS leg lengths
//!               of the ground and moves slower than CONTACT_SPEED_LEGS_S leg lengths/s
//!               (ProtoMotions' 0.08 m and 0.1 m/s at human scale, loosened for video
//!               noise), then a 5-frame majority filter removes one- and two-frame flickers
//! kicking foot  the ankle with the higher peak horizontal speed relative to the mid-hip
//!               (independent of how the root translation was recovered); `--kick-foot`
//!               overrides it. A left-footed kick is mirrored (y -> -y, left <-> right,
//!               [`KeypointClip::mirror`]) so Marta always kicks with her right foot, the
//!               left foot supporting; `mirrored` says so in the reference file.
//! kick instant  the frame of the kicking ankle's peak speed relative to the support ankle
//! swing         lift-off = the first frame after the kicking foot's last contact before
//!               the kick, landing = its first contact after (the clip's ends if none)
//! ball          where the kicking foot meets it: the kicking toe at the kick instant,
//!               moved by the ball's radius along the foot's horizontal velocity, resting
//!               on the ground (human scale here; the retarget places Marta's ball the
//!               same way from her own foot)
//! ```

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::keypoints::{Keypoint, KeypointClip};
use super::MotionError;
use crate::robot::BALL_RADIUS_M;

/// Contact height threshold, in human leg lengths above the ground (0.09 m for a 0.9 m leg).
pub const CONTACT_HEIGHT_LEGS: f64 = 0.10;
/// Contact speed threshold, in human leg lengths per second (0.9 m/s for a 0.9 m leg):
/// video landmarks jitter by several cm per frame, mocap far less.
pub const CONTACT_SPEED_LEGS_S: f64 = 1.0;
/// Fewest single-support frames (kicking foot up) a clip needs.
pub const MIN_SWING_FRAMES: usize = 3;

/// Which foot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Foot {
    /// Left.
    Left,
    /// Right.
    Right,
}

impl Foot {
    /// `"left"` or `"right"`.
    pub const fn name(self) -> &'static str {
        match self {
            Foot::Left => "left",
            Foot::Right => "right",
        }
    }
}

/// How to choose the kicking foot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KickFoot {
    /// From the motion (module doc).
    Auto,
    /// Given.
    Given(Foot),
}

/// What a clip shows, after mirroring to a right-footed kick (module doc). Frames index
/// the clip; the support foot is the left, the kicking foot the right.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipEvents {
    /// The foot that kicks in the source clip.
    pub kicking_foot_in_clip: Foot,
    /// `"auto"` or `"given"`.
    pub kicking_foot_from: String,
    /// True if the clip was mirrored to make the kick right-footed.
    pub mirrored: bool,
    /// Ground height in the clip's frame, m.
    pub ground_z_m: f64,
    /// Human leg length (pelvis to ankle along the leg, median), m.
    pub leg_length_m: f64,
    /// Per frame: the support (left) foot is on the ground.
    pub support_contact: Vec<bool>,
    /// Per frame: the kicking (right) foot is on the ground.
    pub kick_contact: Vec<bool>,
    /// First frame of the swing (kicking foot off the ground).
    pub lift_frame: usize,
    /// Frame of the kick instant.
    pub kick_frame: usize,
    /// Last frame of the swing (the kicking foot lands on the next, or the clip ends).
    pub land_frame: usize,
    /// Time of the kick instant in the clip, s.
    pub kick_time_s: f64,
    /// Ball centre at the kick instant (human scale, the clip's frame), m.
    pub ball_m: [f64; 3],
}

fn speeds(clip: &KeypointClip, f: impl Fn(usize) -> Vector3<f64>, horizontal: bool) -> Vec<f64> {
    let n = clip.len();
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let d = f(b) - f(a);
            let d = if horizontal { d.xy().norm() } else { d.norm() };
            d / (clip.times_s[b] - clip.times_s[a])
        })
        .collect()
}

fn argmax(v: &[f64]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

/// Median over frames of the pelvis-to-ankle length along the legs, m.
pub fn leg_length(clip: &KeypointClip) -> f64 {
    let mut per_frame: Vec<f64> = (0..clip.len())
        .map(|f| {
            let p = |k: Keypoint| clip.point(f, k);
            let side = |hip, knee, ankle| (p(hip) - p(knee)).norm() + (p(knee) - p(ankle)).norm();
            let mid_hip = Point3::from((p(Keypoint::LeftHip).coords + p(Keypoint::RightHip).coords) * 0.5);
            let drop = (p(Keypoint::Pelvis) - mid_hip).norm();
            drop + 0.5
                * (side(Keypoint::LeftHip, Keypoint::LeftKnee, Keypoint::LeftAnkle)
                    + side(Keypoint::RightHip, Keypoint::RightKnee, Keypoint::RightAnkle))
        })
        .collect();
    per_frame.sort_by(f64::total_cmp);
    per_frame[per_frame.len() / 2]
}

/// The foot whose ankle has the higher peak horizontal speed relative to the mid-hip.
pub fn kicking_foot(clip: &KeypointClip) -> Foot {
    let rel = |k: Keypoint| {
        move |f: usize| {
            let mid = (clip.point(f, Keypoint::LeftHip).coords + clip.point(f, Keypoint::RightHip).coords) * 0.5;
            clip.point(f, k).coords - mid
        }
    };
    let l = speeds(clip, rel(Keypoint::LeftAnkle), true);
    let r = speeds(clip, rel(Keypoint::RightAnkle), true);
    if r[argmax(&r)] >= l[argmax(&l)] {
        Foot::Right
    } else {
        Foot::Left
    }
}

/// 5-frame majority filter (the ends use what they have).
fn majority(v: &[bool]) -> Vec<bool> {
    (0..v.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(2), (i + 3).min(v.len()));
            let on = v[a..b].iter().filter(|x| **x).count();
            2 * on > b - a
        })
        .collect()
}

/// Find the events of `clip`, mirroring it in place if the kick is left-footed, so that
/// the returned events are those of a right-footed kick. Refuses a clip with no swing of
/// at least [`MIN_SWING_FRAMES`] frames around the kick, or with no support contact.
pub fn detect(clip: &mut KeypointClip, kick: KickFoot) -> Result<ClipEvents, MotionError> {
    clip.validate()?;
    let id = clip.id.clone();
    let fail = |m: String| MotionError::Retarget {
        clip: id.clone(),
        message: m,
    };
    let (foot, from) = match kick {
        KickFoot::Auto => (kicking_foot(clip), "auto"),
        KickFoot::Given(f) => (f, "given"),
    };
    let mirrored = foot == Foot::Left;
    if mirrored {
        clip.mirror();
    }
    let (kick_ankle, sup_ankle, kick_toe) = (Keypoint::RightAnkle, Keypoint::LeftAnkle, Keypoint::RightToe);
    let n = clip.len();
    let leg = leg_length(clip);
    if leg.partial_cmp(&1e-3) != Some(std::cmp::Ordering::Greater) {
        return Err(fail(format!("the human leg length is {leg} m")));
    }
    let mut lows: Vec<f64> = (0..n)
        .map(|f| {
            clip.point(f, Keypoint::LeftAnkle)
                .z
                .min(clip.point(f, Keypoint::RightAnkle).z)
        })
        .collect();
    lows.sort_by(f64::total_cmp);
    let ground = lows[n / 20];
    let contact = |k: Keypoint| {
        let v = speeds(clip, |f| clip.point(f, k).coords, false);
        let raw: Vec<bool> = (0..n)
            .map(|f| clip.point(f, k).z - ground < CONTACT_HEIGHT_LEGS * leg && v[f] < CONTACT_SPEED_LEGS_S * leg)
            .collect();
        majority(&raw)
    };
    let support_contact = contact(sup_ankle);
    let kick_contact = contact(kick_ankle);
    let rel = speeds(clip, |f| clip.point(f, kick_ankle) - clip.point(f, sup_ankle), false);
    let kick_frame = argmax(&rel);
    if kick_contact[kick_frame] {
        return Err(fail(format!(
            "the kicking ({}) foot is on the ground at its fastest (frame {kick_frame}): no kick found",
            foot.name()
        )));
    }
    // The swing: the kicking foot off the ground around the kick, inside the support
    // foot's contact around the kick (a run-up's steps before the plant are not the kick).
    let mut lift_frame = (0..kick_frame).rev().find(|&f| kick_contact[f]).map_or(0, |f| f + 1);
    let mut land_frame = (kick_frame + 1..n).find(|&f| kick_contact[f]).map_or(n - 1, |f| f - 1);
    let plant = (0..=kick_frame).rev().find(|&f| support_contact[f]).map(|last| {
        let first = (0..=last)
            .rev()
            .take_while(|&f| support_contact[f])
            .last()
            .unwrap_or(last);
        let end = (last..n).take_while(|&f| support_contact[f]).last().unwrap_or(last);
        (first, end)
    });
    if let Some((first, end)) = plant {
        lift_frame = lift_frame.max(first);
        land_frame = land_frame.min(end.max(kick_frame + 1).min(n - 1));
    }
    if land_frame + 1 - lift_frame < MIN_SWING_FRAMES {
        return Err(fail(format!(
            "the kicking foot is off the ground for {} frame(s) ({lift_frame}..={land_frame}), fewer than {MIN_SWING_FRAMES}",
            land_frame + 1 - lift_frame
        )));
    }
    if !support_contact[kick_frame] && !support_contact[lift_frame..=land_frame].iter().any(|c| *c) {
        return Err(fail(format!(
            "the support foot never touches the ground during the swing (frames {lift_frame}..={land_frame}): a jump, not a kick"
        )));
    }
    // Ball: the kicking toe at the kick instant, one radius ahead (a real ball: the
    // human kicked one).
    let toe = clip.point(kick_frame, kick_toe);
    let (a, b) = (kick_frame.saturating_sub(1), (kick_frame + 1).min(n - 1));
    let v = clip.point(b, kick_toe) - clip.point(a, kick_toe);
    let dir = Vector3::new(v.x, v.y, 0.0)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let r = BALL_RADIUS_M;
    let ball = Point3::new(toe.x + dir.x * r, toe.y + dir.y * r, ground + r);
    Ok(ClipEvents {
        kicking_foot_in_clip: foot,
        kicking_foot_from: from.into(),
        mirrored,
        ground_z_m: ground,
        leg_length_m: leg,
        support_contact,
        kick_contact,
        lift_frame,
        kick_frame,
        land_frame,
        kick_time_s: clip.times_s[kick_frame],
        ball_m: ball.coords.into(),
    })
}
