//! The hardware boundary: the one trait between the control loop and the world.
//!
//! ```text
//!            +-------------------+   read(&mut SensorFrame)   +----------------+
//!            |   control loop    | <------------------------- |  impl Robot    |
//!            | observe/infer/... |   write(&JointTargets)     |  SimRobot      |
//!            |                   | -------------------------> |  DynamixelRobot|
//!            +-------------------+   enable(bool), clock,     +----------------+
//!                                    write_gains(&PositionGains)
//! ```
//!
//! Frames are fixed-size and filled in place: no allocation per call. Joint order is
//! the order of `marta.toml`. Units are SI and radians; ticks, rpm units and raw ADC
//! counts never leave a driver.

use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};

/// Health of one device (a servo, the IMU, a foot board) in one frame.
///
/// A driver that could not refresh a device this cycle sets `stale` and keeps the
/// last value, so the loop sees the staleness instead of a silently old number.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceStatus {
    /// The value was not refreshed this cycle (no reply, corrupt reply, not read).
    pub stale: bool,
    /// Hardware error bits as the device reported them (Dynamixel status/alarm
    /// byte; 0 = none). The meaning is per protocol, see the drivers.
    pub hw_error: u8,
    /// Communication errors with this device since the robot was opened.
    pub comm_errors: u32,
}

impl DeviceStatus {
    /// No error and fresh.
    pub fn ok(&self) -> bool {
        !self.stale && self.hw_error == 0
    }
}

/// What the joints measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointFrame {
    /// Joint angles, rad, URDF convention.
    pub position_rad: [f32; JOINT_COUNT],
    /// Joint velocities, rad/s.
    pub velocity_rad_s: [f32; JOINT_COUNT],
    /// Servo output torque estimate, N m (signed along the joint axis).
    pub load_nm: [f32; JOINT_COUNT],
    /// Torque enabled on the servo.
    pub torque_on: [bool; JOINT_COUNT],
    /// Per-servo health.
    pub status: [DeviceStatus; JOINT_COUNT],
}

/// What the IMU measured, in the IMU's own axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuFrame {
    /// Specific force (accelerometer), m/s^2: reads +g upward when at rest.
    pub specific_force_m_s2: [f32; 3],
    /// Angular rate (gyro), rad/s.
    pub angular_rate_rad_s: [f32; 3],
    /// Orientation of the sensor in the world (z up), unit quaternion `[w, x, y, z]`.
    pub orientation_wxyz: [f32; 4],
    /// Health.
    pub status: DeviceStatus,
}

/// What one foot board measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FootFrame {
    /// Normal force per pad, N, in the order of `marta.toml`.
    pub force_n: [f32; FOOT_SENSOR_COUNT],
    /// Health.
    pub status: DeviceStatus,
}

/// A simulator's ground truth at a read: what no sensor of the real robot measures (where
/// the robot and the ball are in the world). [`Robot::sim_truth`] gives it; the flight
/// recorder logs it beside the measurements, marked as simulator truth, for pictures and
/// analysis. Never an input of the observation (the contract is what the robot measures).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimTruth {
    /// World pose of the root link: position, m (x, y, z), then orientation (w, x, y, z).
    pub root: [f32; 7],
    /// World pose of the ball, as `root`; `None` in a world without a ball.
    pub ball: Option<[f32; 7]>,
    /// The ball's world linear velocity, m/s (zero without a ball).
    pub ball_velocity_m_s: [f32; 3],
    /// The ball's radius, m (zero without a ball).
    pub ball_radius_m: f32,
}

/// Everything the robot measured in one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorFrame {
    /// Time of the measurement on the robot's clock ([`Robot::now_ns`]), ns.
    pub timestamp_ns: u64,
    /// Joints.
    pub joints: JointFrame,
    /// Chest IMU.
    pub imu: ImuFrame,
    /// Feet, `[left, right]`.
    pub feet: [FootFrame; 2],
}

impl Default for SensorFrame {
    fn default() -> Self {
        let stale = DeviceStatus {
            stale: true,
            ..DeviceStatus::default()
        };
        SensorFrame {
            timestamp_ns: 0,
            joints: JointFrame {
                position_rad: [0.0; JOINT_COUNT],
                velocity_rad_s: [0.0; JOINT_COUNT],
                load_nm: [0.0; JOINT_COUNT],
                torque_on: [false; JOINT_COUNT],
                status: [stale; JOINT_COUNT],
            },
            imu: ImuFrame {
                specific_force_m_s2: [0.0; 3],
                angular_rate_rad_s: [0.0; 3],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
                status: stale,
            },
            feet: [FootFrame {
                force_n: [0.0; FOOT_SENSOR_COUNT],
                status: stale,
            }; 2],
        }
    }
}

/// What the loop commands in one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointTargets {
    /// Goal positions, rad, URDF convention.
    pub position_rad: [f32; JOINT_COUNT],
}

impl JointTargets {
    /// Targets from an `f64` pose.
    pub fn from_pose(pose: &[f64; JOINT_COUNT]) -> Self {
        JointTargets {
            position_rad: pose.map(|p| p as f32),
        }
    }
}

/// Kind of a hardware failure, for the loop's fault policy (embedded-io style:
/// generic code reacts to the kind without knowing the transport).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum FaultKind {
    /// A device did not answer in time.
    Timeout,
    /// Bytes arrived but did not form a valid reply (checksum, length, framing).
    Corrupt,
    /// A device answered with hardware-error bits set.
    DeviceFault,
    /// The port itself failed (unplugged, permission, I/O error).
    Io,
    /// The robot's configuration does not allow the request.
    Config,
    /// The simulated world failed (e.g. the physics state became non-finite).
    Simulation,
}

/// Errors of a [`Robot`] say what kind of failure they are.
pub trait RobotError: std::error::Error + Send + Sync + 'static {
    /// The kind of failure.
    fn kind(&self) -> FaultKind;
}

/// The hardware boundary: a robot the loop reads, commands and times itself by.
///
/// Implementations: `SimRobot` (rapier, in-process; `marta-sim`), `DynamixelRobot`
/// (serial buses + UM7 + foot boards), and the latter on virtual serial devices.
///
/// The robot owns the clock of its frames: on hardware it is the monotonic clock
/// and [`Robot::sleep_until_ns`] sleeps; in the simulator time is simulated and
/// sleeping advances the physics to the deadline.
pub trait Robot {
    /// The robot's error type.
    type Error: RobotError;

    /// Fill `frame` in place with the latest measurements. Devices that could not be
    /// refreshed are marked stale in the frame; `Err` is for failures of the whole
    /// robot (a bus gone).
    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), Self::Error>;

    /// Command goal positions (rad). Takes effect on the servos' next control tick
    /// (the simulator may add a configured one-cycle latency).
    fn write(&mut self, targets: &JointTargets) -> Result<(), Self::Error>;

    /// Torque on (`true`) or off on every servo.
    fn enable(&mut self, on: bool) -> Result<(), Self::Error>;

    /// Set the position P and D gains of every MX-series servo while running, joint order,
    /// in the units of [`crate::gains`] (the Protocol 1.0 registers: P 1..=254 at 28, D
    /// 0..=254 at 26, written with the configured I at 27 in one packet; a Protocol 2.0
    /// servo gets Position P Gain = 16 x P, and a D other than its configured one is
    /// refused, having no known 2.0 scale). Entries of servos without them (AX-12:
    /// compliance) are skipped. A value out of range on an MX servo is refused before
    /// anything is sent (kind [`FaultKind::Config`]). Takes effect on the servos' next
    /// control tick; allocation-free.
    fn write_gains(&mut self, gains: &crate::gains::PositionGains) -> Result<(), Self::Error>;

    /// The robot's clock, ns since it was opened.
    fn now_ns(&self) -> u64;

    /// Wait until the robot clock reaches `deadline_ns` (absolute). Returns at once
    /// if the deadline has passed.
    fn sleep_until_ns(&mut self, deadline_ns: u64) -> Result<(), Self::Error>;

    /// The simulator's ground truth now ([`SimTruth`]); `None` on a real robot (the
    /// default). Allocation-free: the loop asks at every read it records.
    fn sim_truth(&self) -> Option<SimTruth> {
        None
    }
}
