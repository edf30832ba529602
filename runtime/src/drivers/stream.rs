//! What the UM7 and foot-board readers share: a thread that reads a sensor board's
//! broadcast stream until it is told to stop (stopped and joined on drop), and the port
//! read that treats "no bytes yet" as 0 bytes.

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A reader thread with its stop flag.
pub(crate) struct StreamThread {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl StreamThread {
    /// Start thread `name` running `body(stop)`; `body` returns once `stop` is set.
    pub(crate) fn spawn(name: String, body: impl FnOnce(&AtomicBool) + Send + 'static) -> io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::Builder::new().name(name).spawn(move || body(&s))?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }

    /// Stop the thread and wait for it.
    pub(crate) fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for StreamThread {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `TimedOut`, `WouldBlock` and `Interrupted`: no bytes yet, not a failure.
pub(crate) fn is_idle(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

/// One read of a broadcast stream into `buf`: the bytes that came, 0 when none came yet
/// (after a 1 ms pause on a 0-byte read, so a port without a read timeout does not spin),
/// and on a failing port `on_error` with the reason, then 0 after a 10 ms pause.
pub(crate) fn read_some<Q: io::Read>(port: &mut Q, buf: &mut [u8], on_error: impl FnOnce(String)) -> usize {
    match port.read(buf) {
        Ok(0) => {
            std::thread::sleep(Duration::from_millis(1));
            0
        }
        Ok(n) => n,
        Err(e) if is_idle(&e) => 0,
        Err(e) => {
            on_error(format!("port read failed: {e}"));
            std::thread::sleep(Duration::from_millis(10));
            0
        }
    }
}

/// Whether a device's latest sample is fresh at `now`: it arrived (`at`) no more than
/// `window` ago, and came no more than `window` after the sample before it (`gap`; `None`
/// for the first sample). A device streaming slower than its window is therefore never
/// fresh, rather than fresh for part of each period, so the guard's staleness fault sees
/// it. The one rule of the UM7 and foot-board readers.
pub(crate) fn sample_fresh(at: Option<Instant>, gap: Option<Duration>, now: Instant, window: Duration) -> bool {
    at.is_some_and(|t| now.saturating_duration_since(t) <= window) && gap.is_none_or(|g| g <= window)
}

#[cfg(test)]
mod freshness_tests {
    use super::*;

    #[test]
    fn a_device_slower_than_its_window_is_never_fresh() {
        let window = Duration::from_millis(50);
        let t0 = Instant::now();
        let ms = |m: u64| Duration::from_millis(m);
        // 150 Hz: 6.7 ms between samples; fresh right after one and until the window ends.
        assert!(sample_fresh(Some(t0), Some(Duration::from_micros(6_667)), t0, window));
        assert!(sample_fresh(
            Some(t0),
            Some(Duration::from_micros(6_667)),
            t0 + ms(50),
            window
        ));
        assert!(!sample_fresh(
            Some(t0),
            Some(Duration::from_micros(6_667)),
            t0 + ms(51),
            window
        ));
        // 11 Hz: 91 ms between samples. Before, a sample read 0-50 ms after it arrived was
        // fresh: half of each period. Now none is, even the instant it arrives.
        assert!(!sample_fresh(Some(t0), Some(ms(91)), t0, window));
        assert!(!sample_fresh(Some(t0), Some(ms(91)), t0 + ms(10), window));
        // One late sample (a hiccup) is stale until the next on-time one.
        assert!(!sample_fresh(Some(t0), Some(ms(60)), t0, window));
        assert!(sample_fresh(Some(t0 + ms(7)), Some(ms(7)), t0 + ms(8), window));
        // The first sample has no gap; no sample at all is stale.
        assert!(sample_fresh(Some(t0), None, t0 + ms(1), window));
        assert!(!sample_fresh(None, None, t0, window));
    }
}
