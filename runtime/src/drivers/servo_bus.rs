//! One servo bus of either protocol, as the drivers and the provisioning tools see it:
//! identify, scan, and read/write control-table registers by [`Register`] (address, size
//! and sign from [`crate::dynamixel::table`]), plus the transactions of a control
//! cycle ([`ServoBus::write_goals`], [`ServoBus::write_position_gains`] when the gain schedule
//! changes, and the reads in [`super::dynamixel_robot`]).
//!
//! | protocol | identify            | scan                               | register address |
//! |----------|---------------------|------------------------------------|------------------|
//! | 1.0      | PING, READ 0 (2), READ 2 (1) | PING each ID in the range  | u8               |
//! | 2.0      | PING (model + firmware)      | one broadcast PING         | u16              |

use std::io;
use std::ops::RangeInclusive;

use marta_config::servo::Protocol;

use crate::dynamixel::table::{Register, Variant};
use crate::dynamixel::v1::{self, BusConfig};
use crate::dynamixel::v2::host as v2_bus;
use crate::dynamixel::ErrorKind;

/// A transaction failure of either protocol (the servo ID is inside).
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// Protocol 1.0.
    #[error(transparent)]
    V1(#[from] v1::Error),
    /// Protocol 2.0.
    #[error(transparent)]
    V2(#[from] v2_bus::Error),
    /// A register access this bus cannot encode (a value that does not fit the
    /// register, or a 2-byte address on a 1.0 bus).
    #[error("servo {servo}: {register} cannot hold {value} (or is not addressable on this protocol)")]
    Register {
        /// The servo.
        servo: u8,
        /// The register's e-manual name.
        register: &'static str,
        /// The value (0 for a read).
        value: i64,
    },
}

impl LinkError {
    /// The servo the failure is about.
    pub fn servo(&self) -> u8 {
        match self {
            LinkError::V1(e) => e.servo,
            LinkError::V2(e) => e.servo,
            LinkError::Register { servo, .. } => *servo,
        }
    }

    /// The kind of failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            LinkError::V1(e) => e.kind(),
            LinkError::V2(e) => e.kind(),
            LinkError::Register { .. } => ErrorKind::InvalidInput,
        }
    }

    /// Into a [`super::DriverError`] of `bus`.
    pub fn on(self, bus: &super::BusName) -> super::DriverError {
        match self {
            LinkError::V1(e) => super::DriverError::v1(bus, e),
            LinkError::V2(e) => super::DriverError::v2(bus, e),
            e @ LinkError::Register { .. } => {
                super::DriverError::new(bus, Some(e.servo()), super::DriverCause::Device(e.to_string()))
            }
        }
    }
}

/// What a servo says it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Identity {
    /// Its ID.
    pub id: u8,
    /// Model Number register.
    pub model_number: u16,
    /// Firmware Version register.
    pub firmware: u8,
}

impl Identity {
    /// The control table of this model on this bus's protocol, if we know it.
    pub fn variant(&self) -> Option<Variant> {
        Variant::from_model_number(self.model_number)
    }
}

/// A servo bus: one port, one protocol.
///
/// The 2.0 variant is larger (its fixed packet buffers); a bus is built once per port,
/// so the size costs nothing per cycle and boxing would only add an indirection.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum ServoBus<P> {
    /// Protocol 1.0.
    V1(v1::Bus<P>),
    /// Protocol 2.0.
    V2(v2_bus::Bus<P>),
}

impl<P: io::Read + io::Write> ServoBus<P> {
    /// A bus of `protocol` on `port` at `baud` bit/s.
    pub fn new(port: P, protocol: Protocol, baud: u32, config: BusConfig) -> Self {
        match protocol {
            Protocol::V1 => ServoBus::V1(v1::Bus::with_config(port, baud, config)),
            Protocol::V2 => ServoBus::V2(v2_bus::Bus::with_config(port, baud, config)),
        }
    }

    /// The protocol.
    pub fn protocol(&self) -> Protocol {
        match self {
            ServoBus::V1(_) => Protocol::V1,
            ServoBus::V2(_) => Protocol::V2,
        }
    }

    /// The timing and retry config.
    pub fn config(&self) -> BusConfig {
        match self {
            ServoBus::V1(b) => *b.config(),
            ServoBus::V2(b) => *b.config(),
        }
    }

    /// Replace the timing and retry config.
    pub fn set_config(&mut self, config: BusConfig) {
        match self {
            ServoBus::V1(b) => b.set_config(config),
            ServoBus::V2(b) => b.set_config(config),
        }
    }

    /// Give the port back.
    pub fn into_inner(self) -> P {
        match self {
            ServoBus::V1(b) => b.into_inner(),
            ServoBus::V2(b) => b.into_inner(),
        }
    }

    /// PING `id` and read its model number and firmware version.
    pub fn identify(&mut self, id: u8) -> Result<Identity, LinkError> {
        match self {
            ServoBus::V1(b) => {
                b.ping(id)?;
                let model_number = b.model_number(id)?.data;
                let firmware = b.read_u8(id, 2)?.data;
                Ok(Identity {
                    id,
                    model_number,
                    firmware,
                })
            }
            ServoBus::V2(b) => {
                let r = b.ping(id)?;
                Ok(Identity {
                    id,
                    model_number: r.data.model_number,
                    firmware: r.data.firmware,
                })
            }
        }
    }

    /// Every servo that answers with an ID in `ids`, in ID order. On 1.0 each ID is
    /// pinged (a missing ID costs the ping deadline, so keep the margin short when
    /// scanning); on 2.0 one broadcast PING collects them all.
    pub fn scan(&mut self, ids: RangeInclusive<u8>) -> Result<Vec<Identity>, LinkError> {
        let mut found = Vec::new();
        match self {
            ServoBus::V1(_) => {
                for id in ids.clone().filter(|&id| id <= v1::MAX_ID) {
                    match self.identify(id) {
                        Ok(identity) => found.push(identity),
                        Err(e) if e.kind() == ErrorKind::Io => return Err(e),
                        Err(_) => {}
                    }
                }
            }
            ServoBus::V2(b) => {
                let mut slots = vec![
                    (
                        0u8,
                        v2_bus::PingInfo {
                            model_number: 0,
                            firmware: 0
                        }
                    );
                    253
                ];
                let n = b.broadcast_ping(&mut slots)?;
                found.extend(
                    slots[..n]
                        .iter()
                        .filter(|(id, _)| ids.contains(id))
                        .map(|&(id, p)| Identity {
                            id,
                            model_number: p.model_number,
                            firmware: p.firmware,
                        }),
                );
                found.sort_by_key(|i| i.id);
                found.dedup_by_key(|i| i.id);
            }
        }
        Ok(found)
    }

    /// Read register `reg` of servo `id`; returns the value (sign-extended where the
    /// register is signed) and the alarm bits that came with it (1.0 status hardware
    /// bits; on 2.0 the alert bit as 0x80).
    pub fn read_register(&mut self, id: u8, reg: &Register) -> Result<(i64, u8), LinkError> {
        let mut buf = [0u8; 4];
        let bytes = &mut buf[..usize::from(reg.size)];
        let alarm = match self {
            ServoBus::V1(b) => b.read(id, address_u8(id, reg)?, bytes)?.alarm.bits(),
            ServoBus::V2(b) => {
                if b.read(id, reg.address, bytes)?.alert {
                    v2_bus::ALERT
                } else {
                    0
                }
            }
        };
        // `bytes` has exactly `reg.size` bytes, so decode cannot fail.
        Ok((reg.decode(bytes).unwrap_or_default(), alarm))
    }

    /// Write `value` into register `reg` of servo `id` (the servo's answer, if its
    /// Status Return Level gives one, is checked).
    pub fn write_register(&mut self, id: u8, reg: &Register, value: i64) -> Result<(), LinkError> {
        let mut buf = [0u8; 4];
        let n = reg.encode(value, &mut buf).ok_or(LinkError::Register {
            servo: id,
            register: reg.name,
            value,
        })?;
        match self {
            ServoBus::V1(b) => {
                b.write(id, address_u8(id, reg)?, &buf[..n])?;
            }
            ServoBus::V2(b) => {
                b.write(id, reg.address, &buf[..n])?;
            }
        }
        Ok(())
    }

    /// SYNC_WRITE the goal positions `(id, ticks)` (1.0: 2 bytes at 30; 2.0: 4 bytes at
    /// 116). `scratch` holds the encoded entries; it needs 5 bytes per servo.
    pub fn write_goals(&mut self, goals: &[(u8, i32)], scratch: &mut [u8]) -> Result<(), LinkError> {
        match self {
            ServoBus::V1(b) => {
                for (k, &(_, t)) in goals.iter().enumerate() {
                    let v = u16::try_from(t.clamp(0, i32::from(u16::MAX))).unwrap_or(0);
                    scratch[2 * k..2 * k + 2].copy_from_slice(&v.to_le_bytes());
                }
                let entries = goals
                    .iter()
                    .enumerate()
                    .map(|(k, &(id, _))| (id, &scratch[2 * k..2 * k + 2]));
                b.sync_write(GOAL_POSITION_V1.address as u8, 2, entries)?;
            }
            ServoBus::V2(b) => {
                for (k, &(_, t)) in goals.iter().enumerate() {
                    scratch[4 * k..4 * k + 4].copy_from_slice(&t.to_le_bytes());
                }
                let entries = goals
                    .iter()
                    .enumerate()
                    .map(|(k, &(id, _))| (id, &scratch[4 * k..4 * k + 4]));
                b.sync_write(GOAL_POSITION_V2.address, 4, entries)?;
            }
        }
        Ok(())
    }

    /// SYNC_WRITE the position-controller gains of MX-64 servos, in the units of
    /// [`crate::gains`] (the 1.0 registers). 1.0: D, I, P at [`D_GAIN_V1`]..=[`P_GAIN_V1`]
    /// (26..=28, one byte each) in one packet; 2.0: [`POSITION_P_GAIN_V2`] = 16 x P, 2 bytes
    /// at 84 (KPP = P2 / 128 = P / 8, the same stiffness), its D and I left as they are (the
    /// caller refuses a D change there). Only MX-64s: an AX-12's 26..=29 are its compliance.
    /// `scratch` holds the encoded entries (3 bytes per servo). One broadcast packet, nothing
    /// answers; no allocation.
    pub fn write_position_gains(&mut self, gains: &[PidWrite], scratch: &mut [u8]) -> Result<(), LinkError> {
        match self {
            ServoBus::V1(b) => {
                for (k, g) in gains.iter().enumerate() {
                    scratch[3 * k..3 * k + 3].copy_from_slice(&[g.d, g.i, g.p]);
                }
                let entries = gains
                    .iter()
                    .enumerate()
                    .map(|(k, g)| (g.id, &scratch[3 * k..3 * k + 3]));
                b.sync_write(D_GAIN_V1.address as u8, 3, entries)?;
            }
            ServoBus::V2(b) => {
                for (k, g) in gains.iter().enumerate() {
                    scratch[2 * k..2 * k + 2].copy_from_slice(&p2_position_p_gain(g.p).to_le_bytes());
                }
                let entries = gains
                    .iter()
                    .enumerate()
                    .map(|(k, g)| (g.id, &scratch[2 * k..2 * k + 2]));
                b.sync_write(POSITION_P_GAIN_V2.address, u16::from(POSITION_P_GAIN_V2.size), entries)?;
            }
        }
        Ok(())
    }
}

/// One MX-64's position-controller gains for [`ServoBus::write_position_gains`], 1.0 units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PidWrite {
    /// Servo ID.
    pub id: u8,
    /// P gain (address 28).
    pub p: u8,
    /// I gain (address 27).
    pub i: u8,
    /// D gain (address 26).
    pub d: u8,
}

/// The Protocol 2.0 Position P Gain of a 1.0 P gain: 16 x P (2.0 KPP = P2 / 128, 1.0
/// Kp = P / 8). At most 16 x 254 = 4064, inside the register's 0..=16383.
pub const fn p2_position_p_gain(p: u8) -> u16 {
    16 * p as u16
}

/// D Gain of the MX-64 on 1.0 (address 26, 1 byte; I at 27 and P at 28 follow).
pub const D_GAIN_V1: Register = crate::dynamixel::table::mx64_v1::D_GAIN;
/// P Gain of the MX-64 on 1.0 (address 28, 1 byte).
pub const P_GAIN_V1: Register = crate::dynamixel::table::mx64_v1::P_GAIN;
/// Position P Gain of the MX-64 on 2.0 (address 84, 2 bytes).
pub const POSITION_P_GAIN_V2: Register = crate::dynamixel::table::mx64_v2::POSITION_P_GAIN;

/// Goal Position on 1.0 (MX-64 and AX-12 alike: address 30, 2 bytes).
pub const GOAL_POSITION_V1: Register = crate::dynamixel::table::mx64_v1::GOAL_POSITION;
/// Goal Position on 2.0 (address 116, 4 bytes).
pub const GOAL_POSITION_V2: Register = crate::dynamixel::table::mx64_v2::GOAL_POSITION;

fn address_u8(id: u8, reg: &Register) -> Result<u8, LinkError> {
    u8::try_from(reg.address).map_err(|_| LinkError::Register {
        servo: id,
        register: reg.name,
        value: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// A port that keeps what was written; nothing ever answers.
    #[derive(Default)]
    struct Capture(Vec<u8>);

    impl io::Write for Capture {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.0.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl io::Read for Capture {
        fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
            Err(io::ErrorKind::TimedOut.into())
        }
    }

    fn bus(protocol: Protocol) -> ServoBus<Capture> {
        let config = BusConfig {
            margin: Duration::from_millis(1),
            ..BusConfig::default()
        };
        ServoBus::new(Capture::default(), protocol, 1_000_000, config)
    }

    #[test]
    fn p1_pid_gain_sync_write_bytes() {
        let mut b = bus(Protocol::V1);
        let mut scratch = [0u8; 8];
        let g = PidWrite {
            id: 13,
            p: 200,
            i: 0,
            d: 128,
        };
        b.write_position_gains(&[g], &mut scratch).unwrap();
        // FF FF | ID FE (broadcast) | LEN = 4 + 1 * (3 + 1) = 8 | SYNC_WRITE 0x83 |
        // address 26 (0x1A), data length 3 | servo 13 (0x0D): D 128 (0x80), I 0, P 200
        // (0xC8) | checksum !(FE + 08 + 83 + 1A + 03 + 0D + 80 + 00 + C8) = !0x2FB -> !0xFB
        // = 0x04.
        let want = [0xFF, 0xFF, 0xFE, 0x08, 0x83, 0x1A, 0x03, 0x0D, 0x80, 0x00, 0xC8, 0x04];
        assert_eq!(b.into_inner().0, want);
    }

    #[test]
    fn p2_position_p_gain_sync_write_bytes() {
        let mut b = bus(Protocol::V2);
        let mut scratch = [0u8; 8];
        let g = PidWrite {
            id: 13,
            p: 200,
            i: 0,
            d: 0,
        };
        b.write_position_gains(&[g], &mut scratch).unwrap();
        // 16 x 200 = 3200 = 0x0C80. FF FF FD 00 | ID FE | LEN 0x000A (instruction + 4 +
        // 1 + 2 + CRC 2 = 10) | SYNC_WRITE 0x83 | address 84 = 54 00 | data length 02 00 |
        // servo 13 (0x0D): 80 0C | CRC-16 (poly 0x8005, init 0, no reflection) of the 15
        // bytes before it = 0x2CE7, low byte first (worked bit by bit; the same routine
        // gives the e-manual's PING example, FF FF FD 00 01 03 00 01 -> 19 4E).
        let want = [
            0xFF, 0xFF, 0xFD, 0x00, 0xFE, 0x0A, 0x00, 0x83, 0x54, 0x00, 0x02, 0x00, 0x0D, 0x80, 0x0C, 0xE7, 0x2C,
        ];
        assert_eq!(b.into_inner().0, want);
        assert_eq!(p2_position_p_gain(254), 4064);
    }
}
