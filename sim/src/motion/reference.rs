//! [`ReferenceMotion`]: the retargeted kick Marta imitates, sampled at any time.
//!
//! Frames hold joint angles (rad, joint order), the root (pelvis link) pose, the
//! retargeted key points (Procedure-2 targets), Marta's own key points and CoM for those
//! angles (forward kinematics: the Procedure-1 targets), at their times `t_n`.
//!
//! Sampling (thesis 4.5.2, Eq. 23-24): the phase `phase(t) = (t mod T) / T` in [0, 1),
//! `T` the clip's duration (last frame time); `p_norm = phase * T`;
//! `dt_blend = (p_norm - t_n) / (t_n+1 - t_n)` for the frames around `p_norm`;
//! positions, angles and velocities blend linearly
//! (`(1 - dt_blend) * frame_n + dt_blend * frame_n+1`), the root orientation by slerp.
//! Velocities are finite differences at the frames (central inside, one-sided at the
//! ends), then blended the same way.
//!
//! Looping: cycle `k = floor(t / T)` is shifted in x and y by `k` times the clip's net
//! pelvis travel (last frame - first frame), so the reference walks on with the robot
//! instead of jumping back (thesis 4.5.2, "an offset position for the X and Y axes").
//! The pose itself jumps from the last frame to the first at each cycle boundary (a kick
//! is not a cyclic motion); inside a cycle every quantity is continuous.
//!
//! Servo stiffness: a reference may carry a [`GainProfile`] (the file's `"gains"` key,
//! in clip time, MX P gain register units). A file without one means the gains of
//! `marta.toml`: [`ReferenceMotion::gain_profile`] resolves either against the robot, and
//! [`ReferenceMotion::check_robot`] validates a carried one.

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use marta_runtime::gains::GainProfile;
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::keypoints::{Keypoint, KeypointFrame, KEYPOINT_COUNT};
use super::MotionError;

/// Format tag of the JSON file.
pub const FORMAT: &str = "marta-reference-motion/1";

/// The shortest step between two frames, s (a tenth of a millisecond: ten times finer than
/// the physics step, a hundred than any control period).
pub const MIN_FRAME_STEP_S: f64 = 1e-4;

/// How far a root quaternion's norm may be from 1 (files write 6 or more significant
/// digits; a normalised quaternion printed with 6 decimals is within 1e-5).
pub const QUAT_NORM_TOLERANCE: f64 = 1e-3;

/// Longest reference, s (one kick lasts a few seconds; an episode at most 20 s).
pub const MAX_DURATION_S: f64 = 60.0;

/// How far outside a joint's limits a reference angle may be, rad (the retargeter clamps
/// to the limits exactly; this only absorbs rounding).
pub const LIMIT_TOLERANCE_RAD: f64 = 1e-9;

/// Which retargeting the policy imitates (thesis 4.5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "u8", try_from = "u8")]
pub enum Procedure {
    /// Procedure-1: joint angles by IK; positional targets are Marta's own (FK of the angles).
    One,
    /// Procedure-2: the rescaled 3D key points are the targets.
    Two,
}

impl From<Procedure> for u8 {
    fn from(p: Procedure) -> u8 {
        match p {
            Procedure::One => 1,
            Procedure::Two => 2,
        }
    }
}

impl TryFrom<u8> for Procedure {
    type Error = String;
    fn try_from(v: u8) -> Result<Self, String> {
        match v {
            1 => Ok(Procedure::One),
            2 => Ok(Procedure::Two),
            other => Err(format!("procedure {other} is neither 1 nor 2")),
        }
    }
}

/// What was done to the clip, for the record (and the policy's metadata).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetargetInfo {
    /// The foot that kicks in the source clip (`"left"` or `"right"`).
    pub kicking_foot_in_clip: String,
    /// True if the clip was mirrored to make it right-footed.
    pub mirrored: bool,
    /// Rotation about z applied to put the player-ball line on +x, rad.
    pub yaw_rad: f64,
    /// What defined the player-ball line (`"kicking_foot"`, `"pelvis"` or `"facing"`).
    pub line_of_play: String,
    /// Uniform scale applied to the human, robot m per human m.
    pub scale: f64,
    /// Human leg length (pelvis to ankle along the leg, median over frames), m.
    pub human_leg_length_m: f64,
    /// Marta's leg length (pelvis origin to the ankle pitch axis, zero pose), m.
    pub robot_leg_length_m: f64,
    /// Pelvis travel along x of the scaled clip before normalising, m.
    pub scaled_pelvis_travel_m: f64,
    /// Pelvis travel along x after normalising (thesis 5.3: 0.5 m), m.
    pub pelvis_travel_m: f64,
    /// How the travel was normalised: `"scaled"` (pelvis x offsets scaled), `"ramp"`
    /// (a linear drift added: the clip had no travel of its own) or `"none"`.
    pub travel_mode: String,
    /// Pelvis height at frame 0 (Marta standing in the first pose on the ground), m.
    pub pelvis_height_m: f64,
    /// Time of the strike (the kicking ankle's peak horizontal speed), s.
    pub strike_time_s: f64,
    /// Ball centre at the start: 0.30 m ahead (+x) of Marta's right ankle at frame 0, m.
    pub ball_m: [f64; 3],
    /// Per joint (joint order): frames whose IK angle was clamped to a limit.
    pub clamped_frames: Vec<usize>,
    /// Per joint: the largest amount the IK angle went past a limit, rad.
    pub clamp_excess_max_rad: Vec<f64>,
    /// What the balanced (optimising) retarget did and held; absent for the per-joint IK.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub balance: Option<super::balance::BalanceInfo>,
}

/// One frame of a reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceFrame {
    /// Time, s (the first frame at 0).
    pub t_s: f64,
    /// Root (pelvis link) pose in the world.
    pub root: Isometry3<f64>,
    /// Joint angles, rad, joint order.
    pub q: [f64; JOINT_COUNT],
    /// Retargeted human key points (Procedure-2 targets), world, m.
    pub points: KeypointFrame,
    /// Marta's key points at `root`, `q` (forward kinematics), world, m.
    pub robot_points: KeypointFrame,
    /// Marta's centre of mass at `root`, `q`, world, m.
    pub com: Point3<f64>,
}

/// Largest coordinate of a position in a reference, m (the robot kicks within metres of
/// the origin).
pub const MAX_POSITION_M: f64 = 100.0;

impl ReferenceFrame {
    /// The first field that is not finite (or a position beyond [`MAX_POSITION_M`]).
    fn non_finite(&self) -> Option<&'static str> {
        let pos_ok = |v: &[f64]| v.iter().all(|x| x.abs() <= MAX_POSITION_M);
        let r = self.root.rotation;
        if !self.t_s.is_finite() {
            Some("t_s is not finite")
        } else if !self.q.iter().all(|q| q.is_finite()) {
            Some("q_rad is not finite")
        } else if !pos_ok(self.root.translation.vector.as_slice()) {
            Some("root_pos_m is not finite or beyond 100 m")
        } else if ![r.w, r.i, r.j, r.k].iter().all(|x| x.is_finite()) {
            Some("root_quat_wxyz is not finite")
        } else if !self.points.iter().all(|p| pos_ok(p.coords.as_slice())) {
            Some("points_m is not finite or beyond 100 m")
        } else if !self.robot_points.iter().all(|p| pos_ok(p.coords.as_slice())) {
            Some("robot_points_m is not finite or beyond 100 m")
        } else if !pos_ok(self.com.coords.as_slice()) {
            Some("com_m is not finite or beyond 100 m")
        } else {
            None
        }
    }
}

/// Finite-difference velocities of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rates {
    qd: [f64; JOINT_COUNT],
    root_linvel: Vector3<f64>,
    root_angvel: Vector3<f64>,
    com_vel: Vector3<f64>,
}

/// The reference at one instant (no allocation: fixed-size arrays).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceSample {
    /// The time asked for, s.
    pub t_s: f64,
    /// Phase in the clip, [0, 1).
    pub phase: f64,
    /// Which cycle (0 for the first pass through the clip).
    pub cycle: u64,
    /// Root (pelvis link) pose.
    pub root: Isometry3<f64>,
    /// Root linear velocity, world, m/s.
    pub root_linvel: Vector3<f64>,
    /// Root angular velocity, world, rad/s.
    pub root_angvel: Vector3<f64>,
    /// Joint angles, rad, joint order.
    pub q: [f64; JOINT_COUNT],
    /// Joint velocities, rad/s, joint order.
    pub qd: [f64; JOINT_COUNT],
    /// Retargeted human key points, world, m.
    pub points: KeypointFrame,
    /// Marta's key points for `root`, `q` at the frames, blended linearly between them
    /// like the retargeted points (so between frames they are not exactly the forward
    /// kinematics of the blended angles: on the DeepMimic kick at 30 FPS the two differ
    /// by up to 2 cm at the ankles mid-way through the swing), world, m.
    pub robot_points: KeypointFrame,
    /// Marta's centre of mass, world, m.
    pub com: Point3<f64>,
    /// Its velocity, m/s.
    pub com_vel: Vector3<f64>,
}

impl ReferenceSample {
    /// A key point of the retargeted human.
    pub fn point(&self, k: Keypoint) -> Point3<f64> {
        self.points[k.index()]
    }
}

/// What a reference is and where it came from (everything but the frames).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceMeta {
    /// Clip id (the policy contract's "reference clip").
    pub clip_id: String,
    /// Where the clip came from (format, path, content hash).
    pub source: String,
    /// What the policy imitates.
    pub procedure: Procedure,
    /// Joint names, joint order (checked against the robot with [`ReferenceMotion::check_robot`]).
    pub joint_names: Vec<String>,
    /// Which key points were data (the rest estimated).
    pub measured: [bool; KEYPOINT_COUNT],
    /// [`marta_runtime::contract::robot_hash`] of the robot it was made for (joint names,
    /// servo models, limits, gains, neutral pose; FNV-1a 64, hex): a reference for
    /// another robot is refused by [`ReferenceMotion::check_robot`].
    pub robot_config_fnv1a64: String,
    /// The retargeting record.
    pub retarget: RetargetInfo,
}

/// A reference motion for Marta.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceMotion {
    /// Id, source and the retargeting record.
    pub meta: ReferenceMeta,
    frames: Vec<ReferenceFrame>,
    rates: Vec<Rates>,
    cycle_offset: Vector2<f64>,
    /// The servo gain schedule the reference carries; `None` = the configured gains.
    gains: Option<GainProfile>,
}

fn fd(a: f64, b: f64, dt: f64) -> f64 {
    (b - a) / dt
}

impl ReferenceMotion {
    /// Build from frames (at least two, times strictly increasing from 0); velocities
    /// are computed here.
    pub fn new(meta: ReferenceMeta, frames: Vec<ReferenceFrame>) -> Result<Self, MotionError> {
        let bad = |m: String| MotionError::Retarget {
            clip: meta.clip_id.clone(),
            message: m,
        };
        if frames.len() < 2 {
            return Err(bad(format!("{} frame(s); a reference needs at least 2", frames.len())));
        }
        if frames[0].t_s != 0.0 {
            return Err(bad(format!("the first frame is at {} s, not 0", frames[0].t_s)));
        }
        if let Some(i) = frames
            .windows(2)
            .position(|w| w[1].t_s.partial_cmp(&w[0].t_s) != Some(std::cmp::Ordering::Greater))
        {
            return Err(bad(format!(
                "frame times are not strictly increasing at frame {}",
                i + 1
            )));
        }
        // A step shorter than this is no motion a servo could follow, and it makes every
        // velocity and interpolation weight meaningless (1e-300 s was accepted).
        if let Some(i) = frames.windows(2).position(|w| {
            (w[1].t_s - w[0].t_s)
                .partial_cmp(&MIN_FRAME_STEP_S)
                .is_none_or(|o| o.is_lt())
        }) {
            return Err(bad(format!(
                "frames {i} and {} are {} s apart, less than {MIN_FRAME_STEP_S} s",
                i + 1,
                frames[i + 1].t_s - frames[i].t_s
            )));
        }
        if let Some((i, what)) = frames
            .iter()
            .enumerate()
            .find_map(|(i, f)| f.non_finite().map(|w| (i, w)))
        {
            return Err(bad(format!("frame {i}: {what}")));
        }
        let d = frames[frames.len() - 1].t_s;
        // Refused when longer, or NaN (frames are finite by now; the check stays whole).
        if d.partial_cmp(&MAX_DURATION_S).is_none_or(|o| o.is_gt()) {
            let d = if d.abs() < 1e9 {
                format!("{d}")
            } else {
                format!("{d:e}")
            };
            return Err(bad(format!(
                "the last frame is at {d} s; a reference lasts at most {MAX_DURATION_S} s"
            )));
        }
        if meta.joint_names.len() != JOINT_COUNT {
            return Err(bad(format!(
                "{} joint names, the robot has {JOINT_COUNT}",
                meta.joint_names.len()
            )));
        }
        let n = frames.len();
        let rates = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                let (fa, fb) = (&frames[a], &frames[b]);
                let dt = fb.t_s - fa.t_s;
                let rel = fb.root.rotation * fa.root.rotation.inverse();
                Rates {
                    qd: std::array::from_fn(|j| fd(fa.q[j], fb.q[j], dt)),
                    root_linvel: (fb.root.translation.vector - fa.root.translation.vector) / dt,
                    root_angvel: rel.scaled_axis() / dt,
                    com_vel: (fb.com - fa.com) / dt,
                }
            })
            .collect();
        let (first, last) = (
            &frames[0].root.translation.vector,
            &frames[n - 1].root.translation.vector,
        );
        let cycle_offset = Vector2::new(last.x - first.x, last.y - first.y);
        Ok(ReferenceMotion {
            meta,
            frames,
            rates,
            cycle_offset,
            gains: None,
        })
    }

    /// Give the reference a servo gain schedule (clip time), or take it away (`None`: the
    /// configured gains). Refused if the schedule is malformed or a phase starts at or
    /// after the clip's end (it would never be in force); the values are checked against
    /// the robot by [`ReferenceMotion::check_robot`].
    pub fn set_gains(&mut self, gains: Option<GainProfile>) -> Result<(), MotionError> {
        if let Some(g) = &gains {
            let bad = |message: String| MotionError::Retarget {
                clip: self.meta.clip_id.clone(),
                message,
            };
            g.check_shape().map_err(|e| bad(e.to_string()))?;
            let d = self.duration_s();
            if let Some(p) = g.phases.iter().find(|p| !(p.from_s.is_finite() && p.from_s < d)) {
                return Err(bad(format!(
                    "gain profile phase \"{}\" starts at {} s, at or after the clip's end ({d} s)",
                    p.name, p.from_s
                )));
            }
        }
        self.gains = gains;
        Ok(())
    }

    /// [`ReferenceMotion::set_gains`] by value, for building.
    pub fn with_gains(mut self, gains: GainProfile) -> Result<Self, MotionError> {
        self.set_gains(Some(gains))?;
        Ok(self)
    }

    /// The gain schedule the reference carries (`None`: the configured gains).
    pub fn gains(&self) -> Option<&GainProfile> {
        self.gains.as_ref()
    }

    /// The gain schedule to run the clip with on `cfg`'s robot: the carried one, or one
    /// phase at `marta.toml`'s gains. Check it first with [`ReferenceMotion::check_robot`].
    pub fn gain_profile(&self, cfg: &RobotConfig) -> GainProfile {
        self.gains.clone().unwrap_or_else(|| GainProfile::constant(cfg))
    }

    /// The frames.
    pub fn frames(&self) -> &[ReferenceFrame] {
        &self.frames
    }

    /// Duration of one cycle (the last frame's time), s.
    pub fn duration_s(&self) -> f64 {
        self.frames[self.frames.len() - 1].t_s
    }

    /// Net pelvis travel of one cycle in x and y, m: the offset added per cycle.
    pub fn cycle_offset(&self) -> Vector2<f64> {
        self.cycle_offset
    }

    /// Cycle and time into it, `t = cycle * T + p_norm` with `p_norm` in [0, T) (negative
    /// times count as 0). In the first cycle `p_norm` is `t` itself, bit for bit.
    fn split(&self, t_s: f64) -> (u64, f64) {
        let d = self.duration_s();
        let t = t_s.max(0.0);
        let mut cycle = (t / d).floor();
        let mut p = t - cycle * d;
        if p >= d {
            cycle += 1.0;
            p -= d;
        } else if p < 0.0 {
            cycle -= 1.0;
            p += d;
        }
        (cycle as u64, p.clamp(0.0, d))
    }

    /// Phase of time `t` in the clip, in [0, 1) (negative times count as 0).
    pub fn phase(&self, t_s: f64) -> f64 {
        let ph = self.split(t_s).1 / self.duration_s();
        if ph >= 1.0 {
            0.0
        } else {
            ph
        }
    }

    /// The cycle that time `t` falls in.
    pub fn cycle(&self, t_s: f64) -> u64 {
        self.split(t_s).0
    }

    /// The reference at time `t` (thesis Eq. 23-24, looping with the pelvis offset).
    pub fn sample(&self, t_s: f64) -> ReferenceSample {
        let (cycle, p_norm) = self.split(t_s);
        let phase = self.phase(t_s);
        let n = self.frames.len();
        let k = self.frames.partition_point(|f| f.t_s <= p_norm).clamp(1, n - 1) - 1;
        let (f0, f1) = (&self.frames[k], &self.frames[k + 1]);
        let (r0, r1) = (&self.rates[k], &self.rates[k + 1]);
        // Eq. 23.
        let b = ((p_norm - f0.t_s) / (f1.t_s - f0.t_s)).clamp(0.0, 1.0);
        // Eq. 24.
        let lerp = |a: f64, c: f64| (1.0 - b) * a + b * c;
        let lerpv = |a: &Vector3<f64>, c: &Vector3<f64>| a * (1.0 - b) + c * b;
        let off = self.cycle_offset * cycle as f64;
        let shift = Vector3::new(off.x, off.y, 0.0);
        let lerpp = |a: &Point3<f64>, c: &Point3<f64>| Point3::from(lerpv(&a.coords, &c.coords) + shift);
        let rot = f0.root.rotation.slerp(&f1.root.rotation, b);
        let pos = lerpv(&f0.root.translation.vector, &f1.root.translation.vector) + shift;
        ReferenceSample {
            t_s,
            phase,
            cycle,
            root: Isometry3::from_parts(Translation3::from(pos), rot),
            root_linvel: lerpv(&r0.root_linvel, &r1.root_linvel),
            root_angvel: lerpv(&r0.root_angvel, &r1.root_angvel),
            q: std::array::from_fn(|j| lerp(f0.q[j], f1.q[j])),
            qd: std::array::from_fn(|j| lerp(r0.qd[j], r1.qd[j])),
            points: std::array::from_fn(|i| lerpp(&f0.points[i], &f1.points[i])),
            robot_points: std::array::from_fn(|i| lerpp(&f0.robot_points[i], &f1.robot_points[i])),
            com: lerpp(&f0.com, &f1.com),
            com_vel: lerpv(&r0.com_vel, &r1.com_vel),
        }
    }

    /// The positions the policy's pose and end-effector terms compare against:
    /// Marta's own (FK of the angles) for Procedure-1, the rescaled human's for Procedure-2.
    pub fn position_targets<'a>(&self, s: &'a ReferenceSample) -> &'a KeypointFrame {
        match self.meta.procedure {
            Procedure::One => &s.robot_points,
            Procedure::Two => &s.points,
        }
    }

    /// Refuse a reference made for another robot: another joint order (naming the first
    /// difference), an angle outside a joint's limits (naming the frame and joint), or
    /// another robot hash.
    pub fn check_robot(&self, cfg: &RobotConfig) -> Result<(), MotionError> {
        let m = &self.meta;
        for (i, (mine, theirs)) in m.joint_names.iter().zip(cfg.joint_names()).enumerate() {
            if mine != theirs {
                return Err(MotionError::Mismatch {
                    clip: m.clip_id.clone(),
                    message: format!("joint {i} is \"{mine}\" in the reference, \"{theirs}\" in marta.toml"),
                });
            }
        }
        if cfg.joints.len() != m.joint_names.len() {
            return Err(MotionError::Mismatch {
                clip: m.clip_id.clone(),
                message: format!(
                    "{} joints in the reference, {} in marta.toml",
                    m.joint_names.len(),
                    cfg.joints.len()
                ),
            });
        }
        for (i, f) in self.frames.iter().enumerate() {
            for (j, (q, joint)) in f.q.iter().zip(&cfg.joints).enumerate() {
                // Written so that NaN fails (from_json refuses it before this).
                if !(*q >= joint.min_rad - LIMIT_TOLERANCE_RAD && *q <= joint.max_rad + LIMIT_TOLERANCE_RAD) {
                    return Err(MotionError::Mismatch {
                        clip: m.clip_id.clone(),
                        message: format!(
                            "frame {i} (t = {} s): joint {j} \"{}\" at {q} rad is outside its limits [{}, {}] rad",
                            f.t_s, joint.name, joint.min_rad, joint.max_rad
                        ),
                    });
                }
            }
        }
        let hash = marta_runtime::contract::robot_hash(cfg);
        if m.robot_config_fnv1a64 != hash {
            return Err(MotionError::Mismatch {
                clip: m.clip_id.clone(),
                message: format!(
                    "made for robot hash {}, this marta.toml has {hash} (joints, servos, limits, gains or neutral pose differ: retarget it again)",
                    m.robot_config_fnv1a64
                ),
            });
        }
        if let Some(g) = &self.gains {
            g.validate(cfg).map_err(|e| MotionError::Mismatch {
                clip: m.clip_id.clone(),
                message: e.to_string(),
            })?;
        }
        Ok(())
    }

    /// The JSON document (see [`FORMAT`]).
    /// One frame per line, the header pretty-printed.
    pub fn to_json(&self) -> String {
        let m = &self.meta;
        let mut file = File {
            format: FORMAT.to_string(),
            clip: ClipMeta {
                id: m.clip_id.clone(),
                source: m.source.clone(),
            },
            procedure: m.procedure,
            robot_config_fnv1a64: m.robot_config_fnv1a64.clone(),
            joint_names: m.joint_names.clone(),
            keypoint_names: Keypoint::ALL.iter().map(|k| k.name().to_string()).collect(),
            keypoints_measured: m.measured.to_vec(),
            duration_s: self.duration_s(),
            cycle_offset_m: [self.cycle_offset.x, self.cycle_offset.y],
            retarget: m.retarget.clone(),
            gains: self.gains.clone(),
            frames: self
                .frames
                .iter()
                .map(|f| {
                    let r = f.root.rotation;
                    FileFrame {
                        t_s: f.t_s,
                        root_pos_m: f.root.translation.vector.into(),
                        root_quat_wxyz: [r.w, r.i, r.j, r.k],
                        q_rad: f.q.to_vec(),
                        points_m: f.points.iter().map(|p| p.coords.into()).collect(),
                        robot_points_m: f.robot_points.iter().map(|p| p.coords.into()).collect(),
                        com_m: f.com.coords.into(),
                    }
                })
                .collect(),
        };
        let frames = std::mem::take(&mut file.frames);
        let head = serde_json::to_string_pretty(&file).expect("a reference serialises");
        let head = head
            .strip_suffix("\"frames\": []\n}")
            .expect("frames is the last field of the file");
        let lines: Vec<String> = frames
            .iter()
            .map(|f| format!("    {}", serde_json::to_string(f).expect("a frame serialises")))
            .collect();
        format!("{head}\"frames\": [\n{}\n  ]\n}}\n", lines.join(",\n"))
    }

    /// Parse the JSON document; `what` names it in errors.
    pub fn from_json(text: &str, what: &str) -> Result<Self, MotionError> {
        let file: File = serde_json::from_str(text).map_err(|e| MotionError::json(what, e))?;
        if file.format != FORMAT {
            return Err(MotionError::format(
                what,
                format!("format \"{}\", this build reads \"{FORMAT}\"", file.format),
            ));
        }
        let names: Vec<&str> = Keypoint::ALL.iter().map(|k| k.name()).collect();
        if file.keypoint_names != names {
            return Err(MotionError::format(
                what,
                format!("key points {:?}, this build has {names:?}", file.keypoint_names),
            ));
        }
        let measured: [bool; KEYPOINT_COUNT] = file
            .keypoints_measured
            .try_into()
            .map_err(|_| MotionError::format(what, "keypoints_measured has the wrong length"))?;
        let mut frames = Vec::with_capacity(file.frames.len());
        for (i, f) in file.frames.into_iter().enumerate() {
            let at = format!("{what}: frame {i}");
            let q: [f64; JOINT_COUNT] = f.q_rad.try_into().map_err(|v: Vec<f64>| {
                MotionError::format(&at, format!("{} joint angles, need {JOINT_COUNT}", v.len()))
            })?;
            let pts = |v: Vec<[f64; 3]>, name: &str| -> Result<KeypointFrame, MotionError> {
                let n = v.len();
                let arr: [[f64; 3]; KEYPOINT_COUNT] = v
                    .try_into()
                    .map_err(|_| MotionError::format(&at, format!("{n} {name}, need {KEYPOINT_COUNT}")))?;
                Ok(arr.map(Point3::from))
            };
            let [w, x, y, z] = f.root_quat_wxyz;
            let quat = Quaternion::new(w, x, y, z);
            // A root rotation is a unit quaternion written to the file's precision; one far
            // from unit (its norm overflowing, or a value of another field) is a broken file,
            // not a rotation to normalise.
            let norm = quat.norm();
            if !(norm.is_finite() && (norm - 1.0).abs() <= QUAT_NORM_TOLERANCE) {
                return Err(MotionError::format(
                    &at,
                    format!("root quaternion norm {norm} is not 1 (within {QUAT_NORM_TOLERANCE})"),
                ));
            }
            // Keep a unit quaternion bit for bit (a JSON round trip is then exact).
            let rot = if (norm - 1.0).abs() < 1e-12 {
                Unit::new_unchecked(quat)
            } else {
                Unit::try_new(quat, 1e-9).ok_or_else(|| MotionError::format(&at, "zero root quaternion"))?
            };
            frames.push(ReferenceFrame {
                t_s: f.t_s,
                root: Isometry3::from_parts(Translation3::from(Vector3::from(f.root_pos_m)), rot),
                q,
                points: pts(f.points_m, "points_m")?,
                robot_points: pts(f.robot_points_m, "robot_points_m")?,
                com: Point3::from(f.com_m),
            });
        }
        let stated_duration_s = file.duration_s;
        let meta = ReferenceMeta {
            clip_id: file.clip.id,
            source: file.clip.source,
            procedure: file.procedure,
            joint_names: file.joint_names,
            measured,
            robot_config_fnv1a64: file.robot_config_fnv1a64,
            retarget: file.retarget,
        };
        let mut r = Self::new(meta, frames).map_err(|e| MotionError::format(what, e.to_string()))?;
        // The stated duration is the last frame's time (NaN fails: it is never close).
        let close = (stated_duration_s - r.duration_s()).abs() <= 1e-6;
        if !close {
            return Err(MotionError::format(
                what,
                format!(
                    "duration_s {stated_duration_s} s is not the last frame's time {} s",
                    r.duration_s()
                ),
            ));
        }
        r.set_gains(file.gains)
            .map_err(|e| MotionError::format(what, e.to_string()))?;
        Ok(r)
    }

    /// Read a JSON file.
    pub fn load(path: &std::path::Path) -> Result<Self, MotionError> {
        Self::from_json(&super::read_text(path)?, &path.display().to_string())
    }

    /// Read a JSON file and check it against the robot ([`ReferenceMotion::check_robot`]);
    /// every refusal names the file.
    pub fn load_checked(path: &std::path::Path, cfg: &RobotConfig) -> Result<Self, MotionError> {
        let r = Self::load(path)?;
        r.check_robot(cfg)
            .map_err(|e| MotionError::format(path.display().to_string(), e.to_string()))?;
        Ok(r)
    }

    /// Write a JSON file.
    pub fn save(&self, path: &std::path::Path) -> Result<(), MotionError> {
        std::fs::write(path, self.to_json()).map_err(|source| MotionError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

#[derive(Serialize, Deserialize)]
struct ClipMeta {
    id: String,
    source: String,
}

#[derive(Serialize, Deserialize)]
struct FileFrame {
    t_s: f64,
    root_pos_m: [f64; 3],
    root_quat_wxyz: [f64; 4],
    q_rad: Vec<f64>,
    points_m: Vec<[f64; 3]>,
    robot_points_m: Vec<[f64; 3]>,
    com_m: [f64; 3],
}

#[derive(Serialize, Deserialize)]
struct File {
    format: String,
    clip: ClipMeta,
    procedure: Procedure,
    robot_config_fnv1a64: String,
    joint_names: Vec<String>,
    keypoint_names: Vec<String>,
    keypoints_measured: Vec<bool>,
    duration_s: f64,
    cycle_offset_m: [f64; 2],
    retarget: RetargetInfo,
    /// Absent: the configured gains.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gains: Option<GainProfile>,
    frames: Vec<FileFrame>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn info() -> RetargetInfo {
        RetargetInfo {
            kicking_foot_in_clip: "right".into(),
            mirrored: false,
            yaw_rad: 0.0,
            line_of_play: "kicking_foot".into(),
            scale: 1.0,
            human_leg_length_m: 1.0,
            robot_leg_length_m: 1.0,
            scaled_pelvis_travel_m: 0.0,
            pelvis_travel_m: 0.0,
            travel_mode: "none".into(),
            pelvis_height_m: 0.5,
            strike_time_s: 0.0,
            ball_m: [0.3, 0.0, 0.11],
            clamped_frames: vec![0; JOINT_COUNT],
            clamp_excess_max_rad: vec![0.0; JOINT_COUNT],
            balance: None,
        }
    }

    /// Three frames with non-uniform times: q_0 = t^2, root x = t, a quarter turn in yaw.
    fn toy() -> ReferenceMotion {
        let times = [0.0, 0.1, 0.3];
        let frames = times
            .iter()
            .enumerate()
            .map(|(i, &t)| ReferenceFrame {
                t_s: t,
                root: Isometry3::from_parts(
                    Translation3::new(t, 2.0 * t, 0.5),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5 * i as f64),
                ),
                q: std::array::from_fn(|j| if j == 0 { t * t } else { j as f64 }),
                points: [Point3::new(t, 0.0, 0.0); KEYPOINT_COUNT],
                robot_points: [Point3::new(t, 1.0, 0.0); KEYPOINT_COUNT],
                com: Point3::new(t, 0.0, 0.4),
            })
            .collect();
        let meta = ReferenceMeta {
            clip_id: "toy".into(),
            source: "test".into(),
            procedure: Procedure::One,
            joint_names: (0..JOINT_COUNT).map(|i| format!("j{i}")).collect(),
            measured: [true; KEYPOINT_COUNT],
            robot_config_fnv1a64: "0".into(),
            retarget: info(),
        };
        ReferenceMotion::new(meta, frames).unwrap()
    }

    #[test]
    fn blend_follows_eq_23_24_with_uneven_frames() {
        let r = toy();
        // Half-way between t = 0.1 and 0.3: dt_blend = 0.5.
        let s = r.sample(0.2);
        assert!((s.q[0] - 0.5 * (0.01 + 0.09)).abs() < 1e-12);
        assert!((s.root.translation.x - 0.2).abs() < 1e-12);
        let yaw = s.root.rotation.euler_angles().2;
        assert!(
            (yaw - 0.75).abs() < 1e-12,
            "slerp half-way between 0.5 and 1.0 rad: {yaw}"
        );
        // Velocity at frame 1 is central: (0.09 - 0) / 0.3.
        assert!((r.sample(0.1).qd[0] - 0.3).abs() < 1e-12);
    }

    #[test]
    fn phase_and_cycles() {
        let r = toy();
        assert_eq!(r.phase(0.0), 0.0);
        assert!((r.phase(0.15) - 0.5).abs() < 1e-12);
        assert_eq!(r.cycle(0.31), 1);
        assert!((r.phase(0.45) - 0.5).abs() < 1e-9);
        assert_eq!(r.phase(-1.0), 0.0);
        let d = r.duration_s();
        // The second cycle is the first shifted by the net pelvis travel (0.3, 0.6).
        let (a, b) = (r.sample(0.05), r.sample(0.05 + d));
        let dx = b.root.translation.vector - a.root.translation.vector;
        assert!((dx - Vector3::new(0.3, 0.6, 0.0)).norm() < 1e-12);
        for j in 0..JOINT_COUNT {
            assert!((a.q[j] - b.q[j]).abs() < 1e-12);
        }
    }

    #[test]
    fn json_round_trip_is_exact() {
        let r = toy();
        let back = ReferenceMotion::from_json(&r.to_json(), "toy.json").unwrap();
        assert_eq!(back, r);
    }

    fn robot() -> RobotConfig {
        marta_config::load(marta_config::default_config_path()).unwrap()
    }

    /// `toy()` with the robot's joint names and a stiffened second phase.
    fn toy_with_gains(cfg: &RobotConfig) -> (ReferenceMotion, GainProfile) {
        let mut r = toy();
        r.meta.joint_names = cfg.joint_names().map(str::to_string).collect();
        // A reference this robot accepts: its hash, and angles within the limits.
        r.meta.robot_config_fnv1a64 = marta_runtime::contract::robot_hash(cfg);
        let neutral = cfg.neutral_pose();
        let mut frames = r.frames.clone();
        for f in &mut frames {
            f.q = neutral;
        }
        let r = ReferenceMotion::new(r.meta.clone(), frames).unwrap();
        let mut g = GainProfile::constant(cfg);
        let mut stiff = g.phases[0].clone();
        stiff.name = "single_support".into();
        stiff.from_s = 0.1;
        for p in stiff.p_gain.iter_mut().filter(|p| **p != 0) {
            *p = 200;
        }
        g.phases.push(stiff);
        (r, g)
    }

    #[test]
    fn gains_round_trip_and_absent_means_configured() {
        let cfg = robot();
        let (r, g) = toy_with_gains(&cfg);
        // No "gains" key: the configured gains, and the file keeps its old shape.
        assert!(!r.to_json().contains("\"gains\""));
        assert_eq!(r.gain_profile(&cfg), GainProfile::constant(&cfg));
        let r = r.with_gains(g.clone()).unwrap();
        r.check_robot(&cfg).unwrap();
        let text = r.to_json();
        assert!(text.contains("\"gains\""));
        let back = ReferenceMotion::from_json(&text, "g.json").unwrap();
        assert_eq!(back, r);
        assert_eq!(back.gain_profile(&cfg), g);
        assert_eq!(
            back.gain_profile(&cfg).at(0.2).p_gain[cfg.joint_index("LeftKneePitch").unwrap()],
            200
        );
    }

    #[test]
    fn bad_gains_are_refused_naming_phase_and_joint() {
        let cfg = robot();
        let (r, mut g) = toy_with_gains(&cfg);
        // A phase after the clip's end (0.3 s) would never be in force.
        g.phases[1].from_s = 0.3;
        let e = r.clone().with_gains(g.clone()).unwrap_err().to_string();
        assert!(e.contains("single_support") && e.contains("clip's end"), "{e}");
        // Through the file, the error names the file.
        let mut v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        v["gains"] = serde_json::to_value(&g).unwrap();
        let e = ReferenceMotion::from_json(&v.to_string(), "g.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("g.json: ") && e.contains("clip's end"), "{e}");
        // A value the robot cannot take is refused by check_robot, naming the joint.
        g.phases[1].from_s = 0.1;
        g.phases[1].p_gain[cfg.joint_index("HeadPitch").unwrap()] = 40;
        let r = r.with_gains(g).unwrap();
        let e = r.check_robot(&cfg).unwrap_err().to_string();
        assert!(e.contains("HeadPitch") && e.contains("single_support"), "{e}");
    }

    #[test]
    fn bad_json_names_the_frame() {
        let mut v: serde_json::Value = serde_json::from_str(&toy().to_json()).unwrap();
        v["frames"][0]["q_rad"].as_array_mut().unwrap().pop();
        let text = v.to_string();
        let e = ReferenceMotion::from_json(&text, "r.json").unwrap_err().to_string();
        assert!(e.contains("r.json: frame 0") && e.contains("24 joint angles"), "{e}");
    }

    #[test]
    fn a_reference_lasting_1e300_s_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&toy().to_json()).unwrap();
        v["frames"][2]["t_s"] = serde_json::json!(1e300);
        let e = ReferenceMotion::from_json(&v.to_string(), "r.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("1e300 s") && e.contains("at most 60 s"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&toy().to_json()).unwrap();
        v["frames"][1]["com_m"][2] = serde_json::json!(1e300);
        let e = ReferenceMotion::from_json(&v.to_string(), "r.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame 1: com_m"), "{e}");
    }

    fn shipped() -> (RobotConfig, serde_json::Value) {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/motion/kick_ref.json");
        let v = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        (cfg, v)
    }

    #[test]
    fn the_shipped_reference_fits_the_shipped_robot() {
        let (cfg, v) = shipped();
        ReferenceMotion::from_json(&v.to_string(), "kick_ref.json")
            .unwrap()
            .check_robot(&cfg)
            .unwrap();
    }

    #[test]
    fn angles_outside_the_limits_and_another_robot_hash_are_refused() {
        let (cfg, v) = shipped();
        let check = |v: &serde_json::Value| {
            ReferenceMotion::from_json(&v.to_string(), "kick_ref.json")
                .unwrap()
                .check_robot(&cfg)
                .unwrap_err()
                .to_string()
        };
        let mut huge = v.clone();
        huge["frames"][5]["q_rad"][3] = serde_json::json!(1e300);
        let e = check(&huge);
        assert!(
            e.contains("frame 5") && e.contains(&format!("joint 3 \"{}\"", cfg.joints[3].name)),
            "{e}"
        );
        let mut over = v.clone();
        over["frames"][0]["q_rad"][7] = serde_json::json!(cfg.joints[7].max_rad + 1e-3);
        assert!(check(&over).contains("outside its limits"));
        let mut other = v.clone();
        other["robot_config_fnv1a64"] = serde_json::json!("0123456789abcdef");
        let e = check(&other);
        assert!(e.contains("robot hash 0123456789abcdef"), "{e}");
    }
}
