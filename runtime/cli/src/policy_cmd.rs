//! `marta policy ...`: the contract a policy must carry, and checking a policy file.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use marta_runtime::contract::{check_rate_hz, Contract, ACTION_SIZE, OBS_LAYOUT, OBS_SIZE};
use marta_runtime::policy::Policy;

use crate::load_config;

/// `marta policy ...`
#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Print the contract metadata a policy for this robot must carry (JSON); the
    /// export tools embed exactly this.
    Contract(ContractArgs),
    /// Load a policy, check its contract against the robot and report how it runs.
    Check(CheckArgs),
    /// Run a policy on observations from a JSON file (`[[103 values], ...]`) and print
    /// its actions as JSON: the runtime's own inference, for parity checks of exporters.
    Infer(InferArgs),
}

/// `marta policy infer`
#[derive(Debug, Args)]
pub struct InferArgs {
    /// The ONNX policy.
    #[arg(long)]
    pub policy: PathBuf,
    /// JSON output (what this command always prints; accepted like every command's).
    #[arg(long)]
    pub json: bool,
    /// Observations: a JSON array of arrays of the contract's observation size.
    #[arg(long)]
    pub obs: PathBuf,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
}

/// Robot and rate of a contract.
#[derive(Debug, Args)]
pub struct ContractArgs {
    /// JSON output (what this command always prints; accepted like every command's).
    #[arg(long)]
    pub json: bool,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// Control rate the policy runs at, Hz, in [1, 1000].
    #[arg(long, default_value_t = 50.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 1000.0))]
    pub rate: f64,
    /// Reference clip id.
    #[arg(long, default_value = "")]
    pub clip: String,
    /// Reference clip duration, s, in [0, 600] (the phase input runs over it; 0: no clip).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 600.0))]
    pub clip_duration: f64,
    /// A reference motion (`marta motion retarget` output): sets the clip id, its
    /// duration and the start pose (the clip's first frame) instead.
    #[cfg(feature = "sim")]
    #[arg(long, conflicts_with_all = ["clip", "clip_duration"])]
    pub reference: Option<PathBuf>,
    /// With `--reference`: the policy's start pose, the clip's first frame (`clip`) or
    /// the robot's neutral pose (`neutral`, for policies trained to start from standing).
    #[cfg(feature = "sim")]
    #[arg(long, default_value = "clip", value_parser = ["clip", "neutral"], requires = "reference")]
    pub start_pose: String,
    /// The stand after its one pass over the clip the policy trains on, s, in [0, 60]
    /// (`marta.trained_stand_s`: the deployed loop's default settle); absent: a clip that
    /// loops over the episode.
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(0.0, 60.0))]
    pub trained_stand: Option<f64>,
}

/// `marta policy check`
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The ONNX policy.
    #[arg(long)]
    pub policy: PathBuf,
    /// The robot configuration.
    #[arg(long, default_value_os_t = crate::paths::default_config())]
    pub config: PathBuf,
    /// Control rate it will run at, Hz, in [1, 1000] (default: the policy's own).
    #[arg(long, allow_hyphen_values = true, value_parser = crate::args::f64_in(1.0, 1000.0))]
    pub rate: Option<f64>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The contract the robot expects of a policy at `rate_hz` (start pose: neutral).
pub fn expected_contract(cfg: &marta_config::RobotConfig, rate_hz: f64, clip: &str, clip_duration_s: f64) -> Contract {
    Contract::for_robot(cfg, 1.0 / rate_hz, clip, clip_duration_s, &cfg.neutral_pose())
}

/// The contract the robot expects of the policy file `bytes` at `rate_hz`
/// ([`Contract::for_policy_file`]); the rate is checked ([`check_rate_hz`]).
pub fn expected_for_file(
    cfg: &marta_config::RobotConfig,
    rate_hz: f64,
    path: &std::path::Path,
    bytes: &[u8],
) -> anyhow::Result<Contract> {
    check_rate_hz(rate_hz).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let file = marta_runtime::policy::read_contract(path, bytes)?;
    Ok(Contract::for_policy_file(cfg, 1.0 / rate_hz, &file))
}

/// A policy file loaded and checked against the robot.
pub struct LoadedPolicy {
    /// The policy.
    pub policy: Policy,
    /// The rate it runs at, Hz.
    pub rate_hz: f64,
    /// The contract it was checked against.
    pub expected: Contract,
    /// The file's bytes (for more copies of the policy, one per thread).
    pub bytes: Vec<u8>,
}

/// The one way `marta policy check`, `policy infer`, `run` and `eval` load a policy, so
/// that a file one of them refuses, the others refuse with the same line: read it, take
/// the rate asked for or the file's own, check the rate ([`check_rate_hz`]), then the
/// contract, start pose and graph ([`Policy::from_bytes`]), all before torque is enabled.
pub fn load_policy(cfg: &marta_config::RobotConfig, path: &Path, rate_hz: Option<f64>) -> anyhow::Result<LoadedPolicy> {
    // A refused policy is a bad input file (exit status 4).
    load_policy_file(cfg, path, rate_hz).map_err(|e| match crate::exit::Status::of(&e) {
        crate::exit::Status::Failure => crate::exit::with(crate::exit::Status::Input, e),
        _ => e,
    })
}

fn load_policy_file(
    cfg: &marta_config::RobotConfig,
    path: &Path,
    rate_hz: Option<f64>,
) -> anyhow::Result<LoadedPolicy> {
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("cannot read policy {}: {e}", path.display()))?;
    let rate_hz = match rate_hz {
        Some(r) => r,
        None => peek_rate(path, &bytes, cfg)?,
    };
    let expected = expected_for_file(cfg, rate_hz, path, &bytes)?;
    let policy = Policy::from_bytes(path, &bytes, &expected)?;
    // What the buses cannot take, before any run turns torque on.
    if let Some(problem) = policy.contract().gains_for(cfg).servo_problem(cfg) {
        anyhow::bail!("policy {}: {problem}", path.display());
    }
    Ok(LoadedPolicy {
        policy,
        rate_hz,
        expected,
        bytes,
    })
}

/// Run a `marta policy` command.
pub fn run(cmd: PolicyCommand) -> anyhow::Result<()> {
    match cmd {
        PolicyCommand::Contract(a) => {
            check_rate_hz(a.rate).map_err(|e| anyhow::anyhow!("--rate: {e}"))?;
            let cfg = load_config(&a.config)?;
            #[allow(unused_mut)] // only changed with the simulator's reference loader
            let mut c = expected_contract(&cfg, a.rate, &a.clip, a.clip_duration);
            #[cfg(feature = "sim")]
            if let Some(path) = &a.reference {
                let r = marta_sim::motion::reference::ReferenceMotion::load_checked(path, &cfg)?;
                let q0 = if a.start_pose == "neutral" {
                    cfg.neutral_pose()
                } else {
                    r.frames()[0].q
                };
                let start: [f64; marta_config::JOINT_COUNT] =
                    std::array::from_fn(|j| q0[j].clamp(cfg.joints[j].min_rad, cfg.joints[j].max_rad));
                c = Contract::for_robot(&cfg, 1.0 / a.rate, &r.meta.clip_id, r.duration_s(), &start);
                // The schedule the reference carries (or the configured gains), checked above.
                c.gain_profile = Some(r.gain_profile(&cfg));
                // The ball where the reference has it, in the contract's frame.
                let model = marta_sim::model::RobotModel::new(&cfg)?;
                let [bx, by, _] = r.meta.retarget.ball_m;
                c.ball_offset_m = marta_sim::robot::ball_offset_at(&model, &cfg, [bx, by]);
            }
            c.trained_stand_s = a.trained_stand;
            let metadata: serde_json::Map<String, serde_json::Value> = c
                .to_metadata()
                .into_iter()
                .map(|(k, v)| (k, serde_json::Value::String(v)))
                .collect();
            let layout: Vec<serde_json::Value> = OBS_LAYOUT
                .iter()
                .map(|f| serde_json::json!({"name": f.name, "size": f.size}))
                .collect();
            let centre: Vec<f64> = cfg.joints.iter().map(|j| j.centre_rad()).collect();
            let half: Vec<f64> = cfg.joints.iter().map(|j| j.half_range_rad()).collect();
            let out = serde_json::json!({
                "metadata": metadata,
                "obs_size": OBS_SIZE,
                "action_size": ACTION_SIZE,
                "obs_layout": layout,
                "action_centre_rad": centre,
                "action_half_range_rad": half,
                "neutral_pose_rad": cfg.neutral_pose().to_vec(),
            });
            println!("{}", serde_json::to_string_pretty(&out)?);
            Ok(())
        }
        PolicyCommand::Check(a) => {
            let cfg = load_config(&a.config)?;
            let LoadedPolicy {
                mut policy, rate_hz, ..
            } = load_policy(&cfg, &a.policy, a.rate)?;
            let parity = policy.parity_with_tract(64)?;
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "policy": a.policy.display().to_string(),
                        "ok": true,
                        "contract_version": policy.contract().version,
                        "rate_hz": rate_hz,
                        "reference_clip": policy.contract().reference_clip,
                        "backend": policy.backend().to_string(),
                        "widths": policy.widths(),
                        "parity_max_abs": parity,
                    })
                );
                return Ok(());
            }
            println!(
                "{}: contract v{} ok at {rate_hz} Hz, clip \"{}\", backend {} {:?}, |native - tract| <= {parity:e}",
                a.policy.display(),
                policy.contract().version,
                policy.contract().reference_clip,
                policy.backend(),
                policy.widths().unwrap_or_default()
            );
            Ok(())
        }
        PolicyCommand::Infer(a) => {
            let cfg = load_config(&a.config)?;
            let mut policy = load_policy(&cfg, &a.policy, None)?.policy;
            let text = std::fs::read_to_string(&a.obs)
                .map_err(|e| crate::exit::input(anyhow::anyhow!("cannot read {}: {e}", a.obs.display())))?;
            let rows: Vec<Vec<f32>> = serde_json::from_str(&text).map_err(|e| {
                crate::exit::input(anyhow::anyhow!(
                    "{}: not a JSON array of observations: {e}",
                    a.obs.display()
                ))
            })?;
            let mut out = Vec::with_capacity(rows.len());
            for (i, row) in rows.iter().enumerate() {
                let obs: &[f32; OBS_SIZE] = row.as_slice().try_into().map_err(|_| {
                    crate::exit::input(anyhow::anyhow!(
                        "{}: observation {i} has {} values, the contract's has {OBS_SIZE}",
                        a.obs.display(),
                        row.len()
                    ))
                })?;
                let mut act = [0f32; ACTION_SIZE];
                policy.infer(obs, &mut act)?;
                out.push(act.to_vec());
            }
            let report = serde_json::json!({"backend": policy.backend(), "actions": out});
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
    }
}

/// The control rate recorded in a policy's metadata, Hz (the metadata reader refuses a
/// period that is not finite or shorter than `1 / MAX_RATE_HZ`).
pub fn peek_rate(path: &std::path::Path, bytes: &[u8], _cfg: &marta_config::RobotConfig) -> anyhow::Result<f64> {
    let c = marta_runtime::policy::read_contract(path, bytes)?;
    let rate = 1.0 / c.control_period_s;
    check_rate_hz(rate).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(rate)
}
