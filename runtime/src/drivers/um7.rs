//! UM7 host driver: configures the broadcasts, then a reader thread parses the stream
//! ([`crate::um7::Parser`]) and keeps the latest sample for [`Um7Reader::fill`].
//!
//! ```text
//! start:  write CREG_COM_RATES1..6 (in one batch of 6 registers):
//!           RATES3 = processed accel and gyro at rate_hz, RATES5 = quaternion at rate_hz,
//!           every other broadcast off;            wait for the UM7's acknowledgement
//! then:   the UM7 sends, rate_hz times a second,
//!           batch 0x61 x4  gyro x y z, gyro time        (4 * 4 + 7 = 23 bytes)
//!           batch 0x65 x4  accel x y z, accel time      (23 bytes)
//!           batch 0x6D x3  quaternion ab cd, time       (19 bytes)
//! ```
//!
//! That is 65 bytes (650 bits) per sample: at 115 200 bit/s at most 177 samples/s fit.
//! [`Um7Reader::start`] refuses nothing but prints a warning when `rate_hz` asks for
//! more than the link carries (the UM7 would then drop packets).
//!
//! Axes and units: the sample is given in the UM7's own axes (`marta.toml`'s
//! `mounting_rpy_deg` relates them to the torso), converted to SI by
//! [`crate::um7::Readings`]: rad/s, m/s^2 (specific force), unit quaternion `[w, x, y, z]`.
//! A sample is stale when no complete one arrived within the stale time, or when it came
//! more than the stale time after the one before it (a UM7 slower than the window).

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use marta_config::config::ImuConfig;

use super::stream::{is_idle, read_some, sample_fresh, StreamThread};
use super::{BusName, DriverCause, DriverError};
use crate::boundary::ImuFrame;
use crate::um7::{self, reg, Parser, RateField, Readings, MAX_PACKET_LEN};

/// Bytes per sample of the broadcasts this driver sets up (see the module doc).
pub const SAMPLE_BYTES: usize = marta_config::config::UM7_SAMPLE_BYTES as usize;

/// How long [`Um7Reader::start`] waits for the acknowledgement of its configuration.
pub const CONFIG_TIMEOUT: Duration = Duration::from_millis(500);

/// The six COM_RATES registers this driver writes: processed accelerometer and gyro and
/// the quaternion at `hz`, everything else off.
pub fn com_rates(hz: u8) -> [u32; 6] {
    let rates3 = RateField::PROC_GYRO.set(RateField::PROC_ACCEL.set(0, hz), hz);
    let rates5 = RateField::QUAT.set(0, hz);
    [0, 0, rates3, 0, rates5, 0]
}

#[derive(Debug, Default)]
struct Latest {
    readings: Readings,
    /// When the last complete sample (gyro, accel and quaternion all updated) arrived.
    at: Option<Instant>,
    /// The time between the last two complete samples (the device's measured period).
    gap: Option<Duration>,
    fresh: [bool; 3],
    comm_errors: u32,
    health: u32,
    last_error: Option<String>,
}

/// The running UM7 driver.
pub struct Um7Reader {
    latest: Arc<Mutex<Latest>>,
    thread: StreamThread,
    stale_after: Duration,
}

impl std::fmt::Debug for Um7Reader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Um7Reader").finish_non_exhaustive()
    }
}

impl Um7Reader {
    /// Configure the UM7 on `port` and start reading it.
    ///
    /// Fails when the UM7 does not acknowledge the configuration within
    /// [`CONFIG_TIMEOUT`] (wrong port, wrong baud, nothing connected).
    pub fn start<Q>(mut port: Q, name: BusName, cfg: &ImuConfig, stale_after: Duration) -> Result<Self, DriverError>
    where
        Q: io::Read + io::Write + Send + 'static,
    {
        let hz = u8::try_from(cfg.rate_hz).unwrap_or(u8::MAX);
        let capacity = cfg.baud as f64 / 10.0 / SAMPLE_BYTES as f64;
        if f64::from(hz) > capacity {
            log::warn!(
                "imu ({}): {hz} Hz of {SAMPLE_BYTES}-byte samples needs {} bit/s, the link has {}; the UM7 will drop packets (at most {:.0} Hz fit)",
                name.port,
                u32::from(hz) * SAMPLE_BYTES as u32 * 10,
                cfg.baud,
                capacity.floor()
            );
        }
        let err = |msg: String| DriverError::new(&name, None, DriverCause::Device(msg));
        let mut buf = [0u8; MAX_PACKET_LEN];
        let n = um7::encode_write(&mut buf, reg::CREG_COM_RATES1, &com_rates(hz))
            .map_err(|e| err(format!("cannot encode the configuration: {e}")))?;
        port.write_all(&buf[..n])
            .and_then(|()| port.flush())
            .map_err(|e| err(format!("cannot write the configuration: {e}")))?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let mut parser = Parser::new();
        let deadline = Instant::now() + CONFIG_TIMEOUT;
        let mut acked = false;
        let mut rx = [0u8; 256];
        while !acked {
            if Instant::now() >= deadline {
                return Err(err(format!(
                    "no acknowledgement of the broadcast configuration within {CONFIG_TIMEOUT:?} (is a UM7 at {} bit/s on this port?)",
                    cfg.baud
                )));
            }
            let got = match port.read(&mut rx) {
                Ok(n) => n,
                Err(e) if is_idle(&e) => 0,
                Err(e) => return Err(err(format!("read failed: {e}"))),
            };
            let mut input = &rx[..got];
            loop {
                let (used, event) = parser.feed(input);
                input = &input[used..];
                match event {
                    None => break,
                    Some(Ok(p)) if !p.packet_type.has_data() && p.address == reg::CREG_COM_RATES1 => {
                        if p.packet_type.command_failed() {
                            return Err(err("the UM7 refused the broadcast configuration".into()));
                        }
                        acked = true;
                    }
                    Some(Ok(p)) => absorb(&latest, &p),
                    Some(Err(_)) => {}
                }
            }
        }
        let l = latest.clone();
        let thread = StreamThread::spawn("marta-imu".into(), move |stop| reader(port, parser, &l, stop))
            .map_err(|e| err(format!("cannot start thread: {e}")))?;
        Ok(Self {
            latest,
            thread,
            stale_after,
        })
    }

    /// Copy the latest sample into `out`; stale if none arrived within the stale time
    /// before `now`, or if it came more than the stale time after the one before it: a
    /// UM7 streaming slower than the window (misprovisioned, a failing link) is stale,
    /// not fresh half of the time, so the guard's IMU fault sees it.
    pub fn fill(&self, out: &mut ImuFrame, now: Instant) {
        let l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        let fresh = sample_fresh(l.at, l.gap, now, self.stale_after);
        if let Some(s) = l.readings.imu_sample() {
            out.specific_force_m_s2 = s.accel_m_s2.map(|v| v as f32);
            out.angular_rate_rad_s = s.gyro_rad_s.map(|v| v as f32);
            out.orientation_wxyz = s.quat_wxyz.map(|v| v as f32);
        }
        out.status.stale = !fresh;
        out.status.comm_errors = l.comm_errors;
        // DREG_HEALTH is not broadcast by this configuration: 0 unless read.
        out.status.hw_error = (l.health & 0xFF) as u8;
    }

    /// The reader's last problem (bad packets, undecodable data, a dead port).
    pub fn last_error(&self) -> Option<String> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).last_error.clone()
    }

    /// Stop the reader thread.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}

/// Take one packet into the latest sample.
fn absorb(latest: &Mutex<Latest>, p: &um7::Packet<'_>) {
    let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
    let before = l.readings;
    if let Err(e) = l.readings.update(p) {
        l.comm_errors = l.comm_errors.saturating_add(1);
        l.last_error = Some(format!("undecodable data: {e}"));
        return;
    }
    let now = l.readings;
    // A group counts as fresh once it has been updated since the last complete sample.
    let updated = [
        now.gyro_rad_s.is_some() && now.gyro_time_s != before.gyro_time_s,
        now.accel_m_s2.is_some() && now.accel_time_s != before.accel_time_s,
        now.quat_wxyz.is_some() && now.quat_time_s != before.quat_time_s,
    ];
    for (f, u) in l.fresh.iter_mut().zip(updated) {
        *f |= u;
    }
    if let Some(h) = now.health {
        l.health = h;
    }
    if l.fresh.iter().all(|&f| f) {
        l.fresh = [false; 3];
        let now = Instant::now();
        l.gap = l.at.map(|t| now.saturating_duration_since(t));
        l.at = Some(now);
    }
}

fn reader<Q: io::Read>(mut port: Q, mut parser: Parser, latest: &Mutex<Latest>, stop: &AtomicBool) {
    let mut rx = [0u8; 256];
    while !stop.load(Ordering::Relaxed) {
        let got = read_some(&mut port, &mut rx, |e| {
            latest.lock().unwrap_or_else(|p| p.into_inner()).last_error = Some(e);
        });
        let mut input = &rx[..got];
        loop {
            let (used, event) = parser.feed(input);
            input = &input[used..];
            match event {
                None => break,
                Some(Ok(p)) => absorb(latest, &p),
                Some(Err(e)) => {
                    let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
                    l.comm_errors = l.comm_errors.saturating_add(1);
                    l.last_error = Some(format!("bad packet: {e}"));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_put_accel_gyro_and_quaternion_at_the_rate() {
        let r = com_rates(200);
        assert_eq!(RateField::PROC_ACCEL.get(r[2]), 200);
        assert_eq!(RateField::PROC_GYRO.get(r[2]), 200);
        assert_eq!(RateField::QUAT.get(r[4]), 200);
        assert_eq!(RateField::EULER.get(r[4]), 0);
        assert_eq!((r[0], r[1], r[3], r[5]), (0, 0, 0, 0));
        // 200 Hz does not fit 115 200 bit/s: 65 bytes * 10 bits * 200 = 130 000 bit/s.
        assert!(200.0 > 115_200.0 / 10.0 / SAMPLE_BYTES as f64);
    }
}
