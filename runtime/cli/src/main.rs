//! `marta`: the command line of the Marta kick runtime.
//!
//! ```text
//! marta sim stand  [--config marta.toml] [--seconds S] [--json]   hold the neutral pose in the simulator
//! marta bench sim  [--config marta.toml] [--seconds S] [--json]   physics/control steps per second
//! marta bench bus  [--config marta.toml] [--json]                 bus wire-time bound vs achieved cycle
//! marta sim serve  [--json] [--protocol2 BUS] [--wire-time]       virtual servo buses, UM7, feet on ptys
//! marta servo scan|provision|verify                               Dynamixel scan and provisioning
//! marta eval --policy P [--episodes N] [--plots DIR] [--json]     evaluate a kick policy (Table 4)
//! ```
//! A bad configuration prints every problem it has and exits with status 2.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

// First: its `println!`/`print!` (EPIPE is a clean end, not a panic) shadow std's in every
// module below.
#[macro_use]
mod out;

#[cfg(feature = "sim")]
mod bench_bus;
#[cfg(feature = "sim")]
mod bench_loop;
#[cfg(feature = "sim")]
mod eval_cmd;
mod log_cmd;
#[cfg(feature = "sim")]
mod log_plot;
#[cfg(feature = "sim")]
mod motion_cmd;
#[cfg(feature = "sim")]
mod plot;
mod policy_cmd;
mod run_cmd;
#[cfg(feature = "sim")]
mod serve_cmd;
mod servo_cmd;
#[cfg(feature = "sim")]
mod sim_cmd;

/// The Marta kick runtime.
#[derive(Debug, Parser)]
#[command(name = "marta", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The rapier simulator of Marta.
    #[cfg(feature = "sim")]
    Sim {
        #[command(subcommand)]
        command: sim_cmd::SimCommand,
    },
    /// Reference motions: retarget a human kick to Marta, plot it, replay it.
    #[cfg(feature = "sim")]
    Motion {
        #[command(subcommand)]
        command: motion_cmd::MotionCommand,
    },
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Run a policy through the control loop (the simulator is the default robot).
    Run(run_cmd::RunArgs),
    /// Evaluate a kick policy over seeded simulated episodes (thesis Table 4): upright,
    /// ball travel, foot-ball distance, pose and ankle tracking; plots.
    #[cfg(feature = "sim")]
    Eval(eval_cmd::EvalArgs),
    /// Flight logs: export (MCAP, CSV), plot, info.
    Log {
        #[command(subcommand)]
        command: log_cmd::LogCommand,
    },
    /// Policy contract and policy files.
    Policy {
        #[command(subcommand)]
        command: policy_cmd::PolicyCommand,
    },
    /// Dynamixel servos: scan a port, provision and verify against marta.toml.
    Servo {
        #[command(subcommand)]
        command: servo_cmd::ServoCommand,
    },
    /// Load and validate a robot configuration; print a summary.
    Config {
        /// The robot configuration.
        #[arg(long, default_value_os_t = marta_config::default_config_path())]
        config: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Physics steps/s, control steps/s and real-time factor of the simulator, on one
    /// thread and with one world per thread.
    #[cfg(feature = "sim")]
    Sim(sim_cmd::BenchSimArgs),
    /// Wire-time bound of one control cycle per bus, and the cycle achieved against the
    /// virtual buses with wire-time emulation.
    #[cfg(feature = "sim")]
    Bus(bench_bus::BenchBusArgs),
    /// Per-cycle compute with a 2 x 512 MLP policy, inference (native evaluator, tract,
    /// onnxruntime), and period jitter in real-time mode against the simulator.
    #[cfg(feature = "sim")]
    Loop(bench_loop::BenchLoopArgs),
}

/// Load the robot configuration; on failure the error (every problem, located) is the message.
pub fn load_config(path: &std::path::Path) -> anyhow::Result<marta_config::RobotConfig> {
    marta_config::load(path).map_err(|e| anyhow::Error::new(ConfigFailure(e)))
}

/// Marks an error as a configuration error (exit status 2).
#[derive(Debug)]
struct ConfigFailure(marta_config::ConfigError);

impl std::fmt::Display for ConfigFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for ConfigFailure {}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        #[cfg(feature = "sim")]
        Command::Sim { command } => sim_cmd::run(command),
        #[cfg(feature = "sim")]
        Command::Motion { command } => motion_cmd::run(command),
        Command::Bench { command } => match command {
            #[cfg(feature = "sim")]
            BenchCommand::Sim(args) => sim_cmd::bench(args),
            #[cfg(feature = "sim")]
            BenchCommand::Bus(args) => bench_bus::run(args),
            #[cfg(feature = "sim")]
            BenchCommand::Loop(args) => bench_loop::run(args),
        },
        Command::Policy { command } => policy_cmd::run(command),
        Command::Servo { command } => servo_cmd::run(command),
        Command::Run(args) => run_cmd::run(args),
        #[cfg(feature = "sim")]
        Command::Eval(args) => eval_cmd::run(args),
        Command::Log { command } => log_cmd::run(command),
        Command::Config { config } => load_config(&config).map(|cfg| {
            println!(
                "{}: robot \"{}\", {} joints on {} buses, URDF {:.2} kg, fingerprint {:016x}",
                config.display(),
                cfg.name,
                cfg.joints.len(),
                cfg.buses.len(),
                cfg.urdf.total_mass_kg(),
                cfg.fingerprint()
            );
        }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<ConfigFailure>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
