//! Standard output for every command. `println!` and `print!` in this crate are the
//! macros defined here (they shadow std's, for every module declared after `mod out` in
//! `main.rs`): a closed stdout (EPIPE: `marta policy infer ... | head`) is not an error.
//! The rest of the output is dropped and the command finishes what it was doing (a run
//! still holds, turns torque off and flushes its log) and exits as it would have; std's
//! `println!` panics there instead.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once stdout refused a write: nothing more is written to it.
static CLOSED: AtomicBool = AtomicBool::new(false);

/// Write `args` (and a newline when `newline`) to stdout; on EPIPE, or any other write
/// error (said once on stderr), stop writing to stdout.
pub fn write(args: std::fmt::Arguments<'_>, newline: bool) {
    if CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    let result = out
        .write_fmt(args)
        .and_then(|()| if newline { out.write_all(b"\n") } else { Ok(()) });
    if let Err(e) = result {
        CLOSED.store(true, Ordering::Relaxed);
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            eprintln!("warning: cannot write to stdout ({e}); the rest of the output is dropped");
        }
    }
}

/// Whether stdout refused a write (the reader went away).
#[allow(dead_code)] // for commands that want to stop early; none needs to yet
pub fn closed() -> bool {
    CLOSED.load(Ordering::Relaxed)
}

/// `println!` that survives a closed stdout ([`write`]).
macro_rules! println {
    () => {
        $crate::out::write(format_args!(""), true)
    };
    ($($arg:tt)*) => {
        $crate::out::write(format_args!($($arg)*), true)
    };
}

/// `print!` that survives a closed stdout ([`write`]).
#[allow(unused_macros)] // every command prints whole lines today
macro_rules! print {
    ($($arg:tt)*) => {
        $crate::out::write(format_args!($($arg)*), false)
    };
}
