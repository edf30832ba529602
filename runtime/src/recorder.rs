//! The flight recorder: every cycle's sensors, observation, action, targets, timings and
//! flags, written by a separate thread.
//!
//! The control thread serialises each cycle with postcard into a fixed-size slot
//! ([`SLOT_SIZE`] bytes: a u16 length and the postcard bytes, zero-padded) and pushes it
//! into a preallocated wait-free SPSC ring (`rtrb`); it never blocks and never
//! allocates. When the ring is full the record is dropped and counted.
//!
//! File layout (version 4; the framing is version 2's; version 3's records gained
//! per-device status, version 4's the simulator's truth):
//!
//! ```text
//! "MARTALOG" | u32 LE version | u32 LE header length | u32 LE CRC-32 of the header | JSON header
//! block*:     "BLK2" | u32 LE payload length | u32 LE record count
//!                    | u32 LE CRC-32 of (payload length, record count, payload) | payload
//! payload:    (u16 LE record length | postcard Record)*
//! ```
//!
//! The writer writes a whole block with one `write_all` (every [`BLOCK_RECORDS`]
//! records or [`BLOCK_INTERVAL`]), so after a crash or SIGKILL the file reads back up to
//! its last complete block.
//!
//! [`read_log`] survives corruption: the header is checksummed (a flipped bit is a
//! refusal, never a renamed joint); a block that fails its checks is skipped and reading
//! resynchronises at the next block magic whose block passes its CRC; inside a valid
//! block each record is validated on its own (its length, an exact postcard decode) and
//! a bad one is skipped and counted. [`Log`] reports what was intact and what was not.
//!
//! Each record keeps every device's status that cycle ([`DeviceRecord`]: stale, hardware
//! error bits, communication errors so far) for the devices the header names
//! ([`LogHeader::devices`]: each servo with its bus and ID, the IMU, the foot boards), so
//! a guard fault can be explained from the log alone ([`events`]).
//!
//! A record of a simulated run carries the simulator's truth of its read
//! ([`Record::sim_truth`]: the world poses of the root link and of the ball, which no
//! sensor of the robot measures), marked as such; on the robot it is `None`.
//!
//! Version 3 files still read: a version 3 record is a version 4 record without its last
//! field, the simulator's truth, and postcard writes that `None` as the one byte 0, so each
//! is decoded with a 0 appended (its truth `None`). Older files are refused with a message
//! saying why: version 1 (no header CRC, blocks without a record count) and version 2
//! (records without per-device status). Read them with the marta that wrote them.

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use marta_config::config::{RobotConfig, Side};
use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};
use serde::{Deserialize, Serialize};

use crate::boundary::{DeviceStatus, SensorFrame, SimTruth};
use crate::contract::{ACTION_SIZE, OBS_SIZE};

/// File magic.
pub const MAGIC: &[u8; 8] = b"MARTALOG";
/// Format version (2: checksummed header, blocks carry their record count; 3: per-device
/// status in every record, the devices named in the header; 4: the simulator's truth in
/// every record). [`read_log`] reads versions 3 and 4.
pub const VERSION: u32 = 4;
/// The oldest version [`read_log`] reads (its records lack [`Record::sim_truth`]).
pub const OLDEST_READ: u32 = 3;
/// Block magic (the block framing is unchanged since version 2).
pub const BLOCK_MAGIC: &[u8; 4] = b"BLK2";
/// Bytes before a block's payload: magic, payload length, record count, CRC-32.
pub const BLOCK_HEADER: usize = 16;
/// Bytes before the JSON header: magic, version, header length, header CRC-32.
pub const FILE_HEADER: usize = 20;
/// Largest JSON header read back, bytes (25 joint names and a command line).
pub const MAX_HEADER_BYTES: usize = 1 << 20;
/// Records per block at most.
pub const BLOCK_RECORDS: usize = 50;
/// A partial block is written after this long.
pub const BLOCK_INTERVAL: Duration = Duration::from_millis(200);
/// Fixed slot per record: a [`Record`] is 5 x 25 + 25 + 103 + 10 + 14 + 6 = 283 f32/u32
/// fields (1132 bytes as postcard f32) plus three varints (<= 10 bytes each), plus
/// [`DEVICES`] device statuses of at most 7 bytes (bool, u8, u32 varint <= 5), plus the
/// simulator's truth of at most 2 option tags + 18 f32 = 74 bytes = at most
/// 1162 + 196 + 74 = 1432 bytes; 2 bytes of length; rounded up to 1472.
pub const SLOT_SIZE: usize = 1472;
/// Ring capacity, records (10 s at 100 Hz).
pub const RING_CAPACITY: usize = 1024;

/// Phases of a cycle, in order (the timings of a record).
pub const PHASES: [&str; 6] = ["read", "observe", "infer", "guard", "write", "record"];

/// Devices whose status a record keeps: the servos in the joint order, then the IMU, the
/// left and the right foot board.
pub const DEVICES: usize = JOINT_COUNT + 3;
/// Index of the IMU in [`Record::devices`].
pub const IMU_DEVICE: usize = JOINT_COUNT;
/// Index of the left foot board in [`Record::devices`] (the right one follows).
pub const FOOT_DEVICE: usize = JOINT_COUNT + 1;

/// One device's status in one cycle ([`DeviceStatus`] as logged).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceRecord {
    /// Not refreshed this cycle (no reply, corrupt reply, not read, too old).
    pub stale: bool,
    /// Hardware error bits as the device reported them (0 = none; per protocol).
    pub hw_error: u8,
    /// Communication errors with the device since the robot was opened.
    pub comm_errors: u32,
}

impl From<DeviceStatus> for DeviceRecord {
    fn from(s: DeviceStatus) -> Self {
        DeviceRecord {
            stale: s.stale,
            hw_error: s.hw_error,
            comm_errors: s.comm_errors,
        }
    }
}

impl DeviceRecord {
    /// Fresh and without hardware error.
    pub fn ok(&self) -> bool {
        !self.stale && self.hw_error == 0
    }
}

/// One cycle, as logged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Cycle number (0 = first cycle of the run, ramp included).
    pub cycle: u64,
    /// Robot clock at the read, ns.
    pub t_ns: u64,
    /// Cycle start lateness against its deadline (wall clock), ns.
    pub lateness_ns: u64,
    /// Guard/loop flags ([`crate::safety::flags`]).
    pub flags: u32,
    /// Per-phase compute time, ns ([`PHASES`]).
    pub timings_ns: [u32; 6],
    /// Motion phase in [0, 1).
    pub phase: f32,
    /// Measured joint positions, rad.
    pub position_rad: [f32; JOINT_COUNT],
    /// Measured joint velocities, rad/s.
    pub velocity_rad_s: [f32; JOINT_COUNT],
    /// Measured loads, N m.
    pub load_nm: [f32; JOINT_COUNT],
    /// Targets written, rad.
    pub target_rad: [f32; JOINT_COUNT],
    /// Policy action.
    #[serde(with = "serde_arrays")]
    pub action: [f32; ACTION_SIZE],
    /// Actor observation.
    #[serde(with = "serde_arrays")]
    pub obs: [f32; OBS_SIZE],
    /// IMU specific force, rate, orientation (w, x, y, z).
    pub imu: [f32; 10],
    /// Pad forces, left then right, N.
    pub feet_n: [f32; 2 * FOOT_SENSOR_COUNT],
    /// Every device's status ([`DEVICES`]: servos in the joint order, IMU, left and
    /// right foot board).
    pub devices: [DeviceRecord; DEVICES],
    /// SIMULATOR TRUTH, not a measurement: the world poses of the root link and the ball
    /// at the cycle's read, in a simulated run; `None` on the robot (and in version 3
    /// logs). The last field: a version 3 record is this record without it.
    pub sim_truth: Option<SimTruth>,
}

impl Record {
    /// A record of what `frame` measured (time, joints, IMU, pads, device status); the
    /// cycle's own fields (cycle, flags, timings, phase, targets, action, observation)
    /// are left at zero for the caller to set.
    pub fn of_frame(frame: &SensorFrame) -> Record {
        let mut imu = [0.0; 10];
        imu[..3].copy_from_slice(&frame.imu.specific_force_m_s2);
        imu[3..6].copy_from_slice(&frame.imu.angular_rate_rad_s);
        imu[6..].copy_from_slice(&frame.imu.orientation_wxyz);
        let mut feet_n = [0.0; 2 * FOOT_SENSOR_COUNT];
        feet_n[..FOOT_SENSOR_COUNT].copy_from_slice(&frame.feet[0].force_n);
        feet_n[FOOT_SENSOR_COUNT..].copy_from_slice(&frame.feet[1].force_n);
        let mut devices = [DeviceRecord::default(); DEVICES];
        for (d, s) in devices.iter_mut().zip(&frame.joints.status) {
            *d = (*s).into();
        }
        devices[IMU_DEVICE] = frame.imu.status.into();
        devices[FOOT_DEVICE] = frame.feet[0].status.into();
        devices[FOOT_DEVICE + 1] = frame.feet[1].status.into();
        Record {
            t_ns: frame.timestamp_ns,
            position_rad: frame.joints.position_rad,
            velocity_rad_s: frame.joints.velocity_rad_s,
            load_nm: frame.joints.load_nm,
            imu,
            feet_n,
            devices,
            ..Record::default()
        }
    }
}

/// serde for arrays longer than 32 (postcard writes them as tuples: no length prefix).
mod serde_arrays {
    use serde::de::{Deserializer, Error, SeqAccess, Visitor};
    use serde::ser::{SerializeTuple, Serializer};

    pub fn serialize<S: Serializer, const N: usize>(a: &[f32; N], s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for v in a {
            t.serialize_element(v)?;
        }
        t.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f32; N], D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> Visitor<'de> for V<N> {
            type Value = [f32; N];
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "{N} floats")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[f32; N], A::Error> {
                let mut out = [0.0; N];
                for (i, v) in out.iter_mut().enumerate() {
                    *v = seq.next_element()?.ok_or_else(|| A::Error::invalid_length(i, &self))?;
                }
                Ok(out)
            }
        }
        d.deserialize_tuple(N, V::<N>)
    }
}

impl Default for Record {
    fn default() -> Self {
        Record {
            cycle: 0,
            t_ns: 0,
            lateness_ns: 0,
            flags: 0,
            timings_ns: [0; 6],
            phase: 0.0,
            position_rad: [0.0; JOINT_COUNT],
            velocity_rad_s: [0.0; JOINT_COUNT],
            load_nm: [0.0; JOINT_COUNT],
            target_rad: [0.0; JOINT_COUNT],
            action: [0.0; ACTION_SIZE],
            obs: [0.0; OBS_SIZE],
            imu: [0.0; 10],
            feet_n: [0.0; 2 * FOOT_SENSOR_COUNT],
            devices: [DeviceRecord::default(); DEVICES],
            sim_truth: None,
        }
    }
}

/// The log's JSON header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogHeader {
    /// Joint names in the joint order.
    pub joints: Vec<String>,
    /// Control period, s.
    pub period_s: f64,
    /// Observation layout string.
    pub obs_layout: String,
    /// What ran (policy path, robot).
    pub source: String,
    /// The devices of [`Record::devices`], in that order ([`DEVICES`]).
    pub devices: Vec<DeviceName>,
}

/// A device whose status the records keep, as the header names it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceName {
    /// A servo's joint, or `imu`, `left_foot`, `right_foot`.
    pub name: String,
    /// A servo's bus name, or a sensor board's port.
    pub bus: String,
    /// A servo's ID on its bus; none for the sensor boards.
    pub id: Option<u8>,
}

impl std::fmt::Display for DeviceName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.id {
            Some(id) => write!(f, "servo {id} ({}) on bus {}", self.name, self.bus),
            None => write!(f, "{} on {}", self.name, self.bus),
        }
    }
}

impl LogHeader {
    /// The header of a log of `cfg`'s robot at `period_s`: its joints, the contract's
    /// observation layout, and its devices (each servo with bus and ID, the IMU and the
    /// foot boards with their ports).
    pub fn new(cfg: &RobotConfig, period_s: f64, source: String) -> LogHeader {
        let mut devices: Vec<DeviceName> = cfg
            .joints
            .iter()
            .map(|j| DeviceName {
                name: j.name.clone(),
                bus: cfg.buses[j.bus].name.clone(),
                id: Some(j.id),
            })
            .collect();
        devices.push(DeviceName {
            name: "imu".into(),
            bus: cfg.imu.port.clone(),
            id: None,
        });
        for side in [Side::Left, Side::Right] {
            let f = cfg.feet.iter().find(|f| f.side == side).unwrap_or(&cfg.feet[0]);
            devices.push(DeviceName {
                name: if side == Side::Left { "left_foot" } else { "right_foot" }.into(),
                bus: f.port.clone(),
                id: None,
            });
        }
        LogHeader {
            joints: cfg.joints.iter().map(|j| j.name.clone()).collect(),
            period_s,
            obs_layout: crate::contract::obs_layout_string(),
            source,
            devices,
        }
    }

    /// What a header must be: one name per joint of the records ([`JOINT_COUNT`]), each
    /// non-empty and unique, and a finite control period in (0, 1] s.
    pub fn validate(&self) -> Result<(), String> {
        if self.joints.len() != JOINT_COUNT {
            return Err(format!(
                "the header lists {} joints, the records carry {JOINT_COUNT}",
                self.joints.len()
            ));
        }
        for (i, j) in self.joints.iter().enumerate() {
            if j.trim().is_empty() {
                return Err(format!("joint {i} has an empty name"));
            }
            if let Some(k) = self.joints[..i].iter().position(|o| o == j) {
                return Err(format!("joint {i} \"{j}\" has the name of joint {k}"));
            }
        }
        if !(self.period_s > 0.0 && self.period_s <= 1.0) {
            return Err(format!("control period {} s is outside (0, 1]", self.period_s));
        }
        if self.devices.len() != DEVICES {
            return Err(format!(
                "the header names {} devices, the records carry {DEVICES} (servos, IMU, two foot boards)",
                self.devices.len()
            ));
        }
        if let Some(i) = self.devices.iter().position(|d| d.name.trim().is_empty()) {
            return Err(format!("device {i} has an empty name"));
        }
        Ok(())
    }
}

/// Recorder errors.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// File I/O.
    #[error("flight log {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// Not a flight log, or a broken header.
    #[error("flight log {path}: {what}")]
    Format {
        /// File.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
}

type Slot = [u8; SLOT_SIZE];

/// What the writer thread hands each record to, besides the file (a live view).
pub type Tap = Box<dyn FnMut(&Record) + Send>;

/// The control thread's end of the recorder.
pub struct Recorder {
    producer: rtrb::Producer<Slot>,
    dropped: u64,
    stop: Arc<AtomicBool>,
    written: Arc<AtomicU64>,
    writer: Option<JoinHandle<Result<(), RecorderError>>>,
    path: PathBuf,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.path)
            .field("dropped", &self.dropped)
            .finish_non_exhaustive()
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> RecorderError + '_ {
    move |source| RecorderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Recorder {
    /// Create the file, write the header, start the writer thread.
    pub fn create(path: impl AsRef<Path>, header: &LogHeader) -> Result<Recorder, RecorderError> {
        Recorder::start(Some(path.as_ref()), header, None)
    }

    /// Start the writer thread, writing to `path` (if any) and handing every record to
    /// `tap` (if any) on that thread, never on the caller's: a live view subscribes here
    /// without adding work, blocking or allocation to the real-time cycle.
    /// Without a file, [`Recorder::path`] is empty and [`Recorder::written`] counts the
    /// records handed to the tap.
    pub fn start(
        file_path: Option<&Path>,
        header: &LogHeader,
        mut tap: Option<Tap>,
    ) -> Result<Recorder, RecorderError> {
        let path = file_path.map(Path::to_path_buf).unwrap_or_default();
        header.validate().map_err(|what| RecorderError::Format {
            path: path.clone(),
            what,
        })?;
        let mut file = match file_path {
            Some(p) => Some(File::create(p).map_err(io(p))?),
            None => None,
        };
        let json = serde_json::to_vec(header).expect("header serialises");
        let mut head = Vec::with_capacity(FILE_HEADER + json.len());
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&VERSION.to_le_bytes());
        head.extend_from_slice(&(json.len() as u32).to_le_bytes());
        head.extend_from_slice(&crc32fast::hash(&json).to_le_bytes());
        head.extend_from_slice(&json);
        if let Some(f) = file.as_mut() {
            f.write_all(&head).map_err(io(&path))?;
        }
        let (producer, mut consumer) = rtrb::RingBuffer::<Slot>::new(RING_CAPACITY);
        let stop = Arc::new(AtomicBool::new(false));
        let written = Arc::new(AtomicU64::new(0));
        let (stop2, written2, path2) = (stop.clone(), written.clone(), path.clone());
        let writer = std::thread::Builder::new()
            .name("flight-recorder".into())
            .spawn(move || {
                let mut block: Vec<u8> = Vec::with_capacity(BLOCK_HEADER + BLOCK_RECORDS * SLOT_SIZE);
                let mut n = 0usize;
                let mut since = Instant::now();
                loop {
                    let finishing = stop2.load(Ordering::Acquire);
                    let mut got = false;
                    while let Ok(slot) = consumer.pop() {
                        got = true;
                        if n == 0 {
                            block.clear();
                            block.extend_from_slice(&[0u8; BLOCK_HEADER]);
                        }
                        let len = u16::from_le_bytes([slot[0], slot[1]]) as usize;
                        block.extend_from_slice(&slot[..2 + len]);
                        if let Some(tap) = tap.as_mut() {
                            // Our own encoding: it decodes unless the slot was corrupted in memory.
                            if let Ok(r) = postcard::from_bytes::<Record>(&slot[2..2 + len]) {
                                tap(&r);
                            }
                        }
                        n += 1;
                        if n == BLOCK_RECORDS {
                            flush_block(file.as_mut(), &mut block, n, &path2)?;
                            written2.fetch_add(n as u64, Ordering::Release);
                            n = 0;
                            since = Instant::now();
                        }
                    }
                    if n > 0 && (finishing || since.elapsed() >= BLOCK_INTERVAL) {
                        flush_block(file.as_mut(), &mut block, n, &path2)?;
                        written2.fetch_add(n as u64, Ordering::Release);
                        n = 0;
                        since = Instant::now();
                    }
                    if finishing && consumer.is_empty() {
                        if let Some(f) = &file {
                            f.sync_data().map_err(io(&path2))?;
                        }
                        return Ok(());
                    }
                    if !got {
                        std::thread::sleep(Duration::from_millis(2));
                    }
                }
            })
            .map_err(io(&path))?;
        Ok(Recorder {
            producer,
            dropped: 0,
            stop,
            written,
            writer: Some(writer),
            path,
        })
    }

    /// Hand one record to the writer. Never blocks, never allocates; a full ring drops
    /// the record (counted in [`Recorder::dropped`]).
    pub fn record(&mut self, r: &Record) {
        if self.producer.is_full() {
            self.dropped += 1;
            return;
        }
        let mut buf: Slot = [0u8; SLOT_SIZE];
        match postcard::to_slice(r, &mut buf[2..]) {
            Ok(used) => {
                let len = used.len() as u16;
                buf[..2].copy_from_slice(&len.to_le_bytes());
                if self.producer.push(buf).is_err() {
                    self.dropped += 1;
                }
            }
            Err(_) => self.dropped += 1,
        }
    }

    /// Records dropped because the ring was full.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Records written to the file so far.
    pub fn written(&self) -> u64 {
        self.written.load(Ordering::Acquire)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flush everything queued, close the file, and wait for the writer.
    pub fn finish(mut self) -> Result<u64, RecorderError> {
        self.close()
    }

    fn close(&mut self) -> Result<u64, RecorderError> {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.writer.take() {
            match h.join() {
                Ok(r) => r?,
                Err(_) => {
                    return Err(RecorderError::Format {
                        path: self.path.clone(),
                        what: "writer thread panicked".into(),
                    })
                }
            }
        }
        Ok(self.written())
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let _ = self.close();
    }
}

fn block_crc(len_and_count: &[u8], payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(len_and_count);
    h.update(payload);
    h.finalize()
}

fn flush_block(file: Option<&mut File>, block: &mut [u8], records: usize, path: &Path) -> Result<(), RecorderError> {
    let payload_len = (block.len() - BLOCK_HEADER) as u32;
    block[..4].copy_from_slice(BLOCK_MAGIC);
    block[4..8].copy_from_slice(&payload_len.to_le_bytes());
    block[8..12].copy_from_slice(&(records as u32).to_le_bytes());
    let crc = block_crc(&block[4..12], &block[BLOCK_HEADER..]);
    block[12..16].copy_from_slice(&crc.to_le_bytes());
    match file {
        Some(f) => f.write_all(block).map_err(io(path)),
        None => Ok(()),
    }
}

/// A log read back.
#[derive(Debug, Clone)]
pub struct Log {
    /// The header.
    pub header: LogHeader,
    /// Every intact record, in file order.
    pub records: Vec<Record>,
    /// Why reading stopped before the end of the file, if it did (a crash mid-block).
    pub truncated: Option<String>,
    /// Records skipped inside blocks that pass their CRC (a record that does not decode,
    /// or a record count the payload does not hold).
    pub skipped_records: u64,
    /// Corrupt stretches skipped over, one line each (where, why, where reading resumed).
    pub corrupt: Vec<String>,
}

impl Log {
    /// One line: intact records, skipped records and corrupt stretches; `None` for a
    /// clean, complete log.
    pub fn damage(&self) -> Option<String> {
        if self.skipped_records == 0 && self.corrupt.is_empty() && self.truncated.is_none() {
            return None;
        }
        let mut parts = vec![format!(
            "{} records intact, {} bad records skipped, {} corrupt stretches skipped",
            self.records.len(),
            self.skipped_records,
            self.corrupt.len()
        )];
        parts.extend(self.corrupt.iter().cloned());
        parts.extend(self.truncated.iter().map(|t| format!("truncated: {t}")));
        Some(parts.join("; "))
    }
}

/// Why a block at some offset is not read.
enum BadBlock {
    /// The file ends inside it (a crash mid-write, if nothing valid follows).
    Short(String),
    /// It fails a check.
    Corrupt(String),
}

/// A block that passes its checks: payload range, record count, end offset.
struct Block {
    payload: std::ops::Range<usize>,
    count: usize,
    end: usize,
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn parse_block(bytes: &[u8], at: usize) -> Result<Block, BadBlock> {
    let Some(head) = bytes.get(at..at + BLOCK_HEADER) else {
        return Err(BadBlock::Short(format!("incomplete block header at byte {at}")));
    };
    if &head[..4] != BLOCK_MAGIC {
        return Err(BadBlock::Corrupt(format!("no block magic at byte {at}")));
    }
    let (len, count, crc) = (u32_at(head, 4) as usize, u32_at(head, 8) as usize, u32_at(head, 12));
    if len > BLOCK_RECORDS * SLOT_SIZE || count > BLOCK_RECORDS {
        return Err(BadBlock::Corrupt(format!(
            "block at byte {at} claims {len} bytes and {count} records (at most {} and {BLOCK_RECORDS})",
            BLOCK_RECORDS * SLOT_SIZE
        )));
    }
    let payload = at + BLOCK_HEADER..at + BLOCK_HEADER + len;
    let Some(data) = bytes.get(payload.clone()) else {
        return Err(BadBlock::Short(format!(
            "block at byte {at} cut short ({} of {len} bytes)",
            bytes.len() - at - BLOCK_HEADER
        )));
    };
    if block_crc(&head[4..12], data) != crc {
        return Err(BadBlock::Corrupt(format!("block at byte {at} fails its CRC")));
    }
    Ok(Block {
        end: payload.end,
        payload,
        count,
    })
}

/// The next offset at or after `from` where a block passes its checks.
fn next_valid_block(bytes: &[u8], from: usize) -> Option<usize> {
    let mut at = from;
    while at + BLOCK_HEADER <= bytes.len() {
        let k = bytes[at..].windows(4).position(|w| w == BLOCK_MAGIC)?;
        at += k;
        if parse_block(bytes, at).is_ok() {
            return Some(at);
        }
        at += 1;
    }
    None
}

/// Decode one block's records; a record that fails (its length runs past the payload,
/// or it is not exactly one postcard [`Record`]) is skipped and counted. Returns the
/// records skipped, including those the block's count promises that its framing does not
/// reach.
fn read_records(payload: &[u8], count: usize, version: u32, out: &mut Vec<Record>) -> u64 {
    let (mut p, mut seen, mut skipped) = (0usize, 0u64, 0u64);
    // A version 3 record, with the `None` of the truth it lacks appended.
    let mut v3 = [0u8; SLOT_SIZE + 1];
    while let Some(l) = payload.get(p..p + 2) {
        let n = u16::from_le_bytes([l[0], l[1]]) as usize;
        // A length that runs past the payload leaves the rest of it unframed.
        let Some(rec) = payload.get(p + 2..p + 2 + n) else {
            break;
        };
        seen += 1;
        let rec = match (version, v3.get_mut(..n + 1)) {
            (VERSION, _) => rec,
            (_, Some(buf)) => {
                buf[..n].copy_from_slice(rec);
                buf[n] = 0;
                &buf[..]
            }
            // Longer than any record of the version: not one.
            (_, None) => {
                skipped += 1;
                p += 2 + n;
                continue;
            }
        };
        match postcard::take_from_bytes::<Record>(rec) {
            Ok((r, [])) => out.push(r),
            _ => skipped += 1,
        }
        p += 2 + n;
    }
    skipped + (count as u64).saturating_sub(seen)
}

/// Read a flight log: every intact record of every block that passes its checks,
/// resynchronising after a corrupt stretch, with what was skipped (see [`Log`]).
pub fn read_log(path: impl AsRef<Path>) -> Result<Log, RecorderError> {
    let path = path.as_ref();
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io(path))?;
    parse_log(&bytes, path)
}

/// [`read_log`] of bytes in memory; `path` names them in errors.
pub fn parse_log(bytes: &[u8], path: &Path) -> Result<Log, RecorderError> {
    let fmt = |what: String| RecorderError::Format {
        path: path.to_path_buf(),
        what,
    };
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(fmt("not a Marta flight log (bad magic)".into()));
    }
    let version = u32_at(bytes, 8);
    if version == 1 {
        return Err(fmt(format!(
            "format version 1 (no header checksum, blocks without a record count); this marta reads versions {OLDEST_READ} to {VERSION}: read it with the marta that wrote it"
        )));
    }
    if version == 2 {
        return Err(fmt(format!(
            "format version 2 (records without per-device status); this marta reads versions {OLDEST_READ} to {VERSION}: read it with the marta that wrote it"
        )));
    }
    if !(OLDEST_READ..=VERSION).contains(&version) {
        return Err(fmt(format!(
            "format version {version}, this reader knows versions {OLDEST_READ} to {VERSION}"
        )));
    }
    if bytes.len() < FILE_HEADER {
        return Err(fmt("header cut short".into()));
    }
    let hlen = u32_at(bytes, 12) as usize;
    if hlen > MAX_HEADER_BYTES {
        return Err(fmt(format!(
            "header length {hlen} bytes is more than {MAX_HEADER_BYTES} (a corrupt header)"
        )));
    }
    let json = bytes
        .get(FILE_HEADER..FILE_HEADER + hlen)
        .ok_or_else(|| fmt("header cut short".into()))?;
    if crc32fast::hash(json) != u32_at(bytes, 16) {
        return Err(fmt(
            "the header fails its CRC (a corrupt header: joint names and period cannot be trusted)".into(),
        ));
    }
    let header: LogHeader = serde_json::from_slice(json).map_err(|e| fmt(format!("header: {e}")))?;
    header.validate().map_err(|e| fmt(format!("header: {e}")))?;
    let mut log = Log {
        header,
        records: Vec::new(),
        truncated: None,
        skipped_records: 0,
        corrupt: Vec::new(),
    };
    let mut at = FILE_HEADER + hlen;
    while at < bytes.len() {
        match parse_block(bytes, at) {
            Ok(b) => {
                log.skipped_records += read_records(&bytes[b.payload], b.count, version, &mut log.records);
                at = b.end;
            }
            Err(bad) => match (next_valid_block(bytes, at + 1), bad) {
                (Some(next), BadBlock::Short(why) | BadBlock::Corrupt(why)) => {
                    log.corrupt.push(format!(
                        "{why}: skipped {} bytes to the next valid block at byte {next}",
                        next - at
                    ));
                    at = next;
                }
                (None, BadBlock::Short(why)) => {
                    log.truncated = Some(why);
                    break;
                }
                (None, BadBlock::Corrupt(why)) => {
                    log.corrupt
                        .push(format!("{why}: no valid block in the last {} bytes", bytes.len() - at));
                    break;
                }
            },
        }
    }
    Ok(log)
}

/// What one device's status changed to at one cycle, or a fault cycle's unhealthy
/// devices: the lines of [`events`].
fn device_state(d: &DeviceRecord) -> String {
    let mut parts = Vec::new();
    if d.stale {
        parts.push("stale".to_string());
    }
    if d.hw_error != 0 {
        parts.push(format!("hardware error {:#04x}", d.hw_error));
    }
    if parts.is_empty() {
        parts.push("ok".into());
    }
    parts.push(format!("{} comm errors", d.comm_errors));
    parts.join(", ")
}

/// The log's device history, one line per change: each cycle where a device became stale
/// or fresh, raised or cleared hardware error bits, or counted new communication errors,
/// and every cycle with [`crate::safety::flags::FAULT`] set, with each device that was not
/// ok then. So a guard fault reads as "cycle 412 (4.120 s): FAULT; servo 13 (LeftPelvisPitch)
/// on bus left_leg: stale, 5 comm errors". The first record's unhealthy devices are listed
/// as changes from "ok".
pub fn events(log: &Log) -> Vec<String> {
    let mut out = Vec::new();
    let t0 = log.records.first().map_or(0, |r| r.t_ns);
    let mut prev = [DeviceRecord::default(); DEVICES];
    for r in &log.records {
        let at = format!(
            "cycle {} ({:.3} s)",
            r.cycle,
            (r.t_ns as i128 - t0 as i128) as f64 * 1e-9
        );
        for (i, (d, p)) in r.devices.iter().zip(&prev).enumerate() {
            if d.stale != p.stale || d.hw_error != p.hw_error || d.comm_errors > p.comm_errors {
                out.push(format!("{at}: {}: {}", log.header.devices[i], device_state(d)));
            }
        }
        if r.flags & crate::safety::flags::FAULT != 0 {
            let bad: Vec<String> = r
                .devices
                .iter()
                .enumerate()
                .filter(|(_, d)| !d.ok())
                .map(|(i, d)| format!("{}: {}", log.header.devices[i], device_state(d)))
                .collect();
            out.push(if bad.is_empty() {
                format!(
                    "{at}: FAULT; every device fresh and without hardware error (a guard limit: tilt, target, timing)"
                )
            } else {
                format!("{at}: FAULT; {}", bad.join("; "))
            });
        }
        prev = r.devices;
    }
    out
}

/// Per device, the cycles it was stale and the cycles it reported hardware error bits,
/// and its communication errors at the end; only devices with any of them.
pub fn device_summary(log: &Log) -> Vec<String> {
    let mut out = Vec::new();
    for (i, name) in log.header.devices.iter().enumerate() {
        let stale = log.records.iter().filter(|r| r.devices[i].stale).count();
        let hw = log.records.iter().filter(|r| r.devices[i].hw_error != 0).count();
        let comm = log.records.last().map_or(0, |r| r.devices[i].comm_errors);
        if stale + hw > 0 || comm > 0 {
            out.push(format!(
                "{name}: stale {stale} cycles, hardware error {hw} cycles, {comm} comm errors"
            ));
        }
    }
    out
}

/// One joint's largest action difference in a [`replay`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JointDiff {
    /// Largest |replayed - logged| action over the compared cycles (infinite where one
    /// side is NaN and the other not).
    pub max_abs_diff: f64,
    /// The cycle it occurred at (none when no cycle was compared).
    pub cycle: Option<u64>,
}

/// What a [`replay`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Replay {
    /// Records whose observation went through the policy (the kick's cycles and the
    /// settle's after it: [`crate::safety::flags::KICK`], [`crate::safety::flags::SETTLE`]).
    pub compared: usize,
    /// Records of other phases (ramp, recover, stand, hold: no policy ran).
    pub skipped: usize,
    /// Per action component (joint order), the largest difference.
    pub per_joint: Vec<JointDiff>,
    /// The largest difference over every joint and cycle.
    pub max_abs_diff: f64,
    /// The joint (index) and cycle of [`Replay::max_abs_diff`].
    pub worst: Option<(usize, u64)>,
}

/// |a - b|, 0 for two NaNs (the same non-answer), infinite for one.
fn action_diff(a: f32, b: f32) -> f64 {
    match (a.is_nan(), b.is_nan()) {
        (true, true) => 0.0,
        (false, false) if a == b => 0.0,
        (false, false) => (f64::from(a) - f64::from(b)).abs(),
        _ => f64::INFINITY,
    }
}

/// Run every logged observation of the policy's cycles (kick and settle) through `infer` and compare its
/// action with the logged one, per joint (`infer` is the policy: the observation already
/// holds the logged previous action and phase, so a deterministic policy reproduces
/// the run's actions exactly).
pub fn replay<E>(
    log: &Log,
    mut infer: impl FnMut(&[f32; OBS_SIZE], &mut [f32; ACTION_SIZE]) -> Result<(), E>,
) -> Result<Replay, E> {
    let mut out = Replay {
        compared: 0,
        skipped: 0,
        per_joint: vec![
            JointDiff {
                max_abs_diff: 0.0,
                cycle: None,
            };
            ACTION_SIZE
        ],
        max_abs_diff: 0.0,
        worst: None,
    };
    let mut action = [0.0f32; ACTION_SIZE];
    for r in &log.records {
        if r.flags & (crate::safety::flags::KICK | crate::safety::flags::SETTLE) == 0 {
            out.skipped += 1;
            continue;
        }
        infer(&r.obs, &mut action)?;
        out.compared += 1;
        for (j, (a, b)) in action.iter().zip(&r.action).enumerate() {
            let d = action_diff(*a, *b);
            let jd = &mut out.per_joint[j];
            if jd.cycle.is_none() || d > jd.max_abs_diff {
                *jd = JointDiff {
                    max_abs_diff: d,
                    cycle: Some(r.cycle),
                };
            }
            if out.worst.is_none() || d > out.max_abs_diff {
                out.max_abs_diff = d;
                out.worst = Some((j, r.cycle));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> LogHeader {
        LogHeader {
            joints: (0..JOINT_COUNT).map(|j| format!("joint{j}")).collect(),
            period_s: 0.01,
            obs_layout: "x:1".into(),
            source: "test".into(),
            devices: (0..DEVICES)
                .map(|i| DeviceName {
                    name: format!("dev{i}"),
                    bus: "bus".into(),
                    id: (i < JOINT_COUNT).then_some(i as u8 + 1),
                })
                .collect(),
        }
    }

    /// A log of `n` records (cycle k, obs[102] = k), its bytes, and where each block starts.
    fn written(n: u64) -> (tempfile::TempDir, PathBuf, Vec<u8>, Vec<usize>) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.bin");
        let mut rec = Recorder::create(&path, &header()).unwrap();
        for k in 0..n {
            let mut r = Record {
                cycle: k,
                ..Record::default()
            };
            r.obs[102] = k as f32;
            rec.record(&r);
        }
        assert_eq!(rec.finish().unwrap(), n);
        let bytes = std::fs::read(&path).unwrap();
        let mut starts = Vec::new();
        let mut at = FILE_HEADER + serde_json::to_vec(&header()).unwrap().len();
        while at < bytes.len() {
            starts.push(at);
            at = parse_block(&bytes, at).ok().expect("a clean log").end;
        }
        (dir, path, bytes, starts)
    }

    /// The tap sees every record, in order, on the writer thread; with a file the file has
    /// them too, and without one nothing is written anywhere.
    #[test]
    fn the_tap_sees_every_record_with_or_without_a_file() {
        for with_file in [true, false] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("log.bin");
            let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
            let seen2 = seen.clone();
            let caller = std::thread::current().id();
            let tap: Tap = Box::new(move |r: &Record| {
                assert_ne!(std::thread::current().id(), caller, "the tap runs on the writer thread");
                seen2.lock().unwrap().push(r.cycle);
            });
            let mut rec = Recorder::start(with_file.then_some(path.as_path()), &header(), Some(tap)).unwrap();
            for k in 0..250 {
                rec.record(&Record {
                    cycle: k,
                    ..Record::default()
                });
            }
            assert_eq!(rec.finish().unwrap(), 250);
            assert_eq!(*seen.lock().unwrap(), (0..250).collect::<Vec<u64>>());
            assert_eq!(path.exists(), with_file);
            if with_file {
                assert_eq!(read_log(&path).unwrap().records.len(), 250);
            }
        }
    }

    #[test]
    fn a_record_fits_its_slot() {
        let mut r = Record {
            cycle: u64::MAX,
            t_ns: u64::MAX,
            lateness_ns: u64::MAX,
            flags: u32::MAX,
            ..Record::default()
        };
        r.timings_ns = [u32::MAX; 6];
        r.devices = [DeviceRecord {
            stale: true,
            hw_error: u8::MAX,
            comm_errors: u32::MAX,
        }; DEVICES];
        r.sim_truth = Some(SimTruth {
            root: [f32::MAX; 7],
            ball: Some([f32::MAX; 7]),
            ball_velocity_m_s: [f32::MAX; 3],
            ball_radius_m: f32::MAX,
        });
        let mut buf = [0u8; SLOT_SIZE];
        let used = postcard::to_slice(&r, &mut buf[2..]).unwrap().len();
        assert!(used + 2 <= SLOT_SIZE, "{used}");
    }

    #[test]
    fn round_trip_and_truncation() {
        let (_dir, path, bytes, _) = written(120);
        let log = read_log(&path).unwrap();
        assert_eq!(log.header, header());
        assert_eq!(log.records.len(), 120);
        assert!(log.truncated.is_none() && log.damage().is_none());
        assert_eq!(log.records[77].cycle, 77);
        assert_eq!(log.records[77].obs[102], 77.0);
        // Cut the file inside the last block: the complete blocks still read.
        let log = parse_log(&bytes[..bytes.len() - 10], &path).unwrap();
        assert_eq!(log.records.len(), 100);
        assert!(log.truncated.unwrap().contains("cut short"));
        assert!(log.corrupt.is_empty());
        assert!(parse_log(b"nonsense", &path).is_err());
    }

    #[test]
    fn a_flipped_bit_in_a_block_loses_that_block_only() {
        let (_dir, path, bytes, starts) = written(200);
        assert_eq!(starts.len(), 4);
        let first = starts[0];
        let mut cases = 0;
        // Every 211th byte from the first block on (headers, payloads, CRCs), bit k % 8.
        for (k, pos) in (first..bytes.len()).step_by(211).enumerate() {
            let mut bad = bytes.clone();
            bad[pos] ^= 1 << (k % 8);
            let log = parse_log(&bad, &path).unwrap();
            let hit = starts.iter().rposition(|&s| s <= pos).unwrap();
            let kept: Vec<u64> = log.records.iter().map(|r| r.cycle).collect();
            let expected: Vec<u64> = (0..200).filter(|c| c / 50 != hit as u64).collect();
            assert_eq!(kept, expected, "bit {} of byte {pos} (block {hit})", k % 8);
            // One stretch skipped (or, for a longer length in the last block, a cut end).
            assert_eq!(
                log.corrupt.len() + usize::from(log.truncated.is_some()),
                1,
                "byte {pos}: {:?}",
                log.damage()
            );
            assert!(log.damage().unwrap().contains("150 records intact"));
            cases += 1;
        }
        assert!(cases > 900, "{cases}");
    }

    #[test]
    fn a_flipped_bit_in_the_header_is_refused_not_read_as_another_joint() {
        let (_dir, path, bytes, starts) = written(60);
        for pos in 8..starts[0] {
            for bit in 0..8 {
                let mut bad = bytes.clone();
                bad[pos] ^= 1 << bit;
                assert!(
                    parse_log(&bad, &path).is_err(),
                    "bit {bit} of header byte {pos} read back"
                );
            }
        }
        let mut bad = bytes.clone();
        let at = bytes.windows(7).position(|w| w == b"joint12").unwrap();
        bad[at + 6] ^= 1; // "joint13": a second joint of that name
        let e = parse_log(&bad, &path).unwrap_err().to_string();
        assert!(e.contains("fails its CRC"), "{e}");
    }

    #[test]
    fn a_bad_record_in_a_valid_block_is_skipped_and_counted() {
        let (_dir, path, mut bytes, starts) = written(120);
        // Record 3 of block 1: its cycle becomes a varint longer than a u64's, and the
        // block's CRC is recomputed (the record is bad, the block is not).
        let b = starts[1];
        let payload = b + BLOCK_HEADER;
        let mut p = payload;
        for _ in 0..3 {
            p += 2 + u16::from_le_bytes([bytes[p], bytes[p + 1]]) as usize;
        }
        for x in &mut bytes[p + 2..p + 2 + 11] {
            *x = 0xff;
        }
        let len = u32_at(&bytes, b + 4) as usize;
        let crc = block_crc(&bytes[b + 4..b + 12], &bytes[payload..payload + len]);
        bytes[b + 12..b + 16].copy_from_slice(&crc.to_le_bytes());
        let log = parse_log(&bytes, &path).unwrap();
        assert_eq!(log.records.len(), 119);
        assert_eq!(log.skipped_records, 1);
        assert!(!log.records.iter().any(|r| r.cycle == 53));
        assert!(log
            .damage()
            .unwrap()
            .contains("119 records intact, 1 bad records skipped"));
    }

    /// A version 4 log's bytes as version 3 wrote them: every record without its last
    /// byte (the `None` of its truth), lengths and CRCs made good, the version 3.
    fn as_version_3(bytes: &[u8], first_block: usize) -> Vec<u8> {
        let mut out = bytes[..first_block].to_vec();
        out[8..12].copy_from_slice(&3u32.to_le_bytes());
        let mut at = first_block;
        while at < bytes.len() {
            let b = parse_block(bytes, at).ok().expect("a clean log");
            let mut payload = Vec::new();
            let mut p = b.payload.start;
            while p < b.payload.end {
                let n = u16::from_le_bytes([bytes[p], bytes[p + 1]]) as usize;
                assert_eq!(bytes[p + 1 + n], 0, "a record without truth ends in its None");
                payload.extend_from_slice(&((n - 1) as u16).to_le_bytes());
                payload.extend_from_slice(&bytes[p + 2..p + 1 + n]);
                p += 2 + n;
            }
            let mut head = Vec::new();
            head.extend_from_slice(BLOCK_MAGIC);
            head.extend_from_slice(&(payload.len() as u32).to_le_bytes());
            head.extend_from_slice(&(b.count as u32).to_le_bytes());
            let crc = block_crc(&head[4..12], &payload);
            head.extend_from_slice(&crc.to_le_bytes());
            out.extend_from_slice(&head);
            out.extend_from_slice(&payload);
            at = b.end;
        }
        out
    }

    /// The simulator's truth round-trips; a version 3 log (records one field shorter)
    /// still reads, every record intact, its truth `None`.
    #[test]
    fn sim_truth_round_trips_and_version_3_logs_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.bin");
        let truth = SimTruth {
            root: [0.1, -0.2, 0.55, 0.98, 0.0, 0.199, 0.0],
            ball: Some([0.25, -0.06, 0.11, 1.0, 0.0, 0.0, 0.0]),
            ball_velocity_m_s: [1.5, -0.25, 0.0],
            ball_radius_m: 0.11,
        };
        let mut rec = Recorder::create(&path, &header()).unwrap();
        for k in 0..3u64 {
            rec.record(&Record {
                cycle: k,
                sim_truth: (k != 1).then_some(truth),
                ..Record::default()
            });
        }
        rec.finish().unwrap();
        let log = read_log(&path).unwrap();
        let got: Vec<Option<SimTruth>> = log.records.iter().map(|r| r.sim_truth).collect();
        assert_eq!(got, [Some(truth), None, Some(truth)]);

        let (_dir, path, bytes, starts) = written(120);
        let v3 = as_version_3(&bytes, starts[0]);
        assert_eq!(u32_at(&v3, 8), 3);
        assert_eq!(v3.len(), bytes.len() - 120, "one byte less per record");
        let log = parse_log(&v3, &path).unwrap();
        assert!(log.damage().is_none(), "{:?}", log.damage());
        assert_eq!(log.records, read_log(&path).unwrap().records);
        assert_eq!(log.records[77].obs[102], 77.0);
        assert!(log.records.iter().all(|r| r.sim_truth.is_none()));
        // Read as version 4, the same bytes are a record short each: every one skipped.
        let mut as_v4 = v3.clone();
        as_v4[8..12].copy_from_slice(&4u32.to_le_bytes());
        let log = parse_log(&as_v4, &path).unwrap();
        assert_eq!((log.records.len(), log.skipped_records), (0, 120));
    }

    #[test]
    fn a_version_1_log_is_refused_with_a_reason() {
        let (_dir, path, mut bytes, _) = written(10);
        bytes[8..12].copy_from_slice(&1u32.to_le_bytes());
        let e = parse_log(&bytes, &path).unwrap_err().to_string();
        assert!(
            e.contains("format version 1") && e.contains("reads versions 3 to 4"),
            "{e}"
        );
        bytes[8..12].copy_from_slice(&2u32.to_le_bytes());
        let e = parse_log(&bytes, &path).unwrap_err().to_string();
        assert!(
            e.contains("format version 2 (records without per-device status)") && e.contains("reads versions 3 to 4"),
            "{e}"
        );
        bytes[8..12].copy_from_slice(&5u32.to_le_bytes());
        let e = parse_log(&bytes, &path).unwrap_err().to_string();
        assert!(e.contains("format version 5, this reader knows versions 3 to 4"), "{e}");
    }

    #[test]
    fn device_status_round_trips_and_explains_a_fault() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.bin");
        let mut h = header();
        h.devices[12] = DeviceName {
            name: "LeftPelvisPitch".into(),
            bus: "left_leg".into(),
            id: Some(13),
        };
        h.devices[IMU_DEVICE] = DeviceName {
            name: "imu".into(),
            bus: "/dev/ttyUSB3".into(),
            id: None,
        };
        let mut rec = Recorder::create(&path, &h).unwrap();
        for k in 0..6u64 {
            let mut r = Record {
                cycle: k,
                t_ns: k * 10_000_000,
                ..Record::default()
            };
            // The pelvis pitch servo stops answering at cycle 3 and the guard faults at 4.
            if k >= 3 {
                r.devices[12] = DeviceRecord {
                    stale: true,
                    hw_error: 0,
                    comm_errors: k as u32 - 2,
                };
            }
            if k == 4 {
                r.flags = crate::safety::flags::FAULT;
                r.devices[IMU_DEVICE].hw_error = 0x20;
            }
            rec.record(&r);
        }
        rec.finish().unwrap();
        let log = read_log(&path).unwrap();
        assert_eq!(log.header, h);
        assert_eq!(log.records[4].devices[12].comm_errors, 2);
        let ev = events(&log);
        assert_eq!(
            ev,
            [
                "cycle 3 (0.030 s): servo 13 (LeftPelvisPitch) on bus left_leg: stale, 1 comm errors",
                "cycle 4 (0.040 s): servo 13 (LeftPelvisPitch) on bus left_leg: stale, 2 comm errors",
                "cycle 4 (0.040 s): imu on /dev/ttyUSB3: hardware error 0x20, 0 comm errors",
                "cycle 4 (0.040 s): FAULT; servo 13 (LeftPelvisPitch) on bus left_leg: stale, 2 comm errors; imu on /dev/ttyUSB3: hardware error 0x20, 0 comm errors",
                "cycle 5 (0.050 s): servo 13 (LeftPelvisPitch) on bus left_leg: stale, 3 comm errors",
                "cycle 5 (0.050 s): imu on /dev/ttyUSB3: ok, 0 comm errors",
            ]
        );
        assert_eq!(
            device_summary(&log),
            [
                "servo 13 (LeftPelvisPitch) on bus left_leg: stale 3 cycles, hardware error 0 cycles, 3 comm errors",
                "imu on /dev/ttyUSB3: stale 0 cycles, hardware error 1 cycles, 0 comm errors",
            ]
        );
    }

    #[test]
    fn a_header_without_its_devices_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut h = header();
        h.devices.pop();
        let e = Recorder::create(dir.path().join("l"), &h).unwrap_err().to_string();
        assert!(e.contains("names 27 devices"), "{e}");
    }

    #[test]
    fn a_header_with_the_wrong_joint_count_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut h = header();
        h.joints.push("X5".into());
        let e = Recorder::create(dir.path().join("l"), &h).unwrap_err().to_string();
        assert!(e.contains("26 joints"), "{e}");
    }

    #[test]
    fn replay_finds_the_largest_difference_and_its_cycle() {
        let mut log = read_log(written(0).1).unwrap();
        // Ramp, three kick cycles, the settle (the policy at phase 0), the return.
        for k in 0..6u64 {
            let mut r = Record {
                cycle: k,
                flags: match k {
                    0 => crate::safety::flags::RAMP,
                    4 => crate::safety::flags::SETTLE,
                    5 => crate::safety::flags::RECOVER,
                    _ => crate::safety::flags::KICK,
                },
                ..Record::default()
            };
            r.obs[0] = k as f32;
            r.action = [0.5; ACTION_SIZE];
            log.records.push(r);
        }
        // The policy the run had: the logged actions back exactly.
        let same = replay(&log, |_, a| {
            *a = [0.5; ACTION_SIZE];
            Ok::<_, ()>(())
        })
        .unwrap();
        assert_eq!((same.compared, same.skipped, same.max_abs_diff), (4, 2, 0.0));
        // Another: joint 7 differs by 0.1 * cycle (largest in the settle: the return at
        // cycle 5 ran no policy), joint 3 is NaN at cycle 2.
        let other = replay(&log, |obs, a| {
            *a = [0.5; ACTION_SIZE];
            a[7] = 0.5 + 0.1 * obs[0];
            if obs[0] == 2.0 {
                a[3] = f32::NAN;
            }
            Ok::<_, ()>(())
        })
        .unwrap();
        assert!((other.per_joint[7].max_abs_diff - 0.4).abs() < 1e-6);
        assert_eq!(other.per_joint[7].cycle, Some(4));
        assert_eq!(other.per_joint[3].max_abs_diff, f64::INFINITY);
        assert_eq!(other.worst, Some((3, 2)));
        assert_eq!(other.per_joint[0].max_abs_diff, 0.0);
        // An inference error is passed on.
        assert_eq!(replay(&log, |_, _| Err("boom")).unwrap_err(), "boom");
    }
}
