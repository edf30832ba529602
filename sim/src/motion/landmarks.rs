//! Landmark files (`marta-landmarks/1`): 3D human pose extracted from a video by
//! `tools/pose/extract_pose.py` (BlazePose), made into a [`KeypointClip`].
//!
//! ```text
//! {"format": "marta-landmarks/1",
//!  "source": {"file": "6_freekick.mp4", "sha256": "<64 hex>", "bytes": N},
//!  "video": {"fps": 29.97, "width": 854, "height": 480, "frame_count": N},
//!  "estimator": {"name": "...", "version": "0.10.14", "settings": {...}},
//!  "filter": {...}, "fill": {...}, "summary": {...}, "axes": {...},
//!  "landmark_names": [33 BlazePose names, in order],
//!  "frames": [{"index": i, "t_s": i / fps, "detected": bool, "filled": bool,
//!              "world": [[x, y, z] x 33],     m, origin half-way between the hips,
//!                                             camera axes: x right, y down, z away
//!              "image": [[u, v] x 33],         px, top-left origin
//!              "visibility": [v x 33]}, ...]}  0..1
//! ```
//!
//! The full description is `sim/data/motion/LANDMARKS.md`.
//!
//! **Axes.** The world landmarks are turned to the project's world (z up, x away from
//! the camera, y to the camera's left) by [`soccerkicks::camera_to_world`]: the camera is
//! taken as level (its tilt is not known from a single view).
//!
//! **Root translation (support-foot contact).** BlazePose's world landmarks are centred
//! between the hips in every frame (like HMMR's joints): the body's travel is lost. It is
//! recovered by keeping the foot in ground contact fixed while it is in contact:
//!
//! ```text
//! sole height   h_s(f) = the lower of heel and toe (foot_index) of foot s, z, hip-centred
//! contact       w_L(f) = clamp(0.5 + (h_R - h_L) / (2 * CONTACT_BAND_M), 0, 1), w_R = 1 - w_L
//!               (the lower foot is the support; fully so once it is CONTACT_BAND_M lower
//!                than the other; both feet share the weight in between, e.g. double support)
//! anchor        a_s(f) = foot s's lower point (heel or toe) at frame f
//! root xy       r(0) = 0;  r(f+1) = r(f) - sum_s w̄_s (a_s(f+1) - a_s(f)).xy,
//!               w̄ = the mean of the weights at f and f+1, the same landmark a_s(f) at both
//! root z        r_z(f) = - sum_s w_s(f) h_s(f)   (the support sole on the ground, z = 0)
//! point         p_world(f) = r(f) + p_hip_centred(f)
//! ```
//!
//! so a foot that is the only support does not move in the world, the root is continuous
//! (the weights are continuous in the sole heights), and the ground is z = 0. A flight
//! phase (both feet off the ground, e.g. a run) is not detected: the lower foot is taken as
//! in contact, so the clip's travel during a flight is under-estimated.
//!
//! **Key points** ([`Keypoint`]): pelvis = mid-hips; hips, knees, ankles, shoulders,
//! elbows, wrists from the landmarks of the same names; toes = `foot_index`; neck = the
//! mid-point of the shoulders; head top (not a BlazePose landmark) = the mid-point of the
//! ears plus [`HEAD_TOP_OVER_EARS`] times the neck-to-ears vector, marked unmeasured; chest
//! = half-way up the pelvis-neck line, unmeasured (as for HMMR, see `super::soccerkicks`).
//!
//! Mirroring and the kicking foot are retargeting's business (`super::retarget`).

use nalgebra::{Point3, Vector3};
use serde_json::Value;

use super::keypoints::{Keypoint, KeypointClip, KeypointFrame, KEYPOINT_COUNT};
use super::soccerkicks::camera_to_world;
use super::MotionError;

/// Format tag of a landmark file.
pub const FORMAT: &str = "marta-landmarks/1";

/// Number of BlazePose landmarks.
pub const LANDMARK_COUNT: usize = 33;

/// BlazePose's landmark names, in file order; left and right are the person's own.
pub const LANDMARK_NAMES: [&str; LANDMARK_COUNT] = [
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
];

/// A world landmark farther than this from the hips is not a human pose, m.
pub const MAX_WORLD_M: f64 = 5.0;

/// Height difference of the soles over which the support passes from one foot to the
/// other (module doc), m.
pub const CONTACT_BAND_M: f64 = 0.03;

/// The head top is this fraction of the neck-to-ears vector above the ears (adult head:
/// ears to vertex about 0.12 m, shoulder line to ears about 0.17 m).
pub const HEAD_TOP_OVER_EARS: f64 = 0.7;

/// Index of a landmark by name.
pub fn landmark_index(name: &str) -> Option<usize> {
    LANDMARK_NAMES.iter().position(|n| *n == name)
}

const fn lm(name: &str) -> usize {
    // Only called with names of LANDMARK_NAMES (checked by a test and at compile time
    // through the const evaluation of the constants below).
    let mut i = 0;
    while i < LANDMARK_COUNT {
        if const_eq(LANDMARK_NAMES[i], name) {
            return i;
        }
        i += 1;
    }
    panic!("not a BlazePose landmark");
}

const fn const_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

const L_HIP: usize = lm("left_hip");
const R_HIP: usize = lm("right_hip");
const L_KNEE: usize = lm("left_knee");
const R_KNEE: usize = lm("right_knee");
const L_ANKLE: usize = lm("left_ankle");
const R_ANKLE: usize = lm("right_ankle");
const L_HEEL: usize = lm("left_heel");
const R_HEEL: usize = lm("right_heel");
const L_TOE: usize = lm("left_foot_index");
const R_TOE: usize = lm("right_foot_index");
const L_SHOULDER: usize = lm("left_shoulder");
const R_SHOULDER: usize = lm("right_shoulder");
const L_ELBOW: usize = lm("left_elbow");
const R_ELBOW: usize = lm("right_elbow");
const L_WRIST: usize = lm("left_wrist");
const R_WRIST: usize = lm("right_wrist");
const L_EAR: usize = lm("left_ear");
const R_EAR: usize = lm("right_ear");

/// One frame of a landmark file.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkFrame {
    /// Time, s (index / fps).
    pub t_s: f64,
    /// The estimator found a person in this frame.
    pub detected: bool,
    /// The frame was low-visibility and filled by interpolation (the extractor's `fill`).
    pub filled: bool,
    /// World landmarks as in the file: m, hip-centred, camera axes (x right, y down, z away).
    pub world: [Point3<f64>; LANDMARK_COUNT],
    /// Image landmarks, px (x right, y down from the top-left corner).
    pub image: [[f64; 2]; LANDMARK_COUNT],
    /// Visibility of each landmark, 0..1.
    pub visibility: [f64; LANDMARK_COUNT],
}

/// A parsed and validated landmark file.
#[derive(Debug, Clone, PartialEq)]
pub struct Landmarks {
    /// The video's file name (no directory).
    pub video_file: String,
    /// SHA-256 of the video, lower-case hex.
    pub video_sha256: String,
    /// Frame rate, frames/s.
    pub fps: f64,
    /// Frame width, px.
    pub width: u32,
    /// Frame height, px.
    pub height: u32,
    /// The estimator's name and version (`"<name> <version>"`).
    pub estimator: String,
    /// The frames, in order.
    pub frames: Vec<LandmarkFrame>,
}

fn field<'a>(obj: &'a serde_json::Map<String, Value>, key: &str, at: &str) -> Result<&'a Value, MotionError> {
    obj.get(key)
        .ok_or_else(|| MotionError::format(at, format!("missing field \"{key}\"")))
}

fn object<'a>(v: &'a Value, at: &str) -> Result<&'a serde_json::Map<String, Value>, MotionError> {
    v.as_object()
        .ok_or_else(|| MotionError::format(at, "not a JSON object"))
}

fn string(v: &Value, at: &str) -> Result<String, MotionError> {
    v.as_str()
        .map(str::to_string)
        .ok_or_else(|| MotionError::format(at, format!("{v} is not a string")))
}

fn number(v: &Value, at: &str) -> Result<f64, MotionError> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| MotionError::format(at, format!("{v} is not a finite number")))
}

fn boolean(v: &Value, at: &str) -> Result<bool, MotionError> {
    v.as_bool()
        .ok_or_else(|| MotionError::format(at, format!("{v} is not true or false")))
}

fn pixels(v: &Value, at: &str) -> Result<u32, MotionError> {
    v.as_u64()
        .filter(|n| (1..=100_000).contains(n))
        .map(|n| n as u32)
        .ok_or_else(|| MotionError::format(at, format!("{v} is not a size in px (1..100000)")))
}

/// `n` finite numbers.
fn numbers<const N: usize>(v: &Value, at: &str) -> Result<[f64; N], MotionError> {
    let arr = v
        .as_array()
        .filter(|a| a.len() == N)
        .ok_or_else(|| MotionError::format(at, format!("{} is not an array of {N} numbers", short(v))))?;
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(arr) {
        *o = x
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| MotionError::format(at, format!("{} is not {N} finite numbers", short(v))))?;
    }
    Ok(out)
}

/// A value for a message, cut to a readable length.
fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 60 {
        format!("{}...", s.chars().take(60).collect::<String>())
    } else {
        s
    }
}

/// One entry per landmark: the array under `key`, its `LANDMARK_COUNT` elements parsed by `each`.
fn per_landmark<T: Copy + Default>(
    fo: &serde_json::Map<String, Value>,
    key: &str,
    at: &str,
    each: impl Fn(&Value, &str) -> Result<T, MotionError>,
) -> Result<[T; LANDMARK_COUNT], MotionError> {
    let arr = field(fo, key, at)?
        .as_array()
        .ok_or_else(|| MotionError::format(format!("{at}.{key}"), "not an array"))?;
    if arr.len() != LANDMARK_COUNT {
        return Err(MotionError::format(
            format!("{at}.{key}"),
            format!(
                "{} entries, expected {LANDMARK_COUNT} (one per BlazePose landmark)",
                arr.len()
            ),
        ));
    }
    let mut out = [T::default(); LANDMARK_COUNT];
    for (j, (o, v)) in out.iter_mut().zip(arr).enumerate() {
        *o = each(v, &format!("{at}.{key}[{j}] ({})", LANDMARK_NAMES[j]))?;
    }
    Ok(out)
}

impl Landmarks {
    /// Parse and validate a landmark file; `what` names it in errors. Every error names
    /// the field (and the frame and landmark) that is wrong; no input panics.
    pub fn parse(text: &str, what: &str) -> Result<Self, MotionError> {
        let v: Value = serde_json::from_str(text).map_err(|e| MotionError::json(what, e))?;
        let top = object(&v, what)?;
        let format = string(field(top, "format", what)?, &format!("{what}: format"))?;
        if format != FORMAT {
            return Err(MotionError::format(
                what,
                format!("format \"{format}\" is not \"{FORMAT}\""),
            ));
        }
        let at = |k: &str| format!("{what}: {k}");
        let source = object(field(top, "source", what)?, &at("source"))?;
        let video_file = string(field(source, "file", &at("source"))?, &at("source.file"))?;
        let video_sha256 = string(field(source, "sha256", &at("source"))?, &at("source.sha256"))?;
        if video_sha256.len() != 64 || !video_sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(MotionError::format(
                at("source.sha256"),
                format!("\"{video_sha256}\" is not 64 hexadecimal digits"),
            ));
        }
        let video = object(field(top, "video", what)?, &at("video"))?;
        let fps = number(field(video, "fps", &at("video"))?, &at("video.fps"))?;
        if !(fps > 0.0 && fps <= 1000.0) {
            return Err(MotionError::format(
                at("video.fps"),
                format!("{fps} is not a frame rate (0, 1000] frames/s"),
            ));
        }
        let width = pixels(field(video, "width", &at("video"))?, &at("video.width"))?;
        let height = pixels(field(video, "height", &at("video"))?, &at("video.height"))?;
        let frame_count = field(video, "frame_count", &at("video"))?
            .as_u64()
            .ok_or_else(|| MotionError::format(at("video.frame_count"), "not a count"))?;
        let est = object(field(top, "estimator", what)?, &at("estimator"))?;
        let estimator = format!(
            "{} {}",
            string(field(est, "name", &at("estimator"))?, &at("estimator.name"))?,
            string(field(est, "version", &at("estimator"))?, &at("estimator.version"))?
        );
        let names = field(top, "landmark_names", what)?
            .as_array()
            .ok_or_else(|| MotionError::format(at("landmark_names"), "not an array"))?;
        let listed: Vec<&str> = names.iter().filter_map(Value::as_str).collect();
        if listed != LANDMARK_NAMES {
            let first = (0..LANDMARK_COUNT.max(names.len()))
                .find(|&j| names.get(j).and_then(Value::as_str) != LANDMARK_NAMES.get(j).copied())
                .unwrap_or(0);
            return Err(MotionError::format(
                at("landmark_names"),
                format!(
                    "entry {first} is {}, expected \"{}\" (the 33 BlazePose landmarks in order)",
                    names.get(first).map_or("missing".to_string(), short),
                    LANDMARK_NAMES.get(first).unwrap_or(&"nothing")
                ),
            ));
        }
        let frames_v = field(top, "frames", what)?
            .as_array()
            .ok_or_else(|| MotionError::format(at("frames"), "not an array"))?;
        if frames_v.len() as u64 != frame_count {
            return Err(MotionError::format(
                what,
                format!(
                    "video.frame_count is {frame_count} but there are {} frames",
                    frames_v.len()
                ),
            ));
        }
        if frames_v.len() < 2 {
            return Err(MotionError::format(
                at("frames"),
                format!("{} frame(s); a motion needs at least 2", frames_v.len()),
            ));
        }
        let mut frames = Vec::with_capacity(frames_v.len());
        for (i, fv) in frames_v.iter().enumerate() {
            let fat = format!("{what}: frames[{i}]");
            let fo = object(fv, &fat)?;
            let index = field(fo, "index", &fat)?.as_u64();
            if index != Some(i as u64) {
                return Err(MotionError::format(
                    format!("{fat}.index"),
                    format!("{} is not {i} (frames are numbered in order from 0)", fo["index"]),
                ));
            }
            let t_s = number(field(fo, "t_s", &fat)?, &format!("{fat}.t_s"))?;
            let expected = i as f64 / fps;
            if (t_s - expected).abs() > 0.25 / fps {
                return Err(MotionError::format(
                    format!("{fat}.t_s"),
                    format!("{t_s} s is not index / fps = {expected:.6} s"),
                ));
            }
            let detected = boolean(field(fo, "detected", &fat)?, &format!("{fat}.detected"))?;
            let filled = boolean(field(fo, "filled", &fat)?, &format!("{fat}.filled"))?;
            let world = per_landmark(fo, "world", &fat, |v, at| {
                let [x, y, z] = numbers::<3>(v, at)?;
                if x.abs().max(y.abs()).max(z.abs()) > MAX_WORLD_M {
                    return Err(MotionError::format(
                        at,
                        format!("[{x}, {y}, {z}] is more than {MAX_WORLD_M} m from the hips"),
                    ));
                }
                Ok(Point3::new(x, y, z))
            })?;
            let image = per_landmark(fo, "image", &fat, numbers::<2>)?;
            let visibility = per_landmark(fo, "visibility", &fat, |v, at| {
                let x = number(v, at)?;
                if !(0.0..=1.0).contains(&x) {
                    return Err(MotionError::format(at, format!("{x} is not a visibility in [0, 1]")));
                }
                Ok(x)
            })?;
            frames.push(LandmarkFrame {
                t_s: if i == 0 { 0.0 } else { t_s },
                detected,
                filled,
                world,
                image,
                visibility,
            });
        }
        if let Some(i) = frames
            .windows(2)
            .position(|w| w[1].t_s.partial_cmp(&w[0].t_s) != Some(std::cmp::Ordering::Greater))
        {
            return Err(MotionError::format(
                format!("{what}: frames[{}].t_s", i + 1),
                format!(
                    "{} s is not after the previous frame's {} s",
                    frames[i + 1].t_s,
                    frames[i].t_s
                ),
            ));
        }
        Ok(Landmarks {
            video_file,
            video_sha256,
            fps,
            width,
            height,
            estimator,
            frames,
        })
    }

    /// Read and [`parse`](Self::parse) a landmark file.
    pub fn load(path: &std::path::Path) -> Result<Self, MotionError> {
        let text = super::read_text(path)?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True if there are no frames (never, for a parsed file).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The world landmarks of a frame in the project's axes (z up), still hip-centred.
    pub fn world_z_up(&self, frame: usize) -> [Point3<f64>; LANDMARK_COUNT] {
        let r = camera_to_world();
        self.frames[frame].world.map(|p| r * p)
    }

    /// The global root track (module doc, "Root translation").
    pub fn root_track(&self) -> RootTrack {
        let n = self.frames.len();
        let z_up: Vec<_> = (0..n).map(|f| self.world_z_up(f)).collect();
        // Per frame and foot (0 = left, 1 = right): the lower of heel and toe.
        let lower = |f: usize, side: usize| -> usize {
            let (heel, toe) = if side == 0 { (L_HEEL, L_TOE) } else { (R_HEEL, R_TOE) };
            if z_up[f][heel].z <= z_up[f][toe].z {
                heel
            } else {
                toe
            }
        };
        let sole = |f: usize, side: usize| z_up[f][lower(f, side)].z;
        let left_weight: Vec<f64> = (0..n)
            .map(|f| (0.5 + (sole(f, 1) - sole(f, 0)) / (2.0 * CONTACT_BAND_M)).clamp(0.0, 1.0))
            .collect();
        let mut root = Vec::with_capacity(n);
        let mut xy = Vector3::zeros();
        for f in 0..n {
            if f > 0 {
                let wl = 0.5 * (left_weight[f - 1] + left_weight[f]);
                let step = |side: usize| {
                    let a = lower(f - 1, side);
                    z_up[f][a] - z_up[f - 1][a]
                };
                let d = step(0) * wl + step(1) * (1.0 - wl);
                xy -= Vector3::new(d.x, d.y, 0.0);
            }
            let z = -(left_weight[f] * sole(f, 0) + (1.0 - left_weight[f]) * sole(f, 1));
            root.push(Vector3::new(xy.x, xy.y, z));
        }
        RootTrack { root, left_weight }
    }

    /// Key points per frame (module doc), with the root track added: the clip retargeting
    /// takes. `id` is the clip id; `what` names the file in the clip's source.
    pub fn to_clip(&self, id: &str, what: &str) -> Result<KeypointClip, MotionError> {
        let track = self.root_track();
        let mid = |a: Point3<f64>, b: Point3<f64>| Point3::from((a.coords + b.coords) * 0.5);
        let mut frames = Vec::with_capacity(self.len());
        for (f, r) in track.root.iter().enumerate() {
            let w = self.world_z_up(f).map(|p| p + *r);
            let pelvis = mid(w[L_HIP], w[R_HIP]);
            let neck = mid(w[L_SHOULDER], w[R_SHOULDER]);
            let ears = mid(w[L_EAR], w[R_EAR]);
            let head = ears + (ears - neck) * HEAD_TOP_OVER_EARS;
            let kp: KeypointFrame = [
                pelvis,
                w[L_HIP],
                w[R_HIP],
                w[L_KNEE],
                w[R_KNEE],
                w[L_ANKLE],
                w[R_ANKLE],
                w[L_TOE],
                w[R_TOE],
                mid(pelvis, neck),
                neck,
                head,
                w[L_SHOULDER],
                w[R_SHOULDER],
                w[L_ELBOW],
                w[R_ELBOW],
                w[L_WRIST],
                w[R_WRIST],
            ];
            frames.push(kp);
        }
        let mut measured = [true; KEYPOINT_COUNT];
        measured[Keypoint::Chest.index()] = false;
        measured[Keypoint::Head.index()] = false;
        let filled = self.frames.iter().filter(|f| f.filled).count();
        let clip = KeypointClip {
            id: id.to_string(),
            source: format!(
                "{FORMAT}:{what} video={} sha256={} estimator=\"{}\" frames={} filled={filled} \
                 root=support-foot-contact(lower sole fixed, band {CONTACT_BAND_M} m)",
                self.video_file,
                self.video_sha256,
                self.estimator,
                self.len()
            ),
            times_s: self.frames.iter().map(|f| f.t_s).collect(),
            frames,
            measured,
        };
        clip.validate()?;
        Ok(clip)
    }
}

/// The recovered global root of a landmark clip (module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct RootTrack {
    /// Per frame: the world position of the hip centre (BlazePose's origin), m, z up;
    /// the support sole is at z = 0 and the root starts over the origin in x and y.
    pub root: Vec<Vector3<f64>>,
    /// Per frame: the share of the support the left foot has (1 = the left foot alone
    /// is in contact, 0 = the right foot alone, between: both).
    pub left_weight: Vec<f64>,
}

/// Load a landmark file as a clip with id `video-<video file stem>`.
pub fn load_clip(path: &std::path::Path) -> Result<KeypointClip, MotionError> {
    let lm = Landmarks::load(path)?;
    let stem = std::path::Path::new(&lm.video_file)
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("clip");
    lm.to_clip(&format!("video-{stem}"), &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal valid file: `n` frames of a standing person (camera axes, y down).
    fn file(n: usize) -> Value {
        let mut world = vec![[0.0, 0.0, 0.0]; LANDMARK_COUNT];
        for (j, name) in LANDMARK_NAMES.iter().enumerate() {
            let side = if name.starts_with("left") {
                0.1
            } else if name.starts_with("right") {
                -0.1
            } else {
                0.0
            };
            let y = if name.contains("heel") || name.contains("foot_index") {
                0.9
            } else if name.contains("ankle") {
                0.85
            } else if name.contains("knee") {
                0.45
            } else if name.contains("hip") {
                0.0
            } else if name.contains("shoulder") || name.contains("elbow") {
                -0.45
            } else {
                -0.6
            };
            world[j] = [side, y, 0.0];
        }
        let frames: Vec<Value> = (0..n)
            .map(|i| {
                serde_json::json!({"index": i, "t_s": i as f64 / 30.0, "detected": true, "filled": false,
                    "world": world, "image": vec![[1.0, 2.0]; LANDMARK_COUNT], "visibility": vec![0.9; LANDMARK_COUNT]})
            })
            .collect();
        serde_json::json!({
            "format": FORMAT,
            "source": {"file": "t.mp4", "sha256": "0".repeat(64), "bytes": 1},
            "video": {"fps": 30.0, "width": 640, "height": 480, "frame_count": n},
            "estimator": {"name": "test", "version": "0"},
            "landmark_names": LANDMARK_NAMES.to_vec(),
            "frames": frames,
        })
    }

    fn err(v: &Value) -> String {
        Landmarks::parse(&v.to_string(), "t.json").unwrap_err().to_string()
    }

    #[test]
    fn landmark_constants_name_the_right_landmarks() {
        assert_eq!(landmark_index("left_foot_index"), Some(L_TOE));
        assert_eq!(LANDMARK_NAMES[R_HEEL], "right_heel");
        assert_eq!(LANDMARK_NAMES[L_EAR], "left_ear");
    }

    #[test]
    fn a_valid_file_parses_and_stands_on_the_ground() {
        let lm = Landmarks::parse(&file(3).to_string(), "t.json").unwrap();
        assert_eq!(lm.len(), 3);
        let clip = lm.to_clip("t", "t.json").unwrap();
        // Camera y down is world z up: the head above the pelvis above the feet, the
        // soles (heels, 0.9 m below the hips) on z = 0.
        let p = |k: Keypoint| clip.point(0, k);
        assert!(p(Keypoint::Head).z > p(Keypoint::Neck).z && p(Keypoint::Neck).z > p(Keypoint::Pelvis).z);
        assert!((p(Keypoint::Pelvis).z - 0.9).abs() < 1e-12, "{}", p(Keypoint::Pelvis));
        // Camera x right is world -y: the left hip, at camera x = +0.1, is at world y = -0.1.
        assert!((p(Keypoint::LeftHip).y + 0.1).abs() < 1e-12);
    }

    /// World z up (x forward, y left) to camera axes (x right, y down, z away).
    fn to_camera(p: [f64; 3]) -> [f64; 3] {
        [-p[1], -p[2], p[0]]
    }

    #[test]
    fn the_root_track_recovers_a_known_walk() {
        // A walk at 1.2 m/s along x with bobbing hips: the left foot planted for frames
        // 0-11 (the right swinging 10 cm up until it lands at frame 10), then the left
        // lifting and the right planted.
        let n = 24;
        let fps = 30.0;
        let root = |f: usize| {
            let t = f as f64 / fps;
            [1.2 * t, 0.02 * t, 0.9 + 0.02 * (7.0 * t).sin()]
        };
        let (left_foot, right_foot) = (
            |f: usize| if f < 12 { 0.0 } else { 0.02 * (f - 11) as f64 },
            |f: usize| {
                if f < 10 {
                    0.1
                } else {
                    0.0
                }
            },
        );
        let mut v = file(n);
        for f in 0..n {
            let r = root(f);
            // The right foot swings forward to x = 0.45 by frame 10, then stays.
            let right_x = (0.045 * f as f64).min(0.45);
            for (j, name) in LANDMARK_NAMES.iter().enumerate() {
                let base = v["frames"][f]["world"][j].as_array().unwrap().clone();
                let cam = [
                    base[0].as_f64().unwrap(),
                    base[1].as_f64().unwrap(),
                    base[2].as_f64().unwrap(),
                ];
                // Standing pose of `file` in world axes, relative to the hips.
                let mut w = [cam[2], -cam[0], -cam[1]];
                let foot = name.contains("heel") || name.contains("foot_index") || name.contains("ankle");
                if foot {
                    // Feet in the world, then relative to the root.
                    let (x, lift) = if name.starts_with("left") {
                        (if f < 12 { 0.0 } else { 0.05 * (f - 11) as f64 }, left_foot(f))
                    } else {
                        (right_x, right_foot(f))
                    };
                    let toe = if name.contains("foot_index") { 0.15 } else { 0.0 };
                    let up = if name.contains("ankle") { 0.05 } else { 0.0 };
                    w = [x + toe - r[0], w[1] - r[1], lift + up - r[2]];
                }
                v["frames"][f]["world"][j] = serde_json::json!(to_camera(w));
            }
        }
        let lm = Landmarks::parse(&v.to_string(), "walk").unwrap();
        let track = lm.root_track();
        let r0 = root(0);
        for f in 0..n {
            let (got, want) = (track.root[f], root(f));
            if f <= 9 {
                // Left foot the only support: the root is the truth, up to the start position.
                assert!(
                    (got.x - (want[0] - r0[0])).abs() < 1e-9,
                    "frame {f}: x {} vs {}",
                    got.x,
                    want[0]
                );
                assert!((got.y - (want[1] - r0[1])).abs() < 1e-9, "frame {f}: y {}", got.y);
                assert!((got.z - want[2]).abs() < 1e-9, "frame {f}: z {} vs {}", got.z, want[2]);
            }
        }
        assert_eq!(track.left_weight[0], 1.0);
        assert_eq!(track.left_weight[n - 1], 0.0);
        // From frame 13 the right foot is the only support: it stays where it is.
        let foot = |f: usize| lm.world_z_up(f)[R_HEEL] + track.root[f];
        for f in 14..n {
            assert!((foot(f) - foot(13)).xy().norm() < 1e-9, "frame {f}");
            assert!(foot(f).z.abs() < 1e-9, "frame {f}: {}", foot(f).z);
        }
        // Through the change of support (frames 9-13) the root moves on smoothly: no step
        // is more than 1.5 times the walk's.
        let walk_step = 1.2 / fps;
        for f in 1..n {
            let step = (track.root[f] - track.root[f - 1]).xy().norm();
            assert!(step < 1.5 * walk_step, "frame {f}: step {step} m");
        }
    }

    #[test]
    fn errors_name_the_field_frame_and_landmark() {
        let mut v = file(3);
        v["frames"][1]["world"][27] = serde_json::json!([0.0, "x", 0.0]);
        let e = err(&v);
        assert!(e.contains("frames[1].world[27] (left_ankle)"), "{e}");
        let mut v = file(3);
        v["frames"][2]["visibility"][5] = serde_json::json!(1.5);
        let e = err(&v);
        assert!(
            e.contains("frames[2].visibility[5] (right_eye)") && e.contains("[0, 1]"),
            "{e}"
        );
        let mut v = file(3);
        v["frames"][0]["image"] = serde_json::json!([[1.0, 2.0]]);
        assert!(
            err(&v).contains("frames[0].image: 1 entries, expected 33"),
            "{}",
            err(&v)
        );
        let mut v = file(3);
        v["video"]["frame_count"] = serde_json::json!(4);
        assert!(err(&v).contains("frame_count is 4 but there are 3 frames"));
        let mut v = file(3);
        v["format"] = serde_json::json!("marta-landmarks/0");
        assert!(err(&v).contains("is not \"marta-landmarks/1\""));
        let mut v = file(3);
        v["landmark_names"][30] = serde_json::json!("left_heel");
        assert!(
            err(&v).contains("entry 30 is \"left_heel\", expected \"right_heel\""),
            "{}",
            err(&v)
        );
        let mut v = file(3);
        v["frames"][2]["t_s"] = serde_json::json!(0.5);
        assert!(
            err(&v).contains("frames[2].t_s: 0.5 s is not index / fps"),
            "{}",
            err(&v)
        );
        let mut v = file(3);
        v["frames"][1]["world"][0] = serde_json::json!([0.0, 1e9, 0.0]);
        assert!(err(&v).contains("frames[1].world[0] (nose)") && err(&v).contains("from the hips"));
        let mut v = file(3);
        v["source"]["sha256"] = serde_json::json!("abc");
        assert!(err(&v).contains("source.sha256"));
        let v = file(1);
        assert!(err(&v).contains("1 frame(s)"), "{}", err(&v));
        assert!(Landmarks::parse("", "t.json")
            .unwrap_err()
            .to_string()
            .starts_with("t.json: "));
    }

    #[test]
    fn no_input_panics() {
        // Every prefix of a valid file (truncated downloads), and each top-level key removed.
        let text = file(2).to_string();
        for cut in (0..text.len()).step_by(97) {
            assert!(Landmarks::parse(&text[..cut], "t").is_err());
        }
        let v = file(2);
        for k in v.as_object().unwrap().keys() {
            if k == "filter" {
                continue;
            }
            let mut w = v.clone();
            w.as_object_mut().unwrap().remove(k);
            let e = err(&w);
            assert!(e.contains(&format!("missing field \"{k}\"")), "{k}: {e}");
        }
        for bad in ["null", "[]", "1", "\"x\"", "{\"format\": 3}"] {
            assert!(Landmarks::parse(bad, "t").is_err(), "{bad}");
        }
    }
}
