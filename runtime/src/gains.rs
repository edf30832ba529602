//! Servo stiffness schedules: the P gain each MX-series joint runs with, phase by phase.
//!
//! A kick needs single support, and a support leg at the shipped P = 64 is less stiff than
//! gravity's pull on the body above it (issue 10's measurement). A [`GainProfile`] is the
//! schedule a reference motion carries (for example the support leg stiffened through
//! single support, relaxed again when both feet are down). It is stated in the reference
//! file and in the policy contract, modelled by the simulator, and written to the servos
//! by the deployed loop.
//!
//! Units: the MX-series P gain register as written over Protocol 1.0 (address 28, one
//! byte, 0..=254; Kp = P / 8 PWM counts per tick of error), the unit of
//! `marta.toml`'s `p`. Protocol 2.0 firmware takes the same stiffness as
//! Position P Gain = 16 x P (KPP = P / 128); the driver converts. AX-12 joints have
//! no P gain: their entry must equal the value they run with (0 = not applicable).

use marta_config::config::{RobotConfig, ServoGains};
use marta_config::JOINT_COUNT;
use serde::{Deserialize, Serialize};

use crate::boundary::Robot;

/// Largest P gain register value of an MX-series servo (Protocol 1.0, address 28).
pub const MAX_P_GAIN: u8 = 254;

/// One phase of a schedule: from `from_s` (time in the reference clip, s) on, until the
/// next phase starts, every MX joint runs with `p_gain[j]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainPhase {
    /// Name of the phase, for people (`"double_support"`, `"single_support"`, ...).
    pub name: String,
    /// Start of the phase, s, in the clip's time (0 = first frame).
    pub from_s: f64,
    /// P gain register per joint, joint order; 0 for joints without one (AX-12).
    pub p_gain: [u8; JOINT_COUNT],
}

/// A servo stiffness schedule over a clip's time. The first phase starts at 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GainProfile {
    /// Phases in time order.
    pub phases: Vec<GainPhase>,
}

/// Why a gain profile was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainError {
    /// The profile is empty or its first phase does not start at 0.
    #[error("gain profile: {0}")]
    Shape(String),
    /// A value does not fit the robot.
    #[error("gain profile phase {phase} (\"{name}\"), joint \"{joint}\": {what}")]
    Value {
        /// Phase index.
        phase: usize,
        /// Phase name.
        name: String,
        /// Joint name.
        joint: String,
        /// What is wrong.
        what: String,
    },
}

impl GainProfile {
    /// One phase at the gains of `marta.toml` (what the robot runs with today).
    pub fn constant(cfg: &RobotConfig) -> Self {
        GainProfile {
            phases: vec![GainPhase {
                name: "configured".into(),
                from_s: 0.0,
                p_gain: configured_p_gains(cfg),
            }],
        }
    }

    /// The phase in force at clip time `t_s` (times before 0 get the first phase).
    ///
    /// # Panics
    /// On a profile with no phase (one that [`GainProfile::check_shape`] refuses).
    pub fn at(&self, t_s: f64) -> &GainPhase {
        let mut cur = &self.phases[0];
        for p in &self.phases[1..] {
            // NaN compares false: a NaN time stays in the first phase's gains.
            if t_s >= p.from_s {
                cur = p;
            } else {
                break;
            }
        }
        cur
    }

    /// Check the profile against the robot: at least one phase, the first at 0, times
    /// finite and strictly increasing, MX gains within 1..=[`MAX_P_GAIN`], and AX-12
    /// entries 0 ([`GainProfile::validate_with`] on `marta.toml`'s gains).
    pub fn validate(&self, cfg: &RobotConfig) -> Result<(), GainError> {
        let names: Vec<&str> = cfg.joint_names().collect();
        self.validate_with(&configured_p_gains(cfg), &names)
    }

    /// [`GainProfile::validate`] where only the robot's configured P gains and joint
    /// names are at hand (a policy contract): a joint configured 0 has no P gain (an AX-12)
    /// and must stay 0; every other joint takes 1..=[`MAX_P_GAIN`].
    pub fn validate_with(&self, configured: &[u8; JOINT_COUNT], joint_names: &[&str]) -> Result<(), GainError> {
        self.check_shape()?;
        for (k, ph) in self.phases.iter().enumerate() {
            for (j, (&c, &p)) in configured.iter().zip(&ph.p_gain).enumerate() {
                let what = if c == 0 && p != 0 {
                    format!("P gain {p} on a servo without one (AX-12 compliance); must be 0")
                } else if c != 0 && !(1..=MAX_P_GAIN).contains(&p) {
                    format!("P gain {p} is outside 1..={MAX_P_GAIN}")
                } else {
                    continue;
                };
                return Err(GainError::Value {
                    phase: k,
                    name: ph.name.clone(),
                    joint: joint_names.get(j).map_or_else(|| format!("#{j}"), |n| n.to_string()),
                    what,
                });
            }
        }
        Ok(())
    }

    /// The checks that need no robot: at least one phase, the first at 0, start times
    /// finite and strictly increasing.
    pub fn check_shape(&self) -> Result<(), GainError> {
        let Some(first) = self.phases.first() else {
            return Err(GainError::Shape("no phase".into()));
        };
        if first.from_s != 0.0 {
            return Err(GainError::Shape(format!(
                "the first phase (\"{}\") starts at {} s, not 0",
                first.name, first.from_s
            )));
        }
        for (k, w) in self.phases.windows(2).enumerate() {
            // Written so that NaN fails.
            if !(w[1].from_s.is_finite() && w[1].from_s > w[0].from_s) {
                return Err(GainError::Shape(format!(
                    "phase {} (\"{}\") starts at {} s, not after phase {} at {} s",
                    k + 1,
                    w[1].name,
                    w[1].from_s,
                    k,
                    w[0].from_s
                )));
            }
        }
        Ok(())
    }

    /// Start time of the last phase, s (where the schedule stops changing).
    pub fn last_change_s(&self) -> f64 {
        self.phases.last().map_or(0.0, |p| p.from_s)
    }
}

/// Writes a [`GainProfile`] to a robot as a run goes: the phase in force at each clip
/// time, or the configured gains outside the clip (ramp, return, hold), through
/// [`Robot::write_gains`] only when they change. One mechanism for the deployed loop, the
/// training environment and the open-loop replay, so all three run the same gains at the
/// same clip times. No allocation after [`GainWriter::new`].
#[derive(Debug, Clone, PartialEq)]
pub struct GainWriter {
    profile: GainProfile,
    configured: [u8; JOINT_COUNT],
    last: Option<[u8; JOINT_COUNT]>,
    writes: u64,
}

impl GainWriter {
    /// A writer of `profile` (validated against `cfg` by the caller) on `cfg`'s robot. Nothing
    /// is assumed written: the first [`GainWriter::apply`] writes.
    pub fn new(profile: GainProfile, cfg: &RobotConfig) -> Self {
        GainWriter {
            profile,
            configured: configured_p_gains(cfg),
            last: None,
            writes: 0,
        }
    }

    /// The schedule.
    pub fn profile(&self) -> &GainProfile {
        &self.profile
    }

    /// The gains for clip time `clip_t_s` (`None`: outside the clip, the configured gains).
    pub fn gains_at(&self, clip_t_s: Option<f64>) -> &[u8; JOINT_COUNT] {
        match clip_t_s {
            Some(t) => &self.profile.at(t).p_gain,
            None => &self.configured,
        }
    }

    /// Write the gains for `clip_t_s` (see [`GainWriter::gains_at`]) if they differ from
    /// the last written; returns whether it wrote. A failed write is retried next call.
    pub fn apply<R: Robot + ?Sized>(&mut self, robot: &mut R, clip_t_s: Option<f64>) -> Result<bool, R::Error> {
        let want = *self.gains_at(clip_t_s);
        if self.last == Some(want) {
            return Ok(false);
        }
        robot.write_gains(&want)?;
        self.last = Some(want);
        self.writes += 1;
        Ok(true)
    }

    /// Forget what was written (the servos were reset or power-cycled): the next
    /// [`GainWriter::apply`] writes again.
    pub fn forget(&mut self) {
        self.last = None;
    }

    /// Writes made so far.
    pub fn writes(&self) -> u64 {
        self.writes
    }
}

/// The P gains of `marta.toml`, joint order (0 for compliance servos: no P gain).
pub fn configured_p_gains(cfg: &RobotConfig) -> [u8; JOINT_COUNT] {
    let mut p = [0u8; JOINT_COUNT];
    for (j, joint) in cfg.joints.iter().enumerate() {
        if let ServoGains::Pid { p: pj, .. } = joint.gains {
            p[j] = pj;
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> RobotConfig {
        marta_config::load(marta_config::default_config_path()).unwrap()
    }

    #[test]
    fn constant_profile_is_valid_and_in_force_everywhere() {
        let cfg = cfg();
        let g = GainProfile::constant(&cfg);
        g.validate(&cfg).unwrap();
        assert_eq!(g.at(-1.0).p_gain, configured_p_gains(&cfg));
        assert_eq!(g.at(f64::NAN).name, "configured");
    }

    #[test]
    fn phases_switch_at_their_start() {
        let cfg = cfg();
        let mut g = GainProfile::constant(&cfg);
        let mut stiff = g.phases[0].clone();
        stiff.name = "single_support".into();
        stiff.from_s = 0.5;
        for (j, joint) in cfg.joints.iter().enumerate() {
            if matches!(joint.gains, ServoGains::Pid { .. }) {
                stiff.p_gain[j] = 200;
            }
        }
        g.phases.push(stiff);
        g.validate(&cfg).unwrap();
        assert_eq!(g.at(0.49).name, "configured");
        assert_eq!(g.at(0.5).name, "single_support");
        assert_eq!(g.at(9.0).name, "single_support");
    }

    #[test]
    fn bad_profiles_are_refused_with_the_joint_named() {
        let cfg = cfg();
        let mut g = GainProfile::constant(&cfg);
        let knee = cfg.joint_index("LeftKneePitch").unwrap();
        g.phases[0].p_gain[knee] = 255;
        let e = g.validate(&cfg).unwrap_err().to_string();
        assert!(e.contains("LeftKneePitch") && e.contains("255"), "{e}");

        let mut g = GainProfile::constant(&cfg);
        let neck = cfg.joint_index("NeckYaw").unwrap();
        g.phases[0].p_gain[neck] = 32;
        assert!(g.validate(&cfg).unwrap_err().to_string().contains("NeckYaw"));

        let mut g = GainProfile::constant(&cfg);
        let mut second = g.phases[0].clone();
        second.from_s = f64::NAN;
        g.phases.push(second);
        assert!(matches!(g.validate(&cfg), Err(GainError::Shape(_))));

        let g = GainProfile { phases: vec![] };
        assert!(matches!(g.validate(&cfg), Err(GainError::Shape(_))));
    }
}
