//! The second physics engine of `marta eval --engine mujoco`: the robot's hardware
//! boundary ([`Robot`]) on a MuJoCo world that runs in a Python process
//! (`tools/mujoco/marta_mujoco.py`, MuJoCo from PyPI in `.venv-mujoco`), one process per
//! evaluation thread, kept for all of that thread's episodes.
//!
//! Only the boundary crosses the pipe: the runtime's control loop, guard, observation
//! builder and policy runner run here, exactly as on the rapier robot and on the real one,
//! and the metrics come from the same [`EvalProbe`] applied to the link poses the world
//! reports. The MuJoCo model is built by the Python side from the URDF and `marta.toml`
//! alone and shares no physics code with this crate (its modelling choices are in its
//! module doc).
//!
//! The wire: one JSON object a line each way, request then answer; an answer with
//! `"ok": false` carries the world's one-line reason, which becomes a [`MujocoError`].

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};
use marta_runtime::boundary::{DeviceStatus, FaultKind, JointTargets, Robot, RobotError, SensorFrame, SimTruth};
use marta_runtime::gains::PositionGains;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use serde_json::json;

use crate::eval_support::{EvalProbe, LinkState, Snapshot};
use crate::model::RobotModel;
use crate::randomize::Randomization;

/// The world script, relative to the checkout.
pub const WORLD_SCRIPT: &str = "tools/mujoco/marta_mujoco.py";

/// What the MX-64's D register is taken to act on in the MuJoCo world (the firmware does
/// not publish it; see the world's module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DTerm {
    /// The derivative of the position error (a goal step kicks it).
    Error,
    /// The derivative of the measured position.
    Position,
}

impl DTerm {
    fn as_str(self) -> &'static str {
        match self {
            DTerm::Error => "error",
            DTerm::Position => "position",
        }
    }
}

/// How to start the MuJoCo world.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MujocoSettings {
    /// The Python of the MuJoCo environment.
    pub python: PathBuf,
    /// `tools/mujoco/marta_mujoco.py`.
    pub script: PathBuf,
    /// The robot config the world builds its model from (the URDF is the one it names).
    pub config: PathBuf,
    /// What the MX-64's D term acts on.
    pub d_term: DTerm,
    /// Over what interval the servo differentiates, ms, in [1, 100].
    pub d_interval_ms: f64,
}

/// A failure of the MuJoCo world or of the pipe to it.
#[derive(Debug, thiserror::Error)]
pub enum MujocoError {
    /// The process could not be started.
    #[error("cannot start the MuJoCo world ({python} {script}): {source}")]
    Spawn {
        /// Interpreter.
        python: String,
        /// Script.
        script: String,
        /// Why.
        source: std::io::Error,
    },
    /// The process ended or the pipe broke; its last line on stderr, if any.
    #[error("the MuJoCo world stopped: {0}")]
    Gone(String),
    /// The world refused a request (its one-line reason).
    #[error("the MuJoCo world refused {op}: {why}")]
    Refused {
        /// The request.
        op: &'static str,
        /// Its reason.
        why: String,
    },
    /// An answer that is not what the protocol says.
    #[error("the MuJoCo world answered {op} with {what}")]
    Protocol {
        /// The request.
        op: &'static str,
        /// What was wrong.
        what: String,
    },
}

impl RobotError for MujocoError {
    fn kind(&self) -> FaultKind {
        FaultKind::Simulation
    }
}

/// One MuJoCo world process.
pub struct MujocoServer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    line: String,
    /// MuJoCo's version, as the world reported it.
    pub version: String,
}

#[derive(Deserialize)]
struct Hello {
    ok: bool,
    version: String,
    links: Vec<String>,
}

impl MujocoServer {
    /// Start the world and check that its model has the links of `model`.
    pub fn start(s: &MujocoSettings, model: &RobotModel) -> Result<Self, MujocoError> {
        let mut child = Command::new(&s.python)
            .arg(&s.script)
            .arg("serve")
            .arg("--config")
            .arg(&s.config)
            .args(["--d-term", s.d_term.as_str(), "--d-interval-ms"])
            .arg(s.d_interval_ms.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| MujocoError::Spawn {
                python: s.python.display().to_string(),
                script: s.script.display().to_string(),
                source,
            })?;
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            return Err(MujocoError::Gone("no pipes to the process".into()));
        };
        let mut server = MujocoServer {
            child,
            stdin,
            stdout: BufReader::new(stdout),
            line: String::new(),
            version: String::new(),
        };
        let hello: Hello = server.answer("start")?;
        if !hello.ok {
            return Err(MujocoError::Protocol {
                op: "start",
                what: "a greeting that is not ok".into(),
            });
        }
        let missing: Vec<&str> = model
            .links
            .iter()
            .map(|l| l.name.as_str())
            .filter(|n| !hello.links.iter().any(|h| h == n))
            .collect();
        if !missing.is_empty() {
            return Err(MujocoError::Protocol {
                op: "start",
                what: format!("a model without the links {missing:?}"),
            });
        }
        server.version = hello.version;
        Ok(server)
    }

    fn send(&mut self, op: &'static str, req: &serde_json::Value) -> Result<(), MujocoError> {
        let mut text = req.to_string();
        text.push('\n');
        if self
            .stdin
            .write_all(text.as_bytes())
            .and_then(|_| self.stdin.flush())
            .is_err()
        {
            return Err(self.gone(op));
        }
        Ok(())
    }

    fn answer<T: for<'de> Deserialize<'de>>(&mut self, op: &'static str) -> Result<T, MujocoError> {
        self.line.clear();
        match self.stdout.read_line(&mut self.line) {
            Ok(0) | Err(_) => return Err(self.gone(op)),
            Ok(_) => {}
        }
        #[derive(Deserialize)]
        struct Status {
            ok: bool,
            #[serde(default)]
            error: Option<String>,
        }
        let status: Status = serde_json::from_str(&self.line).map_err(|e| MujocoError::Protocol {
            op,
            what: format!("a line that is not its JSON ({e})"),
        })?;
        if !status.ok {
            return Err(MujocoError::Refused {
                op,
                why: status.error.unwrap_or_else(|| "no reason given".into()),
            });
        }
        serde_json::from_str(&self.line).map_err(|e| MujocoError::Protocol {
            op,
            what: format!("an answer without its fields ({e})"),
        })
    }

    fn call<T: for<'de> Deserialize<'de>>(
        &mut self,
        op: &'static str,
        req: &serde_json::Value,
    ) -> Result<T, MujocoError> {
        self.send(op, req)?;
        self.answer(op)
    }

    /// The process is gone: its last line on stderr.
    fn gone(&mut self, op: &'static str) -> MujocoError {
        let _ = self.child.kill();
        let status = self.child.wait().ok();
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        let last = err.lines().rev().find(|l| !l.trim().is_empty()).map(str::trim);
        MujocoError::Gone(match (last, status) {
            (Some(l), _) => format!("{l} (during {op})"),
            (None, Some(s)) => format!("{s} during {op}, nothing on stderr"),
            (None, None) => format!("during {op}"),
        })
    }
}

impl Drop for MujocoServer {
    /// Ask the world to quit; a process that has not ended after 2 s is killed, so an
    /// evaluation never waits on a stuck world.
    fn drop(&mut self) {
        let _ = self.send("quit", &json!({"op": "quit"}));
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(2);
        while std::time::Instant::now() < deadline {
            match self.child.try_wait() {
                Ok(Some(_)) | Err(_) => return,
                Ok(None) => std::thread::sleep(std::time::Duration::from_millis(10)),
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One episode's world: what [`MujocoRobot::reset`] sends.
#[derive(Debug, Clone)]
pub struct EpisodeWorld<'a> {
    /// The episode's seed (noise, the IMU clock's phase).
    pub seed: u64,
    /// The contract's ball offset, m.
    pub ball_offset_m: [f64; 3],
    /// Multiplies every stall torque.
    pub torque_scale: f64,
    /// The episode's randomisation draw (the same as rapier's for the seed).
    pub randomization: Option<&'a Randomization>,
    /// A push: `(time s, impulse N s, direction rad)`.
    pub push: Option<(f64, f64, f64)>,
}

#[derive(Deserialize)]
struct Reset {
    ball_radius_m: f64,
}

#[derive(Deserialize)]
struct Stepped {
    t_ns: u64,
}

#[derive(Deserialize)]
struct ReadAnswer {
    t_ns: u64,
    position_rad: [f32; JOINT_COUNT],
    velocity_rad_s: [f32; JOINT_COUNT],
    load_nm: [f32; JOINT_COUNT],
    torque_on: [bool; JOINT_COUNT],
    imu: ReadImu,
    feet: [[f32; FOOT_SENSOR_COUNT]; 2],
    truth: Truth,
}

#[derive(Deserialize)]
struct ReadImu {
    specific_force_m_s2: [f32; 3],
    angular_rate_rad_s: [f32; 3],
    orientation_wxyz: [f32; 4],
}

#[derive(Deserialize)]
struct Truth {
    /// `[x, y, z, qw, qx, qy, qz]` per link, the model's link order.
    links: Vec<[f64; 7]>,
    q: [f64; JOINT_COUNT],
    ball: [f64; 7],
    ball_velocity_m_s: [f64; 3],
    foot_ball_m: f64,
}

#[derive(Deserialize)]
struct Ack {}

fn isometry(p: &[f64; 7]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(p[3], p[4], p[5], p[6])),
    )
}

/// The robot of one episode on a [`MujocoServer`], and the snapshots of its reads.
pub struct MujocoRobot<'s> {
    server: &'s mut MujocoServer,
    probe: &'s EvalProbe,
    t_ns: u64,
    ball_radius_m: f64,
    truth: Option<Truth>,
    links: usize,
    /// A snapshot of the true state at every read (the metrics' samples).
    pub samples: Vec<Snapshot>,
}

impl<'s> MujocoRobot<'s> {
    /// Reset the world for an episode; the robot stands in the neutral pose, torque off.
    pub fn reset(
        server: &'s mut MujocoServer,
        probe: &'s EvalProbe,
        model: &RobotModel,
        w: &EpisodeWorld,
    ) -> Result<Self, MujocoError> {
        let links: Vec<&str> = model.links.iter().map(|l| l.name.as_str()).collect();
        let push = w
            .push
            .map(|(t, j, a)| json!({"t_s": t, "impulse_n_s": j, "direction_rad": a}));
        let r: Reset = server.call(
            "reset",
            &json!({
                "op": "reset",
                "seed": w.seed,
                "ball_offset_m": w.ball_offset_m,
                "torque_scale": w.torque_scale,
                "randomization": w.randomization,
                "links": links,
                "push": push,
                "foot_rate_hz": marta_config::config::FOOT_BOARD_RATE_HZ,
            }),
        )?;
        let mut robot = MujocoRobot {
            server,
            probe,
            t_ns: 0,
            ball_radius_m: r.ball_radius_m,
            truth: None,
            links: model.links.len(),
            samples: Vec::new(),
        };
        // The state before the first read (the metrics' start).
        let mut frame = SensorFrame::default();
        robot.read_into(&mut frame)?;
        Ok(robot)
    }

    fn read_into(&mut self, frame: &mut SensorFrame) -> Result<Snapshot, MujocoError> {
        let r: ReadAnswer = self.server.call("read", &json!({"op": "read"}))?;
        if r.truth.links.len() != self.links {
            return Err(MujocoError::Protocol {
                op: "read",
                what: format!("{} link poses", r.truth.links.len()),
            });
        }
        self.t_ns = r.t_ns;
        frame.timestamp_ns = r.t_ns;
        frame.joints.position_rad = r.position_rad;
        frame.joints.velocity_rad_s = r.velocity_rad_s;
        frame.joints.load_nm = r.load_nm;
        frame.joints.torque_on = r.torque_on;
        frame.joints.status = [DeviceStatus::default(); JOINT_COUNT];
        frame.imu.specific_force_m_s2 = r.imu.specific_force_m_s2;
        frame.imu.angular_rate_rad_s = r.imu.angular_rate_rad_s;
        frame.imu.orientation_wxyz = r.imu.orientation_wxyz;
        frame.imu.status = DeviceStatus::default();
        for (side, f) in frame.feet.iter_mut().enumerate() {
            f.force_n = r.feet[side];
            f.status = DeviceStatus::default();
        }
        let poses: Vec<Isometry3<f64>> = r.truth.links.iter().map(isometry).collect();
        let snap = self.probe.snapshot_of(&LinkState {
            t_s: r.t_ns as f64 * 1e-9,
            pose: &|l| poses[l],
            foot_ball_m: r.truth.foot_ball_m,
            ball: Some(Vector3::new(r.truth.ball[0], r.truth.ball[1], r.truth.ball[2])),
            q: r.truth.q,
        });
        self.samples.push(snap);
        self.truth = Some(r.truth);
        Ok(snap)
    }
}

impl Robot for MujocoRobot<'_> {
    type Error = MujocoError;

    fn read(&mut self, frame: &mut SensorFrame) -> Result<(), MujocoError> {
        self.read_into(frame).map(|_| ())
    }

    fn write(&mut self, targets: &JointTargets) -> Result<(), MujocoError> {
        // NaN is not JSON (null instead): the world keeps the old goal for a non-finite one,
        // as the simulated servo does (the guard never lets one through).
        let q = targets.position_rad.map(|v| v.is_finite().then_some(f64::from(v)));
        self.server
            .call::<Ack>("write", &json!({"op": "write", "q": q}))
            .map(|_| ())
    }

    fn enable(&mut self, on: bool) -> Result<(), MujocoError> {
        self.server
            .call::<Ack>("enable", &json!({"op": "enable", "on": on}))
            .map(|_| ())
    }

    fn write_gains(&mut self, gains: &PositionGains) -> Result<(), MujocoError> {
        self.server
            .call::<Ack>("gains", &json!({"op": "gains", "p": gains.p, "d": gains.d}))
            .map(|_| ())
    }

    fn now_ns(&self) -> u64 {
        self.t_ns
    }

    fn sleep_until_ns(&mut self, deadline_ns: u64) -> Result<(), MujocoError> {
        if deadline_ns <= self.t_ns {
            return Ok(());
        }
        let s: Stepped = self
            .server
            .call("step_until", &json!({"op": "step_until", "t_ns": deadline_ns}))?;
        self.t_ns = s.t_ns;
        Ok(())
    }

    fn sim_truth(&self) -> Option<SimTruth> {
        let t = self.truth.as_ref()?;
        let f = |p: &[f64; 7]| p.map(|v| v as f32);
        Some(SimTruth {
            root: f(t.links.first()?),
            ball: Some(f(&t.ball)),
            ball_velocity_m_s: t.ball_velocity_m_s.map(|v| v as f32),
            ball_radius_m: self.ball_radius_m as f32,
        })
    }
}

/// The MuJoCo environment's Python: `$MARTA_MUJOCO_VENV/bin/python`, else the checkout's
/// `.venv-mujoco` (made by `bash scripts/setup-python.sh --mujoco`).
pub fn python_in(root: &Path) -> PathBuf {
    std::env::var_os(VENV_VAR)
        .map_or_else(|| root.join(".venv-mujoco"), PathBuf::from)
        .join("bin/python")
}

/// The environment variable naming another MuJoCo environment than `.venv-mujoco`.
pub const VENV_VAR: &str = "MARTA_MUJOCO_VENV";
