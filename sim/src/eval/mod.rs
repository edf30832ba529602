//! The evaluation engine of `marta eval` (thesis Table 4): seeded episodes of a kick
//! policy through the runtime's own control loop (ramp, one kick, hold) on the simulated
//! robot, and their metrics. The CLI (`runtime/cli/src/eval_cmd.rs`) keeps the arguments,
//! the report and the plots.
//!
//! Each episode is a fresh [`SimRobot`] (default settings, noise on, seed `seed + i`, the
//! ball at the policy's contract offset, as in training) standing at the neutral pose;
//! with [`EvalSetup::randomize`] its world is drawn from the `[randomize]` ranges and the
//! episode's seed, as training draws it ([`crate::randomize`]), and the draw is kept in
//! the episode's metrics. A
//! [`Recording`] wrapper around it implements the [`Robot`] boundary and keeps a
//! [`Snapshot`] of the true state at every `read`, i.e. once per control cycle. The metrics
//! use the training environment's definitions and the `[safety]` table's upright
//! ([`EvalProbe::is_upright`], judged at the end of the hold).
//!
//! Episodes run on threads, one policy per thread; results are in episode order and the
//! same seed gives the same per-episode metrics bit for bit.
//!
//! An [`EpisodeRecorder`] ([`run_episodes_recorded`]) gets each episode's flight-log records
//! through the runtime's recorder, as `marta run --log` writes them (the simulator's truth
//! included): `marta eval --foxglove` serves them live, `marta eval --video` animates them.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use marta_config::config::RandomizeRanges;
use marta_config::RobotConfig;
use marta_runtime::boundary::{JointTargets, Robot, SensorFrame, SimTruth};
use marta_runtime::contract::{Contract, ObservationBuilder};
use marta_runtime::control::{ControlLoop, EndedBy, LoopConfig, LoopError, LoopReport};
use marta_runtime::policy::{Policy, PolicyError};
use marta_runtime::recorder::Recorder;
use marta_runtime::safety::{Guard, SafetyConfig};
use serde::Serialize;

use crate::env::HIT_DISPLACEMENT_M;
use crate::eval_support::{EvalProbe, Snapshot};
use crate::model::RobotModel;
use crate::motion::keypoints::Keypoint;
use crate::motion::reference::ReferenceMotion;
use crate::randomize::Randomization;
use crate::{Push, SimConfig, SimError, SimRobot};

pub mod mujoco;

use mujoco::{EpisodeWorld, MujocoError, MujocoRobot, MujocoServer, MujocoSettings};

/// Runs whose tracks are kept (for the top-view trajectory plots).
pub const PLOTTED_RUNS: usize = 20;

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The simulator could not be built.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The policy could not be loaded on a thread.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// An episode was not run (a thread ended early).
    #[error("episode {0} was not run")]
    NotRun(usize),
    /// The policy and the reference motion do not belong together.
    #[error("{0}")]
    Mismatch(String),
    /// The MuJoCo world failed (start, protocol, or a refused reset).
    #[error(transparent)]
    Mujoco(#[from] MujocoError),
}

/// The physics engine an evaluation runs in.
#[derive(Debug, Clone, Default)]
pub enum Engine {
    /// The project's rapier simulator ([`SimRobot`]).
    #[default]
    Rapier,
    /// MuJoCo, in its own process ([`mujoco`]).
    Mujoco(MujocoSettings),
}

impl Engine {
    /// `"rapier"` or `"mujoco"`.
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Rapier => "rapier",
            Engine::Mujoco(_) => "mujoco",
        }
    }
}

/// `marta eval --push`: a horizontal impulse on the torso at a random instant of the
/// reference's single support.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PushSpec {
    /// Impulse, N s.
    pub impulse_n_s: f64,
    /// The reference's single support, `(first, last)` clip time, s ([`single_support`]).
    pub window_s: (f64, f64),
}

impl PushSpec {
    /// A push of `impulse_n_s` in `reference`'s single support; `None` when its kicking
    /// foot never leaves the ground (nowhere to push).
    pub fn in_single_support(impulse_n_s: f64, reference: &ReferenceMotion) -> Option<Self> {
        single_support(reference).map(|window_s| PushSpec { impulse_n_s, window_s })
    }
}

/// One episode's push, as applied (in the episode's JSON).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AppliedPush {
    /// Impulse, N s.
    pub impulse_n_s: f64,
    /// Direction in the world's xy plane, rad from +x (the robot's forward) toward +y.
    pub direction_rad: f64,
    /// The instant, s of the clip (0 = the kick's first policy cycle, as it happened).
    pub clip_t_s: f64,
    /// The instant, s of the episode's clock.
    pub t_s: f64,
}

/// One episode's metrics.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeMetrics {
    /// Episode index.
    pub episode: usize,
    /// Simulator seed.
    pub seed: u64,
    /// At the end (after the hold) upright by the `[safety]` table: torso tilt < 20 deg and
    /// every fall link at >= 0.8 of its standing height.
    pub upright: bool,
    /// Ball xy displacement from its start, at the end, m.
    pub ball_travel_m: f64,
    /// Minimum right foot to ball distance over the episode, m.
    pub min_foot_ball_m: f64,
    /// The ball moved more than 1 cm at some point.
    pub hit: bool,
    /// Torso link height at the end, m.
    pub chest_height_m: f64,
    /// Torso tilt at the end, deg.
    pub tilt_deg: f64,
    /// Lowest fall link height over its standing height, at the end.
    pub min_fall_ratio: f64,
    /// RMS joint-angle error to the reference over the policy phase, deg.
    pub pose_rmse_deg: Option<f64>,
    /// Mean of the right and left ankle errors, m.
    pub ankle_error_m: Option<f64>,
    /// Mean right ankle position error to the (aligned) reference, m.
    pub right_ankle_error_m: Option<f64>,
    /// Mean left ankle position error, m.
    pub left_ankle_error_m: Option<f64>,
    /// Ramp cycles.
    pub ramp_cycles: u64,
    /// Policy cycles.
    pub policy_cycles: u64,
    /// Hold cycles.
    pub hold_cycles: u64,
    /// The loop's end reason ([`EndedBy`]).
    pub ended_by: String,
    /// The loop's faults, one line each.
    pub faults: Vec<String>,
    /// This episode's domain randomisation draw (with `--randomize`; absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub randomization: Option<Randomization>,
    /// Seconds from the kick's first frame (the first policy cycle) to the last policy
    /// cycle.
    pub cycle_s: f64,
    /// Seconds from the kick's first frame to the first sample with a foot-ball
    /// contact (right foot within 5 mm of the ball) or, without one, the ball's first
    /// move of more than [`HIT_DISPLACEMENT_M`]; `None`: never.
    pub contact_s: Option<f64>,
    /// The push of `--push` (absent without one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub push: Option<AppliedPush>,
}

/// The policy-phase trajectories of one episode kept for the plots: `(pelvis, left
/// ankle, right ankle)` xy per cycle.
pub type Track = Vec<[[f64; 2]; 3]>;

/// What an episode returns: its metrics, and its track when it is one of the plotted runs.
pub type EpisodeResult = Result<(EpisodeMetrics, Option<Track>), EvalError>;

/// Everything an episode needs, shared by the threads.
pub struct EvalSetup<'a> {
    /// The robot.
    pub cfg: &'a Arc<RobotConfig>,
    /// Its model.
    pub model: &'a Arc<RobotModel>,
    /// The metrics' probe of the model.
    pub probe: &'a EvalProbe,
    /// The reference motion the policy imitates.
    pub reference: &'a ReferenceMotion,
    /// The loop's settings of an episode (ramp, one kick, hold).
    pub lc: LoopConfig,
    /// Control period, s.
    pub period_s: f64,
    /// Seed of episode 0.
    pub seed: u64,
    /// Multiplies every servo's stall torque.
    pub torque_scale: f64,
    /// Domain randomisation: each episode's world drawn from these ranges (the robot
    /// config's `[randomize]` table) and its seed; `None`: the nominal robot.
    pub randomize: Option<RandomizeRanges>,
    /// The physics engine.
    pub engine: Engine,
    /// A push in each episode's single support.
    pub push: Option<PushSpec>,
    /// What the rapier servos' D register acts on (MuJoCo's: [`MujocoSettings`]).
    pub d_reading: crate::servo::DTermReading,
}

/// Foot-ball distance under which the foot touches the ball, m (`contact_s`).
pub const CONTACT_DISTANCE_M: f64 = 0.005;
/// The kicking foot is off the ground (the reference's single support) when its ankle is
/// this much above where it stands at frame 0, m.
pub const SWING_CLEARANCE_M: f64 = 0.01;

/// The reference's single support, `(first, last)` clip time, s: the frames where the
/// right (kicking) ankle is more than [`SWING_CLEARANCE_M`] above its frame-0 height.
/// `None` when the foot never leaves the ground.
pub fn single_support(reference: &ReferenceMotion) -> Option<(f64, f64)> {
    let k = Keypoint::RightAnkle.index();
    let z0 = reference.frames().first()?.robot_points[k].z;
    let swing: Vec<f64> = reference
        .frames()
        .iter()
        .filter(|f| f.robot_points[k].z - z0 > SWING_CLEARANCE_M)
        .map(|f| f.t_s)
        .collect();
    Some((*swing.first()?, *swing.last()?))
}

/// Episode `seed`'s push: a direction and an instant of the single support, drawn from
/// the seed alone (the same in both engines).
pub fn draw_push(spec: &PushSpec, seed: u64, clip_start_s: f64) -> AppliedPush {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
    let (first, last) = spec.window_s;
    let clip_t_s = first + (last - first) * rng.random::<f64>();
    let direction_rad = std::f64::consts::TAU * rng.random::<f64>();
    AppliedPush {
        impulse_n_s: spec.impulse_n_s,
        direction_rad,
        clip_t_s,
        t_s: clip_start_s + clip_t_s,
    }
}

/// A [`SimRobot`] that records a [`Snapshot`] at every `read`.
pub struct Recording<'r> {
    robot: SimRobot,
    probe: &'r EvalProbe,
    samples: Vec<Snapshot>,
}

impl Robot for Recording<'_> {
    type Error = SimError;

    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), SimError> {
        self.robot.read(frame)?;
        self.samples.push(self.probe.snapshot(&self.robot));
        Ok(())
    }

    fn write(&mut self, targets: &JointTargets) -> Result<(), SimError> {
        self.robot.write(targets)
    }

    fn enable(&mut self, on: bool) -> Result<(), SimError> {
        self.robot.enable(on)
    }

    fn write_gains(&mut self, gains: &marta_runtime::gains::PositionGains) -> Result<(), SimError> {
        self.robot.write_gains(gains)
    }

    fn now_ns(&self) -> u64 {
        self.robot.now_ns()
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) -> Result<(), SimError> {
        self.robot.sleep_until_ns(deadline_ns)
    }

    fn sim_truth(&self) -> Option<SimTruth> {
        self.robot.sim_truth()
    }
}

/// A policy made for another clip is refused; a different clip duration is a warning
/// (returned, for the report to print).
pub fn check_clip(contract: &Contract, reference: &ReferenceMotion, path: &Path) -> Result<Option<String>, EvalError> {
    let clip = &contract.reference_clip;
    if !clip.is_empty() && *clip != reference.meta.clip_id {
        return Err(EvalError::Mismatch(format!(
            "the policy imitates clip \"{clip}\", the reference motion {} is \"{}\" (pass --reference)",
            path.display(),
            reference.meta.clip_id
        )));
    }
    let d = contract.clip_duration_s;
    Ok((d > 0.0 && (d - reference.duration_s()).abs() > 1e-3).then(|| {
        format!(
            "the policy's clip lasts {d:.3} s, the reference motion {:.3} s",
            reference.duration_s()
        )
    }))
}

/// Where the episodes' flight-log records go (the runtime's [`Recorder`], whose writer
/// thread hands each record to its tap: nothing is added to the control cycle).
pub trait EpisodeRecorder: Sync {
    /// A recorder for episode `i` (`None`: the episode is not recorded).
    fn start(&self, i: usize) -> Option<Recorder>;
    /// Episode `i`'s loop is over (whatever its end): its recorder, to finish.
    fn finish(&self, i: usize, recorder: Recorder);
}

/// Run `episodes` episodes on `threads` threads, one policy each (loaded from `bytes`
/// against `expected`): the metrics in episode order, and the kept tracks. `done` is called
/// after each episode (a progress bar).
pub fn run_episodes(
    setup: &EvalSetup,
    policy_path: &Path,
    bytes: &[u8],
    expected: &Contract,
    episodes: usize,
    threads: usize,
    done: &(dyn Fn() + Sync),
) -> Result<(Vec<EpisodeMetrics>, Vec<Track>), EvalError> {
    run_episodes_recorded(setup, policy_path, bytes, expected, episodes, threads, done, None)
}

/// [`run_episodes`], each episode's records handed to `recorder`, if any.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_recorded(
    setup: &EvalSetup,
    policy_path: &Path,
    bytes: &[u8],
    expected: &Contract,
    episodes: usize,
    threads: usize,
    done: &(dyn Fn() + Sync),
    recorder: Option<&dyn EpisodeRecorder>,
) -> Result<(Vec<EpisodeMetrics>, Vec<Track>), EvalError> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<EpisodeResult>>> = Mutex::new((0..episodes).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, episodes.max(1)) {
            s.spawn(|| {
                let started = Policy::from_bytes(policy_path, bytes, expected)
                    .map_err(EvalError::from)
                    .and_then(|p| {
                        let server = match &setup.engine {
                            Engine::Rapier => None,
                            Engine::Mujoco(m) => Some(MujocoServer::start(m, setup.model)?),
                        };
                        Ok((p, server))
                    });
                let (mut policy, mut server) = match started {
                    Ok(p) => p,
                    Err(e) => {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i < episodes {
                            results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(Err(e));
                        }
                        return;
                    }
                };
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= episodes {
                        return;
                    }
                    let r = episode_in(setup, &mut policy, i, recorder, server.as_mut());
                    results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(r);
                    done();
                }
            });
        }
    });
    let mut per_episode = Vec::with_capacity(episodes);
    let mut tracks = Vec::new();
    for (i, r) in results
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .enumerate()
    {
        let (m, track) = r.ok_or(EvalError::NotRun(i))??;
        per_episode.push(m);
        tracks.extend(track);
    }
    Ok((per_episode, tracks))
}

/// The figures over all episodes.
#[derive(Debug, Clone, Serialize)]
pub struct Aggregate {
    /// Per cent of episodes upright at the end.
    pub upright_pct: f64,
    /// Mean ball travel, m.
    pub ball_travel_m: f64,
    /// Its standard deviation, m.
    pub ball_travel_std_m: f64,
    /// Mean minimum foot-ball distance, m.
    pub min_foot_ball_m: f64,
    /// Per cent of episodes with a hit.
    pub hit_pct: f64,
    /// Mean pose RMSE, deg.
    pub pose_rmse_deg: Option<f64>,
    /// Mean ankle error, m.
    pub ankle_error_m: Option<f64>,
    /// Mean final chest height, m.
    pub chest_height_m: f64,
    /// Episodes that ended by a fault or an error.
    pub faulted: usize,
    /// Mean kick duration as played, s ([`EpisodeMetrics::cycle_s`]).
    pub cycle_s: f64,
    /// Mean time from the kick's first frame to the foot-ball contact, s, over the
    /// episodes with one ([`EpisodeMetrics::contact_s`]).
    pub contact_s: Option<f64>,
}

/// The figures of `per_episode`.
pub fn aggregate(per_episode: &[EpisodeMetrics]) -> Aggregate {
    let n = per_episode.len() as f64;
    let pct = |f: fn(&EpisodeMetrics) -> bool| 100.0 * per_episode.iter().filter(|m| f(m)).count() as f64 / n;
    let (ball_travel_m, ball_travel_std_m) = mean_std(per_episode.iter().map(|m| m.ball_travel_m));
    Aggregate {
        upright_pct: pct(|m| m.upright),
        ball_travel_m,
        ball_travel_std_m,
        min_foot_ball_m: mean_std(per_episode.iter().map(|m| m.min_foot_ball_m)).0,
        hit_pct: pct(|m| m.hit),
        pose_rmse_deg: finite(mean_std(per_episode.iter().filter_map(|m| m.pose_rmse_deg)).0),
        ankle_error_m: finite(mean_std(per_episode.iter().filter_map(|m| m.ankle_error_m)).0),
        chest_height_m: mean_std(per_episode.iter().map(|m| m.chest_height_m)).0,
        faulted: per_episode
            .iter()
            .filter(|m| m.ended_by != EndedBy::Completed.as_str())
            .count(),
        cycle_s: mean_std(per_episode.iter().map(|m| m.cycle_s)).0,
        contact_s: finite(mean_std(per_episode.iter().filter_map(|m| m.contact_s)).0),
    }
}

/// Run episode `i` (seed `seed + i`) with `policy` in rapier: its metrics, and its track
/// when it is one of the first [`PLOTTED_RUNS`].
pub fn episode(s: &EvalSetup, policy: &mut Policy, i: usize) -> EpisodeResult {
    episode_in(s, policy, i, None, None)
}

/// [`episode`], its records handed to `recorder`, if any.
pub fn episode_recorded(
    s: &EvalSetup,
    policy: &mut Policy,
    i: usize,
    recorder: Option<&dyn EpisodeRecorder>,
) -> EpisodeResult {
    episode_in(s, policy, i, recorder, None)
}

/// The loop of one episode on any robot, its records handed to `recorder`.
fn run_loop<R: Robot>(
    s: &EvalSetup,
    policy: &mut Policy,
    robot: &mut R,
    ball_offset: [f64; 3],
    i: usize,
    recorder: Option<&dyn EpisodeRecorder>,
) -> Result<LoopReport, LoopError<R::Error>> {
    let neutral: [f32; marta_config::JOINT_COUNT] = std::array::from_fn(|j| s.cfg.neutral_pose()[j] as f32);
    let guard = Guard::new(s.cfg, SafetyConfig::new(s.cfg, s.period_s), &neutral);
    let builder = ObservationBuilder::new(s.cfg, ball_offset.map(|v| v as f32));
    let stop = AtomicBool::new(false);
    let mut log = recorder.and_then(|r| r.start(i));
    let result = ControlLoop::new(s.cfg, policy, builder, guard, log.as_mut(), s.lc.clone()).run(robot, &stop);
    if let (Some(r), Some(l)) = (recorder, log) {
        r.finish(i, l);
    }
    result
}

/// What a loop returned, engine aside: `(ramp, policy, hold cycles, ended_by, faults)`.
fn loop_outcome<E: std::fmt::Display>(result: &Result<LoopReport, E>) -> (u64, u64, u64, String, Vec<String>) {
    match result {
        Ok(r) => (
            r.ramp_cycles,
            r.cycles,
            r.hold_cycles,
            r.ended_by.to_string(),
            r.faults.clone(),
        ),
        Err(e) => (0, 0, 0, "error".to_string(), vec![e.to_string()]),
    }
}

/// Episode `i` in the setup's engine (`server`: this thread's MuJoCo world).
fn episode_in(
    s: &EvalSetup,
    policy: &mut Policy,
    i: usize,
    recorder: Option<&dyn EpisodeRecorder>,
    server: Option<&mut MujocoServer>,
) -> EpisodeResult {
    let seed = s.seed.wrapping_add(i as u64);
    // The policy's ball offset (the contract's one value): where the ball is, and what
    // the observation says.
    let ball_offset = policy.contract().ball_offset_m;
    // The episode's world, drawn from its seed (the same draw for the same seed).
    let randomization = s
        .randomize
        .as_ref()
        .map(|r| Randomization::sample(r, seed, s.model.links.len()));
    let push = s.push.as_ref().map(|p| draw_push(p, seed, s.lc.ramp_s));
    let cycles = (s.lc.ramp_s + s.lc.settle_s + s.lc.hold_s) / s.period_s + s.lc.kick_ns as f64 * 1e-9 / s.period_s;
    let (start, samples, outcome) = match server {
        None => {
            let sim = SimConfig {
                seed,
                ball_offset_m: ball_offset,
                torque_scale: s.torque_scale,
                randomization: randomization.clone(),
                push: push.map(|p| Push {
                    t_s: p.t_s,
                    impulse_n_s: p.impulse_n_s,
                    direction_rad: p.direction_rad,
                }),
                d_reading: s.d_reading,
                ..SimConfig::default()
            };
            let robot = SimRobot::with_model(s.cfg.clone(), s.model.clone(), sim)?;
            let start = s.probe.snapshot(&robot);
            let mut rec = Recording {
                robot,
                probe: s.probe,
                samples: Vec::with_capacity(cycles as usize + 4),
            };
            let result = run_loop(s, policy, &mut rec, ball_offset, i, recorder);
            (start, rec.samples, loop_outcome(&result))
        }
        Some(server) => {
            let world = EpisodeWorld {
                seed,
                ball_offset_m: ball_offset,
                torque_scale: s.torque_scale,
                randomization: randomization.as_ref(),
                push: push.map(|p| (p.t_s, p.impulse_n_s, p.direction_rad)),
            };
            let mut robot = MujocoRobot::reset(server, s.probe, s.model, &world)?;
            let result = run_loop(s, policy, &mut robot, ball_offset, i, recorder);
            let mut samples = std::mem::take(&mut robot.samples);
            let start = samples.remove(0);
            (start, samples, loop_outcome(&result))
        }
    };
    let (ramp_cycles, policy_cycles, hold_cycles, ended_by, faults) = outcome;
    let end = samples.last().copied().unwrap_or(start);

    let ball0 = start.ball.unwrap_or_default();
    let ball_disp = |s: &Snapshot| {
        let b = s.ball.unwrap_or(ball0);
        [b[0] - ball0[0], b[1] - ball0[1], b[2] - ball0[2]]
    };
    let d_end = ball_disp(&end);
    let ball_travel_m = d_end[0].hypot(d_end[1]);
    let hit = samples
        .iter()
        .any(|s| ball_disp(s).iter().map(|v| v * v).sum::<f64>().sqrt() > HIT_DISPLACEMENT_M);
    let min_foot_ball_m = samples.iter().map(|s| s.foot_ball_m).fold(start.foot_ball_m, f64::min);
    let tilt_deg = end.tilt_rad.to_degrees();
    let upright = s.probe.is_upright(&end);

    // Tracking over the policy phase: reads 1..=ramp are the ramp's (read 0 is the
    // loop's first), the next `policy_cycles` the policy's; the policy's phase 0 is
    // the last ramp read's time.
    let ramp = ramp_cycles as usize;
    let policy_samples = samples
        .get(ramp + 1..(ramp + 1 + policy_cycles as usize).min(samples.len()))
        .unwrap_or(&[]);
    let mut tracking = None;
    let mut track = None;
    if let (Some(t0), false) = (samples.get(ramp), policy_samples.is_empty()) {
        let shift = ref_shift(s.reference, t0);
        let (mut sq, mut err) = (0.0, [0.0f64; 2]);
        for p in policy_samples {
            let r = s.reference.sample(p.t_s - t0.t_s);
            sq += p.q.iter().zip(&r.q).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
            for (side, k) in [Keypoint::LeftAnkle, Keypoint::RightAnkle].into_iter().enumerate() {
                let rp = r.robot_points[k.index()];
                let rp = [rp.x + shift[0], rp.y + shift[1], rp.z + shift[2]];
                err[side] += dist(&p.ankles[side], &rp);
            }
        }
        let n = policy_samples.len() as f64;
        let rmse = (sq / (n * marta_config::JOINT_COUNT as f64)).sqrt().to_degrees();
        tracking = Some((rmse, err[1] / n, err[0] / n));
        if i < PLOTTED_RUNS {
            track = Some(
                std::iter::once(t0)
                    .chain(policy_samples)
                    .map(|p| {
                        [
                            [p.pelvis[0], p.pelvis[1]],
                            [p.ankles[0][0], p.ankles[0][1]],
                            [p.ankles[1][0], p.ankles[1][1]],
                        ]
                    })
                    .collect(),
            );
        }
    }
    // Tempo: the kick as played (its policy cycles), and when the foot first met the ball.
    let cycle_s = policy_cycles as f64 * s.period_s;
    let contact_s = samples.get(ramp).and_then(|t0| {
        policy_samples
            .iter()
            .find(|p| {
                p.foot_ball_m < CONTACT_DISTANCE_M
                    || ball_disp(p).iter().map(|v| v * v).sum::<f64>().sqrt() > HIT_DISPLACEMENT_M
            })
            .map(|p| p.t_s - t0.t_s)
    });
    // The push was timed from the ramp's nominal end; where the kick really began (a ramp
    // stretched by the guard's rate limit starts it later) gives its clip time.
    let push = push.map(|p| AppliedPush {
        clip_t_s: samples.get(ramp).map_or(p.clip_t_s, |t0| p.t_s - t0.t_s),
        ..p
    });
    let m = EpisodeMetrics {
        episode: i,
        seed,
        upright,
        ball_travel_m,
        min_foot_ball_m,
        hit,
        chest_height_m: end.torso_z_m,
        tilt_deg,
        min_fall_ratio: end.min_fall_ratio,
        pose_rmse_deg: tracking.map(|t| t.0),
        ankle_error_m: tracking.map(|t| 0.5 * (t.1 + t.2)),
        right_ankle_error_m: tracking.map(|t| t.1),
        left_ankle_error_m: tracking.map(|t| t.2),
        ramp_cycles,
        policy_cycles,
        hold_cycles,
        ended_by,
        faults,
        randomization,
        cycle_s,
        contact_s,
        push,
    };
    Ok((m, track))
}

/// Translation that puts the reference's pelvis at t = 0 on the robot's pelvis at `t0`.
fn ref_shift(reference: &ReferenceMotion, t0: &Snapshot) -> [f64; 3] {
    let r0 = reference.sample(0.0).root.translation;
    [t0.pelvis[0] - r0.x, t0.pelvis[1] - r0.y, t0.pelvis[2] - r0.z]
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

/// Finite values' mean and population standard deviation (NaN when there are none).
pub fn mean_std(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// `Some(x)` when finite.
pub fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}
