//! The hardware drivers behind [`crate::boundary::Robot`]: Dynamixel buses, the UM7 and
//! the foot boards, on serial ports (or anything `Read + Write`).
//!
//! ```text
//!  DynamixelRobot::read/write/enable         (control loop thread)
//!      |  one handshake per call: op + data into each worker's slot, wait for all
//!      v
//!  +-----------+  +-----------+  +------------+     one thread per bus, started once,
//!  | left_leg  |  | right_leg |  | upper_body |     buffers preallocated: no allocation
//!  | worker    |  | worker    |  | worker     |     per cycle
//!  +-----------+  +-----------+  +------------+
//!   v1::Bus / v2::host::Bus over the bus's port (sync write of goals; bulk/sync read of
//!   position, speed, load; AX-12 read one by one; sync write of the MX-64s' P gains
//!   when the loop's gain schedule changes)
//!
//!  Um7 reader thread, FootBoard reader threads: parse the broadcast stream, keep the
//!  latest sample; `read` copies it and marks it stale when it is too old.
//! ```
//!
//! | module               | what                                                                  |
//! |----------------------|-----------------------------------------------------------------------|
//! | [`servo_bus`]        | one servo bus of either protocol: register access, the cycle's reads |
//! | [`dynamixel_robot`]  | [`DynamixelRobot`]: the `Robot` of the real (or virtual) hardware     |
//! | [`um7`]              | UM7 host driver (configures broadcasts, keeps the latest sample)      |
//! | [`foot_board`]       | foot-board host driver (keeps the latest frame of each board)         |
//! | [`provision`]        | `marta servo scan / provision / verify`                               |
//! | [`budget`]           | wire time of one control cycle per bus, from the packet sizes         |
//!
//! Both Dynamixel protocols' codecs and host clients are in [`crate::dynamixel`] (one
//! shared transport); the UM7 codec is [`crate::um7`].
//!
//! Units: ticks, rpm units, load and current units are converted here ([`JointCodec`]) and
//! never leave a driver. Errors are [`DriverError`]: which bus (and port), which servo, why.

use std::fmt;
use std::sync::Arc;
use std::time::Duration;

use marta_config::config::{BusConfig as BusCfg, JointConfig};
use marta_config::servo::{Protocol, ServoModel};

use crate::boundary::{FaultKind, RobotError};
use crate::dynamixel::table::{self, Variant};
use crate::dynamixel::v2::host as v2_bus;
use crate::dynamixel::{v1, ErrorKind};

pub mod budget;
pub mod dynamixel_robot;
pub mod foot_board;
pub mod provision;
pub mod servo_bus;
mod stream;
pub mod um7;

pub use dynamixel_robot::{DriverOptions, DynamixelRobot};

// ---------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------

/// Why a driver operation failed (the leaf of [`DriverError`]).
#[derive(Debug, thiserror::Error)]
pub enum DriverCause {
    /// A Protocol 1.0 transaction failed.
    #[error("{0}")]
    V1(#[source] v1::Cause),
    /// A Protocol 2.0 transaction failed.
    #[error("{0}")]
    V2(#[source] v2_bus::Cause),
    /// The servo answered with hardware alarm bits set (Protocol 1.0 status bits, or the
    /// Protocol 2.0 Hardware Error Status register). The data that came with it is valid.
    #[error("hardware alarm {bits:#04x} ({})", alarm_names(*protocol, *bits))]
    HardwareAlarm {
        /// The bus's protocol (the bits' meaning).
        protocol: Protocol,
        /// The bits.
        bits: u8,
    },
    /// The port could not be opened or configured.
    #[error("cannot open the port: {0}")]
    Open(String),
    /// A target the driver refuses to send (NaN or infinite).
    #[error("joint {joint} target {value} rad is not finite")]
    InvalidTarget {
        /// Joint index.
        joint: usize,
        /// The value.
        value: f32,
    },
    /// A gain the driver refuses to send: on an MX-series servo a P outside 1..=254 or a D
    /// outside 0..=254, or on a Protocol 2.0 servo a D other than its configured one.
    #[error("joint {joint} {gain} gain {value}: {why}")]
    InvalidGain {
        /// Joint index.
        joint: usize,
        /// Which gain (`'P'` or `'D'`).
        gain: char,
        /// The value.
        value: u8,
        /// Why it is refused.
        why: &'static str,
    },
    /// A register does not hold what the configuration says.
    #[error("{register} is {actual}, expected {expected}")]
    Mismatch {
        /// Register name (e-manual).
        register: &'static str,
        /// Value the configuration wants.
        expected: i64,
        /// Value read back.
        actual: i64,
    },
    /// The servo is not the model the configuration says (or speaks the other protocol).
    #[error("model number {actual}, expected {expected} ({variant:?})")]
    WrongModel {
        /// Model number read.
        actual: u16,
        /// Model number expected.
        expected: u16,
        /// The variant expected.
        variant: Variant,
    },
    /// A sensor board (IMU, foot board) sent nothing usable in time, or something wrong.
    #[error("{0}")]
    Device(String),
    /// The bus worker thread is gone (it panicked).
    #[error("bus worker thread stopped")]
    WorkerGone,
}

/// The names of the alarm bits set in `bits`.
pub fn alarm_names(protocol: Protocol, bits: u8) -> String {
    match protocol {
        Protocol::V1 => v1::StatusError(bits).to_string(),
        Protocol::V2 => {
            // MX-64(2.0) Hardware Error Status (address 70).
            const NAMES: [(u8, &str); 5] = [
                (1 << 0, "input voltage"),
                (1 << 2, "overheating"),
                (1 << 3, "motor encoder"),
                (1 << 4, "electrical shock"),
                (1 << 5, "overload"),
            ];
            let names: Vec<&str> = NAMES.iter().filter(|(b, _)| bits & b != 0).map(|(_, n)| *n).collect();
            if names.is_empty() {
                "no error".into()
            } else {
                names.join(" | ")
            }
        }
    }
}

/// A driver failure: which bus (and its port), which servo, and why.
///
/// The bus and port are shared strings (`Arc<str>`): making an error copies two
/// pointers, so failures in the cycle allocate nothing.
#[derive(Debug)]
pub struct DriverError {
    /// Bus (or device: "imu", "left_foot", ...) name from `marta.toml`.
    pub bus: Arc<str>,
    /// Its serial port.
    pub port: Arc<str>,
    /// The servo ID, when the failure is about one servo.
    pub servo: Option<u8>,
    /// What went wrong.
    pub cause: DriverCause,
}

impl fmt::Display for DriverError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "bus \"{}\" ({})", self.bus, self.port)?;
        if let Some(id) = self.servo {
            write!(f, ", servo {id}")?;
        }
        write!(f, ": {}", self.cause)
    }
}

impl std::error::Error for DriverError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.cause)
    }
}

impl DriverError {
    /// An error of `bus` about `servo`.
    pub fn new(bus: &BusName, servo: Option<u8>, cause: DriverCause) -> Self {
        Self {
            bus: bus.name.clone(),
            port: bus.port.clone(),
            servo,
            cause,
        }
    }

    /// A failed Protocol 1.0 transaction.
    pub fn v1(bus: &BusName, e: v1::Error) -> Self {
        let servo = (e.servo != crate::dynamixel::BROADCAST_ID).then_some(e.servo);
        Self::new(bus, servo, DriverCause::V1(e.cause))
    }

    /// A failed Protocol 2.0 transaction.
    pub fn v2(bus: &BusName, e: v2_bus::Error) -> Self {
        let servo = (e.servo != crate::dynamixel::BROADCAST_ID).then_some(e.servo);
        Self::new(bus, servo, DriverCause::V2(e.cause))
    }

    /// The protocol-level kind, where the failure is a transaction's.
    pub fn error_kind(&self) -> Option<ErrorKind> {
        match &self.cause {
            DriverCause::V1(c) => Some(c.kind()),
            DriverCause::V2(c) => Some(c.kind()),
            _ => None,
        }
    }
}

impl RobotError for DriverError {
    fn kind(&self) -> FaultKind {
        match &self.cause {
            DriverCause::V1(_) | DriverCause::V2(_) => match self.error_kind() {
                Some(ErrorKind::Timeout) => FaultKind::Timeout,
                Some(ErrorKind::Corrupt) => FaultKind::Corrupt,
                Some(ErrorKind::ServoFault) => FaultKind::DeviceFault,
                Some(ErrorKind::Io) => FaultKind::Io,
                _ => FaultKind::Config,
            },
            DriverCause::HardwareAlarm { .. } => FaultKind::DeviceFault,
            DriverCause::Open(_) | DriverCause::WorkerGone => FaultKind::Io,
            DriverCause::InvalidTarget { .. }
            | DriverCause::InvalidGain { .. }
            | DriverCause::Mismatch { .. }
            | DriverCause::WrongModel { .. } => FaultKind::Config,
            DriverCause::Device(_) => FaultKind::DeviceFault,
        }
    }
}

/// A bus's (or device's) name and port, shared by its errors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusName {
    /// Name from `marta.toml`.
    pub name: Arc<str>,
    /// Serial port path.
    pub port: Arc<str>,
}

impl BusName {
    /// From a name and a port.
    pub fn new(name: &str, port: &str) -> Self {
        Self {
            name: name.into(),
            port: port.into(),
        }
    }

    /// Of a configured bus.
    pub fn of(bus: &BusCfg) -> Self {
        Self::new(&bus.name, &bus.port)
    }
}

// ---------------------------------------------------------------------------------------
// Ports
// ---------------------------------------------------------------------------------------

/// The port's own read timeout: short, because the buses loop on `read` until their
/// computed deadline (see [`v1::Bus`]); 1 ms keeps a missed wake-up cheap.
pub const PORT_READ_TIMEOUT: Duration = Duration::from_millis(1);

/// Open `path` at `baud` bit/s, 8N1, raw, no flow control, with [`PORT_READ_TIMEOUT`].
///
/// Works for USB-serial adapters and for ptys (the virtual devices of `marta sim serve`).
pub fn open_port(bus: &BusName, baud: u32) -> Result<serialport::TTYPort, DriverError> {
    serialport::new(&*bus.port, baud)
        .timeout(PORT_READ_TIMEOUT)
        .open_native()
        .map_err(|e| DriverError::new(bus, None, DriverCause::Open(e.to_string())))
}

// ---------------------------------------------------------------------------------------
// Units
// ---------------------------------------------------------------------------------------

/// MX-64 stall current at the datasheet's two supply points, A: 4.1 A at 12 V, 5.2 A
/// at 14.8 V (ROBOTIS e-manual, MX-64 specifications), linear in between as
/// [`ServoModel::motor_at`] is for the torque.
pub fn mx64_stall_current_a(supply_v: f64) -> f64 {
    4.1 + (supply_v - 12.0) / (14.8 - 12.0) * (5.2 - 4.1)
}

/// Output torque per ampere of an MX-64 at `supply_v`, N m/A: stall torque / stall
/// current (1.46 at 12 V, 1.40 at 14.8 V; the e-manual's MX-64(2.0) table gives the same).
/// A straight line through the stall point: an estimate away from stall.
pub fn mx64_torque_per_amp(joint: &JointConfig, supply_v: f64) -> f64 {
    joint.motor.stall_torque_nm / mx64_stall_current_a(supply_v)
}

/// Converts one joint's servo registers to SI and back: direction, zero offset, ticks,
/// speed units, load and current. Built once per joint; `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointCodec {
    /// The control table.
    pub variant: Variant,
    /// +1 or -1.
    pub direction: f64,
    /// Ticks at joint angle 0.
    pub zero_offset_ticks: f64,
    /// rad per tick.
    pub rad_per_tick: f64,
    /// Largest tick of the position range.
    pub max_tick: f64,
    /// Joint limits, rad.
    pub min_rad: f64,
    /// Joint limits, rad.
    pub max_rad: f64,
    /// Stall torque, N m (Protocol 1.0 load is a fraction of it).
    pub stall_torque_nm: f64,
    /// N m per A (Protocol 2.0 current to torque).
    pub torque_per_amp: f64,
}

impl JointCodec {
    /// The codec of `joint` on `bus`; `None` for an AX-12 on a 2.0 bus (refused by the
    /// config loader already).
    pub fn new(joint: &JointConfig, bus: &BusCfg) -> Option<Self> {
        let variant = Variant::new(joint.servo, bus.protocol)?;
        Some(Self {
            variant,
            direction: joint.direction,
            zero_offset_ticks: f64::from(joint.zero_offset_ticks),
            rad_per_tick: joint.servo.rad_per_tick(),
            max_tick: f64::from(joint.servo.max_tick()),
            min_rad: joint.min_rad,
            max_rad: joint.max_rad,
            stall_torque_nm: joint.motor.stall_torque_nm,
            torque_per_amp: match joint.servo {
                ServoModel::Mx64 => mx64_torque_per_amp(joint, bus.supply_voltage_v),
                // No current sensing on the AX-12; never used (it has no 2.0 firmware).
                ServoModel::Ax12 => joint.motor.stall_torque_nm,
            },
        })
    }

    /// Joint angle (rad) of a position register value (ticks, signed on 2.0).
    pub fn position_rad(&self, ticks: i32) -> f64 {
        self.direction * (f64::from(ticks) - self.zero_offset_ticks) * self.rad_per_tick
    }

    /// The Goal Position (ticks) of a joint angle: clamped to the joint limits, then
    /// rounded and kept in the servo's range. `None` for NaN/inf.
    pub fn goal_ticks(&self, rad: f64) -> Option<i32> {
        if !rad.is_finite() {
            return None;
        }
        let rad = rad.clamp(self.min_rad, self.max_rad);
        let t = self.zero_offset_ticks + self.direction * rad / self.rad_per_tick;
        Some(t.round().clamp(0.0, self.max_tick) as i32)
    }

    /// The angle limits as servo ticks `(low, high)` (CW/CCW on 1.0, Min/Max Position
    /// Limit on 2.0): the joint limits through direction and zero offset, rounded inward.
    pub fn limit_ticks(&self) -> (i64, i64) {
        let a = self.zero_offset_ticks + self.direction * self.min_rad / self.rad_per_tick;
        let b = self.zero_offset_ticks + self.direction * self.max_rad / self.rad_per_tick;
        let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
        (
            lo.ceil().clamp(0.0, self.max_tick) as i64,
            hi.floor().clamp(0.0, self.max_tick) as i64,
        )
    }

    /// Joint velocity (rad/s) of a Protocol 1.0 Present Speed.
    pub fn p1_velocity_rad_s(&self, raw: u16) -> f64 {
        self.direction * table::p1_speed_to_rad_s(raw, self.variant.speed_rpm_per_unit())
    }

    /// Joint torque (N m) of a Protocol 1.0 Present Load (a fraction of the maximum
    /// torque, taken as the stall torque: an estimate from the motor drive).
    pub fn p1_load_nm(&self, raw: u16) -> f64 {
        self.direction * table::p1_load_to_fraction(raw) * self.stall_torque_nm
    }

    /// Joint velocity (rad/s) of a Protocol 2.0 Present Velocity.
    pub fn p2_velocity_rad_s(&self, raw: i32) -> f64 {
        self.direction * table::p2_velocity_to_rad_s(raw)
    }

    /// Joint torque (N m) of a Protocol 2.0 Present Current.
    pub fn p2_load_nm(&self, raw: i16) -> f64 {
        self.direction * table::p2_current_to_amps(raw) * self.torque_per_amp
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn cfg() -> marta_config::RobotConfig {
        marta_config::load(marta_config::default_config_path()).unwrap()
    }

    #[test]
    fn codec_round_trips_and_clamps() {
        let cfg = cfg();
        for j in &cfg.joints {
            let c = JointCodec::new(j, &cfg.buses[j.bus]).unwrap();
            let t = c.goal_ticks(j.neutral_rad).unwrap();
            assert!(
                (c.position_rad(t) - j.neutral_rad).abs() <= c.rad_per_tick,
                "{}",
                j.name
            );
            // Beyond the limit: clamped to it.
            let t = c.goal_ticks(j.max_rad + 1.0).unwrap();
            assert!((c.position_rad(t) - j.max_rad).abs() <= c.rad_per_tick, "{}", j.name);
            assert_eq!(c.goal_ticks(f64::NAN), None);
            let (lo, hi) = c.limit_ticks();
            assert!(lo < hi && hi <= c.max_tick as i64, "{}", j.name);
            // The limits in ticks are inside the joint limits.
            for t in [lo, hi] {
                let rad = c.position_rad(t as i32);
                assert!(rad >= j.min_rad - 1e-9 && rad <= j.max_rad + 1e-9, "{}: {rad}", j.name);
            }
        }
    }

    /// A joint of the robot's file with its servo's direction, zero offset and limits
    /// replaced.
    fn joint(name: &str, direction: f64, zero: u32, min_deg: f64, max_deg: f64) -> (JointCodec, JointConfig) {
        let cfg = cfg();
        let mut j = cfg.joints[cfg.joint_index(name).unwrap()].clone();
        (j.direction, j.zero_offset_ticks) = (direction, zero);
        (j.min_rad, j.max_rad) = (min_deg.to_radians(), max_deg.to_radians());
        (JointCodec::new(&j, &cfg.buses[j.bus]).unwrap(), j)
    }

    /// The host's conversion pinned by hand-worked numbers (MX-64: 360/4096 =
    /// 0.087890625 deg per tick; AX-12: 300/1024 = 0.29296875 deg per tick), so that a
    /// sign or offset error fails here even though the virtual servos would not notice
    /// it alone.
    #[test]
    fn codec_table_worked_by_hand() {
        // A reversed MX-64 (LeftKneePitch's servo on its 1.0 bus), zero at 2200, limits
        // -120..+60 deg.
        let (c, _) = joint("LeftKneePitch", -1.0, 2200, -120.0, 60.0);
        let deg = |t: i32| c.position_rad(t).to_degrees();
        // (ticks, joint angle deg): 1024 ticks = 90 deg, against the servo's sense.
        for (t, d) in [
            (2200, 0.0),
            (1176, 90.0),
            (3224, -90.0),
            (2712, -45.0),
            (2199, 0.087890625),
        ] {
            assert_relative_eq!(deg(t), d, epsilon = 1e-9);
        }
        // (joint angle deg, goal ticks): rounded, clamped to the joint limits first.
        for (d, t) in [
            (0.0, 2200),
            (45.0, 1688),
            (-90.0, 3224),
            (60.0, 1517),   // 2200 - 60 / 0.087890625 = 1517.33
            (75.0, 1517),   // past +60 deg: the limit's tick
            (-120.0, 3565), // 2200 + 1365.33
            (-170.0, 3565), // past -120 deg
            (0.05, 2199),   // 2200 - 0.569 ticks, rounded
        ] {
            assert_eq!(c.goal_ticks(f64::to_radians(d)), Some(t), "{d} deg");
        }
        // The limits in ticks, rounded inward: +60 deg is the low tick (reversed).
        assert_eq!(c.limit_ticks(), (1518, 3565));
        // Velocity and load against the servo's sense: 100 units of 0.114 rpm CCW is
        // -11.4 rpm at the joint.
        assert_relative_eq!(
            c.p1_velocity_rad_s(100),
            -11.4 * std::f64::consts::TAU / 60.0,
            epsilon = 1e-12
        );

        // A reversed AX-12 (NeckYaw), zero at 512, limits -100..+140 deg.
        let (c, _) = joint("NeckYaw", -1.0, 512, -100.0, 140.0);
        for (t, d) in [(512, 0.0), (256, 75.0), (768, -75.0), (0, 150.0), (1023, -149.70703125)] {
            assert_relative_eq!(c.position_rad(t).to_degrees(), d, epsilon = 1e-9);
        }
        for (d, t) in [
            (75.0, 256),
            (-75.0, 768),
            (140.0, 34),
            (170.0, 34),
            (-100.0, 853),
            (-120.0, 853),
        ] {
            // 140 deg: 512 - 477.87 = 34.13; -100 deg: 512 + 341.33 = 853.33
            assert_eq!(c.goal_ticks(f64::to_radians(d)), Some(t), "{d} deg");
        }
        assert_eq!(c.limit_ticks(), (35, 853));
        // A forward AX-12 whose limit lies past the end of its range: the servo's last
        // tick (512 + 150 deg would be 1024).
        let (c, _) = joint("NeckYaw", 1.0, 512, -149.7, 150.0);
        assert_eq!(c.goal_ticks(f64::to_radians(150.0)), Some(1023));
        assert_eq!(c.goal_ticks(f64::to_radians(30.0)), Some(614)); // 512 + 102.4
        assert_eq!(c.limit_ticks(), (2, 1023)); // 512 - 510.98 = 1.02, rounded inward
    }

    #[test]
    fn load_and_velocity_follow_the_direction() {
        let cfg = cfg();
        let j = cfg.joints.iter().find(|j| j.direction < 0.0).expect("a reversed joint");
        let c = JointCodec::new(j, &cfg.buses[j.bus]).unwrap();
        // 512 = half load CCW: the joint sees minus half the stall torque.
        assert_relative_eq!(c.p1_load_nm(512), -512.0 / 1023.0 * j.motor.stall_torque_nm);
        assert!(c.p1_velocity_rad_s(100) < 0.0);
        assert!(c.p1_velocity_rad_s(100 | table::P1_DIRECTION_BIT) > 0.0);
    }

    #[test]
    fn mx64_torque_constant_matches_the_datasheet() {
        let cfg = cfg();
        let j = &cfg.joints[0];
        // 14.8 V: 7.3 N m / 5.2 A = 1.404 N m/A (e-manual MX-64(2.0) table).
        assert_relative_eq!(mx64_torque_per_amp(j, 14.8), 7.3 / 5.2, epsilon = 1e-9);
        assert_relative_eq!(mx64_stall_current_a(12.0), 4.1);
    }

    #[test]
    fn errors_name_bus_port_and_servo() {
        let bus = BusName::new("left_leg", "/dev/ttyUSB0");
        let e = DriverError::new(
            &bus,
            Some(13),
            DriverCause::HardwareAlarm {
                protocol: Protocol::V1,
                bits: 0x20,
            },
        );
        assert_eq!(
            e.to_string(),
            "bus \"left_leg\" (/dev/ttyUSB0), servo 13: hardware alarm 0x20 (overload error (0x20))"
        );
        assert_eq!(e.kind(), FaultKind::DeviceFault);
        let t = DriverError::v1(
            &bus,
            v1::Error {
                servo: 12,
                cause: v1::Cause::Timeout {
                    waited: Duration::from_millis(3),
                    received: 0,
                },
            },
        );
        assert_eq!((t.servo, t.kind()), (Some(12), FaultKind::Timeout));
        assert_eq!(
            alarm_names(Protocol::V2, 0x24),
            "overheating | overload",
            "2.0 hardware error status bits"
        );
    }
}
