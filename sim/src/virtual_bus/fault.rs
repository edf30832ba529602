//! Faults the virtual devices can be told to have, while they run.
//!
//! | spec                                  | effect                                                        |
//! |---------------------------------------|---------------------------------------------------------------|
//! | `silent:BUS:ID`                       | servo ID never answers (and, in a bulk/sync read, the servos after it wait for it forever, as on a real bus) |
//! | `hw-error:BUS:ID:BITS`                | servo ID reports hardware alarm BITS (1.0: status byte bits; 2.0: Hardware Error Status, with the alert bit) |
//! | `stuck:BUS:ID`                        | servo ID's joint is stuck: its position freezes, it reports overload (bit 5 in both protocols) and, as its Shutdown register says, turns its torque off |
//! | `drop:BUS:ID[:P]`                     | one byte of each of servo ID's answers is lost (with probability P, default 1) |
//! | `corrupt:BUS:ID[:P]`                  | one byte of each answer is flipped (probability P)            |
//! | `delay:BUS:ID:MS`                     | each answer comes MS milliseconds late                        |
//! | `silent:imu`, `silent:left_foot`, ... | the device sends nothing                                      |
//! | `corrupt:imu[:P]`, ...                | one byte of each packet/frame is flipped (probability P)      |
//!
//! `ID` may be `*` (every servo of the bus) for `drop`, `corrupt` and `delay`.
//!
//! A fault must name something the robot has: [`Faults::inject`] refuses a bus, servo ID
//! or sensor board that is not in the robot's configuration, listing the valid ones (a
//! typo would otherwise inject nothing, and a test of it would test nothing).

use std::fmt;
use std::str::FromStr;
use std::sync::Mutex;
use std::time::Duration;

use marta_config::config::RobotConfig;
use rand::Rng;

/// Which servos of a bus a fault applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// One servo ID.
    Id(u8),
    /// Every servo.
    All,
}

impl Target {
    fn matches(self, id: u8) -> bool {
        match self {
            Target::Id(t) => t == id,
            Target::All => true,
        }
    }
}

/// One injected fault (see the module doc for the spec syntax).
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// A servo that never answers.
    Silent {
        /// Bus name.
        bus: String,
        /// Servo ID.
        id: u8,
    },
    /// Hardware alarm bits reported by a servo.
    HwError {
        /// Bus name.
        bus: String,
        /// Servo ID.
        id: u8,
        /// The bits, in the bus protocol's own encoding.
        bits: u8,
    },
    /// A joint stuck in place (overload alarm, torque shut off).
    Stuck {
        /// Bus name.
        bus: String,
        /// Servo ID.
        id: u8,
    },
    /// Lost bytes in answers.
    Drop {
        /// Bus name.
        bus: String,
        /// Which servos.
        target: Target,
        /// Probability per answer.
        probability: f64,
    },
    /// Flipped bytes in answers.
    Corrupt {
        /// Bus name.
        bus: String,
        /// Which servos.
        target: Target,
        /// Probability per answer.
        probability: f64,
    },
    /// Late answers.
    Delay {
        /// Bus name.
        bus: String,
        /// Which servos.
        target: Target,
        /// Extra delay per answer.
        delay: Duration,
    },
    /// A sensor board (`imu`, `left_foot`, `right_foot`) that sends nothing.
    DeviceSilent {
        /// Device name.
        device: String,
    },
    /// Flipped bytes from a sensor board.
    DeviceCorrupt {
        /// Device name.
        device: String,
        /// Probability per packet.
        probability: f64,
    },
}

/// A fault spec that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("bad fault spec \"{spec}\": {why} (e.g. silent:left_leg:13, hw-error:left_leg:13:0x04, stuck:upper_body:33, drop:left_leg:*:0.1, corrupt:left_leg:13, delay:left_leg:13:30, silent:imu)")]
pub struct FaultParseError {
    /// The spec.
    pub spec: String,
    /// What is wrong.
    pub why: &'static str,
}

fn is_device(name: &str) -> bool {
    matches!(name, "imu" | "left_foot" | "right_foot")
}

impl FromStr for Fault {
    type Err = FaultParseError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let bad = |why| FaultParseError {
            spec: spec.to_string(),
            why,
        };
        let parts: Vec<&str> = spec.split(':').collect();
        let id =
            |s: &str| -> Result<u8, FaultParseError> { s.parse::<u8>().map_err(|_| bad("servo ID must be 0..=253")) };
        let target = |s: &str| -> Result<Target, FaultParseError> {
            if s == "*" {
                Ok(Target::All)
            } else {
                Ok(Target::Id(id(s)?))
            }
        };
        let prob = |s: Option<&&str>| -> Result<f64, FaultParseError> {
            match s {
                None => Ok(1.0),
                Some(p) => p
                    .parse::<f64>()
                    .ok()
                    .filter(|p| (0.0..=1.0).contains(p))
                    .ok_or(bad("probability must be in 0..=1")),
            }
        };
        let bits = |s: &str| -> Result<u8, FaultParseError> {
            let v = if let Some(hex) = s.strip_prefix("0x") {
                u8::from_str_radix(hex, 16)
            } else {
                s.parse::<u8>()
            };
            v.map_err(|_| bad("bits must be a byte (decimal or 0x..)"))
        };
        let kind = parts.first().copied().unwrap_or("");
        let bus = parts
            .get(1)
            .map(|s| s.to_string())
            .ok_or(bad("missing bus or device"))?;
        if is_device(&bus) {
            return match kind {
                "silent" if parts.len() == 2 => Ok(Fault::DeviceSilent { device: bus }),
                "corrupt" if parts.len() <= 3 => Ok(Fault::DeviceCorrupt {
                    device: bus,
                    probability: prob(parts.get(2))?,
                }),
                _ => Err(bad("a sensor board takes silent or corrupt[:P]")),
            };
        }
        let servo = parts.get(2).ok_or(bad("missing servo ID"))?;
        match (kind, parts.len()) {
            ("silent", 3) => Ok(Fault::Silent { bus, id: id(servo)? }),
            ("stuck", 3) => Ok(Fault::Stuck { bus, id: id(servo)? }),
            ("hw-error", 4) => Ok(Fault::HwError {
                bus,
                id: id(servo)?,
                bits: bits(parts[3])?,
            }),
            ("drop", 3 | 4) => Ok(Fault::Drop {
                bus,
                target: target(servo)?,
                probability: prob(parts.get(3))?,
            }),
            ("corrupt", 3 | 4) => Ok(Fault::Corrupt {
                bus,
                target: target(servo)?,
                probability: prob(parts.get(3))?,
            }),
            ("delay", 4) => Ok(Fault::Delay {
                bus,
                target: target(servo)?,
                delay: Duration::from_secs_f64(
                    parts[3]
                        .parse::<f64>()
                        .ok()
                        .filter(|ms| (0.0..=10_000.0).contains(ms))
                        .ok_or(bad("delay is milliseconds, 0..=10000"))?
                        / 1e3,
                ),
            }),
            _ => Err(bad("unknown kind or wrong number of fields")),
        }
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let t = |t: &Target| match t {
            Target::Id(id) => id.to_string(),
            Target::All => "*".into(),
        };
        match self {
            Fault::Silent { bus, id } => write!(f, "silent:{bus}:{id}"),
            Fault::HwError { bus, id, bits } => write!(f, "hw-error:{bus}:{id}:{bits:#04x}"),
            Fault::Stuck { bus, id } => write!(f, "stuck:{bus}:{id}"),
            Fault::Drop {
                bus,
                target,
                probability,
            } => write!(f, "drop:{bus}:{}:{probability}", t(target)),
            Fault::Corrupt {
                bus,
                target,
                probability,
            } => write!(f, "corrupt:{bus}:{}:{probability}", t(target)),
            Fault::Delay { bus, target, delay } => {
                write!(f, "delay:{bus}:{}:{}", t(target), delay.as_secs_f64() * 1e3)
            }
            Fault::DeviceSilent { device } => write!(f, "silent:{device}"),
            Fault::DeviceCorrupt { device, probability } => write!(f, "corrupt:{device}:{probability}"),
        }
    }
}

/// A fault that names a bus, servo or sensor board the robot does not have.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("fault \"{fault}\": {why}")]
pub struct FaultTargetError {
    /// The fault, as a spec.
    pub fault: String,
    /// What it names that does not exist, and what does.
    pub why: String,
}

/// What faults can name: the buses with their servo IDs, and the sensor boards.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FaultTargets {
    buses: Vec<(String, Vec<u8>)>,
    devices: Vec<&'static str>,
}

impl FaultTargets {
    /// Every bus, servo ID and sensor board of `cfg`.
    pub fn of(cfg: &RobotConfig) -> Self {
        let buses = cfg
            .buses
            .iter()
            .enumerate()
            .map(|(b, bus)| {
                let mut ids: Vec<u8> = cfg.joints.iter().filter(|j| j.bus == b).map(|j| j.id).collect();
                ids.sort_unstable();
                (bus.name.clone(), ids)
            })
            .collect();
        FaultTargets {
            buses,
            devices: vec!["imu", "left_foot", "right_foot"],
        }
    }

    /// Refuse a fault that names nothing of this robot.
    pub fn check(&self, fault: &Fault) -> Result<(), FaultTargetError> {
        let err = |why: String| FaultTargetError {
            fault: fault.to_string(),
            why,
        };
        let (bus, target) = match fault {
            Fault::Silent { bus, id } | Fault::HwError { bus, id, .. } | Fault::Stuck { bus, id } => {
                (bus, Target::Id(*id))
            }
            Fault::Drop { bus, target, .. } | Fault::Corrupt { bus, target, .. } | Fault::Delay { bus, target, .. } => {
                (bus, *target)
            }
            Fault::DeviceSilent { device } | Fault::DeviceCorrupt { device, .. } => {
                return if self.devices.contains(&device.as_str()) {
                    Ok(())
                } else {
                    Err(err(format!(
                        "no sensor board \"{device}\" (boards: {})",
                        self.devices.join(", ")
                    )))
                };
            }
        };
        let Some((_, ids)) = self.buses.iter().find(|(name, _)| name == bus) else {
            let names: Vec<&str> = self.buses.iter().map(|(n, _)| n.as_str()).collect();
            return Err(err(format!(
                "no bus \"{bus}\" (buses: {}; sensor boards: {})",
                names.join(", "),
                self.devices.join(", ")
            )));
        };
        match target {
            Target::Id(id) if !ids.contains(&id) => {
                let list: Vec<String> = ids.iter().map(u8::to_string).collect();
                Err(err(format!("no servo ID {id} on bus {bus} (IDs: {})", list.join(", "))))
            }
            _ => Ok(()),
        }
    }
}

/// What happens to one answer on its way out.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Mangle {
    /// Drop a byte.
    pub drop: bool,
    /// Flip a byte.
    pub corrupt: bool,
    /// Extra delay.
    pub delay: Duration,
}

/// The faults in force, shared by every virtual device (cheap to query: one lock).
#[derive(Debug)]
pub struct Faults {
    targets: FaultTargets,
    list: Mutex<Vec<Fault>>,
}

impl Faults {
    /// No faults yet, on a robot with these buses, servos and boards.
    pub fn new(targets: FaultTargets) -> Self {
        Faults {
            targets,
            list: Mutex::new(Vec::new()),
        }
    }

    /// Add a fault; one that names a bus, servo or board the robot lacks is refused.
    pub fn inject(&self, fault: Fault) -> Result<(), FaultTargetError> {
        self.targets.check(&fault)?;
        self.lock().push(fault);
        Ok(())
    }

    /// Remove every fault.
    pub fn clear(&self) {
        self.lock().clear();
    }

    /// The faults in force.
    pub fn list(&self) -> Vec<Fault> {
        self.lock().clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Fault>> {
        self.list.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether servo `id` of `bus` is silent.
    pub fn silent(&self, bus: &str, id: u8) -> bool {
        self.lock()
            .iter()
            .any(|f| matches!(f, Fault::Silent { bus: b, id: i } if b == bus && *i == id))
    }

    /// Whether servo `id` of `bus` is stuck.
    pub fn stuck(&self, bus: &str, id: u8) -> bool {
        self.lock()
            .iter()
            .any(|f| matches!(f, Fault::Stuck { bus: b, id: i } if b == bus && *i == id))
    }

    /// Injected hardware alarm bits of servo `id` of `bus`.
    pub fn hw_bits(&self, bus: &str, id: u8) -> u8 {
        self.lock()
            .iter()
            .filter_map(|f| match f {
                Fault::HwError { bus: b, id: i, bits } if b == bus && *i == id => Some(*bits),
                _ => None,
            })
            .fold(0, |a, b| a | b)
    }

    /// What happens to the next answer of servo `id` of `bus`.
    pub fn mangle(&self, bus: &str, id: u8, rng: &mut impl Rng) -> Mangle {
        let mut m = Mangle::default();
        for f in self.lock().iter() {
            match f {
                Fault::Drop {
                    bus: b,
                    target,
                    probability,
                } if b == bus && target.matches(id) => m.drop |= rng.random_bool(*probability),
                Fault::Corrupt {
                    bus: b,
                    target,
                    probability,
                } if b == bus && target.matches(id) => m.corrupt |= rng.random_bool(*probability),
                Fault::Delay { bus: b, target, delay } if b == bus && target.matches(id) => m.delay += *delay,
                _ => {}
            }
        }
        m
    }

    /// Whether sensor board `device` is silent.
    pub fn device_silent(&self, device: &str) -> bool {
        self.lock()
            .iter()
            .any(|f| matches!(f, Fault::DeviceSilent { device: d } if d == device))
    }

    /// Whether the next packet of sensor board `device` gets a flipped byte.
    pub fn device_corrupt(&self, device: &str, rng: &mut impl Rng) -> bool {
        let p = self
            .lock()
            .iter()
            .filter_map(|f| match f {
                Fault::DeviceCorrupt { device: d, probability } if d == device => Some(*probability),
                _ => None,
            })
            .fold(0.0, f64::max);
        p > 0.0 && rng.random_bool(p)
    }
}

/// Apply `m` to the bytes of an answer (in place): a dropped byte is removed from the
/// middle, a corrupted one is flipped. Returns the new length.
pub fn apply(m: Mangle, bytes: &mut Vec<u8>, rng: &mut impl Rng) {
    if bytes.is_empty() {
        return;
    }
    if m.corrupt {
        let i = rng.random_range(0..bytes.len());
        bytes[i] ^= 0x5A;
    }
    if m.drop {
        let i = rng.random_range(0..bytes.len());
        bytes.remove(i);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_round_trip() {
        for spec in [
            "silent:left_leg:13",
            "hw-error:left_leg:13:0x04",
            "stuck:upper_body:33",
            "drop:left_leg:*:0.1",
            "corrupt:right_leg:21:1",
            "delay:left_leg:13:30",
            "silent:imu",
            "corrupt:left_foot:0.5",
        ] {
            let f: Fault = spec.parse().unwrap();
            let again: Fault = f.to_string().parse().unwrap();
            assert_eq!(f, again, "{spec}");
        }
        assert!("silent:left_leg".parse::<Fault>().is_err());
        assert!("drop:left_leg:13:2".parse::<Fault>().is_err());
        assert!("melt:left_leg:13".parse::<Fault>().is_err());
    }

    fn shipped() -> Faults {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        Faults::new(FaultTargets::of(&cfg))
    }

    #[test]
    fn a_fault_that_names_nothing_is_refused_with_what_exists() {
        let f = shipped();
        let e = f
            .inject("silent:left_legg:13".parse().unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no bus \"left_legg\"") && e.contains("left_leg, right_leg") && e.contains("imu"),
            "{e}"
        );
        let e = f.inject("silent:left_leg:99".parse().unwrap()).unwrap_err().to_string();
        assert!(e.contains("no servo ID 99 on bus left_leg (IDs: 11, 12"), "{e}");
        let e = f
            .inject("delay:right_leg:13:5".parse().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no servo ID 13 on bus right_leg"), "{e}");
        assert!(f.list().is_empty());
        f.inject("drop:left_leg:*:0.5".parse().unwrap()).unwrap();
        f.inject("silent:imu".parse().unwrap()).unwrap();
        assert_eq!(f.list().len(), 2);
    }

    #[test]
    fn queries() {
        let f = shipped();
        f.inject("silent:left_leg:13".parse().unwrap()).unwrap();
        f.inject("hw-error:left_leg:14:0x04".parse().unwrap()).unwrap();
        f.inject("hw-error:left_leg:14:0x20".parse().unwrap()).unwrap();
        assert!(f.silent("left_leg", 13) && !f.silent("right_leg", 13));
        assert_eq!(f.hw_bits("left_leg", 14), 0x24);
        f.clear();
        assert!(!f.silent("left_leg", 13));
    }
}
