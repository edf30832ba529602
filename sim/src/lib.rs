//! A rapier3d simulation of Marta that implements the runtime's hardware boundary.
//!
//! * [`model`]: the kinematic tree from the URDF + `marta.toml`, forward kinematics.
//! * [`servo`]: a Dynamixel in position mode (PID/compliance -> duty -> DC motor line).
//! * [`robot`]: [`SimRobot`], the world (robot, ground, ball), IMU and foot-pad models,
//!   simulated time; implements [`marta_runtime::boundary::Robot`].
//! * [`env`]: the kick-imitation environment (thesis 4.6) used for training.
//! * [`randomize`]: domain randomisation, one world per episode seed from the
//!   `[randomize]` table of `marta.toml`.
//! * [`virtual_bus`]: virtual servo buses, UM7 and foot boards on ptys, backed by the simulator.
//! * `render` (feature "render"): the rasteriser of the robot, the ball and a reference's
//!   ghost, side and top view, for animations and the Gymnasium `rgb_array` render.
//!
//! Frames: z up, x forward, y left, SI units. The project's math is nalgebra; rapier's
//! glam types are converted in [`convert`] and nowhere else.
#![deny(missing_docs)]

pub mod convert;
pub mod env;
pub mod eval;
pub mod eval_support;
pub mod model;
pub mod motion;
pub mod randomize;
#[cfg(feature = "render")]
pub mod render;
pub mod robot;
pub mod servo;
pub mod stand;
pub mod virtual_bus;

pub use robot::{JointKind, Push, SimConfig, SimRobot};

use marta_runtime::boundary::{FaultKind, RobotError};

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The URDF/config describes something the simulator cannot build.
    #[error("robot model: {0}")]
    Model(String),
    /// The physics state became non-finite (the world exploded).
    #[error("simulation diverged at t = {time_s:.3} s: {what}")]
    Diverged {
        /// Simulated time, s.
        time_s: f64,
        /// What was non-finite.
        what: String,
    },
    /// A servo command the simulated servo refuses (a P gain outside 1..=254, a D gain
    /// outside 0..=254).
    #[error("joint {joint}: {gain} gain {value} is {why}")]
    InvalidGain {
        /// The joint's name.
        joint: String,
        /// Which gain (`'P'` or `'D'`).
        gain: char,
        /// The value.
        value: u8,
        /// Why it is refused (`"outside 1..=254"`).
        why: &'static str,
    },
}

impl RobotError for SimError {
    fn kind(&self) -> FaultKind {
        match self {
            SimError::Model(_) => FaultKind::Config,
            SimError::Diverged { .. } => FaultKind::Simulation,
            SimError::InvalidGain { .. } => FaultKind::Config,
        }
    }
}
