//! `marta log ...`: read a flight log back, export it (MCAP for Foxglove, CSV), plot it,
//! list its device events (what explains a guard fault), and replay its observations
//! through a policy.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};
use marta_runtime::recorder::{device_summary, events, read_log, replay, Log, PHASES};

/// `marta log ...`
#[derive(Debug, Subcommand)]
pub enum LogCommand {
    /// Export a flight log to MCAP (Foxglove) or CSV.
    Export(ExportArgs),
    /// Plot targets vs measured joint positions and the cycle-time histogram (PNG).
    #[cfg(feature = "sim")]
    Plot(crate::log_plot::PlotArgs),
    /// Animate a flight log (GIF): the measured robot from the side and from above, the
    /// reference ghosted with `--reference`.
    #[cfg(feature = "sim")]
    Render(crate::log_render::RenderArgs),
    /// Summarise a flight log (with each device that was stale or reported an error).
    Info {
        /// The flight log.
        log: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The log's device history: each change of a servo's, the IMU's or a foot board's
    /// status (stale, hardware error bits, new comm errors) and every fault cycle with
    /// the devices that were not ok then.
    Events {
        /// The flight log.
        log: PathBuf,
        /// Print the events as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Run the logged observations of the kick's cycles through a policy and report the
    /// largest action difference (per joint, which cycle); exits non-zero above
    /// `--tolerance`.
    Replay(ReplayArgs),
}

/// `marta log replay`
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The flight log.
    pub log: PathBuf,
    /// The ONNX policy.
    #[arg(long)]
    pub policy: PathBuf,
    /// The robot configuration the policy is checked against.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// Largest action difference (action units, [-1, 1]) still a match, in [0, 2]. The
    /// default allows for float rounding between evaluator builds (a different SIMD path),
    /// far below what a different policy gives.
    #[arg(long, default_value_t = 1e-4, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 2.0))]
    pub tolerance: f64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `marta log export`
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The flight log.
    pub log: PathBuf,
    /// Write MCAP here (Foxglove: joint states, transforms of every URDF link, IMU, feet,
    /// guard flags, timings, policy; zstd; config and URDF attached).
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// The robot configuration the run used (for the URDF and the joint names).
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// Attach this policy's contract (its ONNX metadata) to the MCAP.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Write CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Print what was written as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Run a `marta log` command.
pub fn run(cmd: LogCommand) -> anyhow::Result<()> {
    match cmd {
        #[cfg(feature = "sim")]
        LogCommand::Plot(a) => crate::log_plot::run(a),
        #[cfg(feature = "sim")]
        LogCommand::Render(a) => crate::log_render::run(&a),
        LogCommand::Info { log, json } => {
            let l = read_log(&log)?;
            let first_fault = events(&l).into_iter().find(|e| e.contains(": FAULT;"));
            if json {
                let first = l.records.first().map_or(0, |r| r.t_ns);
                let last = l.records.last().map_or(0, |r| r.t_ns);
                println!(
                    "{}",
                    serde_json::json!({
                        "log": log.display().to_string(),
                        "records": l.records.len(),
                        "seconds": (last as i128 - first as i128) as f64 * 1e-9,
                        "rate_hz": 1.0 / l.header.period_s,
                        "joints": l.header.joints,
                        "source": l.header.source,
                        "damage": l.damage().map(|d| d.to_string()),
                        "devices": device_summary(&l),
                        "first_fault": first_fault,
                    })
                );
            } else {
                println!("{}", info(&log, &l));
                for line in device_summary(&l) {
                    println!("  {line}");
                }
                if let Some(fault) = first_fault {
                    println!("  first fault: {fault}");
                }
            }
            Ok(())
        }
        LogCommand::Events { log, json } => {
            let l = read_log(&log)?;
            if let Some(why) = l.damage() {
                log::warn!("{}: {why}", log.display());
            }
            let ev = events(&l);
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "log": log.display().to_string(),
                        "records": l.records.len(),
                        "damage": l.damage().map(|d| d.to_string()),
                        "events": ev,
                    })
                );
                return Ok(());
            }
            if ev.is_empty() {
                println!(
                    "{}: every device fresh and without error in all {} records",
                    log.display(),
                    l.records.len()
                );
            }
            for line in ev {
                println!("{line}");
            }
            Ok(())
        }
        LogCommand::Replay(a) => run_replay(&a),
        LogCommand::Export(a) => {
            anyhow::ensure!(
                a.mcap.is_some() || a.csv.is_some(),
                "give --mcap FILE and/or --csv FILE"
            );
            // Before anything is read or written: no output is the log or the other output.
            if let Some(csv) = &a.csv {
                crate::args::refuse_overwrite(("--csv", csv), &[("LOG", &a.log)])?;
            }
            if let Some(mcap) = &a.mcap {
                let mut inputs = vec![("LOG", a.log.as_path())];
                inputs.extend(a.csv.as_deref().map(|c| ("--csv", c)));
                inputs.extend(a.policy.as_deref().map(|c| ("--policy", c)));
                inputs.push(("--config", a.config.as_path()));
                crate::args::refuse_overwrite(("--mcap", mcap), &inputs)?;
            }
            let l = read_log(&a.log)?;
            if let Some(why) = l.damage() {
                eprintln!(
                    "warning: {}: {why}; exporting the {} intact records",
                    a.log.display(),
                    l.records.len()
                );
            }
            if let Some(p) = &a.csv {
                write_csv(&l, p).with_context(|| format!("writing {}", p.display()))?;
                if !a.json {
                    eprintln!("{}: {} rows", p.display(), l.records.len());
                }
            }
            if let Some(p) = &a.mcap {
                let cfg = crate::load_config(&a.config)?;
                write_mcap(&l, p, &cfg, a.policy.as_deref()).with_context(|| format!("writing {}", p.display()))?;
                if !a.json {
                    eprintln!(
                        "{}: {} cycles on {} topics (zstd), config, URDF{} attached",
                        p.display(),
                        l.records.len(),
                        crate::foxglove_out::TOPICS.len(),
                        if a.policy.is_some() { " and policy contract" } else { "" }
                    );
                }
            }
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "log": a.log.display().to_string(),
                        "records": l.records.len(),
                        "csv": a.csv.as_ref().map(|p| p.display().to_string()),
                        "mcap": a.mcap.as_ref().map(|p| p.display().to_string()),
                        "damage": l.damage().map(|d| d.to_string()),
                    })
                );
            }
            Ok(())
        }
    }
}

fn run_replay(a: &ReplayArgs) -> anyhow::Result<()> {
    let cfg = crate::load_config(&a.config)?;
    let l = read_log(&a.log)?;
    if let Some(why) = l.damage() {
        eprintln!(
            "warning: {}: {why}; replaying the {} intact records",
            a.log.display(),
            l.records.len()
        );
    }
    let layout = marta_runtime::contract::obs_layout_string();
    anyhow::ensure!(
        l.header.obs_layout == layout,
        "{}: its observation layout \"{}\" is not this runtime's \"{layout}\": its observations cannot be replayed",
        a.log.display(),
        l.header.obs_layout
    );
    let mut policy = crate::policy_cmd::load_policy(&cfg, &a.policy, None)?.policy;
    let r = replay(&l, |obs, act| policy.infer(obs, act))?;
    anyhow::ensure!(
        r.compared > 0,
        "{}: no cycle of the kick in its {} records (nothing the policy ran on)",
        a.log.display(),
        l.records.len()
    );
    let name = |j: usize| l.header.joints.get(j).map_or("?", String::as_str);
    // Fails on NaN: a difference that is not a number is not within the tolerance.
    let pass = r.max_abs_diff <= a.tolerance;
    if a.json {
        let per_joint: Vec<serde_json::Value> = r
            .per_joint
            .iter()
            .enumerate()
            .map(|(j, d)| serde_json::json!({"joint": name(j), "max_abs_diff": finite_or_str(d.max_abs_diff), "cycle": d.cycle}))
            .collect();
        let v = serde_json::json!({
            "log": a.log.display().to_string(),
            "policy": a.policy.display().to_string(),
            "backend": policy.backend(),
            "compared": r.compared,
            "skipped": r.skipped,
            "max_abs_diff": finite_or_str(r.max_abs_diff),
            "worst_joint": r.worst.map(|(j, _)| name(j)),
            "worst_cycle": r.worst.map(|(_, c)| c),
            "tolerance": a.tolerance,
            "pass": pass,
            "per_joint": per_joint,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let (j, c) = r.worst.unwrap_or((0, 0));
        let worst = if r.max_abs_diff > 0.0 {
            format!("{:.3e} ({} at cycle {c})", r.max_abs_diff, name(j))
        } else {
            "0 (every action identical)".to_string()
        };
        println!(
            "{}: {} cycles of the policy (kick, settle) replayed through {} ({} records of other phases skipped): largest action difference {worst}, tolerance {:.1e}: {}",
            a.log.display(),
            r.compared,
            a.policy.display(),
            r.skipped,
            a.tolerance,
            if pass { "match" } else { "MISMATCH" }
        );
        let mut worst: Vec<(usize, f64, Option<u64>)> = r
            .per_joint
            .iter()
            .enumerate()
            .map(|(j, d)| (j, d.max_abs_diff, d.cycle))
            .collect();
        worst.sort_by(|x, y| y.1.total_cmp(&x.1));
        for (j, d, c) in worst.iter().take(5).filter(|w| w.1 > 0.0) {
            println!("  {:<18} {d:.3e} at cycle {}", name(*j), c.unwrap_or(0));
        }
    }
    if !pass {
        let (j, c) = r.worst.unwrap_or((0, 0));
        anyhow::bail!(
            "{}: the policy {} differs from the logged actions by {:.3e} ({} at cycle {c}), more than the tolerance {:.1e}",
            a.log.display(),
            a.policy.display(),
            r.max_abs_diff,
            name(j),
            a.tolerance
        );
    }
    Ok(())
}

/// A number for JSON, or "inf" (JSON has no infinity).
fn finite_or_str(x: f64) -> serde_json::Value {
    if x.is_finite() {
        serde_json::json!(x)
    } else {
        serde_json::json!(x.to_string())
    }
}

/// One line about a log.
pub fn info(path: &Path, l: &Log) -> String {
    let first = l.records.first().map_or(0, |r| r.t_ns);
    let last = l.records.last().map_or(0, |r| r.t_ns);
    format!(
        "{}: {} records over {:.2} s at {} Hz, {} joints, source \"{}\"{}",
        path.display(),
        l.records.len(),
        // Signed: a clock that stepped back gives a negative span, not a wrapped one.
        (last as i128 - first as i128) as f64 * 1e-9,
        1.0 / l.header.period_s,
        l.header.joints.len(),
        l.header.source,
        l.damage().map(|d| format!(" (damaged: {d})")).unwrap_or_default()
    )
}

fn write_csv(l: &Log, path: &Path) -> anyhow::Result<()> {
    let mut w = BufWriter::new(std::fs::File::create(path)?);
    let mut head = vec![
        "cycle".to_string(),
        "t_s".into(),
        "flags".into(),
        "lateness_us".into(),
        "phase".into(),
    ];
    head.extend(PHASES.iter().map(|p| format!("{p}_us")));
    for kind in ["pos", "target", "vel", "load"] {
        head.extend(l.header.joints.iter().map(|j| format!("{j}.{kind}")));
    }
    head.extend(
        [
            "imu.fx", "imu.fy", "imu.fz", "imu.wx", "imu.wy", "imu.wz", "imu.qw", "imu.qx", "imu.qy", "imu.qz",
        ]
        .map(String::from),
    );
    head.extend((0..14).map(|k| format!("foot.{}{}", if k < 7 { "L" } else { "R" }, k % 7)));
    head.extend((0..l.records.first().map_or(0, |r| r.action.len())).map(|k| format!("action.{k}")));
    // The simulator's truth (not a measurement; empty in a log of the robot).
    for what in ["root", "ball"] {
        head.extend(["x", "y", "z", "qw", "qx", "qy", "qz"].map(|c| format!("sim_truth.{what}.{c}")));
    }
    head.extend(["vx", "vy", "vz"].map(|c| format!("sim_truth.ball.{c}")));
    writeln!(w, "{}", head.join(","))?;
    for r in &l.records {
        let mut row: Vec<String> = vec![
            r.cycle.to_string(),
            format!("{:.6}", r.t_ns as f64 * 1e-9),
            r.flags.to_string(),
            format!("{:.1}", r.lateness_ns as f64 * 1e-3),
            r.phase.to_string(),
        ];
        row.extend(r.timings_ns.iter().map(|t| format!("{:.3}", f64::from(*t) * 1e-3)));
        for v in [&r.position_rad, &r.target_rad, &r.velocity_rad_s, &r.load_nm] {
            row.extend(v.iter().map(|x| x.to_string()));
        }
        row.extend(r.imu.iter().map(|x| x.to_string()));
        row.extend(r.feet_n.iter().map(|x| x.to_string()));
        row.extend(r.action.iter().map(|x| x.to_string()));
        let t = r.sim_truth.as_ref();
        let cells = |v: Option<&[f32]>, n: usize| -> Vec<String> {
            match v {
                Some(v) => v.iter().map(|x| x.to_string()).collect(),
                None => vec![String::new(); n],
            }
        };
        row.extend(cells(t.map(|t| &t.root[..]), 7));
        row.extend(cells(t.and_then(|t| t.ball.as_ref()).map(|b| &b[..]), 7));
        row.extend(cells(
            t.filter(|t| t.ball.is_some()).map(|t| &t.ball_velocity_m_s[..]),
            3,
        ));
        writeln!(w, "{}", row.join(","))?;
    }
    w.flush()?;
    Ok(())
}

/// Write `l` as MCAP through the Foxglove SDK: the channels of [`crate::foxglove_out`],
/// zstd chunks, the run's metadata, and the configuration, the URDF and (with `policy`) the
/// policy contract attached.
fn write_mcap(l: &Log, path: &Path, cfg: &marta_config::RobotConfig, policy: Option<&Path>) -> anyhow::Result<()> {
    use foxglove::{McapAttachment, McapCompression, McapWriteOptions};
    use std::borrow::Cow;
    // Read everything that can fail before the file exists.
    let contract = policy
        .map(|p| -> anyhow::Result<String> {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            let c = marta_runtime::policy::read_contract(p, &bytes)?;
            let map: serde_json::Map<String, serde_json::Value> = c
                .to_metadata()
                .into_iter()
                .map(|(k, v)| (k, serde_json::Value::String(v)))
                .collect();
            Ok(serde_json::to_string_pretty(&map)?)
        })
        .transpose()?;
    let urdf_name = format!("{}.urdf", cfg.name.to_lowercase());
    let ctx = foxglove::Context::new();
    let channels = crate::foxglove_out::Channels::new(&ctx, cfg, &l.header)?;
    let options = McapWriteOptions::new()
        .compression(Some(McapCompression::Zstd))
        .chunk_size(Some(1 << 20));
    let mcap = ctx
        .mcap_writer_with_options(options)
        .create_new_buffered_file(path)
        .with_context(|| format!("creating {}", path.display()))?;
    let t0 = l.records.first().map_or(0, |r| r.t_ns);
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), l.header.source.clone());
    meta.insert("period_s".to_string(), l.header.period_s.to_string());
    meta.insert("obs_layout".to_string(), l.header.obs_layout.clone());
    meta.insert("records".to_string(), l.records.len().to_string());
    meta.insert("robot".to_string(), cfg.name.clone());
    meta.insert("robot_hash".to_string(), marta_runtime::contract::robot_hash(cfg));
    let version = <crate::Cli as clap::CommandFactory>::command()
        .get_version()
        .unwrap_or("unknown")
        .to_string();
    meta.insert("marta_version".to_string(), version);
    if let Some(why) = l.damage() {
        meta.insert("damage".to_string(), why);
    }
    mcap.write_metadata("marta.run", meta)?;
    let attach = |name: &str, media_type: &str, data: &[u8]| {
        mcap.attach(&McapAttachment {
            log_time: t0,
            create_time: t0,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: Cow::Borrowed(data),
        })
    };
    attach("marta.toml", "application/toml", cfg.source_text.as_bytes())?;
    attach(&urdf_name, "application/xml", cfg.urdf.text.as_bytes())?;
    if let Some(c) = &contract {
        attach("policy-contract.json", "application/json", c.as_bytes())?;
    }
    for r in &l.records {
        channels.log(r);
    }
    mcap.close()?;
    Ok(())
}
