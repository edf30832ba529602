//! Virtual Dynamixel servos on one virtual bus (a pty), backed by the simulated robot.
//!
//! ```text
//! host --instruction--> pty --> parser (v1::InstructionParser | v2::InstructionParser)
//!                                 |  refresh the addressed servos' present registers
//!                                 |  from the physics snapshot; apply writes to the
//!                                 v  control table and the simulator's commands
//! host <---status------ pty <-- answers, in order, each after its Return Delay Time,
//!                               timed at the baud when wire time is emulated
//! ```
//!
//! What a servo does, per protocol:
//!
//! | instruction         | 1.0 (MX-64, AX-12)                                  | 2.0 (MX-64(2.0))                          |
//! |---------------------|-----------------------------------------------------|-------------------------------------------|
//! | PING                | answers (any Status Return Level); broadcast: none  | model + firmware; broadcast: all, ID order |
//! | READ                | data, if Status Return Level >= 1                   | same                                      |
//! | WRITE / REG_WRITE   | table rules ([`super::control_table`]); answer at level 2 | same, 2.0 error numbers             |
//! | ACTION              | applies the held REG_WRITE                          | same                                      |
//! | RESET / FACTORY_RESET | factory table, **ID kept** (see below)            | factory table (mode 0x01/0x02 keep ID)    |
//! | SYNC_WRITE          | each listed servo writes, none answers              | same                                      |
//! | BULK_READ           | MX-64 only (an AX-12 ignores it); answers in list order, each after the one before | same (all servos) |
//! | SYNC_READ           | (no such instruction)                               | answers in ID-list order                  |
//!
//! Side effects of registers: Torque Enable switches the simulated servo; Goal Position
//! (checked against the CW/CCW Angle Limits on 1.0: clamped, angle-limit bit; against the
//! Min/Max Position Limit on 2.0: refused, data-limit error) becomes its goal; Torque
//! Limit (1.0) and PWM Limit (2.0) scale its torque; P Gain (1.0, MX-64) and Position P
//! Gain (2.0, as P2 / 16) set its stiffness, and read back as written (until a host
//! writes one, the simulated servo runs `marta.toml`'s gains, as a real one does once the
//! driver's torque-on has written them); Lock (1.0) and torque on (2.0) lock
//! the EEPROM; ID renames the servo. Present Position/Speed/Load (1.0) and Present
//! Position/Velocity/Current (2.0) come from the joint's true state through the servo's
//! own encoder ([`super::encoder`]: direction, zero offset and resolution from
//! `marta.toml` and the servo model, written apart from the host driver's codec, so that
//! an error in either shows in the pty tests instead of cancelling out).
//! Alarms (injected, or a stuck joint's overload) are reported in every status and,
//! where the Shutdown register selects them, turn the torque off.
//!
//! Resynchronisation: a packet whose bytes stop coming (a host that died mid-write, a
//! truncated `FF FF 01`) is dropped when the line has been idle for
//! [`packet_idle_timeout`], as a real servo's firmware drops a half-received packet;
//! without it the parser would take the next instructions' bytes as the rest of the
//! broken one (about 42 pings for a length byte read as 0xFF).
//!
//! Deviation: a 1.0 RESET on a real servo sets its ID to 1; here it keeps its ID, so a
//! test cannot put two servos on one ID by accident.

use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use marta_config::config::{BusConfig as BusCfg, JointConfig};
use marta_config::servo::Protocol;
use marta_runtime::drivers::mx64_torque_per_amp;
use marta_runtime::dynamixel::table::{self, Variant, RPM_TO_RAD_S};
use marta_runtime::dynamixel::{transfer_time, v1, v2, BROADCAST_ID};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serialport::{SerialPort, TTYPort};

use super::control_table::{ControlTable, TableError};
use super::encoder::Encoder;
use super::fault::{self, Faults};
use super::world::{Shared, Snapshot};

/// Firmware Version the virtual servos report (an MX-64 1.0 firmware of 2014-2018 era
/// reads 41; AX-12A firmware 24; MX-64(2.0) firmware 41).
pub const FIRMWARE_VERSION: [(Variant, u8); 3] = [(Variant::Mx64V1, 41), (Variant::Ax12, 24), (Variant::Mx64V2, 41)];

/// Temperature the servos report at rest, deg C.
const TEMPERATURE_C: i64 = 40;

/// The 1.0 Baud Rate register value for `baud` (2 Mbps / (n + 1)).
fn p1_baud_code(baud: u32) -> i64 {
    ((2_000_000.0 / f64::from(baud.max(1))).round() as i64 - 1).clamp(0, 254)
}

/// The 2.0 Baud Rate register value for `baud`.
fn p2_baud_code(baud: u32) -> i64 {
    const RATES: [u32; 8] = [
        9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000,
    ];
    RATES.iter().position(|&r| r == baud).unwrap_or(3) as i64
}

/// A 1.0 signed-magnitude value (bits 0..9, bit 10 = CW = negative).
fn p1_signed(v: f64) -> i64 {
    let m = v.abs().round().min(1023.0) as i64;
    if v < 0.0 && m > 0 {
        m | i64::from(table::P1_DIRECTION_BIT)
    } else {
        m
    }
}

/// One virtual servo.
#[derive(Debug, Clone)]
pub struct VirtualServo {
    /// Its ID now.
    pub id: u8,
    /// Its joint (joint order).
    pub joint: usize,
    variant: Variant,
    encoder: Encoder,
    /// Stall torque, N m (a 1.0 Present Load of 1023).
    stall_torque_nm: f64,
    /// N m per A (2.0 Present Current).
    torque_per_amp: f64,
    supply_v: f64,
    baud: u32,
    table: ControlTable,
    registered: Option<(u16, Vec<u8>)>,
    stuck_ticks: Option<i32>,
    shutdown: bool,
    alarm: u8,
}

/// What an instruction did, for its status packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    /// Done.
    Ok,
    /// 1.0 status bits / 2.0 error number.
    Error(u8),
}

impl VirtualServo {
    /// A factory-fresh servo for `joint` on `bus`, goal at its present position.
    pub fn new(joint: &JointConfig, bus: &BusCfg, snap: &Snapshot) -> Option<Self> {
        let variant = Variant::new(joint.servo, bus.protocol)?;
        let mut s = Self {
            id: joint.id,
            joint: joint.index,
            variant,
            encoder: Encoder::new(joint),
            stall_torque_nm: joint.motor.stall_torque_nm,
            torque_per_amp: mx64_torque_per_amp(joint, bus.supply_voltage_v),
            supply_v: bus.supply_voltage_v,
            baud: bus.baud,
            table: ControlTable::new(variant, joint.id),
            registered: None,
            stuck_ticks: None,
            shutdown: false,
            alarm: 0,
        };
        s.factory(joint.id, snap);
        Some(s)
    }

    fn v2(&self) -> bool {
        self.variant == Variant::Mx64V2
    }

    /// Reset the table to factory values, keeping `id`.
    fn factory(&mut self, id: u8, snap: &Snapshot) {
        let variant = self.variant;
        let v2 = self.v2();
        let fw = FIRMWARE_VERSION
            .iter()
            .find(|(v, _)| *v == variant)
            .map_or(0, |(_, f)| *f);
        let baud = if v2 {
            p2_baud_code(self.baud)
        } else {
            p1_baud_code(self.baud)
        };
        let mut t = ControlTable::new(variant, id);
        t.set(t.reg("Baud Rate"), baud);
        t.set(t.reg("Firmware Version"), i64::from(fw));
        if !v2 {
            // Torque Limit starts at Max Torque.
            let max = t.get(t.reg("Max Torque"));
            t.set(t.reg("Torque Limit"), max);
        }
        self.table = t;
        let present = self.ticks_of(snap.joints[self.joint].angle);
        let t = &mut self.table;
        t.set(t.reg("Goal Position"), i64::from(present));
        self.registered = None;
        self.refresh(snap, 0, false);
    }

    /// The encoder reading of a joint angle, ticks.
    fn ticks_of(&self, angle: f64) -> i32 {
        self.encoder.ticks(angle)
    }

    /// Refresh the present registers from `snap`; `alarm` are the injected hardware bits
    /// (protocol encoding), `stuck` whether the joint is stuck.
    fn refresh(&mut self, snap: &Snapshot, alarm: u8, stuck: bool) {
        let js = snap.joints[self.joint];
        if stuck {
            let now = self.ticks_of(js.angle);
            self.stuck_ticks.get_or_insert(now);
        } else {
            self.stuck_ticks = None;
        }
        let ticks = self.stuck_ticks.unwrap_or_else(|| self.ticks_of(js.angle));
        let (vel, tau) = if self.stuck_ticks.is_some() {
            (0.0, 0.0)
        } else {
            (self.encoder.to_servo(js.velocity), self.encoder.to_servo(js.torque))
        };
        // A stuck joint overloads its motor: overload is bit 5 in both protocols.
        self.alarm = alarm | if stuck { 0x20 } else { 0 };
        let t = &mut self.table;
        let moving = i64::from(vel.abs() > 0.05);
        if self.variant == Variant::Mx64V2 {
            t.set(t.reg("Present Position"), i64::from(ticks));
            t.set(t.reg("Present Velocity"), i64::from(table::rad_s_to_p2_velocity(vel)));
            let amps = tau / self.torque_per_amp;
            t.set(
                t.reg("Present Current"),
                (amps / table::P2_CURRENT_A_PER_UNIT).round() as i64,
            );
            t.set(t.reg("Present Input Voltage"), (self.supply_v * 10.0).round() as i64);
            t.set(t.reg("Present Temperature"), TEMPERATURE_C);
            t.set(t.reg("Moving"), moving);
            t.set(t.reg("Hardware Error Status"), i64::from(self.alarm));
        } else {
            let unit = self.variant.speed_rpm_per_unit() * RPM_TO_RAD_S;
            t.set(t.reg("Present Position"), i64::from(ticks));
            t.set(t.reg("Present Speed"), p1_signed(vel / unit));
            t.set(t.reg("Present Load"), p1_signed(tau / self.stall_torque_nm * 1023.0));
            t.set(t.reg("Present Voltage"), (self.supply_v * 10.0).round() as i64);
            t.set(t.reg("Present Temperature"), TEMPERATURE_C);
            t.set(t.reg("Moving"), moving);
        }
        // Shutdown: the alarms the Shutdown register selects turn the torque off.
        let shutdown_mask = self.table.get(self.table.reg("Shutdown")) as u8;
        if self.alarm & shutdown_mask != 0 {
            self.shutdown = true;
            let t = &mut self.table;
            t.set(t.reg("Torque Enable"), 0);
        } else if self.alarm == 0 {
            self.shutdown = false;
        }
    }

    /// The 1.0 status byte / 2.0 ERROR byte for an instruction outcome.
    fn status_byte(&self, outcome: Outcome) -> u8 {
        let code = match outcome {
            Outcome::Ok => 0,
            Outcome::Error(e) => e,
        };
        if self.v2() {
            code | if self.alarm != 0 { v2::error::ALERT } else { 0 }
        } else {
            code | (self.alarm & v1::StatusError::HARDWARE.bits())
        }
    }

    fn status_return_level(&self) -> i64 {
        self.table.get(self.table.reg("Status Return Level"))
    }

    /// Return Delay Time, 2 us per unit.
    fn return_delay(&self) -> Duration {
        Duration::from_micros(2 * self.table.get(self.table.reg("Return Delay Time")) as u64)
    }

    fn table_error(&self, e: TableError) -> u8 {
        if self.v2() {
            match e {
                TableError::OutOfTable | TableError::Access | TableError::Locked => v2::error::ACCESS,
                TableError::Partial => v2::error::DATA_LENGTH,
                TableError::Range => v2::error::DATA_RANGE,
            }
        } else {
            v1::StatusError::RANGE.bits()
        }
    }

    /// READ `len` bytes at `address`.
    fn read(&self, address: u16, len: usize) -> Result<Vec<u8>, Outcome> {
        let mut out = vec![0u8; len];
        self.table
            .read(address, &mut out)
            .map_err(|e| Outcome::Error(self.table_error(e)))?;
        Ok(out)
    }

    /// A host WRITE of `data` at `address`, with every side effect.
    fn write(&mut self, address: u16, data: &[u8], world: &Shared) -> Outcome {
        let locked = if self.v2() {
            self.table.get(self.table.reg("Torque Enable")) != 0
        } else {
            self.table.get(self.table.reg("Lock")) != 0
        };
        if let Err(e) = self.table.check_write(address, data, locked) {
            return Outcome::Error(self.table_error(e));
        }
        let mut data = data.to_vec();
        let mut bits = 0u8;
        // Goal Position against the angle limits.
        let goal = self.table.reg("Goal Position");
        let (ga, ge) = (usize::from(goal.address), usize::from(goal.end()));
        let (a, e) = (usize::from(address), usize::from(address) + data.len());
        if a <= ga && ge <= e {
            let value = goal.decode(&data[ga - a..ge - a]).unwrap_or(0);
            let (lo, hi) = if self.v2() {
                (
                    self.table.get(self.table.reg("Min Position Limit")),
                    self.table.get(self.table.reg("Max Position Limit")),
                )
            } else {
                (
                    self.table.get(self.table.reg("CW Angle Limit")),
                    self.table.get(self.table.reg("CCW Angle Limit")),
                )
            };
            if !(lo..=hi).contains(&value) {
                if self.v2() {
                    return Outcome::Error(v2::error::DATA_LIMIT);
                }
                bits |= v1::StatusError::ANGLE_LIMIT.bits();
                let mut b = [0u8; 4];
                let n = goal.encode(value.clamp(lo, hi), &mut b).unwrap_or(0);
                data[ga - a..ga - a + n].copy_from_slice(&b[..n]);
            }
        }
        self.table.write(address, &data);
        let touched: Vec<&'static table::Register> = self.table.touched(address, data.len()).collect();
        for r in touched {
            let v = self.table.get(r);
            match r.name {
                "Torque Enable" => {
                    let on = v != 0 && !self.shutdown;
                    if !on {
                        let t = &mut self.table;
                        t.set(t.reg("Torque Enable"), 0);
                    }
                    world.command(|c| c.torque_on[self.joint] = on);
                }
                "Goal Position" => {
                    let rad = self.encoder.angle(v);
                    world.command(|c| c.goal_rad[self.joint] = Some(rad));
                }
                // The position P gain: the simulated servo's stiffness (its model is in
                // 1.0 units; 2.0's KPP = P2 / 128 is 1.0's P / 8 at P = P2 / 16, rounded,
                // saturating at 255).
                "P Gain" => world.command(|c| c.p_gain[self.joint] = Some(v.clamp(0, 255) as u8)),
                // The 1.0 D gain (Kd = D x 4 / 1000). 2.0's Position D Gain has no stated
                // relation to it, so the simulated servo does not model a write of that one
                // (the host driver never sends it).
                "D Gain" => world.command(|c| c.d_gain[self.joint] = Some(v.clamp(0, 255) as u8)),
                "Position P Gain" => {
                    let p = ((v as f64) / 16.0).round().clamp(0.0, 255.0) as u8;
                    world.command(|c| c.p_gain[self.joint] = Some(p))
                }
                "Torque Limit" => world.command(|c| c.torque_limit[self.joint] = v as f64 / 1023.0),
                "PWM Limit" => world.command(|c| c.torque_limit[self.joint] = v as f64 / 885.0),
                "ID" => self.id = v as u8,
                _ => {}
            }
        }
        if bits == 0 {
            Outcome::Ok
        } else {
            Outcome::Error(bits)
        }
    }
}

/// A received instruction, copied out of its parser: ID, instruction, parameters, and its
/// length on the wire.
type Received = (u8, u8, Vec<u8>, usize);

/// One answer on its way out.
#[derive(Debug)]
struct Answer {
    id: u8,
    bytes: Vec<u8>,
    return_delay: Duration,
}

/// Counters of a virtual bus.
#[derive(Debug, Default, Clone, Copy)]
pub struct BusStats {
    /// Instruction packets received.
    pub instructions: u64,
    /// Status packets sent.
    pub answers: u64,
    /// Received packets that did not parse.
    pub bad_packets: u64,
}

/// A virtual bus: its servos and its pty.
pub struct VirtualBus {
    name: String,
    protocol: Protocol,
    baud: u32,
    servos: Vec<VirtualServo>,
    master: TTYPort,
    world: Arc<Shared>,
    faults: Arc<Faults>,
    wire_time: bool,
    wire_free: Instant,
    rng: Pcg64Mcg,
    stats: Arc<std::sync::Mutex<BusStats>>,
}

impl std::fmt::Debug for VirtualBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VirtualBus")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

/// How long the line may be idle inside a packet before the partial packet is dropped:
/// 50 byte times at the bus's baud, and at least 10 ms. A host writes a packet in one go,
/// but its bytes can still come in pieces: a USB-serial adapter sends a long packet in
/// 1 ms USB frames, and a pty hands a write to its reader through a kernel work queue
/// that a loaded machine delays by milliseconds. A host retries a lost answer after its
/// deadline (the wire time plus a margin, 20 ms by default), after this timeout.
pub fn packet_idle_timeout(baud: u32) -> Duration {
    let byte = Duration::from_secs_f64(10.0 / f64::from(baud.max(1)));
    (byte * 50).max(Duration::from_millis(10))
}

/// Sleep until `t`: the OS sleep to within 300 us, then yield until it is reached (the
/// timer slack of a normal thread is 50 us, too coarse for byte times of 10 us).
pub fn sleep_until(t: Instant) {
    loop {
        let now = Instant::now();
        if now >= t {
            return;
        }
        let left = t - now;
        if left > Duration::from_micros(300) {
            std::thread::sleep(left - Duration::from_micros(250));
        } else {
            std::thread::yield_now();
        }
    }
}

impl VirtualBus {
    /// A bus named `name` with `servos`, served on `master`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        bus: &BusCfg,
        servos: Vec<VirtualServo>,
        master: TTYPort,
        world: Arc<Shared>,
        faults: Arc<Faults>,
        wire_time: bool,
        seed: u64,
        stats: Arc<std::sync::Mutex<BusStats>>,
    ) -> Self {
        Self {
            name: bus.name.clone(),
            protocol: bus.protocol,
            baud: bus.baud,
            servos,
            master,
            world,
            faults,
            wire_time,
            wire_free: Instant::now(),
            rng: Pcg64Mcg::seed_from_u64(seed),
            stats,
        }
    }

    /// Serve until `quit`.
    pub fn run(mut self, quit: &AtomicBool) {
        let _ = self.master.set_timeout(Duration::from_millis(20));
        let mut buf = [0u8; 512];
        let mut p1 = v1::InstructionParser::new();
        let mut p2 = v2::InstructionParser::new();
        let idle = packet_idle_timeout(self.baud);
        let mut last_byte: Option<Instant> = None;
        while !quit.load(Ordering::Relaxed) {
            let n = match self.master.read(&mut buf) {
                Ok(0) => continue,
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => {
                    // No host has the pty open right now (EIO): wait for one.
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
            };
            let arrived = Instant::now();
            // A gap on the line ends whatever packet was being received.
            if last_byte.is_some_and(|t| arrived.duration_since(t) > idle) {
                p1.clear();
                p2.clear();
            }
            last_byte = Some(arrived);
            let mut input = &buf[..n];
            loop {
                // Copy the packet out of the parser (the handlers need `&mut self`).
                let packet: Option<Result<Received, ()>> = match self.protocol {
                    Protocol::V1 => {
                        let (used, event) = p1.feed(input);
                        input = &input[used..];
                        event.map(|r| {
                            r.map(|p| {
                                (
                                    p.id,
                                    p.instruction,
                                    p.params.to_vec(),
                                    v1::PACKET_OVERHEAD + p.params.len(),
                                )
                            })
                            .map_err(|_| ())
                        })
                    }
                    Protocol::V2 => {
                        let (used, event) = p2.feed(input);
                        input = &input[used..];
                        event.map(|r| {
                            r.map(|p| {
                                (
                                    p.id,
                                    p.instruction,
                                    p.params.to_vec(),
                                    v2::PREFIX_LEN + 1 + p.params.len() + v2::CRC_LEN,
                                )
                            })
                            .map_err(|_| ())
                        })
                    }
                };
                match packet {
                    None => break,
                    Some(Err(())) => self.stats.lock().unwrap_or_else(|p| p.into_inner()).bad_packets += 1,
                    Some(Ok((id, instruction, params, len))) => {
                        self.stats.lock().unwrap_or_else(|p| p.into_inner()).instructions += 1;
                        let answers = match self.protocol {
                            Protocol::V1 => self.handle_v1(id, instruction, &params),
                            Protocol::V2 => self.handle_v2(id, instruction, &params),
                        };
                        self.emit(arrived, len, answers);
                    }
                }
            }
        }
    }

    /// Refresh every servo from the physics and the faults.
    fn refresh(&mut self) {
        let snap = self.world.snapshot();
        for s in &mut self.servos {
            let alarm = self.faults.hw_bits(&self.name, s.id);
            let stuck = self.faults.stuck(&self.name, s.id);
            let was_on = !s.shutdown;
            s.refresh(&snap, alarm, stuck);
            if was_on && s.shutdown {
                let j = s.joint;
                self.world.command(|c| c.torque_on[j] = false);
            }
        }
    }

    fn find(&self, id: u8) -> Option<usize> {
        self.servos.iter().position(|s| s.id == id)
    }

    /// Whether servo `k` answers at all.
    fn answers(&self, k: usize) -> bool {
        !self.faults.silent(&self.name, self.servos[k].id)
    }

    fn status(&self, k: usize, outcome: Outcome, data: &[u8]) -> Answer {
        self.status_from(k, self.servos[k].id, outcome, data)
    }

    /// A status packet of servo `k` sent as `id` (the ID the instruction was addressed
    /// to: a write that changes the ID is still answered under the old one).
    fn status_from(&self, k: usize, id: u8, outcome: Outcome, data: &[u8]) -> Answer {
        let s = &self.servos[k];
        let error = s.status_byte(outcome);
        let mut buf = vec![0u8; 2 * data.len() + 16];
        let n = match self.protocol {
            Protocol::V1 => v1::encode_status(&mut buf, id, v1::StatusError(error), data).unwrap_or(0),
            Protocol::V2 => v2::encode_status(&mut buf, id, error, data).unwrap_or(0),
        };
        buf.truncate(n);
        Answer {
            id,
            bytes: buf,
            return_delay: s.return_delay(),
        }
    }

    /// The servos an instruction to `id` addresses.
    fn targets(&self, id: u8) -> Vec<usize> {
        if id == BROADCAST_ID {
            (0..self.servos.len()).collect()
        } else {
            self.find(id).into_iter().collect()
        }
    }

    fn handle_v1(&mut self, id: u8, instruction: u8, params: &[u8]) -> Vec<Answer> {
        self.refresh();
        let packet = v1::InstructionPacket {
            id,
            instruction,
            params,
        };
        let unicast = (id != BROADCAST_ID)
            .then(|| self.find(id))
            .flatten()
            .filter(|&k| self.answers(k));
        let level2 = |s: &Self, k: usize| s.servos[k].status_return_level() >= 2;
        let mut out = Vec::new();
        match packet.decode() {
            Err(_) => {
                if let Some(k) = unicast {
                    out.push(self.status(k, Outcome::Error(v1::StatusError::INSTRUCTION.bits()), &[]));
                }
            }
            Ok(v1::Instruction::Ping) => {
                if let Some(k) = unicast {
                    out.push(self.status(k, Outcome::Ok, &[]));
                }
            }
            Ok(v1::Instruction::Read { address, length }) => {
                if let Some(k) = unicast.filter(|&k| self.servos[k].status_return_level() >= 1) {
                    out.push(match self.servos[k].read(u16::from(address), usize::from(length)) {
                        Ok(data) => self.status(k, Outcome::Ok, &data),
                        Err(e) => self.status(k, e, &[]),
                    });
                }
            }
            Ok(v1::Instruction::Write { address, data }) => {
                for k in self.targets(id) {
                    let outcome = self.servos[k].write(u16::from(address), data, &self.world);
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status_from(k, id, outcome, &[]));
                    }
                }
            }
            Ok(v1::Instruction::RegWrite { address, data }) => {
                for k in self.targets(id) {
                    self.servos[k].registered = Some((u16::from(address), data.to_vec()));
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, Outcome::Ok, &[]));
                    }
                }
            }
            Ok(v1::Instruction::Action) => {
                for k in self.targets(id) {
                    let outcome = match self.servos[k].registered.take() {
                        Some((a, d)) => self.servos[k].write(a, &d, &self.world),
                        None => Outcome::Error(v1::StatusError::INSTRUCTION.bits()),
                    };
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, outcome, &[]));
                    }
                }
            }
            Ok(v1::Instruction::Reset) => {
                let snap = self.world.snapshot();
                for k in self.targets(id) {
                    let keep = self.servos[k].id;
                    self.servos[k].factory(keep, &snap);
                    let j = self.servos[k].joint;
                    self.world.command(|c| c.torque_on[j] = false);
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, Outcome::Ok, &[]));
                    }
                }
            }
            Ok(v1::Instruction::SyncWrite(sw)) => {
                for (sid, data) in sw.entries() {
                    if let Some(k) = self.find(sid) {
                        self.servos[k].write(u16::from(sw.address), data, &self.world);
                    }
                }
            }
            Ok(v1::Instruction::BulkRead(br)) => {
                // Each servo answers after the one before it: a missing answer stops the rest.
                for r in br.requests() {
                    let Some(k) = self.find(r.id).filter(|&k| self.answers(k)) else {
                        break;
                    };
                    let s = &self.servos[k];
                    if s.variant == Variant::Ax12 || s.status_return_level() < 1 {
                        break;
                    }
                    out.push(match s.read(u16::from(r.address), usize::from(r.len)) {
                        Ok(data) => self.status(k, Outcome::Ok, &data),
                        Err(e) => self.status(k, e, &[]),
                    });
                }
            }
        }
        out
    }

    fn handle_v2(&mut self, id: u8, instruction: u8, params: &[u8]) -> Vec<Answer> {
        self.refresh();
        let packet = v2::Packet {
            id,
            instruction,
            params,
        };
        let unicast = (id != BROADCAST_ID)
            .then(|| self.find(id))
            .flatten()
            .filter(|&k| self.answers(k));
        let level2 = |s: &Self, k: usize| s.servos[k].status_return_level() >= 2;
        let mut out = Vec::new();
        match packet.decode() {
            Err(_) => {
                if let Some(k) = unicast {
                    out.push(self.status(k, Outcome::Error(v2::error::INSTRUCTION), &[]));
                }
            }
            Ok(v2::Instruction::Status { .. }) => {}
            Ok(v2::Instruction::Ping) => {
                let mut ks: Vec<usize> = if id == BROADCAST_ID {
                    (0..self.servos.len()).filter(|&k| self.answers(k)).collect()
                } else {
                    unicast.into_iter().collect()
                };
                ks.sort_by_key(|&k| self.servos[k].id);
                for k in ks {
                    let t = &self.servos[k].table;
                    let model = t.get(t.reg("Model Number")) as u16;
                    let fw = t.get(t.reg("Firmware Version")) as u8;
                    let [m0, m1] = model.to_le_bytes();
                    out.push(self.status(k, Outcome::Ok, &[m0, m1, fw]));
                }
            }
            Ok(v2::Instruction::Read { address, length }) => {
                if let Some(k) = unicast.filter(|&k| self.servos[k].status_return_level() >= 1) {
                    out.push(match self.servos[k].read(address, usize::from(length)) {
                        Ok(data) => self.status(k, Outcome::Ok, &data),
                        Err(e) => self.status(k, e, &[]),
                    });
                }
            }
            Ok(v2::Instruction::Write { address, data }) => {
                for k in self.targets(id) {
                    let outcome = self.servos[k].write(address, data, &self.world);
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status_from(k, id, outcome, &[]));
                    }
                }
            }
            Ok(v2::Instruction::RegWrite { address, data }) => {
                for k in self.targets(id) {
                    self.servos[k].registered = Some((address, data.to_vec()));
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, Outcome::Ok, &[]));
                    }
                }
            }
            Ok(v2::Instruction::Action) => {
                for k in self.targets(id) {
                    let outcome = match self.servos[k].registered.take() {
                        Some((a, d)) => self.servos[k].write(a, &d, &self.world),
                        None => Outcome::Error(v2::error::INSTRUCTION),
                    };
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, outcome, &[]));
                    }
                }
            }
            Ok(v2::Instruction::FactoryReset { .. }) | Ok(v2::Instruction::Reboot) => {
                let reset = instruction == v2::instruction::FACTORY_RESET;
                let snap = self.world.snapshot();
                for k in self.targets(id) {
                    if reset {
                        let keep = self.servos[k].id;
                        self.servos[k].factory(keep, &snap);
                    }
                    let j = self.servos[k].joint;
                    let t = &mut self.servos[k].table;
                    t.set(t.reg("Torque Enable"), 0);
                    self.world.command(|c| c.torque_on[j] = false);
                    if unicast == Some(k) && level2(self, k) {
                        out.push(self.status(k, Outcome::Ok, &[]));
                    }
                }
            }
            Ok(v2::Instruction::Clear { .. }) => {
                if let Some(k) = unicast.filter(|&k| level2(self, k)) {
                    out.push(self.status(k, Outcome::Ok, &[]));
                }
            }
            Ok(v2::Instruction::SyncWrite(sw)) => {
                for (sid, data) in sw.entries() {
                    if let Some(k) = self.find(sid) {
                        self.servos[k].write(sw.address, data, &self.world);
                    }
                }
            }
            Ok(v2::Instruction::BulkWrite(bw)) => {
                for e in bw.entries() {
                    if let Some(k) = self.find(e.id) {
                        self.servos[k].write(e.address, e.data, &self.world);
                    }
                }
            }
            Ok(v2::Instruction::SyncRead { address, length, ids }) => {
                for &sid in ids {
                    let Some(k) = self.find(sid).filter(|&k| self.answers(k)) else {
                        break;
                    };
                    out.push(match self.servos[k].read(address, usize::from(length)) {
                        Ok(data) => self.status(k, Outcome::Ok, &data),
                        Err(e) => self.status(k, e, &[]),
                    });
                }
            }
            Ok(v2::Instruction::BulkRead(br)) => {
                for e in br.entries() {
                    let Some(k) = self.find(e.id).filter(|&k| self.answers(k)) else {
                        break;
                    };
                    out.push(match self.servos[k].read(e.address, usize::from(e.length)) {
                        Ok(data) => self.status(k, Outcome::Ok, &data),
                        Err(e) => self.status(k, e, &[]),
                    });
                }
            }
        }
        out
    }

    /// Send the answers to an instruction of `len` bytes whose bytes arrived at `arrived`.
    fn emit(&mut self, arrived: Instant, len: usize, answers: Vec<Answer>) {
        let mut t = if self.wire_time {
            arrived.max(self.wire_free) + transfer_time(len, self.baud)
        } else {
            Instant::now()
        };
        for a in answers {
            let m = self.faults.mangle(&self.name, a.id, &mut self.rng);
            let mut bytes = a.bytes;
            fault::apply(m, &mut bytes, &mut self.rng);
            if self.wire_time {
                t += a.return_delay + transfer_time(bytes.len(), self.baud);
            }
            t += m.delay;
            if self.wire_time || !m.delay.is_zero() {
                sleep_until(t);
            }
            if self.master.write_all(&bytes).is_ok() {
                self.stats.lock().unwrap_or_else(|p| p.into_inner()).answers += 1;
            }
        }
        if self.wire_time {
            self.wire_free = t;
        }
    }
}

#[cfg(test)]
mod idle_tests {
    use super::packet_idle_timeout;
    use std::time::Duration;

    #[test]
    fn the_idle_timeout_is_50_byte_times_and_at_least_10_ms() {
        assert_eq!(packet_idle_timeout(1_000_000), Duration::from_millis(10));
        assert_eq!(packet_idle_timeout(57_600), Duration::from_millis(10));
        // 50 bytes of 10 bits: 52.1 ms at 9600 bit/s, 26.0 ms at 19 200 (to 50 ns).
        for (baud, ns) in [(9_600u32, 52_083_333u128), (19_200, 26_041_666)] {
            let got = packet_idle_timeout(baud).as_nanos();
            assert!(got.abs_diff(ns) <= 50, "{baud}: {got} ns");
        }
    }
}
