//! [`DynamixelRobot`]: the [`Robot`] of the real hardware (or of the virtual devices of
//! `marta sim serve`, which speak the same wire protocols).
//!
//! ```text
//! open:   one worker thread per bus (started once), UM7 and foot-board reader threads
//! write:  targets -> ticks (direction, zero offset, clamped to the joint limits)
//!         -> every worker in parallel: one SYNC_WRITE of Goal Position
//! write_gains: P and D gains (1.0 register units, see crate::gains) checked, then every
//!         worker in parallel: one SYNC_WRITE of the MX-64s' D, I, P Gain (1.0: 26..=28,
//!         3 bytes, I the configured one) or Position P Gain (2.0: 84, 2 bytes, 16 x P; D
//!         stays the configured one); AX-12s skipped
//! read:   every worker in parallel:
//!           1.0  BULK_READ  36..41 (position, speed, load) of the healthy MX-64s
//!                READ       36..41 of each AX-12 (the AX-12 has no bulk read)
//!           2.0  SYNC_READ  126..135 (current, velocity, position) of the healthy servos
//!                READ       70 (Hardware Error Status) of a servo that raised the alert bit
//!         + the latest IMU and foot samples
//! enable: every servo's Torque Enable, one WRITE each, answered (Status Return Level 2),
//!         so a failure names the servo; the others are still tried. Before torque on,
//!         the gains of marta.toml (1.0: MX-64 PID, AX-12 compliance; RAM registers)
//! drop:   enable(false) on every servo (failures printed per servo), stop the threads
//! ```
//!
//! The handshake between the loop and a worker is a mutex-protected slot and two condition
//! variables: the loop writes the operation (and the goals) into the slot and bumps a
//! sequence number; the worker runs it on its own buffers and copies the results back.
//! All buffers are fixed arrays sized by [`JOINT_COUNT`]: `read` and `write` allocate
//! nothing (errors carry `Arc<str>` names, so even a failing cycle does not allocate).
//!
//! Failures are per servo: a servo whose answer fails (timeout, corrupt, fault) is marked
//! stale in the frame with its previous value kept and its `comm_errors` counted, its
//! error is kept ([`DynamixelRobot::last_error`]), and it leaves the bulk/sync read
//! (a silent servo would otherwise stop the servos after it from answering: in a bulk
//! read each servo waits for the answer of the one before). It is then polled on its own
//! every [`DriverOptions::probe_every`] cycles and rejoins when it answers. Hardware
//! alarm bits go to the frame's `hw_error` (1.0: the status byte's hardware bits; 2.0:
//! Hardware Error Status) and are kept as errors too. Only a failure of a whole bus (the
//! port) makes `read`/`write` return `Err`.

use std::io;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use marta_config::config::{RobotConfig, ServoGains};
use marta_config::foot_board::FootCalibration;
use marta_config::servo::{Protocol, ServoModel};
use marta_config::JOINT_COUNT;

use super::foot_board::FootBoardReader;
use super::servo_bus::{PidWrite, ServoBus};
use super::um7::Um7Reader;
use super::{BusName, DriverCause, DriverError, JointCodec};
use crate::boundary::{DeviceStatus, JointTargets, Robot, SensorFrame};
use crate::dynamixel::table::{mx64_v1, mx64_v2, Register, Variant};
use crate::dynamixel::v1::{BulkReadRequest, BusConfig, StatusError};
use crate::dynamixel::ErrorKind;
use crate::gains::{mx_gain_problem, GainProblem, PositionGains};

/// Options of a [`DynamixelRobot`].
#[derive(Debug, Clone)]
pub struct DriverOptions {
    /// Timing and retries of every servo bus. The default suits unprovisioned servos on
    /// adapters with the 16 ms latency timer (20 ms margin, 508 us return delay, one
    /// retry); these only bound how long a *failing* transaction waits.
    pub bus: BusConfig,
    /// Cycles between individual polls of a servo that stopped answering.
    pub probe_every: u32,
    /// An IMU sample older than this, or that came more than this after the one before
    /// it (a device slower than its window), is stale.
    pub imu_stale_after: Duration,
    /// A foot-board sample older than this, or late after its predecessor, is stale.
    pub foot_stale_after: Duration,
    /// Foot-board frame rate asked for at start, Hz.
    pub foot_rate_hz: u16,
    /// ADC counts to newtons, `[left, right]`.
    pub foot_calibration: [FootCalibration; 2],
}

impl Default for DriverOptions {
    fn default() -> Self {
        Self {
            bus: BusConfig::default(),
            probe_every: 25,
            imu_stale_after: Duration::from_millis(marta_config::config::IMU_STALE_AFTER_MS.into()),
            foot_stale_after: Duration::from_millis(marta_config::config::FOOT_STALE_AFTER_MS.into()),
            foot_rate_hz: super::foot_board::DEFAULT_RATE_HZ,
            foot_calibration: [super::foot_board::DEFAULT_CALIBRATION; 2],
        }
    }
}

/// Present position, speed and load on 1.0: 6 bytes from address 36.
const P1_STATE: (u8, usize) = (36, 6);
/// Present current, velocity and position on 2.0: 10 bytes from address 126.
const P2_STATE: (u16, usize) = (126, 10);

/// One servo as its worker knows it.
#[derive(Debug, Clone, Copy)]
struct ServoInfo {
    joint: usize,
    id: u8,
    codec: JointCodec,
    gains: ServoGains,
}

impl ServoInfo {
    /// The position-controller registers of `marta.toml`'s gains, as one write:
    /// 1.0 MX-64 D, I, P at 26..=28; AX-12 CW/CCW compliance margin and slope at
    /// 26..=29. `None` on 2.0: its PID registers (80..=85) have another scale and the
    /// configuration gives 1.0 values, so the servo keeps its own.
    fn gain_write(&self) -> Option<(u16, [u8; 4], usize)> {
        match (self.codec.variant, self.gains) {
            (Variant::Mx64V1, ServoGains::Pid { p, i, d }) => Some((26, [d, i, p, 0], 3)),
            (Variant::Ax12, ServoGains::Compliance { slope, margin }) => Some((26, [margin, margin, slope, slope], 4)),
            _ => None,
        }
    }

    /// An MX-64 (either protocol): it has a position P gain the loop may change.
    fn has_p_gain(&self) -> bool {
        self.codec.variant.model() == ServoModel::Mx64
    }

    /// `marta.toml`'s I gain (0 for a compliance servo).
    fn configured_i(&self) -> u8 {
        self.gains.i().unwrap_or(0)
    }

    /// `marta.toml`'s D gain (0 for a compliance servo).
    fn configured_d(&self) -> u8 {
        self.gains.d().unwrap_or(0)
    }

    fn torque_enable(&self) -> &'static Register {
        match self.codec.variant {
            Variant::Mx64V2 => &mx64_v2::TORQUE_ENABLE,
            _ => &mx64_v1::TORQUE_ENABLE, // 24 on the AX-12 too
        }
    }
}

/// What the loop asks a worker to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Op {
    Read,
    Write,
    Gains,
    Enable(bool),
    Quit,
}

/// One servo's latest state, in SI.
#[derive(Debug, Clone, Copy, Default)]
struct Reading {
    position_rad: f32,
    velocity_rad_s: f32,
    load_nm: f32,
    torque_on: bool,
    status: DeviceStatus,
}

/// The slot shared by the loop and one worker.
struct Slot {
    seq: u64,
    done: u64,
    op: Op,
    goals: [i32; JOINT_COUNT],
    /// P gain per servo of the worker (1.0 register units), for [`Op::Gains`].
    p_gains: [u8; JOINT_COUNT],
    /// D gain per servo of the worker (1.0 register units), for [`Op::Gains`].
    d_gains: [u8; JOINT_COUNT],
    readings: [Reading; JOINT_COUNT],
    errors: [Option<DriverError>; JOINT_COUNT],
    bus_error: Option<DriverError>,
}

struct Shared {
    slot: Mutex<Slot>,
    go: Condvar,
    done: Condvar,
}

fn lock(m: &Mutex<Slot>) -> MutexGuard<'_, Slot> {
    // A worker that panicked leaves the slot as it was: its data is still plain values.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The loop's side of one worker.
struct Worker {
    name: BusName,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    servos: Vec<ServoInfo>,
}

/// The [`Robot`] of Dynamixel buses, a UM7 and two foot boards. See the module doc.
pub struct DynamixelRobot {
    cfg: Arc<RobotConfig>,
    workers: Vec<Worker>,
    imu: Option<Um7Reader>,
    feet: [Option<FootBoardReader>; 2],
    start: Instant,
    last_errors: [Option<DriverError>; JOINT_COUNT],
    call_errors: [Option<DriverError>; JOINT_COUNT],
    shut_down: bool,
}

impl std::fmt::Debug for DynamixelRobot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DynamixelRobot")
            .field("buses", &self.workers.iter().map(|w| &*w.name.name).collect::<Vec<_>>())
            .field("imu", &self.imu.is_some())
            .finish_non_exhaustive()
    }
}

impl DynamixelRobot {
    /// Open every port of `cfg` (servo buses, IMU, foot boards) as serial ports and start
    /// the driver threads.
    pub fn open(cfg: Arc<RobotConfig>, opts: DriverOptions) -> Result<Self, DriverError> {
        let mut buses = Vec::with_capacity(cfg.buses.len());
        for b in &cfg.buses {
            buses.push(super::open_port(&BusName::of(b), b.baud)?);
        }
        let imu_name = BusName::new("imu", &cfg.imu.port);
        let imu = super::open_port(&imu_name, cfg.imu.baud)?;
        let mut feet = [None, None];
        for (slot, f) in feet.iter_mut().zip(&cfg.feet) {
            *slot = Some(super::open_port(&foot_name(f), f.baud)?);
        }
        Self::with_ports(cfg, buses, Some(imu), feet, opts)
    }

    /// Start the drivers on ports already open: `buses` in the order of `cfg.buses`, the
    /// IMU's and the foot boards' (`[left, right]`) ports where present (a missing sensor
    /// reads stale). Any `Read + Write` works: serial ports, ptys, in-memory pipes.
    pub fn with_ports<P, Q>(
        cfg: Arc<RobotConfig>,
        buses: Vec<P>,
        imu: Option<Q>,
        feet: [Option<Q>; 2],
        opts: DriverOptions,
    ) -> Result<Self, DriverError>
    where
        P: io::Read + io::Write + Send + 'static,
        Q: io::Read + io::Write + Send + 'static,
    {
        if buses.len() != cfg.buses.len() {
            return Err(DriverError::new(
                &BusName::new("config", &cfg.source.display().to_string()),
                None,
                DriverCause::Device(format!("{} ports given for {} buses", buses.len(), cfg.buses.len())),
            ));
        }
        let mut workers = Vec::with_capacity(buses.len());
        for (b, (bus_cfg, port)) in cfg.buses.iter().zip(buses).enumerate() {
            let name = BusName::of(bus_cfg);
            let servos: Vec<ServoInfo> = cfg
                .joints
                .iter()
                .filter(|j| j.bus == b)
                .filter_map(|j| {
                    Some(ServoInfo {
                        joint: j.index,
                        id: j.id,
                        codec: JointCodec::new(j, bus_cfg)?,
                        gains: j.gains,
                    })
                })
                .collect();
            let shared = Arc::new(Shared {
                slot: Mutex::new(Slot {
                    seq: 0,
                    done: 0,
                    op: Op::Read,
                    goals: [0; JOINT_COUNT],
                    p_gains: [0; JOINT_COUNT],
                    d_gains: [0; JOINT_COUNT],
                    readings: [Reading {
                        status: DeviceStatus {
                            stale: true,
                            ..DeviceStatus::default()
                        },
                        ..Reading::default()
                    }; JOINT_COUNT],
                    errors: std::array::from_fn(|_| None),
                    bus_error: None,
                }),
                go: Condvar::new(),
                done: Condvar::new(),
            });
            let bus = ServoBus::new(port, bus_cfg.protocol, bus_cfg.baud, opts.bus);
            let mut state = WorkerState::new(name.clone(), bus, servos.clone(), opts.probe_every);
            let sh = shared.clone();
            let thread = std::thread::Builder::new()
                .name(format!("marta-bus-{}", bus_cfg.name))
                .spawn(move || state.run(&sh))
                .map_err(|e| DriverError::new(&name, None, DriverCause::Open(format!("cannot start thread: {e}"))))?;
            workers.push(Worker {
                name,
                shared,
                thread: Some(thread),
                servos,
            });
        }
        let imu = match imu {
            Some(port) => Some(Um7Reader::start(
                port,
                BusName::new("imu", &cfg.imu.port),
                &cfg.imu,
                opts.imu_stale_after,
            )?),
            None => None,
        };
        let mut readers = [None, None];
        for ((slot, port), f) in readers.iter_mut().zip(feet).zip(&cfg.feet) {
            if let Some(port) = port {
                *slot = Some(FootBoardReader::start(
                    port,
                    foot_name(f),
                    f,
                    opts.foot_calibration[f.side as usize],
                    opts.foot_rate_hz,
                    opts.foot_stale_after,
                )?);
            }
        }
        Ok(Self {
            cfg,
            workers,
            imu,
            feet: readers,
            start: Instant::now(),
            last_errors: std::array::from_fn(|_| None),
            call_errors: std::array::from_fn(|_| None),
            shut_down: false,
        })
    }

    /// The robot configuration.
    pub fn config(&self) -> &RobotConfig {
        &self.cfg
    }

    /// The latest error of joint `j`'s servo (timed out, corrupt, faulted, reporting
    /// hardware alarm bits), kept while the servo is stale or alarmed; `None` once it
    /// reads fine again.
    pub fn last_error(&self, j: usize) -> Option<&DriverError> {
        self.last_errors.get(j).and_then(Option::as_ref)
    }

    /// Every joint with a [`Self::last_error`], with its error.
    pub fn errors(&self) -> impl Iterator<Item = (usize, &DriverError)> {
        self.last_errors
            .iter()
            .enumerate()
            .filter_map(|(j, e)| e.as_ref().map(|e| (j, e)))
    }

    /// The IMU reader's last problem (no data, bad packets), if any.
    pub fn imu_error(&self) -> Option<String> {
        self.imu.as_ref().and_then(Um7Reader::last_error)
    }

    /// Foot board `side`'s (0 left, 1 right) last problem, if any.
    pub fn foot_error(&self, side: usize) -> Option<String> {
        self.feet.get(side)?.as_ref().and_then(FootBoardReader::last_error)
    }

    /// Switch every servo's torque on or off, each one on its own; returns every
    /// failure (a whole bus's included), each printed to stderr as it is found.
    pub fn enable_all(&mut self, on: bool) -> Vec<DriverError> {
        let result = round(&self.workers, &mut self.call_errors, Op::Enable(on), |_, _| {});
        let mut failures: Vec<DriverError> = self.call_errors.iter_mut().filter_map(Option::take).collect();
        failures.extend(result.err());
        for e in &failures {
            log::error!("torque {}: {e}", if on { "on" } else { "off" });
        }
        failures
    }

    /// Turn every servo's torque off (each one tried; failures printed per servo and
    /// returned), stop the threads. Called by `drop` if not called before.
    pub fn shutdown(&mut self) -> Vec<DriverError> {
        if self.shut_down {
            return Vec::new();
        }
        self.shut_down = true;
        let failures = self.enable_all(false);
        for worker in &mut self.workers {
            {
                let mut slot = lock(&worker.shared.slot);
                slot.op = Op::Quit;
                slot.seq += 1;
                worker.shared.go.notify_one();
            }
            if let Some(t) = worker.thread.take() {
                let _ = t.join();
            }
        }
        if let Some(imu) = self.imu.as_mut() {
            imu.stop();
        }
        for f in self.feet.iter_mut().flatten() {
            f.stop();
        }
        failures
    }
}

impl Drop for DynamixelRobot {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Run `op` on every worker in parallel and wait for all. `prepare` fills each worker's
/// slot first. Moves this call's per-servo errors into `errors` (by joint); returns the
/// first whole-bus error.
fn round(
    workers: &[Worker],
    errors: &mut [Option<DriverError>; JOINT_COUNT],
    op: Op,
    prepare: impl Fn(usize, &mut Slot),
) -> Result<(), DriverError> {
    for (w, worker) in workers.iter().enumerate() {
        let mut slot = lock(&worker.shared.slot);
        prepare(w, &mut slot);
        slot.op = op;
        slot.seq += 1;
        worker.shared.go.notify_one();
    }
    let mut first: Option<DriverError> = None;
    for worker in workers {
        let shared = &worker.shared;
        let mut slot = lock(&shared.slot);
        while slot.done != slot.seq {
            let finished = worker.thread.as_ref().is_none_or(|t| t.is_finished());
            if finished {
                first.get_or_insert_with(|| DriverError::new(&worker.name, None, DriverCause::WorkerGone));
                break;
            }
            slot = shared
                .done
                .wait_timeout(slot, Duration::from_millis(100))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        for (k, s) in worker.servos.iter().enumerate() {
            errors[s.joint] = slot.errors[k].take();
        }
        if let Some(e) = slot.bus_error.take() {
            first.get_or_insert(e);
        }
    }
    first.map_or(Ok(()), Err)
}

fn foot_name(f: &marta_config::config::FootBoardConfig) -> BusName {
    let side = match f.side {
        marta_config::config::Side::Left => "left_foot",
        marta_config::config::Side::Right => "right_foot",
    };
    BusName::new(side, &f.port)
}

impl Robot for DynamixelRobot {
    type Error = DriverError;

    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), DriverError> {
        frame.timestamp_ns = self.now_ns();
        let result = round(&self.workers, &mut self.call_errors, Op::Read, |_, _| {});
        for worker in &self.workers {
            let slot = lock(&worker.shared.slot);
            for (k, s) in worker.servos.iter().enumerate() {
                let r = &slot.readings[k];
                let j = s.joint;
                frame.joints.position_rad[j] = r.position_rad;
                frame.joints.velocity_rad_s[j] = r.velocity_rad_s;
                frame.joints.load_nm[j] = r.load_nm;
                frame.joints.torque_on[j] = r.torque_on;
                frame.joints.status[j] = r.status;
                // Keep a servo's error while it is stale or alarmed.
                match self.call_errors[j].take() {
                    Some(e) => self.last_errors[j] = Some(e),
                    None if r.status.ok() => self.last_errors[j] = None,
                    None => {}
                }
            }
        }
        let now = Instant::now();
        match &self.imu {
            Some(imu) => imu.fill(&mut frame.imu, now),
            None => frame.imu.status.stale = true,
        }
        for (out, reader) in frame.feet.iter_mut().zip(&self.feet) {
            match reader {
                Some(r) => r.fill(out, now),
                None => out.status.stale = true,
            }
        }
        result
    }

    fn write(&mut self, targets: &JointTargets) -> Result<(), DriverError> {
        if let Some((j, &v)) = targets.position_rad.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            let b = &self.cfg.buses[self.cfg.joints[j].bus];
            let e = DriverError::new(
                &BusName::of(b),
                Some(self.cfg.joints[j].id),
                DriverCause::InvalidTarget { joint: j, value: v },
            );
            return Err(e);
        }
        round(&self.workers, &mut self.call_errors, Op::Write, |w, slot| {
            for (k, s) in self.workers[w].servos.iter().enumerate() {
                // Finite (checked above), so goal_ticks is Some.
                slot.goals[k] = s
                    .codec
                    .goal_ticks(f64::from(targets.position_rad[s.joint]))
                    .unwrap_or(0);
            }
        })
    }

    /// A P outside 1..=254 or a D outside 0..=254 for an MX-64, or a D other than the
    /// configured one on a Protocol 2.0 bus, is refused before any bus is touched, naming the
    /// bus and servo; a whole bus's failure is returned as for [`Robot::write`].
    fn write_gains(&mut self, gains: &PositionGains) -> Result<(), DriverError> {
        // All or nothing: refuse before any bus is touched.
        for worker in &self.workers {
            for s in worker.servos.iter().filter(|s| s.has_p_gain()) {
                let (p, d) = (gains.p[s.joint], gains.d[s.joint]);
                let refused = mx_gain_problem(p, d).or_else(|| {
                    (s.codec.variant == Variant::Mx64V2 && d != s.configured_d()).then_some(GainProblem {
                        gain: 'D',
                        value: d,
                        why: "a Protocol 2.0 servo keeps its configured D (the 2.0 D gain has no known 1.0 scale)",
                    })
                });
                if let Some(GainProblem { gain, value, why }) = refused {
                    return Err(DriverError::new(
                        &worker.name,
                        Some(s.id),
                        DriverCause::InvalidGain {
                            joint: s.joint,
                            gain,
                            value,
                            why,
                        },
                    ));
                }
            }
        }
        round(&self.workers, &mut self.call_errors, Op::Gains, |w, slot| {
            for (k, s) in self.workers[w].servos.iter().enumerate() {
                slot.p_gains[k] = gains.p[s.joint];
                slot.d_gains[k] = gains.d[s.joint];
            }
        })
    }

    /// Every servo is tried; failures are printed per servo. Returns the first failure
    /// (all of them: [`DynamixelRobot::enable_all`]).
    fn enable(&mut self, on: bool) -> Result<(), DriverError> {
        let mut failures = self.enable_all(on).into_iter();
        match failures.next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn now_ns(&self) -> u64 {
        u64::try_from(self.start.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) -> Result<(), DriverError> {
        // Sleep to within 200 us (the OS timer's slack is ~50 us), then yield-spin.
        loop {
            let now = self.now_ns();
            if now >= deadline_ns {
                return Ok(());
            }
            let left = deadline_ns - now;
            if left > 200_000 {
                std::thread::sleep(Duration::from_nanos(left - 200_000));
            } else {
                std::thread::yield_now();
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// The worker
// ---------------------------------------------------------------------------------------

/// Health of one servo in its worker.
#[derive(Debug, Clone, Copy, Default)]
struct Health {
    /// Out of the bulk/sync read since its last failure.
    failed: bool,
    /// Cycles since it was last polled on its own.
    since_probe: u32,
    /// 2.0: the last Hardware Error Status read, and cycles since.
    hw_status: u8,
    hw_age: u32,
}

/// A worker's own state: the bus and fixed buffers.
struct WorkerState<P> {
    name: BusName,
    bus: ServoBus<P>,
    servos: Vec<ServoInfo>,
    probe_every: u32,
    readings: [Reading; JOINT_COUNT],
    errors: [Option<DriverError>; JOINT_COUNT],
    health: [Health; JOINT_COUNT],
    bus_error: Option<DriverError>,
    // 1.0 bulk read
    requests: [BulkReadRequest; JOINT_COUNT],
    alarms: [StatusError; JOINT_COUNT],
    // 2.0 sync read
    ids: [u8; JOINT_COUNT],
    alerts: [bool; JOINT_COUNT],
    // both
    map: [usize; JOINT_COUNT],
    data: [u8; P2_STATE.1 * JOINT_COUNT],
    goals: [(u8, i32); JOINT_COUNT],
    /// The position gains of the MX-64s, the first `n_p_gains`, for [`Op::Gains`].
    p_gains: [PidWrite; JOINT_COUNT],
    n_p_gains: usize,
    scratch: [u8; 5 * JOINT_COUNT],
}

impl<P: io::Read + io::Write> WorkerState<P> {
    fn new(name: BusName, bus: ServoBus<P>, servos: Vec<ServoInfo>, probe_every: u32) -> Self {
        Self {
            name,
            bus,
            servos,
            probe_every: probe_every.max(1),
            readings: [Reading {
                status: DeviceStatus {
                    stale: true,
                    ..DeviceStatus::default()
                },
                ..Reading::default()
            }; JOINT_COUNT],
            errors: std::array::from_fn(|_| None),
            health: [Health::default(); JOINT_COUNT],
            bus_error: None,
            requests: [BulkReadRequest {
                id: 0,
                address: 0,
                len: 1,
            }; JOINT_COUNT],
            alarms: [StatusError::NONE; JOINT_COUNT],
            ids: [0; JOINT_COUNT],
            alerts: [false; JOINT_COUNT],
            map: [0; JOINT_COUNT],
            data: [0; P2_STATE.1 * JOINT_COUNT],
            goals: [(0, 0); JOINT_COUNT],
            p_gains: [PidWrite::default(); JOINT_COUNT],
            n_p_gains: 0,
            scratch: [0; 5 * JOINT_COUNT],
        }
    }

    fn run(&mut self, shared: &Shared) {
        let mut seen = 0u64;
        loop {
            let op = {
                let mut slot = lock(&shared.slot);
                while slot.seq == seen {
                    slot = shared.go.wait(slot).unwrap_or_else(|p| p.into_inner());
                }
                seen = slot.seq;
                if slot.op == Op::Write {
                    for (k, s) in self.servos.iter().enumerate() {
                        self.goals[k] = (s.id, slot.goals[k]);
                    }
                }
                if slot.op == Op::Gains {
                    self.n_p_gains = 0;
                    for (k, s) in self.servos.iter().enumerate().filter(|(_, s)| s.has_p_gain()) {
                        self.p_gains[self.n_p_gains] = PidWrite {
                            id: s.id,
                            p: slot.p_gains[k],
                            i: s.configured_i(),
                            d: slot.d_gains[k],
                        };
                        self.n_p_gains += 1;
                    }
                }
                slot.op
            };
            match op {
                Op::Read => self.read_cycle(),
                Op::Write => self.write_cycle(),
                Op::Gains => self.write_gains(),
                Op::Enable(on) => self.enable(on),
                Op::Quit => {}
            }
            let mut slot = lock(&shared.slot);
            slot.readings = self.readings;
            for (dst, src) in slot.errors.iter_mut().zip(self.errors.iter_mut()) {
                *dst = src.take();
            }
            slot.bus_error = self.bus_error.take();
            slot.done = seen;
            shared.done.notify_one();
            if op == Op::Quit {
                return;
            }
        }
    }

    fn write_cycle(&mut self) {
        let n = self.servos.len();
        if n == 0 {
            return;
        }
        if let Err(e) = self.bus.write_goals(&self.goals[..n], &mut self.scratch) {
            self.bus_error = Some(e.on(&self.name));
        }
    }

    fn write_gains(&mut self) {
        let n = self.n_p_gains;
        if n == 0 {
            return;
        }
        if let Err(e) = self.bus.write_position_gains(&self.p_gains[..n], &mut self.scratch) {
            self.bus_error = Some(e.on(&self.name));
        }
    }

    fn enable(&mut self, on: bool) {
        for k in 0..self.servos.len() {
            let s = self.servos[k];
            // The gains live in RAM (lost at power-off): set them before the torque.
            if let (true, Some((address, bytes, n)), ServoBus::V1(bus)) = (on, s.gain_write(), &mut self.bus) {
                if let Err(e) = bus.write(s.id, address as u8, &bytes[..n]) {
                    self.readings[k].status.comm_errors += 1;
                    self.errors[k] = Some(DriverError::v1(&self.name, e));
                    continue;
                }
            }
            match self.bus.write_register(s.id, s.torque_enable(), i64::from(on)) {
                Ok(()) => self.readings[k].torque_on = on,
                Err(e) => {
                    self.readings[k].status.comm_errors += 1;
                    self.errors[k] = Some(e.on(&self.name));
                }
            }
        }
    }

    fn read_cycle(&mut self) {
        match self.bus.protocol() {
            Protocol::V1 => self.read_v1(),
            Protocol::V2 => self.read_v2(),
        }
        // Servos out of the group read: polled on their own now and then, stale otherwise.
        for k in 0..self.servos.len() {
            let is_ax = self.servos[k].codec.variant.model() == ServoModel::Ax12;
            let h = &mut self.health[k];
            if h.failed {
                h.since_probe += 1;
                if h.since_probe >= self.probe_every {
                    h.since_probe = 0;
                    self.read_one(k);
                } else {
                    self.readings[k].status.stale = true;
                }
            } else if is_ax && self.bus.protocol() == Protocol::V1 {
                self.read_one(k);
            }
        }
    }

    /// BULK_READ of the healthy MX-64s.
    fn read_v1(&mut self) {
        let mut n = 0;
        for (k, s) in self.servos.iter().enumerate() {
            if s.codec.variant == Variant::Mx64V1 && !self.health[k].failed {
                self.requests[n] = BulkReadRequest {
                    id: s.id,
                    address: P1_STATE.0,
                    len: P1_STATE.1 as u8,
                };
                self.map[n] = k;
                n += 1;
            }
        }
        if n == 0 {
            return;
        }
        let len = P1_STATE.1;
        let ServoBus::V1(bus) = &mut self.bus else { return };
        let result = bus.bulk_read(&self.requests[..n], &mut self.data[..len * n], &mut self.alarms[..n]);
        let (good, failed) = match result {
            Ok(()) => (n, None),
            Err(e) if e.servo == crate::dynamixel::BROADCAST_ID || e.kind() == ErrorKind::Io => {
                self.bus_error = Some(DriverError::v1(&self.name, e));
                self.mark_all_stale();
                return;
            }
            Err(e) => {
                let at = self.requests[..n].iter().position(|r| r.id == e.servo).unwrap_or(n);
                (at, Some((at, e)))
            }
        };
        for i in 0..good {
            let k = self.map[i];
            let bytes: [u8; 6] = self.data[len * i..len * (i + 1)].try_into().unwrap_or([0; 6]);
            self.accept_v1(k, &bytes, self.alarms[i]);
        }
        if let Some((at, e)) = failed {
            self.reject(self.map[at], DriverError::v1(&self.name, e));
            // The servos after the failed one did not answer the bulk read (each waits for
            // the one before): read them on their own this cycle.
            for i in at + 1..n {
                self.read_one(self.map[i]);
            }
        }
    }

    /// SYNC_READ of the healthy servos.
    fn read_v2(&mut self) {
        let mut n = 0;
        for (k, s) in self.servos.iter().enumerate() {
            if !self.health[k].failed {
                self.ids[n] = s.id;
                self.map[n] = k;
                n += 1;
            }
        }
        if n == 0 {
            return;
        }
        let len = P2_STATE.1;
        let ServoBus::V2(bus) = &mut self.bus else { return };
        let result = bus.sync_read(
            P2_STATE.0,
            len as u16,
            &self.ids[..n],
            &mut self.data[..len * n],
            &mut self.alerts[..n],
        );
        let (good, failed) = match result {
            Ok(()) => (n, None),
            Err(e) if e.servo == crate::dynamixel::BROADCAST_ID || e.kind() == ErrorKind::Io => {
                self.bus_error = Some(DriverError::v2(&self.name, e));
                self.mark_all_stale();
                return;
            }
            Err(e) => {
                let at = self.ids[..n].iter().position(|&id| id == e.servo).unwrap_or(n);
                (at, Some((at, e)))
            }
        };
        for i in 0..good {
            let k = self.map[i];
            let bytes: [u8; 10] = self.data[len * i..len * (i + 1)].try_into().unwrap_or([0; 10]);
            self.accept_v2(k, &bytes, self.alerts[i]);
        }
        if let Some((at, e)) = failed {
            self.reject(self.map[at], DriverError::v2(&self.name, e));
            for i in at + 1..n {
                self.read_one(self.map[i]);
            }
        }
    }

    /// READ one servo's state on its own.
    fn read_one(&mut self, k: usize) {
        let id = self.servos[k].id;
        match &mut self.bus {
            ServoBus::V1(bus) => {
                let mut b = [0u8; 6];
                match bus.read(id, P1_STATE.0, &mut b) {
                    Ok(r) => self.accept_v1(k, &b, r.alarm),
                    Err(e) => {
                        let e = DriverError::v1(&self.name, e);
                        self.reject(k, e)
                    }
                }
            }
            ServoBus::V2(bus) => {
                let mut b = [0u8; 10];
                match bus.read(id, P2_STATE.0, &mut b) {
                    Ok(r) => self.accept_v2(k, &b, r.alert),
                    Err(e) => {
                        let e = DriverError::v2(&self.name, e);
                        self.reject(k, e)
                    }
                }
            }
        }
    }

    fn accept_v1(&mut self, k: usize, b: &[u8; 6], alarm: StatusError) {
        let c = self.servos[k].codec;
        let r = &mut self.readings[k];
        r.position_rad = c.position_rad(i32::from(u16::from_le_bytes([b[0], b[1]]))) as f32;
        r.velocity_rad_s = c.p1_velocity_rad_s(u16::from_le_bytes([b[2], b[3]])) as f32;
        r.load_nm = c.p1_load_nm(u16::from_le_bytes([b[4], b[5]])) as f32;
        r.status.stale = false;
        r.status.hw_error = alarm.bits();
        self.health[k].failed = false;
        if !alarm.is_empty() {
            self.errors[k] = Some(DriverError::new(
                &self.name,
                Some(self.servos[k].id),
                DriverCause::HardwareAlarm {
                    protocol: Protocol::V1,
                    bits: alarm.bits(),
                },
            ));
        }
    }

    fn accept_v2(&mut self, k: usize, b: &[u8; 10], alert: bool) {
        let c = self.servos[k].codec;
        {
            let r = &mut self.readings[k];
            r.load_nm = c.p2_load_nm(i16::from_le_bytes([b[0], b[1]])) as f32;
            r.velocity_rad_s = c.p2_velocity_rad_s(i32::from_le_bytes([b[2], b[3], b[4], b[5]])) as f32;
            r.position_rad = c.position_rad(i32::from_le_bytes([b[6], b[7], b[8], b[9]])) as f32;
            r.status.stale = false;
        }
        self.health[k].failed = false;
        let id = self.servos[k].id;
        if alert {
            // Read Hardware Error Status when the alert first shows, then now and then.
            let h = &mut self.health[k];
            if h.hw_status == 0 || h.hw_age >= self.probe_every {
                h.hw_age = 0;
                if let ServoBus::V2(bus) = &mut self.bus {
                    match bus.read_u8(id, mx64_v2::HARDWARE_ERROR_STATUS.address) {
                        // Alert but no bit: still report the alert itself.
                        Ok(r) => self.health[k].hw_status = if r.data == 0 { 0x80 } else { r.data },
                        Err(e) => {
                            self.readings[k].status.comm_errors += 1;
                            self.errors[k] = Some(DriverError::v2(&self.name, e));
                            self.health[k].hw_status = 0x80;
                        }
                    }
                }
            } else {
                h.hw_age += 1;
            }
        } else {
            self.health[k].hw_status = 0;
        }
        let bits = self.health[k].hw_status;
        self.readings[k].status.hw_error = bits;
        if bits != 0 {
            self.errors[k].get_or_insert(DriverError::new(
                &self.name,
                Some(id),
                DriverCause::HardwareAlarm {
                    protocol: Protocol::V2,
                    bits,
                },
            ));
        }
    }

    fn reject(&mut self, k: usize, e: DriverError) {
        if e.error_kind() == Some(ErrorKind::Io) {
            self.bus_error = Some(e);
            self.mark_all_stale();
            return;
        }
        let r = &mut self.readings[k];
        r.status.stale = true;
        r.status.comm_errors = r.status.comm_errors.saturating_add(1);
        self.errors[k] = Some(e);
        let h = &mut self.health[k];
        h.failed = true;
        h.since_probe = 0;
    }

    fn mark_all_stale(&mut self) {
        for r in &mut self.readings[..self.servos.len()] {
            r.status.stale = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_default_covers_unprovisioned_servos() {
        let o = DriverOptions::default();
        assert_eq!(o.bus.return_delay, Duration::from_micros(508));
        assert!(o.probe_every > 1);
    }
}
