//! `marta servo scan | provision | verify`: find servos on a port, write the settings of
//! `marta.toml` into them, check them (see `marta_runtime::drivers::provision`).
//!
//! ```text
//! marta servo scan --port /dev/ttyUSB0 --baud 1000000 --protocol 1 [--ids 0-253] [--json]
//! marta servo provision --config marta.toml [--bus NAME]..
//! marta servo verify    --config marta.toml [--bus NAME]..
//! ```
//!
//! Every problem is printed with its bus, port and servo ID; `provision` and `verify`
//! exit non-zero when any servo is missing, is the wrong model, or does not hold (read
//! back) the configured value.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use marta_config::servo::Protocol;
use marta_runtime::drivers::provision::{provision_bus, verify_bus, ServoReport};
use marta_runtime::drivers::servo_bus::ServoBus;
use marta_runtime::drivers::{open_port, BusName};
use marta_runtime::dynamixel::table::Variant;
use marta_runtime::dynamixel::v1::BusConfig;
use serde::Serialize;

use crate::load_config;

/// `marta servo ...`
#[derive(Debug, Subcommand)]
pub enum ServoCommand {
    /// List the servos that answer on a port: ID, model, firmware version.
    Scan(ScanArgs),
    /// Write marta.toml's settings (return delay 0, angle limits, torque limit, status
    /// return level) into every servo with its torque off, and read them back.
    Provision(ConfigArgs),
    /// Check every servo's model and settings against marta.toml.
    Verify(ConfigArgs),
}

/// `marta servo scan`
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// Serial port.
    #[arg(long)]
    port: String,
    /// Baud rate, bit/s, in [9600, 4500000].
    #[arg(long, default_value_t = 1_000_000, allow_hyphen_values = true, value_parser = crate::args::int_in(9600u32, 4_500_000))]
    baud: u32,
    /// Protocol, in [1, 2]: 1 (1.0) or 2 (2.0).
    #[arg(long, default_value_t = 1, allow_hyphen_values = true, value_parser = crate::args::int_in(1u8, 2))]
    protocol: u8,
    /// IDs to try, `FIRST-LAST` (1.0 pings each one).
    #[arg(long, default_value = "0-253")]
    ids: String,
    /// Wait per missing ID beyond the wire time, ms, in [0, 1000] (the adapter's latency
    /// timer: 16 ms by default, 1 ms once set low).
    #[arg(long, default_value_t = 20, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, 1000))]
    margin_ms: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `marta servo provision | verify`
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// The robot configuration.
    #[arg(long, default_value_os_t = marta_config::default_config_path())]
    config: PathBuf,
    /// Only these buses (default: all). Repeatable.
    #[arg(long = "bus", value_name = "NAME")]
    buses: Vec<String>,
    /// Margin of each transaction's deadline beyond the wire time, ms, in [0, 1000].
    #[arg(long, default_value_t = 20, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, 1000))]
    margin_ms: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct Found {
    id: u8,
    model_number: u16,
    model: String,
    firmware: u8,
}

fn parse_ids(s: &str) -> anyhow::Result<std::ops::RangeInclusive<u8>> {
    let (a, b) = s.split_once('-').unwrap_or((s, s));
    let a: u8 = a
        .trim()
        .parse()
        .with_context(|| format!("--ids {s}: expected FIRST-LAST"))?;
    let b: u8 = b
        .trim()
        .parse()
        .with_context(|| format!("--ids {s}: expected FIRST-LAST"))?;
    if a > b || b > 253 {
        bail!("--ids {s}: expected FIRST-LAST within 0-253");
    }
    Ok(a..=b)
}

fn model_name(model_number: u16) -> String {
    match Variant::from_model_number(model_number) {
        Some(Variant::Mx64V1) => "MX-64 (Protocol 1.0 firmware)".into(),
        Some(Variant::Mx64V2) => "MX-64(2.0)".into(),
        Some(Variant::Ax12) => "AX-12".into(),
        None => format!("unknown model {model_number}"),
    }
}

/// Run a `marta servo` command.
pub fn run(cmd: ServoCommand) -> anyhow::Result<()> {
    match cmd {
        ServoCommand::Scan(a) => scan(a),
        ServoCommand::Provision(a) => per_bus(a, true),
        ServoCommand::Verify(a) => per_bus(a, false),
    }
}

fn scan(a: ScanArgs) -> anyhow::Result<()> {
    let ids = parse_ids(&a.ids)?;
    let protocol = if a.protocol == 2 { Protocol::V2 } else { Protocol::V1 };
    let name = BusName::new("scan", &a.port);
    let port = open_port(&name, a.baud)?;
    let config = BusConfig::default().with_margin(Duration::from_millis(a.margin_ms));
    let mut bus = ServoBus::new(port, protocol, a.baud, config);
    let found = bus
        .scan(ids.clone())
        .map_err(|e| e.on(&name))
        .with_context(|| format!("scan of {} at {} bit/s, Protocol {protocol}", a.port, a.baud))?;
    let found: Vec<Found> = found
        .iter()
        .map(|i| Found {
            id: i.id,
            model_number: i.model_number,
            model: model_name(i.model_number),
            firmware: i.firmware,
        })
        .collect();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"port": a.port, "baud": a.baud, "protocol": protocol.to_string(), "servos": found})
        );
    } else {
        println!(
            "{}: {} servo(s) at {} bit/s, Protocol {protocol}, IDs {}-{}",
            a.port,
            found.len(),
            a.baud,
            ids.start(),
            ids.end()
        );
        for f in &found {
            println!(
                "  id {:>3}  model {:>4}  {}  firmware {}",
                f.id, f.model_number, f.model, f.firmware
            );
        }
    }
    Ok(())
}

#[derive(Debug, Serialize)]
struct ServoLine {
    bus: String,
    port: String,
    joint: String,
    id: u8,
    model_number: Option<u16>,
    firmware: Option<u8>,
    ok: bool,
    problems: Vec<String>,
}

fn line(bus: &marta_config::config::BusConfig, r: &ServoReport) -> ServoLine {
    ServoLine {
        bus: bus.name.clone(),
        port: bus.port.clone(),
        joint: r.joint.clone(),
        id: r.id,
        model_number: r.identity.map(|i| i.model_number),
        firmware: r.identity.map(|i| i.firmware),
        ok: r.ok(),
        problems: r.problems.iter().map(ToString::to_string).collect(),
    }
}

fn per_bus(a: ConfigArgs, provision: bool) -> anyhow::Result<()> {
    let cfg = load_config(&a.config)?;
    for b in &a.buses {
        if !cfg.buses.iter().any(|x| &x.name == b) {
            bail!(
                "--bus {b}: no such bus in {} (buses: {})",
                a.config.display(),
                cfg.buses.iter().map(|x| x.name.as_str()).collect::<Vec<_>>().join(", ")
            );
        }
    }
    let config = BusConfig::default().with_margin(Duration::from_millis(a.margin_ms));
    let chosen: Vec<usize> = (0..cfg.buses.len())
        .filter(|&b| a.buses.is_empty() || a.buses.contains(&cfg.buses[b].name))
        .collect();
    // The buses are independent: do them in parallel.
    let results: Vec<(usize, Result<Vec<ServoReport>, String>)> = std::thread::scope(|s| {
        let handles: Vec<_> = chosen
            .iter()
            .map(|&b| {
                let cfg = &cfg;
                s.spawn(move || {
                    let bc = &cfg.buses[b];
                    let port = open_port(&BusName::of(bc), bc.baud).map_err(|e| e.to_string())?;
                    let mut bus = ServoBus::new(port, bc.protocol, bc.baud, config);
                    Ok(if provision {
                        provision_bus(&mut bus, cfg, b)
                    } else {
                        verify_bus(&mut bus, cfg, b)
                    })
                })
            })
            .collect();
        chosen
            .iter()
            .zip(handles)
            .map(|(&b, h)| (b, h.join().unwrap_or_else(|_| Err("bus thread panicked".into()))))
            .collect()
    });
    let mut lines = Vec::new();
    let mut failures = 0usize;
    let mut bus_errors = Vec::new();
    for (b, r) in results {
        match r {
            Ok(reports) => {
                for r in &reports {
                    failures += usize::from(!r.ok());
                    lines.push(line(&cfg.buses[b], r));
                }
            }
            Err(e) => {
                failures += 1;
                bus_errors.push(e);
            }
        }
    }
    let verb = if provision { "provision" } else { "verify" };
    if a.json {
        println!(
            "{}",
            serde_json::json!({"command": verb, "ok": failures == 0, "servos": lines, "bus_errors": bus_errors})
        );
    } else {
        for l in &lines {
            let what = match (l.model_number, l.firmware) {
                (Some(m), Some(f)) => format!("{} firmware {f}", model_name(m)),
                _ => "no answer".into(),
            };
            println!(
                "{} ({}) servo {:>3} {:<20} {what}: {}",
                l.bus,
                l.port,
                l.id,
                l.joint,
                if l.ok { "ok" } else { "FAILED" }
            );
            for p in &l.problems {
                println!("    - {p}");
            }
        }
        for e in &bus_errors {
            println!("{e}");
        }
    }
    if failures > 0 {
        bail!("{verb}: {failures} servo(s) or bus(es) failed");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn id_ranges() {
        assert_eq!(parse_ids("0-253").unwrap(), 0..=253);
        assert_eq!(parse_ids("7").unwrap(), 7..=7);
        assert!(parse_ids("9-3").is_err());
        assert!(parse_ids("0-254").is_err());
    }
}
