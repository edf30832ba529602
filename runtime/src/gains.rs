//! Servo stiffness schedules: the P (and D) gain each MX-series joint runs with, phase by
//! phase.
//!
//! A kick needs single support, and a support leg at the shipped P = 64 is less stiff than
//! gravity's pull on the body above it (issue 10's measurement). A [`GainProfile`] is the
//! schedule a reference motion carries (for example the support leg stiffened through
//! single support, relaxed again when both feet are down). It is stated in the reference
//! file and in the policy contract, modelled by the simulator, and written to the servos
//! by the deployed loop.
//!
//! Units: the MX-series P and D gain registers as written over Protocol 1.0 (P at address
//! 28, D at 26, one byte each, 0..=254; Kp = P / 8 PWM counts per tick of error, Kd = D x
//! 4 / 1000 counts per tick/s), the units of `marta.toml`'s `p` and `d`. Protocol 2.0
//! firmware takes the same stiffness as Position P Gain = 16 x P (KPP = P / 128); the driver
//! converts. Its D gain (address 80) has no stated relation to 1.0's, so a phase may change D
//! only on 1.0 buses (the driver refuses otherwise). AX-12 joints have no P or D gain:
//! their entries must be 0. A phase without `d_gain` keeps the configured D (every
//! schedule written before D was scheduled).

use marta_config::config::RobotConfig;
use marta_config::JOINT_COUNT;
use serde::{Deserialize, Serialize};

use crate::boundary::Robot;

/// Largest P gain register value of an MX-series servo (Protocol 1.0, address 28).
pub const MAX_P_GAIN: u8 = 254;
/// Largest D gain register value of an MX-series servo (Protocol 1.0, address 26).
pub const MAX_D_GAIN: u8 = 254;

/// Why an MX-series servo cannot take a gain ([`mx_gain_problem`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GainProblem {
    /// Which gain, `'P'` or `'D'`.
    pub gain: char,
    /// Its value.
    pub value: u8,
    /// Why it is refused (`"outside 1..=254"`).
    pub why: &'static str,
}

/// The range check of an MX-series servo's gains, one rule for the schedules, the drivers
/// and the simulator: P in 1..=[`MAX_P_GAIN`], D in 0..=[`MAX_D_GAIN`]; `None` when both fit.
pub fn mx_gain_problem(p: u8, d: u8) -> Option<GainProblem> {
    if !(1..=MAX_P_GAIN).contains(&p) {
        Some(GainProblem {
            gain: 'P',
            value: p,
            why: "outside 1..=254",
        })
    } else if d > MAX_D_GAIN {
        Some(GainProblem {
            gain: 'D',
            value: d,
            why: "outside 0..=254",
        })
    } else {
        None
    }
}

/// The position-controller gains of every joint at one time, joint order, in the units of
/// this module; 0 for joints without them (AX-12). What [`Robot::write_gains`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PositionGains {
    /// P gain register per joint.
    pub p: [u8; JOINT_COUNT],
    /// D gain register per joint.
    pub d: [u8; JOINT_COUNT],
}

impl PositionGains {
    /// The gains of `marta.toml`.
    pub fn configured(cfg: &RobotConfig) -> Self {
        PositionGains {
            p: configured_p_gains(cfg),
            d: configured_d_gains(cfg),
        }
    }
}

/// One phase of a schedule: from `from_s` (time in the reference clip, s) on, until the
/// next phase starts, every MX joint runs with `p_gain[j]` and `d_gain[j]` (the configured D
/// without one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainPhase {
    /// Name of the phase, for people (`"double_support"`, `"single_support"`, ...).
    pub name: String,
    /// Start of the phase, s, in the clip's time (0 = first frame).
    pub from_s: f64,
    /// P gain register per joint, joint order; 0 for joints without one (AX-12).
    pub p_gain: [u8; JOINT_COUNT],
    /// D gain register per joint, joint order; 0 for joints without one (AX-12). Absent:
    /// the configured D gains.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d_gain: Option<[u8; JOINT_COUNT]>,
}

/// A servo stiffness schedule over a clip's time. The first phase starts at 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
                d_gain: None,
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
    /// finite and strictly increasing, MX P gains within 1..=[`MAX_P_GAIN`], D gains within
    /// 0..=[`MAX_D_GAIN`], and AX-12 entries 0 ([`GainProfile::validate_with`] on
    /// `marta.toml`'s gains).
    pub fn validate(&self, cfg: &RobotConfig) -> Result<(), GainError> {
        let names: Vec<&str> = cfg.joint_names().collect();
        self.validate_with(&configured_p_gains(cfg), &names)
    }

    /// [`GainProfile::validate`] where only the robot's configured P gains and joint
    /// names are at hand (a policy contract): a joint configured 0 has no P gain (an AX-12)
    /// and must stay 0 (P and D); every other joint takes P in 1..=[`MAX_P_GAIN`] and D in
    /// 0..=[`MAX_D_GAIN`].
    pub fn validate_with(&self, configured: &[u8; JOINT_COUNT], joint_names: &[&str]) -> Result<(), GainError> {
        self.check_shape()?;
        for (k, ph) in self.phases.iter().enumerate() {
            for (j, (&c, &p)) in configured.iter().zip(&ph.p_gain).enumerate() {
                let d = ph.d_gain.map_or(0, |d| d[j]);
                let what = if c == 0 && p != 0 {
                    format!("P gain {p} on a servo without one (AX-12 compliance); must be 0")
                } else if c == 0 && d != 0 {
                    format!("D gain {d} on a servo without one (AX-12 compliance); must be 0")
                } else if let Some(bad) = (c != 0).then(|| mx_gain_problem(p, d)).flatten() {
                    format!("{} gain {} is {}", bad.gain, bad.value, bad.why)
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

    /// What the servos of `cfg` may not take of this schedule, found before torque is on:
    /// a P or D above the `[safety]` caps of `marta.toml` (`mx64_max_p_gain`,
    /// `mx64_max_d_gain`), or a D gain other than the configured one for a servo on a
    /// Protocol 2.0 bus (the 2.0 D gain has no known scale from the 1.0 register the
    /// schedule is written in, so the driver refuses that write; refused here, a kick never
    /// stops at its first gain change). `None` when every phase can be written.
    pub fn servo_problem(&self, cfg: &RobotConfig) -> Option<String> {
        let configured = configured_d_gains(cfg);
        let caps = (cfg.safety.mx64_max_p_gain, cfg.safety.mx64_max_d_gain);
        for phase in &self.phases {
            for (j, joint) in cfg.joints.iter().enumerate() {
                if joint.servo != marta_config::servo::ServoModel::Mx64 {
                    continue;
                }
                let d = phase.d_gain.map_or(configured[j], |d| d[j]);
                if phase.p_gain[j] > caps.0 || d > caps.1 {
                    return Some(format!(
                        "gain profile phase \"{}\": joint {} (MX-64, servo ID {}) at P {} / D {}, above the [safety] caps mx64_max_p_gain {} / mx64_max_d_gain {} of the robot config",
                        phase.name, joint.name, joint.id, phase.p_gain[j], d, caps.0, caps.1
                    ));
                }
            }
        }
        for phase in &self.phases {
            let Some(d) = phase.d_gain else { continue };
            for (j, joint) in cfg.joints.iter().enumerate() {
                let bus = &cfg.buses[joint.bus];
                if joint.gains.p().is_some()
                    && bus.protocol == marta_config::servo::Protocol::V2
                    && d[j] != configured[j]
                {
                    return Some(format!(
                        "gain profile phase \"{}\": joint {} (bus {}, servo ID {}) is on a Protocol 2.0 bus, whose servos keep their configured D {} (the 2.0 D gain has no known scale from the 1.0 register), and the phase sets D {}",
                        phase.name, joint.name, bus.name, joint.id, configured[j], d[j]
                    ));
                }
            }
        }
        None
    }

    /// Start time of the last phase, s (where the schedule stops changing).
    pub fn last_change_s(&self) -> f64 {
        self.phases.last().map_or(0.0, |p| p.from_s)
    }

    /// Per joint, the seconds of a kick of `clip_s` seconds (clip time 0 to `clip_s`) plus a
    /// settle of `settle_s` (which runs at the clip-time-0 phase: the deployed loop's
    /// settle holds the phase at 0) that the servo spends above its `configured` P gain.
    /// 0 for a joint without a P gain (AX-12: `configured` 0 and the profile's 0).
    pub fn seconds_above(&self, configured: &[u8; JOINT_COUNT], clip_s: f64, settle_s: f64) -> [f64; JOINT_COUNT] {
        let mut out = [0.0; JOINT_COUNT];
        for (k, phase) in self.phases.iter().enumerate() {
            let start = phase.from_s.clamp(0.0, clip_s);
            let end = self.phases.get(k + 1).map_or(clip_s, |n| n.from_s.clamp(0.0, clip_s));
            let span = (end - start).max(0.0) + if k == 0 { settle_s.max(0.0) } else { 0.0 };
            for (j, o) in out.iter_mut().enumerate() {
                if phase.p_gain[j] > configured[j] {
                    *o += span;
                }
            }
        }
        out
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
    configured: PositionGains,
    last: Option<PositionGains>,
    writes: u64,
}

impl GainWriter {
    /// A writer of `profile` (validated against `cfg` by the caller) on `cfg`'s robot. Nothing
    /// is assumed written: the first [`GainWriter::apply`] writes.
    pub fn new(profile: GainProfile, cfg: &RobotConfig) -> Self {
        GainWriter {
            profile,
            configured: PositionGains::configured(cfg),
            last: None,
            writes: 0,
        }
    }

    /// The schedule.
    pub fn profile(&self) -> &GainProfile {
        &self.profile
    }

    /// The gains for clip time `clip_t_s` (`None`: outside the clip, the configured gains;
    /// a phase without D gains: the configured D).
    pub fn gains_at(&self, clip_t_s: Option<f64>) -> PositionGains {
        match clip_t_s {
            Some(t) => {
                let ph = self.profile.at(t);
                PositionGains {
                    p: ph.p_gain,
                    d: ph.d_gain.unwrap_or(self.configured.d),
                }
            }
            None => self.configured,
        }
    }

    /// Write the gains for `clip_t_s` (see [`GainWriter::gains_at`]) if they differ from
    /// the last written; returns whether it wrote. A failed write is retried next call.
    pub fn apply<R: Robot + ?Sized>(&mut self, robot: &mut R, clip_t_s: Option<f64>) -> Result<bool, R::Error> {
        let want = self.gains_at(clip_t_s);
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

/// The D gains of `marta.toml`, joint order (0 for compliance servos: no D gain).
pub fn configured_d_gains(cfg: &RobotConfig) -> [u8; JOINT_COUNT] {
    std::array::from_fn(|j| cfg.joints[j].gains.d().unwrap_or(0))
}

/// The P gains of `marta.toml`, joint order (0 for compliance servos: no P gain).
pub fn configured_p_gains(cfg: &RobotConfig) -> [u8; JOINT_COUNT] {
    std::array::from_fn(|j| cfg.joints[j].gains.p().unwrap_or(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> RobotConfig {
        marta_config::load(marta_config::default_config_path()).unwrap()
    }

    #[test]
    fn seconds_above_the_configured_gain_count_each_phase_and_the_settle() {
        let mut configured = [0u8; JOINT_COUNT];
        configured[0] = 64;
        configured[1] = 64;
        let phase = |name: &str, from_s: f64, p0: u8, p1: u8| {
            let mut p_gain = [0u8; JOINT_COUNT];
            p_gain[0] = p0;
            p_gain[1] = p1;
            GainPhase {
                name: name.into(),
                from_s,
                p_gain,
                d_gain: None,
            }
        };
        let profile = GainProfile {
            phases: vec![
                phase("stiff", 0.0, 254, 64),
                phase("swing", 1.0, 254, 254),
                phase("out", 3.0, 64, 32),
            ],
        };
        let s = profile.seconds_above(&configured, 4.0, 2.0);
        // Joint 0: [0, 3) of the clip and the 2 s settle at phase 0; joint 1: [1, 3) only.
        assert_eq!(s[0], 5.0);
        assert_eq!(s[1], 2.0);
        assert!(s[2..].iter().all(|&v| v == 0.0));
        // A clip shorter than the schedule: phases past its end count nothing.
        let s = profile.seconds_above(&configured, 0.5, 0.0);
        assert_eq!((s[0], s[1]), (0.5, 0.0));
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
            if joint.gains.p().is_some() {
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
    fn a_phase_without_d_gains_keeps_the_configured_d_and_one_with_them_writes_them() {
        let cfg = cfg();
        let knee = cfg.joint_index("LeftKneePitch").unwrap();
        let neck = cfg.joint_index("NeckYaw").unwrap();
        let mut g = GainProfile::constant(&cfg);
        let mut damped = g.phases[0].clone();
        damped.name = "damped".into();
        damped.from_s = 1.0;
        damped.d_gain = Some(configured_p_gains(&cfg).map(|p| if p == 0 { 0 } else { 128 }));
        g.phases.push(damped);
        g.validate(&cfg).unwrap();
        let w = GainWriter::new(g.clone(), &cfg);
        assert_eq!(w.gains_at(Some(0.5)).d, configured_d_gains(&cfg));
        assert_eq!(w.gains_at(Some(1.5)).d[knee], 128);
        assert_eq!(w.gains_at(Some(1.5)).d[neck], 0);
        assert_eq!(w.gains_at(None), PositionGains::configured(&cfg));
        // A file without d_gain (every schedule before D) reads as the configured D.
        let json = serde_json::to_string(&GainProfile::constant(&cfg)).unwrap();
        assert!(!json.contains("d_gain"), "{json}");
        let back: GainProfile = serde_json::from_str(&json).unwrap();
        assert_eq!(back.phases[0].d_gain, None);
        let back: GainProfile = serde_json::from_str(&serde_json::to_string(&g).unwrap()).unwrap();
        assert_eq!(back, g);
        // D on an AX-12, or above 254, is refused by name.
        let mut bad = g.clone();
        bad.phases[1].d_gain.as_mut().unwrap()[neck] = 4;
        let e = bad.validate(&cfg).unwrap_err().to_string();
        assert!(e.contains("NeckYaw") && e.contains("D gain 4"), "{e}");
        let mut bad = g;
        bad.phases[1].d_gain.as_mut().unwrap()[knee] = 255;
        let e = bad.validate(&cfg).unwrap_err().to_string();
        assert!(e.contains("LeftKneePitch") && e.contains("D gain 255"), "{e}");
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
