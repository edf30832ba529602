//! Foot-board host driver, over the wire types of [`marta_config::foot_board`].
//!
//! ```text
//! start:  host -> board   COBS(postcard(SetRate { hz }) ++ crc) 00
//!                         COBS(postcard(SetStreaming { on: true }) ++ crc) 00
//! then:   board -> host   COBS(postcard(FootFrame) ++ crc) 00     hz times a second
//!
//!   FootFrame { seq, board_time_us, side, raw: [u16; 7] ADC counts, status }
//! ```
//!
//! A reader thread decodes the stream ([`FrameDecoder`]) and keeps the latest frame;
//! [`FootBoardReader::fill`] turns its counts into newtons with the board's
//! [`FootCalibration`] and marks it stale when it is older than the stale time.
//!
//! Health in the frame's [`DeviceStatus`]: `comm_errors` counts undecodable frames
//! (CRC, COBS, length) and frames lost by sequence number; `hw_error` carries the board's
//! [`FootStatus`] flags except `TARED` and `RESET`, which are not faults (ADC saturated,
//! overrun, sensor fault). A frame from the wrong side (swapped ports) is refused and
//! reported.
//!
//! [`DeviceStatus`]: crate::boundary::DeviceStatus

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use marta_config::config::FootBoardConfig;
use marta_config::foot_board::{
    encode_command, FootCalibration, FootCommand, FootFrame as WireFrame, FootStatus, FrameDecoder, COMMAND_WIRE_MAX,
};
use marta_config::FOOT_SENSOR_COUNT;

use super::stream::{read_some, sample_fresh, StreamThread};
use super::{BusName, DriverCause, DriverError};
use crate::boundary::FootFrame;

/// Frame rate asked for by default, Hz.
pub const DEFAULT_RATE_HZ: u16 = marta_config::config::FOOT_BOARD_RATE_HZ as u16;

/// Newtons per ADC count of the default calibration: 0.01 N per count, no offset, so the
/// 16-bit range covers 655 N per pad (a FlexiForce A201 is rated to 445 N). An estimate:
/// no board has been calibrated; replace it with each board's measured calibration.
pub const DEFAULT_NEWTONS_PER_COUNT: f64 = 0.01;

/// The default calibration of every pad ([`DEFAULT_NEWTONS_PER_COUNT`], offset 0).
pub const DEFAULT_CALIBRATION: FootCalibration = FootCalibration::uniform(0.0, DEFAULT_NEWTONS_PER_COUNT);

/// Status flags that are faults (reported in `hw_error`).
pub const FAULT_FLAGS: u8 = FootStatus::ADC_SATURATED.0 | FootStatus::OVERRUN.0 | FootStatus::SENSOR_FAULT.0;

#[derive(Debug, Default)]
struct Latest {
    frame: Option<WireFrame>,
    at: Option<Instant>,
    /// The time between the last two frames (the board's measured period).
    gap: Option<Duration>,
    comm_errors: u32,
    last_error: Option<String>,
}

/// The running driver of one foot board.
pub struct FootBoardReader {
    latest: Arc<Mutex<Latest>>,
    thread: StreamThread,
    calibration: FootCalibration,
    stale_after: Duration,
}

impl std::fmt::Debug for FootBoardReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FootBoardReader").finish_non_exhaustive()
    }
}

impl FootBoardReader {
    /// Ask the board on `port` to stream at `rate_hz` and start reading it.
    pub fn start<Q>(
        mut port: Q,
        name: BusName,
        cfg: &FootBoardConfig,
        calibration: FootCalibration,
        rate_hz: u16,
        stale_after: Duration,
    ) -> Result<Self, DriverError>
    where
        Q: io::Read + io::Write + Send + 'static,
    {
        let err = |msg: String| DriverError::new(&name, None, DriverCause::Device(msg));
        let mut buf = [0u8; COMMAND_WIRE_MAX * 2];
        let mut n = 0;
        for cmd in [
            FootCommand::SetRate { hz: rate_hz },
            FootCommand::SetStreaming { on: true },
        ] {
            n += encode_command(&cmd, &mut buf[n..]).map_err(|e| err(format!("cannot encode {cmd:?}: {e}")))?;
        }
        port.write_all(&buf[..n])
            .and_then(|()| port.flush())
            .map_err(|e| err(format!("cannot write the start commands: {e}")))?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let (l, side) = (latest.clone(), cfg.side);
        let thread = StreamThread::spawn(format!("marta-{}", name.name), move |stop| reader(port, side, &l, stop))
            .map_err(|e| err(format!("cannot start thread: {e}")))?;
        Ok(Self {
            latest,
            thread,
            calibration,
            stale_after,
        })
    }

    /// Copy the latest forces (N) into `out`; stale if no frame arrived within the stale
    /// time before `now`, or if it came more than the stale time after the frame before
    /// it (a board slower than the window).
    pub fn fill(&self, out: &mut FootFrame, now: Instant) {
        let l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(f) = &l.frame {
            let n = self.calibration.newtons(&f.raw);
            for (o, v) in out.force_n.iter_mut().zip(n).take(FOOT_SENSOR_COUNT) {
                *o = v as f32;
            }
            out.status.hw_error = f.status.0 & FAULT_FLAGS;
        }
        out.status.stale = !sample_fresh(l.at, l.gap, now, self.stale_after);
        out.status.comm_errors = l.comm_errors;
    }

    /// The reader's last problem, if any.
    pub fn last_error(&self) -> Option<String> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).last_error.clone()
    }

    /// Stop the reader thread.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}

fn reader<Q: io::Read>(mut port: Q, side: marta_config::config::Side, latest: &Mutex<Latest>, stop: &AtomicBool) {
    let mut decoder = FrameDecoder::new();
    let mut rx = [0u8; 256];
    while !stop.load(Ordering::Relaxed) {
        let got = read_some(&mut port, &mut rx, |e| {
            latest.lock().unwrap_or_else(|p| p.into_inner()).last_error = Some(e);
        });
        decoder.feed(&rx[..got], |outcome| {
            let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
            match outcome {
                Ok(f) if f.side != side => {
                    l.comm_errors = l.comm_errors.saturating_add(1);
                    l.last_error = Some(format!(
                        "frame from the {:?} foot board on the {side:?} foot's port (ports swapped?)",
                        f.side
                    ));
                }
                Ok(f) => {
                    if let Some(prev) = &l.frame {
                        if !f.status.contains(FootStatus::RESET) {
                            let lost = u32::from(f.frames_lost_since(prev.seq));
                            if lost > 0 {
                                l.comm_errors = l.comm_errors.saturating_add(lost);
                            }
                        }
                    }
                    l.frame = Some(f);
                    let now = Instant::now();
                    l.gap = l.at.map(|t| now.saturating_duration_since(t));
                    l.at = Some(now);
                }
                Err(e) => {
                    l.comm_errors = l.comm_errors.saturating_add(1);
                    l.last_error = Some(format!("bad frame: {e}"));
                }
            }
        });
    }
}
