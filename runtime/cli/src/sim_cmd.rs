//! `marta sim ...` and `marta bench sim`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use marta_runtime::boundary::{JointTargets, Robot, SensorFrame};
use marta_sim::model::RobotModel;
use marta_sim::{JointKind, SimConfig, SimRobot};
use serde::Serialize;

use crate::load_config;

/// `marta sim ...`
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Hold the neutral pose under servo control and print a summary.
    Stand(StandArgs),
    /// Serve the robot's serial devices (servo buses, UM7, foot boards), simulated, on
    /// pseudo-terminals.
    Serve(crate::serve_cmd::ServeArgs),
}

/// Options shared by the simulator commands.
#[derive(Debug, Args)]
pub struct WorldArgs {
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    config: PathBuf,
    /// Physics step, s, in [0.0001, 0.01].
    #[arg(long, default_value_t = 0.001, allow_hyphen_values = true, value_parser = crate::args::f64_in(1e-4, 0.01))]
    physics_dt: f64,
    /// rapier joint kind.
    #[arg(long, value_enum, default_value_t = Kind::Impulse)]
    joint_kind: Kind,
    /// Seed of the sensor noise, in [0, 18446744073709551615].
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, value_parser = crate::args::int_in(0u64, u64::MAX))]
    seed: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
enum Kind {
    Impulse,
    Multibody,
}

impl From<Kind> for JointKind {
    fn from(k: Kind) -> Self {
        match k {
            Kind::Impulse => JointKind::Impulse,
            Kind::Multibody => JointKind::Multibody,
        }
    }
}

impl WorldArgs {
    /// `--seconds` and `--period` each have their range; together they must give at
    /// least one control step, and a control period no shorter than the physics step.
    fn check_period(&self, seconds: f64, period: f64) -> anyhow::Result<()> {
        // Both comparisons fail on NaN (the parsers refuse it before this).
        if period.partial_cmp(&self.physics_dt).is_none_or(|o| o.is_lt()) {
            return Err(crate::exit::usage(format!(
                "--period {period} s is shorter than --physics-dt {} s",
                self.physics_dt
            )));
        }
        if period.partial_cmp(&seconds).is_none_or(|o| o.is_gt()) {
            return Err(crate::exit::usage(format!(
                "--period {period} s is longer than --seconds {seconds} s: no control step would run"
            )));
        }
        Ok(())
    }

    fn sim_config(&self, kind: Kind) -> SimConfig {
        SimConfig {
            physics_dt_s: self.physics_dt,
            joint_kind: kind.into(),
            seed: self.seed,
            ..SimConfig::default()
        }
    }
}

/// `marta sim stand`
#[derive(Debug, Args)]
pub struct StandArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Simulated seconds, in [0.01, 3600].
    #[arg(long, default_value_t = 10.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.01, 3600.0))]
    seconds: f64,
    /// Control period, s, in [0.001, 0.1] (at least the physics step, at most --seconds).
    #[arg(long, default_value_t = 0.01, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.001, 0.1))]
    period: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Run a `marta sim` command.
pub fn run(cmd: SimCommand) -> anyhow::Result<()> {
    match cmd {
        SimCommand::Serve(a) => crate::serve_cmd::run(a),
        SimCommand::Stand(a) => {
            a.world.check_period(a.seconds, a.period)?;
            let cfg = Arc::new(load_config(&a.world.config)?);
            let mut robot = SimRobot::new(cfg, a.world.sim_config(a.world.joint_kind))?;
            let report = marta_sim::stand::stand(&mut robot, a.seconds, a.period)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!(
                    "{}: chest {:.3} m (start {:.3}), tilt {:.2} deg, pelvis drift {:.1} mm, feet {:.1} N = {:.3} m g, worst tracking {:.2} deg ({})",
                    if report.upright { "upright" } else { "FALLEN" },
                    report.chest_height_m,
                    report.chest_height_start_m,
                    report.final_tilt_deg,
                    report.pelvis_drift_m * 1e3,
                    report.foot_force_sum_n,
                    report.foot_force_ratio,
                    report.worst_tracking_error_deg,
                    report.worst_tracking_joint
                );
            }
            if !report.upright {
                bail!("the robot fell");
            }
            Ok(())
        }
    }
}

/// `marta bench sim`
#[derive(Debug, Args)]
pub struct BenchSimArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Simulated seconds per world, in [0.01, 3600].
    #[arg(long, default_value_t = 10.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.01, 3600.0))]
    seconds: f64,
    /// Control period, s, in [0.001, 0.1] (one read + write per period; at least the
    /// physics step, at most --seconds).
    #[arg(long, default_value_t = 0.01, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.001, 0.1))]
    period: f64,
    /// Thread counts to run (one world per thread), each in [1, 256]; default 1 and
    /// every core.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_parser = crate::args::int_in(1usize, 256))]
    threads: Vec<usize>,
    /// Benchmark both joint kinds (impulse and multibody) instead of --joint-kind.
    #[arg(long)]
    both_kinds: bool,
    /// Also run the MuJoCo reference (scripts/bench_mujoco.py) on the same robot,
    /// timestep and standing controller, and report the ratio.
    #[arg(long)]
    mujoco: bool,
    /// Python interpreter for --mujoco (default: the project's .venv-mujoco, made by `bash
    /// scripts/setup-python.sh --mujoco`, else python3).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
struct ThreadRun {
    threads: usize,
    physics_steps_per_s: f64,
    physics_steps_per_s_per_thread: f64,
    control_steps_per_s: f64,
    realtime_factor: f64,
    upright_all: bool,
}

#[derive(Debug, Serialize)]
struct KindRuns {
    joint_kind: Kind,
    physics_dt_s: f64,
    control_period_s: f64,
    seconds: f64,
    bodies: usize,
    runs: Vec<ThreadRun>,
}

#[derive(Debug, Serialize)]
struct BenchReport {
    engine: &'static str,
    cores: usize,
    kinds: Vec<KindRuns>,
    #[serde(skip_serializing_if = "Option::is_none")]
    mujoco: Option<serde_json::Value>,
    /// rapier physics steps/s per core / MuJoCo's, one thread (first kind).
    #[serde(skip_serializing_if = "Option::is_none")]
    ratio_vs_mujoco_1_thread: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ratio_vs_mujoco_2_threads: Option<f64>,
}

/// One world standing for `seconds`: (physics steps, control steps, wall s, upright).
fn stand_world(
    cfg: Arc<marta_config::RobotConfig>,
    model: Arc<RobotModel>,
    sim: SimConfig,
    seconds: f64,
    period: f64,
) -> anyhow::Result<(u64, u64, f64, bool)> {
    let mut robot = SimRobot::with_model(cfg.clone(), model, sim)?;
    let targets = JointTargets::from_pose(&cfg.neutral_pose());
    let mut frame = SensorFrame::default();
    robot.enable(true)?;
    let period_ns = (period * 1e9).round() as u64;
    let cycles = (seconds / period).round() as u64;
    let z0 = robot.link_pose(0).translation.z;
    let start = Instant::now();
    for k in 1..=cycles {
        robot.read(&mut frame)?;
        robot.write(&targets)?;
        robot.sleep_until_ns(k * period_ns)?;
    }
    let wall = start.elapsed().as_secs_f64();
    let upright = robot.link_pose(0).translation.z > z0 - 0.05;
    Ok((robot.physics_steps(), cycles, wall, upright))
}

/// Run `marta bench sim`.
pub fn bench(a: BenchSimArgs) -> anyhow::Result<()> {
    a.world.check_period(a.seconds, a.period)?;
    let cfg = Arc::new(load_config(&a.world.config)?);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if a.threads.is_empty() {
        let mut t = vec![1, cores];
        t.dedup();
        t
    } else {
        a.threads.clone()
    };
    let kinds = if a.both_kinds {
        vec![Kind::Impulse, Kind::Multibody]
    } else {
        vec![a.world.joint_kind]
    };
    let model = Arc::new(RobotModel::new(&cfg)?);
    let mut out = Vec::new();
    for kind in kinds {
        let sim = a.world.sim_config(kind);
        let mut runs = Vec::new();
        for &n in &threads {
            let results: Vec<anyhow::Result<(u64, u64, f64, bool)>> = std::thread::scope(|s| {
                let handles: Vec<_> = (0..n)
                    .map(|_| {
                        let (cfg, model, sim) = (cfg.clone(), model.clone(), sim.clone());
                        s.spawn(move || stand_world(cfg, model, sim, a.seconds, a.period))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("bench thread panicked"))
                    .collect()
            });
            let results = results.into_iter().collect::<anyhow::Result<Vec<_>>>()?;
            let wall = results.iter().map(|r| r.2).fold(0.0, f64::max);
            let steps: u64 = results.iter().map(|r| r.0).sum();
            let control: u64 = results.iter().map(|r| r.1).sum();
            let per_thread = results.iter().map(|r| r.0 as f64 / r.2).sum::<f64>() / n as f64;
            let run = ThreadRun {
                threads: n,
                physics_steps_per_s: steps as f64 / wall,
                physics_steps_per_s_per_thread: per_thread,
                control_steps_per_s: control as f64 / wall,
                realtime_factor: a.seconds / (results.iter().map(|r| r.2).sum::<f64>() / n as f64),
                upright_all: results.iter().all(|r| r.3),
            };
            if !a.json {
                eprintln!(
                    "{kind:?}, {n} thread(s): {:.0} physics steps/s ({:.0} per thread), {:.0} control steps/s, real-time factor {:.1} per world",
                    run.physics_steps_per_s, run.physics_steps_per_s_per_thread, run.control_steps_per_s, run.realtime_factor
                );
            }
            runs.push(run);
        }
        out.push(KindRuns {
            joint_kind: kind,
            physics_dt_s: a.world.physics_dt,
            control_period_s: a.period,
            seconds: a.seconds,
            bodies: model.links.len(),
            runs,
        });
    }
    let mut report = BenchReport {
        engine: "rapier3d 0.36",
        cores,
        kinds: out,
        mujoco: None,
        ratio_vs_mujoco_1_thread: None,
        ratio_vs_mujoco_2_threads: None,
    };
    if a.mujoco {
        let mj = run_mujoco(a.python.as_deref(), &a.world.config, a.seconds)?;
        let per_process = |n: u64| {
            mj["runs"]
                .as_array()
                .and_then(|r| r.iter().find(|x| x["processes"].as_u64() == Some(n)))
                .and_then(|x| x["physics_steps_per_s_per_process"].as_f64())
        };
        let ours = |n: usize| {
            report.kinds[0]
                .runs
                .iter()
                .find(|r| r.threads == n)
                .map(|r| r.physics_steps_per_s_per_thread)
        };
        report.ratio_vs_mujoco_1_thread = ours(1).zip(per_process(1)).map(|(a, b)| a / b);
        report.ratio_vs_mujoco_2_threads = ours(2).zip(per_process(2)).map(|(a, b)| a / b);
        report.mujoco = Some(mj);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if let Some(r) = report.ratio_vs_mujoco_1_thread {
        eprintln!("rapier / MuJoCo physics steps/s per core, 1 thread: {r:.2}");
    }
    Ok(())
}

/// The checkout's `relative` ([`crate::paths`]).
fn repo_file(relative: &str) -> PathBuf {
    crate::paths::in_checkout(relative)
}

fn run_mujoco(python: Option<&Path>, config: &Path, seconds: f64) -> anyhow::Result<serde_json::Value> {
    let venv = repo_file(".venv-mujoco/bin/python");
    let python = python
        .map(Path::to_path_buf)
        .unwrap_or(if venv.exists() { venv } else { "python3".into() });
    let script = repo_file("scripts/bench_mujoco.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        .args(["--pads", "--seconds", &seconds.to_string(), "--config"])
        .arg(config)
        .arg("--urdf")
        .arg(repo_file("firmware-config/urdf/marta.urdf"))
        .output()
        .with_context(|| format!("running {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed ({}): {}",
            script.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        );
    }
    serde_json::from_slice(&out.stdout).context("parsing the MuJoCo bench's JSON")
}
