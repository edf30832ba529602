//! `marta_sim._native`: the Python binding of the kick-imitation environment
//! ([`marta_sim::env`], thesis 4.6).
//!
//! Two classes, both stepping the physics with the GIL released (`py.detach`), so other
//! Python threads (a learner, a logger) run while the simulator works:
//!
//! * [`PyKickEnv`] (`KickEnv` in Python): one [`KickEnv`]. `reset(seed)` gives
//!   `(actor, critic, info)`; `step(action)` gives
//!   `(actor, critic, reward, terminated, truncated, info)`; the actor observation is the
//!   deployable contract's (`OBS_SIZE` float32), the critic's the privileged simulator
//!   state (`CRITIC_SIZE` float32, [`CRITIC_LAYOUT`]).
//! * [`PyVecKickEnv`] (`VecKickEnv` in Python): N environments stepped on a fixed number
//!   of threads, with auto-reset in the same step (final observations returned), and
//!   environment `i` of a vector seeded `s` exactly a single environment seeded `s + i`.
//!
//! Both have `bench_rust(steps, seed)`: the same reset/step loop as a Python caller's, run
//! entirely in Rust, to measure what the binding costs (`scripts/bench_env.py`).
//!
//! The Gymnasium wrappers are in Python (`marta_sim.gym_env`, `marta_sim.vector`).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use marta_config::config::{ConfigError, RobotConfig};
use marta_runtime::contract::{ACTION_SIZE, OBS_SIZE};
use marta_sim::env::{
    EnvConfig, EnvError, KickEnv, Preset, StepInfo, VecBuffers, VecKickEnv, CRITIC_LAYOUT, CRITIC_SIZE, TERM_COUNT,
    TERM_NAMES,
};
use marta_sim::motion::reference::ReferenceMotion;
use marta_sim::motion::MotionError;
use marta_sim::SimConfig;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

/// The repository root, as seen when this crate was compiled (`sim/python/../..`).
const REPO_ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// `REPO_ROOT/rel`, without the `..` where the file exists.
fn in_repo(rel: &str) -> PathBuf {
    let p = PathBuf::from(REPO_ROOT).join(rel);
    std::fs::canonicalize(&p).unwrap_or(p)
}

/// The robot configuration used when neither `config=` nor `MARTA_CONFIG` names one.
fn default_config() -> PathBuf {
    in_repo("firmware-config/marta.toml")
}

/// The reference motion used when neither `reference=` nor `MARTA_REFERENCE` names one.
fn default_reference() -> PathBuf {
    in_repo("sim/data/motion/kick_ref.json")
}

/// An explicit path, else the environment variable, else the default.
fn pick_path(explicit: Option<PathBuf>, var: &str, default: fn() -> PathBuf) -> PathBuf {
    explicit
        .or_else(|| std::env::var_os(var).filter(|v| !v.is_empty()).map(PathBuf::from))
        .unwrap_or_else(default)
}

/// The info key of each reward term (`r_pose`, `r_root`, ...), in [`TERM_NAMES`] order.
fn term_keys() -> [String; TERM_COUNT] {
    TERM_NAMES.map(|n| format!("r_{n}"))
}

/// Everything the constructor arguments decide: the robot, the clip, the settings.
struct Loaded {
    cfg: Arc<RobotConfig>,
    reference: Arc<ReferenceMotion>,
    reference_path: PathBuf,
    ec: EnvConfig,
}

/// The keyword arguments shared by both classes.
#[allow(clippy::too_many_arguments)]
fn load(
    config: Option<PathBuf>,
    reference: Option<PathBuf>,
    preset: &str,
    control_period_s: Option<f64>,
    timeout_s: f64,
    rsi: bool,
    fall_fraction: Option<f64>,
    neutral_start_prob: f64,
    torque_scale: Option<f64>,
    noise: bool,
    stand_after_s: Option<f64>,
    randomize: bool,
    ball_goal_m: Option<f64>,
) -> PyResult<Loaded> {
    let preset = Preset::parse(preset).ok_or_else(|| {
        let names: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
        PyValueError::new_err(format!("unknown preset \"{preset}\"; one of {}", names.join(", ")))
    })?;
    let config_path = pick_path(config, "MARTA_CONFIG", default_config);
    let cfg = marta_config::config::load(&config_path).map_err(|e| match e {
        ConfigError::Io { .. } => PyOSError::new_err(format!("robot config: {e}")),
        _ => PyValueError::new_err(format!("robot config: {e}")),
    })?;
    let reference_path = pick_path(reference, "MARTA_REFERENCE", default_reference);
    let motion = ReferenceMotion::load(&reference_path).map_err(|e| match e {
        MotionError::Io { .. } => PyOSError::new_err(format!("reference motion: {e}")),
        _ => PyValueError::new_err(format!("reference motion {}: {e}", reference_path.display())),
    })?;
    let ec = EnvConfig {
        preset,
        control_period_s,
        torque_scale,
        timeout_s,
        rsi,
        fall_fraction,
        neutral_start_prob,
        stand_after_s,
        randomize,
        ball_goal_m,
        sim: if noise {
            SimConfig::default()
        } else {
            SimConfig::noiseless()
        },
    };
    Ok(Loaded {
        cfg: Arc::new(cfg),
        reference: Arc::new(motion),
        reference_path,
        ec,
    })
}

/// An [`EnvError`] as a Python `ValueError`, naming the reference file where it is about it.
fn env_err(e: EnvError, reference: &std::path::Path) -> PyErr {
    match e {
        EnvError::Invalid(m) if m.starts_with("reference motion") => {
            PyValueError::new_err(format!("{}: {m}", reference.display()))
        }
        e => PyValueError::new_err(e.to_string()),
    }
}

/// Read an action (any float array, or a sequence numpy converts) of `shape` into `out`.
fn read_action(obj: &Bound<'_, PyAny>, shape: &[usize], out: &mut [f32]) -> PyResult<()> {
    let py = obj.py();
    let check = |got: &[usize]| -> PyResult<()> {
        if got == shape {
            Ok(())
        } else {
            Err(PyValueError::new_err(format!(
                "action has shape {got:?}; expected {shape:?} (values in [-1, 1])"
            )))
        }
    };
    if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        check(a.shape())?;
        let r = a.try_readonly()?;
        for (o, v) in out.iter_mut().zip(r.as_array().iter()) {
            *o = *v;
        }
        return Ok(());
    }
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        check(a.shape())?;
        let r = a.try_readonly()?;
        for (o, v) in out.iter_mut().zip(r.as_array().iter()) {
            *o = *v as f32;
        }
        return Ok(());
    }
    // Lists, other dtypes: let numpy convert (and fail on what is not numeric).
    let np = py.import("numpy")?;
    let converted = np
        .call_method1("asarray", (obj,))
        .and_then(|a| a.call_method1("astype", ("float32",)))
        .map_err(|e| PyValueError::new_err(format!("action is not a float array: {e}")))?;
    let a = converted.cast::<PyArrayDyn<f32>>()?;
    check(a.shape())?;
    let r = a.try_readonly()?;
    for (o, v) in out.iter_mut().zip(r.as_array().iter()) {
        *o = *v;
    }
    Ok(())
}

/// The step information as a dict (terms as `r_<name>`).
fn info_dict<'py>(py: Python<'py>, info: &StepInfo) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in term_keys().iter().zip(info.terms.values()) {
        d.set_item(k, v)?;
    }
    d.set_item("time_s", info.time_s)?;
    d.set_item("reference_time_s", info.reference_time_s)?;
    d.set_item("hit", info.hit)?;
    d.set_item("ball_travel_m", info.ball_travel_m)?;
    d.set_item("min_foot_ball_m", info.min_foot_ball_m)?;
    d.set_item("tilt_rad", info.tilt_rad)?;
    d.set_item("min_fall_ratio", info.min_fall_ratio)?;
    d.set_item("diverged", info.diverged)?;
    d.set_item("guard_fault", info.guard_fault)?;
    Ok(d)
}

/// `CRITIC_LAYOUT` as a list of `(name, size)`.
fn layout_list(py: Python<'_>) -> PyResult<Bound<'_, PyList>> {
    PyList::new(py, CRITIC_LAYOUT.iter().map(|&(n, s)| (n, s)))
}

fn vec1<T: numpy::Element>(py: Python<'_>, v: Vec<T>) -> Bound<'_, PyArray1<T>> {
    Array1::from_vec(v).into_pyarray(py)
}

fn vec2<T: numpy::Element>(py: Python<'_>, v: Vec<T>, cols: usize) -> Bound<'_, PyArray2<T>> {
    let rows = v.len() / cols;
    Array2::from_shape_vec((rows, cols), v)
        .expect("rows x cols values")
        .into_pyarray(py)
}

/// One simulated Marta with the kick task (`marta_sim::env::KickEnv`).
///
/// `KickEnv(config=None, reference=None, preset="EXP-01", control_period_s=None,
/// timeout_s=20.0, rsi=True, fall_fraction=None, neutral_start_prob=0.0, torque_scale=None,
/// noise=True, stand_after_s=None, randomize=False, ball_goal_m=None)`; `fall_fraction=None`
/// is the config's `[safety] fall_height_fraction`; `stand_after_s=None` loops the clip over
/// the episode, a number makes the deployed kick's episode (one pass, then that many seconds
/// of standing); `ball_goal_m`, a distance, adds the ball's travel over it (at most 1) to
/// the goal term after the hit (`marta_sim::env::RewardSpec::ball_goal_m`).
/// `config`/`reference` default to `$MARTA_CONFIG`/`$MARTA_REFERENCE`, else the
/// repository's `firmware-config/marta.toml` and `sim/data/motion/kick_ref.json`.
/// `control_period_s`/`torque_scale` default to the preset's; `noise=False` removes the
/// IMU and foot-pad noise. A file that cannot be read raises `OSError`, one that does
/// not validate `ValueError`; both name the file.
#[pyclass(name = "KickEnv", module = "marta_sim._native")]
pub struct PyKickEnv {
    env: KickEnv,
    actor: [f32; OBS_SIZE],
    critic: [f32; CRITIC_SIZE],
    /// The rasteriser of [`PyKickEnv::render`], made at its first call (per panel size).
    renderer: Option<marta_sim::render::Renderer>,
}

impl PyKickEnv {
    fn outputs<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray1<f32>>, Bound<'py, PyArray1<f32>>) {
        (
            PyArray1::from_slice(py, &self.actor),
            PyArray1::from_slice(py, &self.critic),
        )
    }
}

#[pymethods]
impl PyKickEnv {
    #[new]
    #[pyo3(signature = (config=None, reference=None, preset="EXP-01", control_period_s=None, timeout_s=20.0, rsi=true, fall_fraction=None, neutral_start_prob=0.0, torque_scale=None, noise=true, stand_after_s=None, randomize=false, ball_goal_m=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        config: Option<PathBuf>,
        reference: Option<PathBuf>,
        preset: &str,
        control_period_s: Option<f64>,
        timeout_s: f64,
        rsi: bool,
        fall_fraction: Option<f64>,
        neutral_start_prob: f64,
        torque_scale: Option<f64>,
        noise: bool,
        stand_after_s: Option<f64>,
        randomize: bool,
        ball_goal_m: Option<f64>,
    ) -> PyResult<Self> {
        let l = load(
            config,
            reference,
            preset,
            control_period_s,
            timeout_s,
            rsi,
            fall_fraction,
            neutral_start_prob,
            torque_scale,
            noise,
            stand_after_s,
            randomize,
            ball_goal_m,
        )?;
        let env = py
            .detach(|| KickEnv::new(l.cfg, l.reference, l.ec))
            .map_err(|e| env_err(e, &l.reference_path))?;
        Ok(PyKickEnv {
            env,
            actor: [0.0; OBS_SIZE],
            critic: [0.0; CRITIC_SIZE],
            renderer: None,
        })
    }

    /// Start an episode: `seed` (a non-negative int) reseeds the environment (the same
    /// seed gives the same episode bit for bit); `None` continues its random stream.
    /// Returns `(actor float32[OBS_SIZE], critic float32[CRITIC_SIZE], info)`.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyTuple>> {
        let PyKickEnv { env, actor, critic, .. } = self;
        py.detach(|| env.reset_into(seed, actor, critic));
        let (a, c) = self.outputs(py);
        let info = info_dict(py, self.env.last_info())?;
        PyTuple::new(py, [a.into_any(), c.into_any(), info.into_any()])
    }

    /// A picture of the present state: `uint8[height, width, 3]` RGB, the simulated robot
    /// (its true link poses) from the side and from above, the ball, and the reference's
    /// pose and key points at the present reference time ghosted (the rasteriser of
    /// `marta log render`, `marta_sim::render`). The views follow the robot. `panel` is each
    /// view's width, px, in [100, 2000] (even; `ValueError` outside).
    #[pyo3(signature = (panel=320))]
    fn render<'py>(&mut self, py: Python<'py>, panel: u32) -> PyResult<Bound<'py, PyArray3<u8>>> {
        use marta_sim::render::{Ball, Ghost, Renderer, Scene, View};
        if !(100..=2000).contains(&panel) {
            return Err(PyValueError::new_err(format!(
                "render panel {panel} px is outside [100, 2000]"
            )));
        }
        let panel = panel & !1;
        if self.renderer.as_ref().map(|r| r.size().0) != Some(2 * panel) {
            let r = Renderer::new(self.env.robot().model().clone(), panel)
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
            self.renderer = Some(r);
        }
        let renderer = self.renderer.as_ref().expect("made above");
        let env = &self.env;
        let (w, h) = renderer.size();
        let frame = py
            .detach(|| {
                let robot = env.robot();
                let poses = robot.link_poses();
                let ball = robot.ball_pose().map(|b| Ball {
                    center: nalgebra::Point3::from(b.translation.vector),
                    radius_m: marta_sim::robot::BALL_RADIUS_M,
                });
                let info = env.last_info();
                let reference = env.reference();
                // Training loops the clip: the ghost is the pose of the time into this pass.
                let d = reference.duration_s();
                let t = if d > 0.0 {
                    info.reference_time_s.rem_euclid(d)
                } else {
                    0.0
                };
                let ghost = Ghost::of_reference(renderer.model(), reference, t, &nalgebra::Isometry3::identity());
                let root = poses[0].translation.vector;
                let scene = Scene {
                    title: format!(
                        "t = {:.2} s  reference {:.2} s  {}",
                        info.time_s,
                        t,
                        if info.hit { "hit" } else { "" }
                    ),
                    label: "sim",
                    poses: &poses,
                    ball,
                    ghost: Some(&ghost),
                    view: View::around(root.x, root.y),
                };
                renderer.frame(&scene)
            })
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let a = Array3::from_shape_vec((h as usize, w as usize, 3), frame)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(a.into_pyarray(py))
    }

    /// Step with `action` (`ACTION_SIZE` values in [-1, 1], float32 or float64; another
    /// shape raises `ValueError`). Returns
    /// `(actor, critic, reward, terminated, truncated, info)`. After the episode ended
    /// (`terminated or truncated`) `reset` must come first (`RuntimeError` otherwise).
    fn step<'py>(&mut self, py: Python<'py>, action: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyTuple>> {
        let mut a = [0.0f32; ACTION_SIZE];
        read_action(action, &[ACTION_SIZE], &mut a)?;
        if self.env.is_done() {
            return Err(PyRuntimeError::new_err(
                "the episode has ended (terminated or truncated): call reset() first",
            ));
        }
        let PyKickEnv { env, actor, critic, .. } = self;
        let info = py.detach(|| env.step_into(&a, actor, critic));
        let (o, c) = self.outputs(py);
        PyTuple::new(
            py,
            [
                o.into_any(),
                c.into_any(),
                info.reward.into_pyobject(py)?.into_any(),
                pyo3::types::PyBool::new(py, info.terminated).to_owned().into_any(),
                pyo3::types::PyBool::new(py, info.truncated).to_owned().into_any(),
                info_dict(py, &info)?.into_any(),
            ],
        )
    }

    /// The reset/step loop a Python caller runs (reset with `seed`, then `steps` steps
    /// of the zero action, resetting when an episode ends), entirely in Rust with the
    /// GIL released. Returns steps per second. Leaves the environment mid-episode.
    fn bench_rust(&mut self, py: Python<'_>, steps: u64, seed: u64) -> f64 {
        let PyKickEnv { env, actor, critic, .. } = self;
        py.detach(|| {
            let zero = [0.0f32; ACTION_SIZE];
            let start = Instant::now();
            env.reset_into(Some(seed), actor, critic);
            for _ in 0..steps {
                let info = env.step_into(&zero, actor, critic);
                if info.terminated || info.truncated {
                    env.reset_into(None, actor, critic);
                }
            }
            steps as f64 / start.elapsed().as_secs_f64()
        })
    }

    /// The control period, s (one `step`).
    #[getter]
    fn control_period_s(&self) -> f64 {
        self.env.control_period_s()
    }

    /// Episode timeout, s.
    #[getter]
    fn timeout_s(&self) -> f64 {
        self.env.config().timeout_s
    }

    /// Size of the actor (contract) observation.
    #[getter]
    fn obs_size(&self) -> usize {
        OBS_SIZE
    }

    /// Size of the critic (privileged) observation.
    #[getter]
    fn critic_size(&self) -> usize {
        CRITIC_SIZE
    }

    /// Size of the action.
    #[getter]
    fn action_size(&self) -> usize {
        ACTION_SIZE
    }

    /// The reward terms, in order (`info` has each as `r_<name>`).
    #[getter]
    fn term_names(&self) -> Vec<&'static str> {
        TERM_NAMES.to_vec()
    }

    /// The critic observation's parts: a list of `(name, size)` in order.
    #[getter]
    fn critic_layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        layout_list(py)
    }

    /// The preset's name (`EXP-01` ...).
    #[getter]
    fn preset(&self) -> &'static str {
        self.env.spec().preset.name()
    }

    /// The episode has ended; `step` needs a `reset` first.
    #[getter]
    fn done(&self) -> bool {
        self.env.is_done()
    }

    fn __repr__(&self) -> String {
        format!(
            "KickEnv(preset={:?}, control_period_s={}, timeout_s={})",
            self.env.spec().preset.name(),
            self.env.control_period_s(),
            self.env.config().timeout_s
        )
    }
}

/// The shared vector environment and its output buffers.
struct Vector {
    env: VecKickEnv,
    threads: usize,
    out: VecBuffers,
}

impl Vector {
    fn len(&self) -> usize {
        self.env.len()
    }

    fn reset(&mut self, seeds: &[Option<u64>]) {
        self.env.reset_each(seeds, &mut self.out);
    }

    fn step(&mut self, actions: &[f32]) {
        self.env
            .step(actions, &mut self.out)
            .expect("the action buffer is sized for the vector");
    }
}

/// N kick environments stepped on `threads` threads, auto-resetting in the step.
///
/// `VecKickEnv(num_envs, threads=2, **kwargs)` with the keyword arguments of
/// `KickEnv`. Environment `i` of a vector reset with seed `s` is exactly a `KickEnv`
/// reset with seed `s + i`.
#[pyclass(name = "VecKickEnv", module = "marta_sim._native")]
pub struct PyVecKickEnv {
    v: Vector,
    period_s: f64,
    timeout_s: f64,
    preset: Preset,
}

#[pymethods]
impl PyVecKickEnv {
    #[new]
    #[pyo3(signature = (num_envs, threads=2, config=None, reference=None, preset="EXP-01", control_period_s=None, timeout_s=20.0, rsi=true, fall_fraction=None, neutral_start_prob=0.0, torque_scale=None, noise=true, stand_after_s=None, randomize=false, ball_goal_m=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        num_envs: usize,
        threads: usize,
        config: Option<PathBuf>,
        reference: Option<PathBuf>,
        preset: &str,
        control_period_s: Option<f64>,
        timeout_s: f64,
        rsi: bool,
        fall_fraction: Option<f64>,
        neutral_start_prob: f64,
        torque_scale: Option<f64>,
        noise: bool,
        stand_after_s: Option<f64>,
        randomize: bool,
        ball_goal_m: Option<f64>,
    ) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        if threads == 0 {
            return Err(PyValueError::new_err("threads must be at least 1"));
        }
        let l = load(
            config,
            reference,
            preset,
            control_period_s,
            timeout_s,
            rsi,
            fall_fraction,
            neutral_start_prob,
            torque_scale,
            noise,
            stand_after_s,
            randomize,
            ball_goal_m,
        )?;
        let env = py
            .detach(|| VecKickEnv::new(l.cfg.clone(), l.reference.clone(), l.ec.clone(), num_envs, threads))
            .map_err(|e| env_err(e, &l.reference_path))?;
        let period_s = env.envs()[0].control_period_s();
        let preset = env.envs()[0].spec().preset;
        Ok(PyVecKickEnv {
            v: Vector {
                env,
                threads: threads.min(num_envs),
                out: VecBuffers::new(num_envs),
            },
            period_s,
            timeout_s,
            preset,
        })
    }

    /// Reset every environment. `seed`: `None` (each continues its random stream), an
    /// int `s` (environment `i` gets `s + i`) or a sequence of `num_envs` ints (or
    /// `None`s). Returns `(actor [n, OBS_SIZE], critic [n, CRITIC_SIZE])` float32.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyTuple>> {
        let n = self.v.len();
        let seeds: Vec<Option<u64>> = match seed {
            None => vec![None; n],
            Some(s) if s.is_none() => vec![None; n],
            Some(s) => {
                if let Ok(base) = s.extract::<u64>() {
                    (0..n as u64).map(|i| Some(base.wrapping_add(i))).collect()
                } else {
                    let list: Vec<Option<u64>> = s.extract().map_err(|_| {
                        PyValueError::new_err("seed must be None, a non-negative int or a sequence of them")
                    })?;
                    if list.len() != n {
                        return Err(PyValueError::new_err(format!(
                            "{} seeds for {n} environments",
                            list.len()
                        )));
                    }
                    list
                }
            }
        };
        let v = &mut self.v;
        py.detach(|| v.reset(&seeds));
        let a = vec2(py, self.v.out.actor.clone(), OBS_SIZE);
        let c = vec2(py, self.v.out.critic.clone(), CRITIC_SIZE);
        PyTuple::new(py, [a.into_any(), c.into_any()])
    }

    /// Step every environment with its row of `actions` (`[num_envs, ACTION_SIZE]`,
    /// float32 or float64; another shape raises `ValueError`). An environment whose
    /// episode ends is reset in the same call: `actor`/`critic` are then its new
    /// episode's first observations and `final_actor`/`final_critic` its last ones
    /// (zero rows elsewhere).
    ///
    /// Returns a dict of arrays: `actor`, `critic`, `reward`, `terminated`,
    /// `truncated`, `final_actor`, `final_critic`, `terms` `[n, 6]` (`term_names`
    /// order), `hit`, `ball_travel_m`, `min_foot_ball_m`, `time_s`,
    /// `reference_time_s`, `tilt_rad`, `min_fall_ratio`, `diverged`, `guard_fault` (the step's, before
    /// any reset).
    fn step<'py>(&mut self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        let n = self.v.len();
        let mut acts = vec![0.0f32; n * ACTION_SIZE];
        read_action(actions, &[n, ACTION_SIZE], &mut acts)?;
        let v = &mut self.v;
        py.detach(|| v.step(&acts));
        let out = &self.v.out;
        let d = PyDict::new(py);
        d.set_item("actor", vec2(py, out.actor.clone(), OBS_SIZE))?;
        d.set_item("critic", vec2(py, out.critic.clone(), CRITIC_SIZE))?;
        let col = |f: fn(&StepInfo) -> f64| vec1(py, out.info.iter().map(f).collect());
        let flag = |f: fn(&StepInfo) -> bool| vec1(py, out.info.iter().map(f).collect());
        d.set_item("reward", col(|i| i.reward))?;
        d.set_item("terminated", flag(|i| i.terminated))?;
        d.set_item("truncated", flag(|i| i.truncated))?;
        d.set_item("final_actor", vec2(py, out.final_actor.clone(), OBS_SIZE))?;
        d.set_item("final_critic", vec2(py, out.final_critic.clone(), CRITIC_SIZE))?;
        let terms: Vec<f64> = out.info.iter().flat_map(|i| i.terms.values()).collect();
        d.set_item("terms", vec2(py, terms, TERM_COUNT))?;
        d.set_item("hit", flag(|i| i.hit))?;
        d.set_item("ball_travel_m", col(|i| i.ball_travel_m))?;
        d.set_item("min_foot_ball_m", col(|i| i.min_foot_ball_m))?;
        d.set_item("time_s", col(|i| i.time_s))?;
        d.set_item("reference_time_s", col(|i| i.reference_time_s))?;
        d.set_item("tilt_rad", col(|i| i.tilt_rad))?;
        d.set_item("min_fall_ratio", col(|i| i.min_fall_ratio))?;
        d.set_item("diverged", flag(|i| i.diverged))?;
        d.set_item("guard_fault", flag(|i| i.guard_fault))?;
        Ok(d)
    }

    /// The reset/step loop a Python caller runs (reset with `seed`, then `steps` vector
    /// steps of zero actions, auto-resetting), entirely in Rust with the GIL released.
    /// Returns environment steps per second (`num_envs` per vector step).
    fn bench_rust(&mut self, py: Python<'_>, steps: u64, seed: u64) -> f64 {
        let v = &mut self.v;
        py.detach(|| {
            let n = v.len();
            let zero = vec![0.0f32; n * ACTION_SIZE];
            let seeds: Vec<Option<u64>> = (0..n as u64).map(|i| Some(seed.wrapping_add(i))).collect();
            let start = Instant::now();
            v.reset(&seeds);
            for _ in 0..steps {
                v.step(&zero);
            }
            (steps * n as u64) as f64 / start.elapsed().as_secs_f64()
        })
    }

    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.v.len()
    }

    /// Number of threads a step uses.
    #[getter]
    fn threads(&self) -> usize {
        self.v.threads
    }

    /// The control period, s (one `step`).
    #[getter]
    fn control_period_s(&self) -> f64 {
        self.period_s
    }

    /// Episode timeout, s.
    #[getter]
    fn timeout_s(&self) -> f64 {
        self.timeout_s
    }

    /// Size of the actor (contract) observation.
    #[getter]
    fn obs_size(&self) -> usize {
        OBS_SIZE
    }

    /// Size of the critic (privileged) observation.
    #[getter]
    fn critic_size(&self) -> usize {
        CRITIC_SIZE
    }

    /// Size of one environment's action.
    #[getter]
    fn action_size(&self) -> usize {
        ACTION_SIZE
    }

    /// The reward terms, in the order of the `terms` columns.
    #[getter]
    fn term_names(&self) -> Vec<&'static str> {
        TERM_NAMES.to_vec()
    }

    /// The critic observation's parts: a list of `(name, size)` in order.
    #[getter]
    fn critic_layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        layout_list(py)
    }

    /// The preset's name (`EXP-01` ...).
    #[getter]
    fn preset(&self) -> &'static str {
        self.preset.name()
    }

    fn __repr__(&self) -> String {
        format!(
            "VecKickEnv(num_envs={}, threads={}, preset={:?}, control_period_s={})",
            self.v.len(),
            self.v.threads,
            self.preset.name(),
            self.period_s
        )
    }
}

/// The native module: the two classes and the environment's constants.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<PyKickEnv>()?;
    m.add_class::<PyVecKickEnv>()?;
    m.add("OBS_SIZE", OBS_SIZE)?;
    m.add("ACTION_SIZE", ACTION_SIZE)?;
    m.add("CRITIC_SIZE", CRITIC_SIZE)?;
    m.add("CRITIC_LAYOUT", layout_list(py)?)?;
    m.add("TERM_NAMES", TERM_NAMES.to_vec())?;
    m.add("INFO_TERM_KEYS", term_keys().to_vec())?;
    m.add("PRESETS", Preset::ALL.iter().map(|p| p.name()).collect::<Vec<_>>())?;
    m.add("DEFAULT_CONFIG", default_config())?;
    m.add("DEFAULT_REFERENCE", default_reference())?;
    Ok(())
}
