//! `marta.toml` as typed data, and its validating loader.
//!
//! The loader parses the file strictly (unknown keys are errors, reported with line
//! and column by the TOML parser), then checks the robot as a whole and reports
//! **every** problem it finds, each with its location (`file:line`, the joint or bus
//! by name and index, the key). Angles are degrees in the file and radians here.
//!
//! The joint order of the project is the order of `[[joints]]` in the file.

use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::servo::{MotorCurve, Protocol, ServoModel};
use crate::urdf::{self, UrdfModel};
use crate::{FOOT_SENSOR_COUNT, JOINT_COUNT};

// ----------------------------------------------------------------------------
// The file as written (strict: unknown keys are errors).
// ----------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    robot: RawRobot,
    safety: RawSafety,
    randomize: Option<RawRandomize>,
    buses: Vec<RawBus>,
    imu: RawImu,
    foot_boards: Vec<RawFootBoard>,
    joints: Vec<RawJoint>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    name: String,
    urdf: String,
    fall_links: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSafety {
    fall_tilt_deg: f64,
    fall_height_fraction: f64,
    upright_max_tilt_deg: f64,
    upright_min_height_fraction: f64,
    upright_hold_s: f64,
    mx64_max_p_gain: u32,
    mx64_max_d_gain: u32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRandomize {
    stall_torque_scale: [f64; 2],
    no_load_speed_scale: [f64; 2],
    pid_gain_scale: [f64; 2],
    armature_scale: [f64; 2],
    ground_friction: [f64; 2],
    link_mass_scale: [f64; 2],
    command_latency_probability: f64,
    imu_accel_bias_std_m_s2: f64,
    imu_gyro_bias_std_rad_s: f64,
    imu_noise_scale: [f64; 2],
    ball_mass_kg: [f64; 2],
    ball_restitution: [f64; 2],
    ball_rolling_resistance: [f64; 2],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBus {
    name: String,
    port: String,
    baud: u32,
    protocol: f64,
    supply_voltage_v: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawImu {
    model: String,
    port: String,
    baud: u32,
    link: String,
    position_m: [f64; 3],
    mounting_rpy_deg: [f64; 3],
    rate_hz: u32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFootBoard {
    side: String,
    port: String,
    baud: u32,
    link: String,
    sensors: Vec<RawFootSensor>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFootSensor {
    name: String,
    link: String,
    position_m: [f64; 2],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawJoint {
    name: String,
    servo: ServoModel,
    bus: String,
    id: u8,
    direction: i8,
    zero_offset_ticks: u32,
    min_deg: f64,
    max_deg: f64,
    neutral_deg: f64,
    gains: RawGains,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGains {
    p: Option<u8>,
    i: Option<u8>,
    d: Option<u8>,
    compliance_slope: Option<u8>,
    compliance_margin: Option<u8>,
}

// ----------------------------------------------------------------------------
// The validated robot.
// ----------------------------------------------------------------------------

/// The whole robot, validated. Built by [`load`] / [`load_str`].
#[derive(Debug, Clone)]
pub struct RobotConfig {
    /// The `marta.toml` this was loaded from.
    pub source: PathBuf,
    /// Exact text of the file, for hashing into the policy contract.
    pub source_text: String,
    /// Robot name.
    pub name: String,
    /// Links whose height marks a fall (thesis 4.6.1.5).
    pub fall_links: Vec<String>,
    /// The `[safety]` table: the thresholds of the one definition of tilt, fall and
    /// upright (`marta_runtime::safety`).
    pub safety: SafetyLimits,
    /// The `[randomize]` table: the ranges of the domain randomisation (`None` when the
    /// file has no such table; then nothing can be randomised).
    pub randomize: Option<RandomizeRanges>,
    /// Servo buses, in file order.
    pub buses: Vec<BusConfig>,
    /// The chest IMU.
    pub imu: ImuConfig,
    /// Foot boards, `[left, right]`.
    pub feet: [FootBoardConfig; 2],
    /// The joints, in THE joint order (exactly [`JOINT_COUNT`]).
    pub joints: Vec<JointConfig>,
    /// The parsed URDF, consistent with `joints` (checked at load).
    pub urdf: UrdfModel,
}

/// The `[safety]` table of `marta.toml`, validated (angles in radians). What the loop's
/// guard, the training environment's termination, `marta eval`, `marta run`, `marta motion
/// replay` and the tests call a fall and upright (`marta_runtime::safety::Posture`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    /// The guard's fall fault: torso tilt from vertical (IMU) beyond this, rad.
    pub fall_tilt_rad: f64,
    /// Fallen: a fall link below this fraction of its standing height (ends a training
    /// episode).
    pub fall_height_fraction: f64,
    /// Upright: torso tilt below this, rad ...
    pub upright_max_tilt_rad: f64,
    /// ... and every fall link at least this fraction of its standing height ...
    pub upright_min_height_fraction: f64,
    /// ... judged after a hold of this long at the end of an episode, s.
    pub upright_hold_s: f64,
    /// The largest P gain register (Protocol 1.0 scale, 1..=254) any gain schedule may
    /// write to an MX-64: a policy file whose schedule asks for more is refused on load.
    pub mx64_max_p_gain: u8,
    /// The largest D gain register (0..=254) a schedule may write to an MX-64.
    pub mx64_max_d_gain: u8,
}

/// The `[randomize]` table of `marta.toml`, validated: the spread of the real robot and
/// its pitch that training (`marta-train --randomize`) and `marta eval --randomize`
/// sample per episode from the episode's seed (`marta_sim::randomize`). A range is
/// `[lo, hi]`, sampled uniformly; a scale multiplies the configured or modelled value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomizeRanges {
    /// Each servo's stall torque, times this (one draw per servo).
    pub stall_torque_scale: [f64; 2],
    /// Each servo's no-load speed, times this (one draw per servo).
    pub no_load_speed_scale: [f64; 2],
    /// Each servo's position-controller gains (P, I and D; an AX-12's compliance
    /// slope, inverted), times this (one draw per servo).
    pub pid_gain_scale: [f64; 2],
    /// Each servo's reflected rotor inertia (armature), times this (one draw per servo).
    pub armature_scale: [f64; 2],
    /// The friction coefficient of the feet (every robot collider) on the pitch.
    pub ground_friction: [f64; 2],
    /// Each link's mass and inertia, times this (one draw per link).
    pub link_mass_scale: [f64; 2],
    /// Probability that an episode applies each action one control period late.
    pub command_latency_probability: f64,
    /// Constant accelerometer bias per axis and episode, 1 sigma, m/s^2.
    pub imu_accel_bias_std_m_s2: f64,
    /// Constant gyro bias per axis and episode, 1 sigma, rad/s.
    pub imu_gyro_bias_std_rad_s: f64,
    /// The IMU's white noise (accelerometer, gyro, orientation), times this.
    pub imu_noise_scale: [f64; 2],
    /// The ball's mass, kg.
    pub ball_mass_kg: [f64; 2],
    /// The ball's restitution on the pitch.
    pub ball_restitution: [f64; 2],
    /// The ball's rolling-resistance coefficient on the pitch (resisting force over
    /// weight).
    pub ball_rolling_resistance: [f64; 2],
}

/// One Dynamixel bus (one serial port).
#[derive(Debug, Clone, PartialEq)]
pub struct BusConfig {
    /// Bus name, referenced by joints.
    pub name: String,
    /// Serial device path.
    pub port: String,
    /// Baud rate, bit/s.
    pub baud: u32,
    /// Wire protocol of every servo on the bus.
    pub protocol: Protocol,
    /// Servo supply voltage on this bus, V.
    pub supply_voltage_v: f64,
}

/// The UM7 IMU.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuConfig {
    /// Serial device path.
    pub port: String,
    /// Baud rate, bit/s.
    pub baud: u32,
    /// URDF link the IMU is bolted to.
    pub link: String,
    /// Position in the link frame, m.
    pub position_m: [f64; 3],
    /// Rotation from the sensor frame to the link frame, roll/pitch/yaw in radians.
    pub mounting_rpy_rad: [f64; 3],
    /// Broadcast rate, Hz.
    pub rate_hz: u32,
}

pub use crate::foot_board::Side;

/// One foot pressure board and its pads.
#[derive(Debug, Clone, PartialEq)]
pub struct FootBoardConfig {
    /// Which foot.
    pub side: Side,
    /// Serial device path.
    pub port: String,
    /// Baud rate, bit/s.
    pub baud: u32,
    /// The foot link.
    pub link: String,
    /// The pads, in frame order.
    pub sensors: [FootSensorConfig; FOOT_SENSOR_COUNT],
}

/// One pressure pad on a sole.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FootSensorConfig {
    /// Pad name.
    pub name: String,
    /// URDF link the pad is on (foot or toe).
    pub link: String,
    /// Centre of the pad on the sole plane, in the link frame (x forward, y left), m.
    pub position_m: [f64; 2],
}

/// Position controller settings of a servo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoGains {
    /// MX-series PID registers as written to the servo (Protocol 1.0: D at 26,
    /// I at 27, P at 28; Kp = P / 8, in PWM counts per tick of error).
    Pid {
        /// P gain register.
        p: u8,
        /// I gain register.
        i: u8,
        /// D gain register.
        d: u8,
    },
    /// AX-series compliance: full torque beyond `slope` ticks of error, none
    /// inside `margin` ticks.
    Compliance {
        /// Compliance slope, ticks.
        slope: u8,
        /// Compliance margin, ticks.
        margin: u8,
    },
}

impl ServoGains {
    /// The P gain register (`None` for a compliance servo, which has none).
    pub fn p(&self) -> Option<u8> {
        match *self {
            ServoGains::Pid { p, .. } => Some(p),
            ServoGains::Compliance { .. } => None,
        }
    }

    /// The I gain register (`None` for a compliance servo).
    pub fn i(&self) -> Option<u8> {
        match *self {
            ServoGains::Pid { i, .. } => Some(i),
            ServoGains::Compliance { .. } => None,
        }
    }

    /// The D gain register (`None` for a compliance servo).
    pub fn d(&self) -> Option<u8> {
        match *self {
            ServoGains::Pid { d, .. } => Some(d),
            ServoGains::Compliance { .. } => None,
        }
    }
}

/// One joint and its servo.
#[derive(Debug, Clone, PartialEq)]
pub struct JointConfig {
    /// Table-2 name.
    pub name: String,
    /// Position in the joint order.
    pub index: usize,
    /// Servo model.
    pub servo: ServoModel,
    /// Index into [`RobotConfig::buses`].
    pub bus: usize,
    /// Servo ID on its bus.
    pub id: u8,
    /// +1.0 or -1.0: joint angle = direction * (ticks - zero_offset_ticks) * rad_per_tick.
    pub direction: f64,
    /// Servo ticks at joint angle zero.
    pub zero_offset_ticks: u32,
    /// Lower limit, rad.
    pub min_rad: f64,
    /// Upper limit, rad.
    pub max_rad: f64,
    /// Standing pose, rad.
    pub neutral_rad: f64,
    /// Position controller settings.
    pub gains: ServoGains,
    /// Motor torque-speed line at this bus's supply voltage.
    pub motor: MotorCurve,
}

impl JointConfig {
    /// Joint angle (rad) of a servo position (ticks).
    pub fn ticks_to_rad(&self, ticks: u32) -> f64 {
        self.direction * (f64::from(ticks) - f64::from(self.zero_offset_ticks)) * self.servo.rad_per_tick()
    }

    /// Servo position (ticks, rounded and clamped to the servo's range) of a joint angle.
    pub fn rad_to_ticks(&self, rad: f64) -> u32 {
        let t = f64::from(self.zero_offset_ticks) + self.direction * rad / self.servo.rad_per_tick();
        t.round().clamp(0.0, f64::from(self.servo.max_tick())) as u32
    }

    /// Half the range: the action mapping's scale, rad.
    pub fn half_range_rad(&self) -> f64 {
        0.5 * (self.max_rad - self.min_rad)
    }

    /// Centre of the range: the action mapping's offset, rad.
    pub fn centre_rad(&self) -> f64 {
        0.5 * (self.max_rad + self.min_rad)
    }
}

impl RobotConfig {
    /// Index of a joint by name.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// The joint names, in the joint order.
    pub fn joint_names(&self) -> impl Iterator<Item = &str> {
        self.joints.iter().map(|j| j.name.as_str())
    }

    /// Neutral (standing) pose, rad, in the joint order.
    pub fn neutral_pose(&self) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|i| self.joints[i].neutral_rad)
    }

    /// FNV-1a 64-bit hash of the file's exact bytes: any edit of `marta.toml` (a comment
    /// included) changes it. Not the policy contract's robot hash
    /// (`marta_runtime::contract::robot_hash`, of what a policy depends on only).
    pub fn fingerprint(&self) -> u64 {
        fnv1a64(self.source_text.as_bytes())
    }
}

/// FNV-1a, 64 bit (stable across platforms and Rust versions, unlike `DefaultHasher`).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

// ----------------------------------------------------------------------------
// Errors.
// ----------------------------------------------------------------------------

/// One thing wrong with a configuration, with where it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// `file:line` where known, else the file.
    pub location: String,
    /// What is wrong, naming the joint/bus/key.
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.location, self.message)
    }
}

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not valid TOML or does not have the expected keys/types
    /// (unknown keys included); the message carries line and column.
    #[error("1 problem(s) in {}:\n  - {}:{message}", path.display(), path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message after the file's name: `LINE: message (at line L, column
        /// C)`, or ` message` when the parser gave no location.
        message: String,
    },
    /// The file parsed, but the robot it describes is inconsistent.
    #[error("{} problem(s) in {}:\n{}", problems.len(), path.display(), ProblemList(problems))]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Every problem found.
        problems: Vec<Problem>,
    },
}

struct ProblemList<'a>(&'a [Problem]);

impl fmt::Display for ProblemList<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (k, p) in self.0.iter().enumerate() {
            if k > 0 {
                writeln!(f)?;
            }
            write!(f, "  - {p}")?;
        }
        Ok(())
    }
}

impl ConfigError {
    /// The problems of an [`ConfigError::Invalid`], empty otherwise.
    pub fn problems(&self) -> &[Problem] {
        match self {
            ConfigError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

// ----------------------------------------------------------------------------
// Loading.
// ----------------------------------------------------------------------------

/// Load and validate `marta.toml` (and the URDF it names, relative to the file).
pub fn load(path: impl AsRef<Path>) -> Result<RobotConfig, ConfigError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    load_str(&text, path)
}

/// The TOML parser's error as one line, `LINE: message (at line L, column C)` after the
/// file's name, as every config problem is located (the parser's own rendering is a
/// multi-line snippet of the file).
fn parse_message(e: &toml::de::Error, text: &str) -> String {
    let message = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("{line}: {message} (at line {line}, column {column})")
        }
        None => format!(" {message}"),
    }
}

/// Validate `marta.toml` text; `path` names the file in messages and anchors the
/// relative URDF path.
pub fn load_str(text: &str, path: &Path) -> Result<RobotConfig, ConfigError> {
    let raw: RawFile = toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        message: parse_message(&e, text),
    })?;
    let mut v = Validator {
        file: path.display().to_string(),
        text,
        problems: Vec::new(),
    };
    let buses = v.buses(&raw.buses);
    let joints = v.joints(&raw.joints, &raw.buses, &buses);
    let imu = v.imu(&raw.imu);
    let feet = v.feet(&raw.foot_boards);
    let safety = v.safety(&raw.safety);
    let randomize = raw.randomize.as_ref().map(|r| v.randomize(r));
    v.whole(&raw);

    let urdf_path = path.parent().unwrap_or(Path::new(".")).join(&raw.robot.urdf);
    let urdf = match urdf::parse_file(&urdf_path) {
        Ok(model) => Some(model),
        Err(message) => {
            v.problems.push(Problem {
                location: v.line_of(&format!("urdf = \"{}\"", raw.robot.urdf)),
                message: format!("robot.urdf {}: {message}", urdf_path.display()),
            });
            None
        }
    };
    if let Some(model) = &urdf {
        let urdf_file = urdf_path.display().to_string();
        for p in urdf::check_against(model, &joints, &urdf_file) {
            v.problems.push(p);
        }
        let mut need_link = |what: String, link: &str, anchor: String| {
            if !model.has_link(link) {
                let location = v.line_of(&anchor);
                v.problems.push(Problem {
                    location,
                    message: format!("{what}: link \"{link}\" is not in the URDF {urdf_file}"),
                });
            }
        };
        for l in &raw.robot.fall_links {
            need_link("robot.fall_links".into(), l, format!("\"{l}\""));
        }
        need_link("imu.link".into(), &raw.imu.link, format!("link = \"{}\"", raw.imu.link));
        for b in &raw.foot_boards {
            need_link(
                format!("foot_boards[{}].link", b.side),
                &b.link,
                format!("link = \"{}\"", b.link),
            );
            for s in &b.sensors {
                need_link(
                    format!("foot_boards[{}].sensors \"{}\".link", b.side, s.name),
                    &s.link,
                    format!("link = \"{}\"", s.link),
                );
            }
        }
    }

    if !v.problems.is_empty() {
        return Err(ConfigError::Invalid {
            path: path.to_path_buf(),
            problems: v.problems,
        });
    }
    // Every `None`/short value above was reported as a problem, so these hold.
    let (Some(urdf), Some(feet)) = (urdf, feet) else {
        unreachable!("validation reported no problem but left a part unbuilt")
    };
    Ok(RobotConfig {
        source: path.to_path_buf(),
        source_text: text.to_string(),
        name: raw.robot.name,
        fall_links: raw.robot.fall_links,
        safety,
        randomize,
        buses: buses.into_iter().map(|b| b.expect("checked")).collect(),
        imu,
        feet,
        joints,
        urdf,
    })
}

/// Bytes the UM7 sends per sample with the broadcasts the host driver sets up
/// (`marta_runtime::drivers::um7`): a batch of 4 registers (gyro x, y, z, time) and one of
/// 4 (accel x, y, z, time), each 's' 'n' 'p' PT ADDR + 4 * 4 data + 2 checksum = 23 bytes,
/// and the quaternion batch of 3 registers (ab, cd, time), 5 + 3 * 4 + 2 = 19 bytes.
pub const UM7_SAMPLE_BYTES: u32 = 23 + 23 + 19;

/// Bits per byte on a UART line: start, 8 data, stop.
pub const UART_BITS_PER_BYTE: u32 = 10;

/// Frame rate the host asks of a foot board (`FootCommand::SetRate`), Hz.
pub const FOOT_BOARD_RATE_HZ: u32 = 200;

/// The drivers' staleness window of the IMU, ms: a sample older than this, or one that came
/// more than this after the sample before it, is stale (the runtime's `DriverOptions`).
/// An IMU whose period is longer can never be fresh, so `imu.rate_hz` must be above
/// `1000 / IMU_STALE_AFTER_MS` Hz.
pub const IMU_STALE_AFTER_MS: u32 = 50;

/// The drivers' staleness window of a foot board, ms (as [`IMU_STALE_AFTER_MS`]).
pub const FOOT_STALE_AFTER_MS: u32 = 50;

// A foot board at its rate is always fresh.
const _: () = assert!(1000 / FOOT_BOARD_RATE_HZ < FOOT_STALE_AFTER_MS);

/// Common UART rates a foot board's USB-serial link may run at, bit/s.
const FOOT_BOARD_BAUDS: [u32; 11] = [
    9_600, 19_200, 38_400, 57_600, 115_200, 230_400, 460_800, 921_600, 1_000_000, 2_000_000, 3_000_000,
];

/// Largest distance of the IMU from its link's origin, m (Marta is about 1 m tall).
const IMU_MAX_OFFSET_M: f64 = 0.5;

/// Largest distance of a pad from its link's origin on the sole, m (a foot is ~0.2 m long).
const PAD_MAX_OFFSET_M: f64 = 0.2;

/// `|v| <= bound`; false for NaN (so a NaN is refused wherever this guards a value).
fn within(v: f64, bound: f64) -> bool {
    v.abs() <= bound
}

struct Validator<'a> {
    file: String,
    text: &'a str,
    problems: Vec<Problem>,
}

/// Dynamixel Protocol 1.0 baud rates: register value n gives 2 Mbps / (n + 1)
/// (n = 1..=254), plus the MX-series extras 2.25, 2.5 and 3 Mbps (values 250-252).
/// The servo accepts a rate within 3 % of one of these.
fn is_protocol1_baud(baud: u32) -> bool {
    let near = |nominal: f64| (f64::from(baud) - nominal).abs() <= 0.03 * nominal;
    (1..=254u32).any(|n| near(2_000_000.0 / f64::from(n + 1)))
        || [2_250_000.0, 2_500_000.0, 3_000_000.0].into_iter().any(near)
}

/// Dynamixel Protocol 2.0 baud rates (MX-64 2.0 firmware, register 8 values 0..=7).
const PROTOCOL2_BAUDS: [u32; 8] = [
    9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000,
];

impl Validator<'_> {
    /// `file:line` of the first line containing `needle` (the file alone if absent).
    fn line_of(&self, needle: &str) -> String {
        self.line_after(needle, 0)
    }

    /// `file:line` of the first line at or after `from_line` (1-based) containing `needle`.
    fn line_after(&self, needle: &str, from_line: usize) -> String {
        match self
            .text
            .lines()
            .enumerate()
            .skip(from_line.saturating_sub(1))
            .find(|(_, l)| l.contains(needle) && !l.trim_start().starts_with('#'))
        {
            Some((n, _)) => format!("{}:{}", self.file, n + 1),
            None => self.file.clone(),
        }
    }

    /// 1-based line of the `k`-th (0-based) table header `[[name]]` or `[name]`, 0 if absent.
    fn table_line(&self, header: &str, k: usize) -> usize {
        self.text
            .lines()
            .enumerate()
            .filter(|(_, l)| l.trim_start().starts_with(header))
            .nth(k)
            .map_or(0, |(n, _)| n + 1)
    }

    fn push(&mut self, location: String, message: String) {
        self.problems.push(Problem { location, message });
    }

    fn buses(&mut self, raw: &[RawBus]) -> Vec<Option<BusConfig>> {
        let mut seen = HashSet::new();
        raw.iter()
            .enumerate()
            .map(|(k, b)| {
                let at = self.line_after(&format!("name = \"{}\"", b.name), self.table_line("[[buses]]", k));
                let what = format!("buses[{k}] \"{}\"", b.name);
                if !seen.insert(b.name.clone()) {
                    self.push(at.clone(), format!("{what}: duplicate bus name"));
                }
                let protocol = if b.protocol == 1.0 {
                    Some(Protocol::V1)
                } else if b.protocol == 2.0 {
                    Some(Protocol::V2)
                } else {
                    self.push(at.clone(), format!("{what}.protocol: {} is not 1.0 or 2.0", b.protocol));
                    None
                };
                match protocol {
                    Some(Protocol::V1) if !is_protocol1_baud(b.baud) => self.push(
                        at.clone(),
                        format!(
                            "{what}.baud: {} bit/s is not a Dynamixel Protocol 1.0 rate (2 Mbps / (n + 1), or 2.25/2.5/3 Mbps)",
                            b.baud
                        ),
                    ),
                    Some(Protocol::V2) if !PROTOCOL2_BAUDS.contains(&b.baud) => self.push(
                        at.clone(),
                        format!("{what}.baud: {} bit/s is not a Dynamixel Protocol 2.0 rate {PROTOCOL2_BAUDS:?}", b.baud),
                    ),
                    _ => {}
                }
                if b.port.is_empty() {
                    self.push(at.clone(), format!("{what}.port: empty"));
                }
                Some(BusConfig {
                    name: b.name.clone(),
                    port: b.port.clone(),
                    baud: b.baud,
                    protocol: protocol?,
                    supply_voltage_v: b.supply_voltage_v,
                })
            })
            .collect()
    }

    fn joints(&mut self, raw: &[RawJoint], raw_buses: &[RawBus], buses: &[Option<BusConfig>]) -> Vec<JointConfig> {
        if raw.len() != JOINT_COUNT {
            self.push(
                self.file.clone(),
                format!("{} [[joints]] given, Marta has {JOINT_COUNT}", raw.len()),
            );
        }
        let mut names: HashMap<&str, usize> = HashMap::new();
        let mut ids: HashMap<(usize, u8), &str> = HashMap::new();
        let mut out = Vec::with_capacity(raw.len());
        let mut voltage_reported: Vec<(usize, ServoModel)> = Vec::new();
        for (k, j) in raw.iter().enumerate() {
            // The k-th [[joints]] table (a duplicate name is located at its own table).
            let line = self.table_line("[[joints]]", k);
            let at = self.line_after(&format!("name = \"{}\"", j.name), line);
            let key_at = |v: &Self, key: &str| v.line_after(key, line.max(1));
            let what = format!("joint \"{}\" (joints[{k}])", j.name);
            if let Some(first) = names.insert(&j.name, k) {
                self.push(
                    at.clone(),
                    format!("{what}: duplicate joint name (also joints[{first}])"),
                );
            }
            let bus = raw_buses.iter().position(|b| b.name == j.bus);
            let Some(bus) = bus else {
                self.push(
                    key_at(self, "bus ="),
                    format!(
                        "{what}.bus: no bus named \"{}\" (buses: {})",
                        j.bus,
                        bus_names(raw_buses)
                    ),
                );
                continue;
            };
            if let Some(other) = ids.insert((bus, j.id), &j.name) {
                self.push(
                    key_at(self, "id ="),
                    format!(
                        "{what}.id: servo ID {} is already used by joint \"{other}\" on bus \"{}\"",
                        j.id, j.bus
                    ),
                );
            }
            if j.id > 252 {
                self.push(
                    key_at(self, "id ="),
                    format!("{what}.id: {} is outside 0..=252 (253 reserved, 254 broadcast)", j.id),
                );
            }
            let bus_cfg = buses[bus].as_ref();
            if let Some(b) = bus_cfg {
                if !j.servo.speaks(b.protocol) {
                    self.push(
                        key_at(self, "servo ="),
                        format!(
                            "{what}: an {} speaks Protocol 1.0 only, but bus \"{}\" is Protocol {}",
                            j.servo, b.name, b.protocol
                        ),
                    );
                }
                if b.baud > j.servo.max_baud() {
                    self.push(
                        key_at(self, "servo ="),
                        format!(
                            "{what}: an {} runs at most {} bit/s, bus \"{}\" is at {} bit/s",
                            j.servo,
                            j.servo.max_baud(),
                            b.name,
                            b.baud
                        ),
                    );
                }
            }
            if let Some((key, v)) = [
                ("min_deg", j.min_deg),
                ("max_deg", j.max_deg),
                ("neutral_deg", j.neutral_deg),
            ]
            .into_iter()
            .find(|(_, v)| !v.is_finite())
            {
                self.push(key_at(self, key), format!("{what}.{key}: {v} is not a finite angle"));
            } else if j.min_deg >= j.max_deg {
                self.push(
                    key_at(self, "min_deg"),
                    format!("{what}: min_deg {} >= max_deg {}", j.min_deg, j.max_deg),
                );
            } else if !(j.min_deg..=j.max_deg).contains(&j.neutral_deg) {
                self.push(
                    key_at(self, "neutral_deg"),
                    format!(
                        "{what}.neutral_deg: {} is outside [{}, {}]",
                        j.neutral_deg, j.min_deg, j.max_deg
                    ),
                );
            }
            if j.direction != 1 && j.direction != -1 {
                self.push(
                    key_at(self, "direction"),
                    format!("{what}.direction: {} is not 1 or -1", j.direction),
                );
            }
            if j.zero_offset_ticks > j.servo.max_tick() {
                self.push(
                    key_at(self, "zero_offset_ticks"),
                    format!(
                        "{what}.zero_offset_ticks: {} exceeds the {}'s {}",
                        j.zero_offset_ticks,
                        j.servo,
                        j.servo.max_tick()
                    ),
                );
            } else {
                // Both limits must map into the servo's tick range.
                let step = j.servo.rad_per_tick();
                for (key, deg) in [("min_deg", j.min_deg), ("max_deg", j.max_deg)] {
                    let t = f64::from(j.zero_offset_ticks) + f64::from(j.direction) * deg.to_radians() / step;
                    if !(-0.5..=f64::from(j.servo.max_tick()) + 0.5).contains(&t) {
                        self.push(
                            key_at(self, key),
                            format!(
                                "{what}.{key}: {deg} deg is tick {t:.0}, outside the {}'s range 0..={} around zero_offset_ticks {}",
                                j.servo,
                                j.servo.max_tick(),
                                j.zero_offset_ticks
                            ),
                        );
                    }
                }
            }
            let gains = match (j.servo, &j.gains) {
                (
                    ServoModel::Mx64,
                    RawGains {
                        p: Some(p),
                        i,
                        d,
                        compliance_slope: None,
                        compliance_margin: None,
                    },
                ) => Some(ServoGains::Pid {
                    p: *p,
                    i: i.unwrap_or(0),
                    d: d.unwrap_or(0),
                }),
                (
                    ServoModel::Ax12,
                    RawGains {
                        p: None,
                        i: None,
                        d: None,
                        compliance_slope: Some(slope),
                        compliance_margin,
                    },
                ) => Some(ServoGains::Compliance {
                    slope: *slope,
                    margin: compliance_margin.unwrap_or(0),
                }),
                (ServoModel::Mx64, _) => {
                    self.push(
                        key_at(self, "gains"),
                        format!("{what}.gains: an MX-64 takes {{ p, i, d }} (PID registers), not compliance settings"),
                    );
                    None
                }
                (ServoModel::Ax12, _) => {
                    self.push(
                        key_at(self, "gains"),
                        format!(
                            "{what}.gains: an AX-12 takes {{ compliance_slope, compliance_margin }}, it has no PID"
                        ),
                    );
                    None
                }
            };
            if let Some(ServoGains::Compliance { slope: 0, .. }) = gains {
                self.push(
                    key_at(self, "gains"),
                    format!("{what}.gains.compliance_slope: must be > 0"),
                );
            }
            if let Some(ServoGains::Pid { p: 0, .. }) = gains {
                self.push(
                    key_at(self, "gains"),
                    format!("{what}.gains.p: 0 leaves the servo limp (no position control); must be > 0"),
                );
            }
            let motor = bus_cfg.and_then(|b| {
                let m = j.servo.motor_at(b.supply_voltage_v);
                // Said once per bus and servo model, not once per joint on it.
                if m.is_none() && !voltage_reported.contains(&(bus, j.servo)) {
                    voltage_reported.push((bus, j.servo));
                    let (lo, hi) = j.servo.voltage_range_v();
                    self.push(
                        self.line_of(&format!("name = \"{}\"", b.name)),
                        format!(
                            "{what}: bus \"{}\" supply_voltage_v {} V is outside the {}'s {lo}..{hi} V",
                            b.name, b.supply_voltage_v, j.servo
                        ),
                    );
                }
                m
            });
            if let (Some(gains), Some(motor)) = (gains, motor) {
                out.push(JointConfig {
                    name: j.name.clone(),
                    index: k,
                    servo: j.servo,
                    bus,
                    id: j.id,
                    direction: f64::from(j.direction.signum()),
                    zero_offset_ticks: j.zero_offset_ticks,
                    min_rad: j.min_deg.to_radians(),
                    max_rad: j.max_deg.to_radians(),
                    neutral_rad: j.neutral_deg.to_radians(),
                    gains,
                    motor,
                });
            }
        }
        out
    }

    fn imu(&mut self, raw: &RawImu) -> ImuConfig {
        // Every key of the [imu] table is located within it.
        let section = self.table_line("[imu]", 0);
        let key_at = |v: &Self, key: &str| v.line_after(key, section.max(1));
        if raw.model != "UM7" {
            self.push(
                key_at(self, "model ="),
                format!("imu.model: \"{}\" is not supported (UM7)", raw.model),
            );
        }
        if raw.port.trim().is_empty() {
            self.push(key_at(self, "port ="), "imu.port: empty".into());
        }
        if raw.rate_hz == 0 || raw.rate_hz > 255 {
            self.push(
                key_at(self, "rate_hz"),
                format!("imu.rate_hz: {} is outside the UM7's 1..=255 Hz", raw.rate_hz),
            );
        } else if raw.rate_hz * IMU_STALE_AFTER_MS <= 1000 {
            self.push(
                key_at(self, "rate_hz"),
                format!(
                    "imu.rate_hz: {} Hz is a sample every {:.1} ms, not inside the drivers' {IMU_STALE_AFTER_MS} ms staleness window (the fall check would run on old samples): at least {} Hz",
                    raw.rate_hz,
                    1000.0 / f64::from(raw.rate_hz),
                    1000 / IMU_STALE_AFTER_MS + 1
                ),
            );
        } else if raw.baud > 0
            && u64::from(raw.rate_hz) * u64::from(UM7_SAMPLE_BYTES * UART_BITS_PER_BYTE) > u64::from(raw.baud)
        {
            let bits = UM7_SAMPLE_BYTES * UART_BITS_PER_BYTE;
            self.push(
                key_at(self, "rate_hz"),
                format!(
                    "imu.rate_hz: {} Hz of {UM7_SAMPLE_BYTES}-byte samples ({bits} bits each) needs {} bit/s, more than imu.baud {} (at most {} Hz fit)",
                    raw.rate_hz,
                    raw.rate_hz * bits,
                    raw.baud,
                    raw.baud / bits
                ),
            );
        }
        if let Some(v) = raw.position_m.iter().find(|v| !within(**v, IMU_MAX_OFFSET_M)) {
            self.push(
                key_at(self, "position_m"),
                format!("imu.position_m: {v} m is not a finite offset within {IMU_MAX_OFFSET_M} m of the link"),
            );
        }
        if let Some(v) = raw.mounting_rpy_deg.iter().find(|v| !within(**v, 360.0)) {
            self.push(
                key_at(self, "mounting_rpy_deg"),
                format!("imu.mounting_rpy_deg: {v} is not a finite angle within [-360, 360] deg"),
            );
        }
        // UM7 baud rates (CREG_COM_SETTINGS baud field).
        const UM7_BAUDS: [u32; 12] = [
            9_600, 14_400, 19_200, 38_400, 57_600, 115_200, 128_000, 153_600, 230_400, 256_000, 460_800, 921_600,
        ];
        if !UM7_BAUDS.contains(&raw.baud) {
            self.push(
                key_at(self, "baud ="),
                format!("imu.baud: {} bit/s is not a UM7 rate {UM7_BAUDS:?}", raw.baud),
            );
        }
        ImuConfig {
            port: raw.port.clone(),
            baud: raw.baud,
            link: raw.link.clone(),
            position_m: raw.position_m,
            mounting_rpy_rad: raw.mounting_rpy_deg.map(f64::to_radians),
            rate_hz: raw.rate_hz,
        }
    }

    fn feet(&mut self, raw: &[RawFootBoard]) -> Option<[FootBoardConfig; 2]> {
        let mut left = None;
        let mut right = None;
        for (k, b) in raw.iter().enumerate() {
            let at = self.line_of(&format!("side = \"{}\"", b.side));
            let side = match b.side.as_str() {
                "left" => Side::Left,
                "right" => Side::Right,
                other => {
                    self.push(
                        at,
                        format!("foot_boards[{k}].side: \"{other}\" is not \"left\" or \"right\""),
                    );
                    continue;
                }
            };
            if b.sensors.len() != FOOT_SENSOR_COUNT {
                self.push(
                    at.clone(),
                    format!(
                        "foot_boards[{k}] ({}): {} sensors given, a foot board has {FOOT_SENSOR_COUNT}",
                        b.side,
                        b.sensors.len()
                    ),
                );
                continue;
            }
            let table = self.table_line("[[foot_boards]]", k);
            let key_at = |v: &Self, key: &str| v.line_after(key, table.max(1));
            if b.port.trim().is_empty() {
                self.push(
                    key_at(self, "port ="),
                    format!("foot_boards[{k}] ({}).port: empty", b.side),
                );
            }
            if !FOOT_BOARD_BAUDS.contains(&b.baud) {
                self.push(
                    key_at(self, "baud ="),
                    format!(
                        "foot_boards[{k}] ({}).baud: {} bit/s is not one of {FOOT_BOARD_BAUDS:?}",
                        b.side, b.baud
                    ),
                );
            } else if FOOT_BOARD_RATE_HZ * crate::foot_board::FRAME_WIRE_MAX as u32 * UART_BITS_PER_BYTE > b.baud {
                self.push(
                    key_at(self, "baud ="),
                    format!(
                        "foot_boards[{k}] ({}).baud: {} bit/s does not carry {FOOT_BOARD_RATE_HZ} frames/s of up to {} bytes",
                        b.side,
                        b.baud,
                        crate::foot_board::FRAME_WIRE_MAX
                    ),
                );
            }
            for s in &b.sensors {
                if let Some(v) = s.position_m.iter().find(|v| !within(**v, PAD_MAX_OFFSET_M)) {
                    self.push(
                        key_at(self, &format!("name = \"{}\"", s.name)),
                        format!(
                            "foot_boards[{k}] ({}) pad \"{}\".position_m: {v} m is not a finite offset within {PAD_MAX_OFFSET_M} m of its link",
                            b.side, s.name
                        ),
                    );
                }
            }
            let board = FootBoardConfig {
                side,
                port: b.port.clone(),
                baud: b.baud,
                link: b.link.clone(),
                sensors: std::array::from_fn(|i| FootSensorConfig {
                    name: b.sensors[i].name.clone(),
                    link: b.sensors[i].link.clone(),
                    position_m: b.sensors[i].position_m,
                }),
            };
            let slot = if side == Side::Left { &mut left } else { &mut right };
            if slot.replace(board).is_some() {
                self.push(at, format!("foot_boards[{k}]: a second \"{}\" foot board", b.side));
            }
        }
        match (left, right) {
            (Some(l), Some(r)) => Some([l, r]),
            (l, r) => {
                let missing = if l.is_none() { "left" } else { "right" };
                if l.is_none() || r.is_none() {
                    self.push(self.file.clone(), format!("foot_boards: no \"{missing}\" foot board"));
                }
                None
            }
        }
    }
}

impl Validator<'_> {
    /// The `[safety]` table: every value finite and in its range, upright stricter than
    /// fallen.
    fn safety(&mut self, raw: &RawSafety) -> SafetyLimits {
        let line = self.table_line("[safety]", 0).max(1);
        let checks: [(&str, f64, f64, f64, &str); 5] = [
            ("fall_tilt_deg", raw.fall_tilt_deg, 1.0, 90.0, "deg"),
            ("fall_height_fraction", raw.fall_height_fraction, 0.05, 0.99, ""),
            ("upright_max_tilt_deg", raw.upright_max_tilt_deg, 1.0, 90.0, "deg"),
            (
                "upright_min_height_fraction",
                raw.upright_min_height_fraction,
                0.05,
                0.99,
                "",
            ),
            ("upright_hold_s", raw.upright_hold_s, 0.0, 60.0, "s"),
        ];
        for (key, v, lo, hi, unit) in checks {
            // Written so that NaN fails it.
            if !(v >= lo && v <= hi) {
                let at = self.line_after(&format!("{key} ="), line);
                let unit = if unit.is_empty() {
                    String::new()
                } else {
                    format!(" {unit}")
                };
                self.push(at, format!("safety.{key}: {v}{unit} is not in [{lo}, {hi}]"));
            }
        }
        if raw.upright_max_tilt_deg > raw.fall_tilt_deg {
            let at = self.line_after("upright_max_tilt_deg =", line);
            self.push(
                at,
                format!(
                    "safety.upright_max_tilt_deg: {} deg is beyond fall_tilt_deg {} deg (upright must be stricter than the guard's fall)",
                    raw.upright_max_tilt_deg, raw.fall_tilt_deg
                ),
            );
        }
        if raw.upright_min_height_fraction < raw.fall_height_fraction {
            let at = self.line_after("upright_min_height_fraction =", line);
            self.push(
                at,
                format!(
                    "safety.upright_min_height_fraction: {} is below fall_height_fraction {} (upright must be stricter than fallen)",
                    raw.upright_min_height_fraction, raw.fall_height_fraction
                ),
            );
        }
        let mut cap = |key: &str, v: u32, lo: u32| -> u8 {
            if (lo..=254).contains(&v) {
                v as u8
            } else {
                let at = self.line_after(&format!("{key} ="), line);
                self.push(at, format!("safety.{key}: {v} is not a register value in [{lo}, 254]"));
                254
            }
        };
        let mx64_max_p_gain = cap("mx64_max_p_gain", raw.mx64_max_p_gain, 1);
        let mx64_max_d_gain = cap("mx64_max_d_gain", raw.mx64_max_d_gain, 0);
        SafetyLimits {
            fall_tilt_rad: raw.fall_tilt_deg.to_radians(),
            fall_height_fraction: raw.fall_height_fraction,
            upright_max_tilt_rad: raw.upright_max_tilt_deg.to_radians(),
            upright_min_height_fraction: raw.upright_min_height_fraction,
            upright_hold_s: raw.upright_hold_s,
            mx64_max_p_gain,
            mx64_max_d_gain,
        }
    }

    /// The `[randomize]` table: every bound finite and within its key's limits, every
    /// range `[lo, hi]` with `lo <= hi`.
    fn randomize(&mut self, raw: &RawRandomize) -> RandomizeRanges {
        let line = self.table_line("[randomize]", 0).max(1);
        // (key, range, smallest lo, largest hi).
        let ranges: [(&str, [f64; 2], f64, f64); 10] = [
            ("stall_torque_scale", raw.stall_torque_scale, 0.1, 10.0),
            ("no_load_speed_scale", raw.no_load_speed_scale, 0.1, 10.0),
            ("pid_gain_scale", raw.pid_gain_scale, 0.1, 10.0),
            ("armature_scale", raw.armature_scale, 0.0, 10.0),
            ("ground_friction", raw.ground_friction, 0.05, 3.0),
            ("link_mass_scale", raw.link_mass_scale, 0.1, 10.0),
            ("imu_noise_scale", raw.imu_noise_scale, 0.0, 100.0),
            ("ball_mass_kg", raw.ball_mass_kg, 0.05, 2.0),
            ("ball_restitution", raw.ball_restitution, 0.0, 1.0),
            ("ball_rolling_resistance", raw.ball_rolling_resistance, 0.0, 1.0),
        ];
        for (key, [lo, hi], min, max) in ranges {
            let at = self.line_after(&format!("{key} ="), line);
            // Written so that NaN fails it.
            if !(lo >= min && lo <= max && hi >= min && hi <= max) {
                self.push(
                    at,
                    format!("randomize.{key}: [{lo}, {hi}] is not a range of finite values within [{min}, {max}]"),
                );
            } else if lo > hi {
                self.push(at, format!("randomize.{key}: [{lo}, {hi}] is inverted (lo > hi)"));
            }
        }
        let values: [(&str, f64, f64); 3] = [
            ("command_latency_probability", raw.command_latency_probability, 1.0),
            ("imu_accel_bias_std_m_s2", raw.imu_accel_bias_std_m_s2, 5.0),
            ("imu_gyro_bias_std_rad_s", raw.imu_gyro_bias_std_rad_s, 1.0),
        ];
        for (key, v, max) in values {
            if !(v >= 0.0 && v <= max) {
                let at = self.line_after(&format!("{key} ="), line);
                self.push(at, format!("randomize.{key}: {v} is not in [0, {max}]"));
            }
        }
        RandomizeRanges {
            stall_torque_scale: raw.stall_torque_scale,
            no_load_speed_scale: raw.no_load_speed_scale,
            pid_gain_scale: raw.pid_gain_scale,
            armature_scale: raw.armature_scale,
            ground_friction: raw.ground_friction,
            link_mass_scale: raw.link_mass_scale,
            command_latency_probability: raw.command_latency_probability,
            imu_accel_bias_std_m_s2: raw.imu_accel_bias_std_m_s2,
            imu_gyro_bias_std_rad_s: raw.imu_gyro_bias_std_rad_s,
            imu_noise_scale: raw.imu_noise_scale,
            ball_mass_kg: raw.ball_mass_kg,
            ball_restitution: raw.ball_restitution,
            ball_rolling_resistance: raw.ball_rolling_resistance,
        }
    }

    /// Checks across tables: fall links given, every bus used, one device per port.
    fn whole(&mut self, raw: &RawFile) {
        if raw.robot.fall_links.is_empty() {
            self.push(
                self.line_of("fall_links"),
                "robot.fall_links: empty (nothing would detect a fall)".into(),
            );
        }
        for (k, b) in raw.buses.iter().enumerate() {
            if !raw.joints.iter().any(|j| j.bus == b.name) {
                self.push(
                    self.line_after(&format!("name = \"{}\"", b.name), self.table_line("[[buses]]", k)),
                    format!("buses[{k}] \"{}\": no joint is on this bus", b.name),
                );
            }
        }
        // Every serial port is one device's: (what, port, where).
        let mut ports: Vec<(String, &str, String)> = Vec::new();
        for (k, b) in raw.buses.iter().enumerate() {
            let at = self.line_after("port =", self.table_line("[[buses]]", k).max(1));
            ports.push((format!("bus \"{}\"", b.name), b.port.as_str(), at));
        }
        ports.push((
            "the IMU".into(),
            raw.imu.port.as_str(),
            self.line_after("port =", self.table_line("[imu]", 0).max(1)),
        ));
        for (k, f) in raw.foot_boards.iter().enumerate() {
            let at = self.line_after("port =", self.table_line("[[foot_boards]]", k).max(1));
            ports.push((format!("the {} foot board", f.side), f.port.as_str(), at));
        }
        for (i, (what, port, at)) in ports.iter().enumerate() {
            if port.trim().is_empty() {
                continue;
            }
            if let Some((first, _, _)) = ports[..i].iter().find(|(_, p, _)| p == port) {
                self.problems.push(Problem {
                    location: at.clone(),
                    message: format!("{what}: port \"{port}\" is already {first}'s (one device per serial port)"),
                });
            }
        }
    }
}

fn bus_names(buses: &[RawBus]) -> String {
    buses.iter().map(|b| b.name.as_str()).collect::<Vec<_>>().join(", ")
}
