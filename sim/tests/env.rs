//! The kick-imitation environment: reward terms, reference-state initialisation,
//! termination, timeout, determinism, and vector == single.

use std::sync::Arc;

use marta_config::JOINT_COUNT;
use marta_runtime::boundary::Robot;
use marta_runtime::contract::{ActionMap, ACTION_SIZE, OBS_SIZE};
use marta_sim::env::reward::{reward, GoalState, Preset, TERM_NAMES};
use marta_sim::env::{reference_state, Compare, EnvConfig, KickEnv, VecKickEnv, CRITIC_SIZE};
use marta_sim::model::RobotModel;
use marta_sim::motion::reference::ReferenceMotion;
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

fn root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn setup() -> (Arc<marta_config::config::RobotConfig>, Arc<ReferenceMotion>) {
    let cfg = marta_config::config::load(root().join("firmware-config/marta.toml")).expect("config");
    let reference = ReferenceMotion::load(&root().join("sim/data/motion/kick_ref.json")).expect("reference");
    (Arc::new(cfg), Arc::new(reference))
}

#[test]
fn every_term_is_one_at_the_reference_and_falls_with_the_error() {
    let (cfg, reference) = setup();
    let model = RobotModel::new(&cfg).unwrap();
    let torso = model.link_index("torso").unwrap();
    for preset in Preset::ALL {
        let spec = preset.spec(&cfg);
        for t in [0.1, 0.5, 0.633, 1.2] {
            let r = reference_state(&model, &reference, spec.compare, torso, t);
            // The goal term is 1 after a hit (the thesis's rule); the other five at zero error.
            let goal = GoalState {
                ball_start: Point3::new(0.2, 0.0, 0.11),
                hit: true,
                ball_travel_m: 0.7,
            };
            let at = reward(&spec, &r, &r, &goal);
            for (name, v) in TERM_NAMES.iter().zip(at.values()) {
                assert_eq!(v, 1.0, "{} {name} at t={t}", preset.name());
            }
            let wsum: f64 = spec.weights.values().iter().sum();
            assert!((at.total - wsum).abs() < 1e-12);

            // Each error, growing, lowers its term (the goal's own test is below).
            let mut last = [1.0; 6];
            for k in 1..=4 {
                let e = 0.05 * k as f64;
                let mut s = r.clone();
                for j in 0..JOINT_COUNT {
                    s.q[j] += e;
                    s.qd[j] += 10.0 * e;
                }
                for p in s.points.iter_mut() {
                    *p += Vector3::new(e, 0.0, 0.0);
                }
                for v in s.point_vels.iter_mut() {
                    *v += Vector3::new(10.0 * e, 0.0, 0.0);
                }
                s.chest = UnitQuaternion::from_euler_angles(e, 0.0, 0.0) * s.chest;
                s.root = Translation3::new(e, 0.0, 0.0) * s.root;
                s.com_vel += Vector3::new(e, 0.0, 0.0);
                let miss = GoalState { hit: false, ..goal };
                let got = reward(&spec, &s, &r, &miss).values();
                for i in 0..5 {
                    assert!(
                        got[i] < last[i] && got[i] > 0.0,
                        "{} {} at error {e}: {} then {}",
                        preset.name(),
                        TERM_NAMES[i],
                        last[i],
                        got[i]
                    );
                }
                last = got;
            }
        }
    }
}

#[test]
fn goal_term_grows_as_the_toe_nears_the_ball() {
    let (cfg, reference) = setup();
    let model = RobotModel::new(&cfg).unwrap();
    let torso = model.link_index("torso").unwrap();
    let spec = Preset::Exp01.spec(&cfg);
    let r = reference_state(&model, &reference, Compare::Angles, torso, 0.3);
    let toe = r.points[marta_sim::motion::keypoints::Keypoint::RightToe.index()];
    let mut last = 0.0;
    for d in [0.5, 0.3, 0.1, 0.0] {
        let goal = GoalState {
            ball_start: toe + Vector3::new(d, 0.0, 0.0),
            hit: false,
            ball_travel_m: 0.0,
        };
        let g = reward(&spec, &r, &r, &goal).goal;
        assert!(g > last, "goal {g} at {d} m");
        last = g;
    }
    assert_eq!(last, 1.0);
}

#[test]
fn rsi_starts_at_the_reference_pose_and_velocities() {
    let (cfg, reference) = setup();
    let ec = EnvConfig {
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), ec).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    let mut starts = Vec::new();
    for seed in 0..6 {
        env.reset_into(Some(seed), &mut a, &mut c);
        let t0 = env.last_info().reference_time_s;
        starts.push(t0);
        assert!((0.0..reference.duration_s()).contains(&t0));
        let s = reference.sample(t0);
        for j in 0..JOINT_COUNT {
            let st = env.robot().joint_state(j);
            let q = s.q[j].clamp(cfg.joints[j].min_rad, cfg.joints[j].max_rad);
            assert!((st.angle - q).abs() < 1e-4, "joint {j} angle {} vs {q}", st.angle);
            assert!(
                (st.velocity - s.qd[j]).abs() < 1e-2 * (1.0 + s.qd[j].abs()),
                "joint {} velocity {} vs reference {}",
                cfg.joints[j].name,
                st.velocity,
                s.qd[j]
            );
        }
        // The critic's reference-angle errors are ~0 at the start.
        assert!(c[..JOINT_COUNT].iter().all(|e| e.abs() < 1e-3));
    }
    starts.sort_by(f64::total_cmp);
    starts.dedup();
    assert_eq!(starts.len(), 6, "RSI draws different start times per seed");
}

#[test]
fn a_fall_terminates_and_the_timeout_truncates() {
    let (cfg, reference) = setup();
    // Torque off (the robot collapses): a fall link drops and the episode terminates.
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), EnvConfig::default()).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(3), &mut a, &mut c);
    env.robot_mut().enable(false).unwrap();
    let mut steps = 0;
    // NaN actions are held at the last safe targets by the guard (and the torque is off).
    let limp = [f32::NAN; ACTION_SIZE];
    let info = loop {
        let i = env.step_into(&limp, &mut a, &mut c);
        steps += 1;
        if i.terminated || i.truncated {
            break i;
        }
        assert!(steps < 1000);
    };
    assert!(info.terminated && !info.truncated, "{info:?}");
    // A fall link below its height, or the runtime guard's IMU tilt limit first.
    assert!(info.min_fall_ratio < 0.6 || info.guard_fault, "{info:?}");
    assert!(info.time_s < 20.0);
    // After the end, step does nothing until reset.
    let again = env.step_into(&limp, &mut a, &mut c);
    assert_eq!(again.time_s, info.time_s);
    assert!(env.is_done());

    // A short timeout from the start of the clip (both feet down) truncates exactly. (The
    // clip's first pose leans back: held for 0.4 s the torso passes the guard's 50 deg.)
    let ec = EnvConfig {
        timeout_s: 0.2,
        rsi: false,
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), ec).unwrap();
    env.reset_into(Some(1), &mut a, &mut c);
    let map = ActionMap::new(&cfg);
    let mut hold = [0f32; ACTION_SIZE];
    map.to_action(&reference.sample(0.0).q.map(|v| v as f32), &mut hold);
    let mut n = 0;
    let last = loop {
        let i = env.step_into(&hold, &mut a, &mut c);
        n += 1;
        if i.terminated || i.truncated {
            break i;
        }
    };
    assert!(last.truncated && !last.terminated, "{last:?}");
    assert_eq!(n, 5, "0.2 s at 40 ms");
}

fn rollout(env: &mut KickEnv, seed: u64, steps: usize) -> Vec<(Vec<f32>, f64, bool)> {
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(seed), &mut a, &mut c);
    let mut out = Vec::new();
    for k in 0..steps {
        let act: [f32; ACTION_SIZE] = std::array::from_fn(|j| ((k * 7 + j * 3) % 11) as f32 / 11.0 - 0.5);
        let i = env.step_into(&act, &mut a, &mut c);
        let mut o = a.to_vec();
        o.extend_from_slice(&c);
        out.push((o, i.reward, i.terminated || i.truncated));
        if i.terminated || i.truncated {
            env.reset_into(None, &mut a, &mut c);
        }
    }
    out
}

#[test]
fn seeded_episodes_repeat_and_the_vector_matches_single_envs() {
    let (cfg, reference) = setup();
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), EnvConfig::default()).unwrap();
    let a = rollout(&mut env, 11, 60);
    let b = rollout(&mut env, 11, 60);
    assert_eq!(a, b, "same seed, same episode");
    let c = rollout(&mut env, 12, 60);
    assert_ne!(a, c);

    let n = 3;
    let mut venv = VecKickEnv::new(cfg.clone(), reference.clone(), EnvConfig::default(), n, 2).unwrap();
    let mut buf = marta_sim::env::VecBuffers::new(n);
    venv.reset(Some(20), &mut buf);
    let mut singles: Vec<KickEnv> = (0..n)
        .map(|_| KickEnv::new(cfg.clone(), reference.clone(), EnvConfig::default()).unwrap())
        .collect();
    let mut obs = vec![([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]); n];
    for (i, (e, (a, c))) in singles.iter_mut().zip(obs.iter_mut()).enumerate() {
        e.reset_into(Some(20 + i as u64), a, c);
        assert_eq!(&buf.actor[i * OBS_SIZE..(i + 1) * OBS_SIZE], &a[..]);
    }
    let mut ends = 0;
    for k in 0..80 {
        let acts: Vec<f32> = (0..n * ACTION_SIZE)
            .map(|x| (((k * 5 + x) % 13) as f32 / 13.0 - 0.5) * 1.5)
            .collect();
        venv.step(&acts, &mut buf).unwrap();
        for i in 0..n {
            let act: &[f32; ACTION_SIZE] = acts[i * ACTION_SIZE..(i + 1) * ACTION_SIZE].try_into().unwrap();
            let (a, c) = &mut obs[i];
            let info = singles[i].step_into(act, a, c);
            assert_eq!(buf.info[i], info, "env {i} step {k}");
            if info.terminated || info.truncated {
                ends += 1;
                assert_eq!(&buf.final_actor[i * OBS_SIZE..(i + 1) * OBS_SIZE], &a[..]);
                assert_eq!(&buf.final_critic[i * CRITIC_SIZE..(i + 1) * CRITIC_SIZE], &c[..]);
                singles[i].reset_into(None, a, c);
            }
            assert_eq!(&buf.actor[i * OBS_SIZE..(i + 1) * OBS_SIZE], &a[..], "env {i} step {k}");
            assert_eq!(&buf.critic[i * CRITIC_SIZE..(i + 1) * CRITIC_SIZE], &c[..]);
        }
    }
    assert!(ends > 0, "the comparison covered auto-resets");
}

#[test]
fn presets_parse_and_bad_settings_are_refused() {
    assert_eq!(Preset::parse("EXP-01"), Some(Preset::Exp01));
    assert_eq!(Preset::parse("exp04"), Some(Preset::Exp04));
    assert_eq!(Preset::parse("EXP-05"), None);
    assert_eq!(Preset::parse("foo1"), None);
    let (cfg, reference) = setup();
    let bad = EnvConfig {
        control_period_s: Some(0.0125),
        sim: marta_sim::SimConfig {
            physics_dt_s: 0.002,
            ..marta_sim::SimConfig::default()
        },
        ..EnvConfig::default()
    };
    let e = KickEnv::new(cfg.clone(), reference.clone(), bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("0.0125"), "{e}");
    for d in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let bad = EnvConfig {
            ball_goal_m: Some(d),
            ..EnvConfig::default()
        };
        let e = KickEnv::new(cfg.clone(), reference.clone(), bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("ball_goal_m"), "{d}: {e}");
    }
}

#[test]
fn the_ball_goal_pays_the_travel_after_the_hit_and_only_then() {
    let (cfg, reference) = setup();
    let model = RobotModel::new(&cfg).unwrap();
    let torso = model.link_index("torso").unwrap();
    let thesis = Preset::Exp01.spec(&cfg);
    assert_eq!(thesis.ball_goal_m, None, "no preset has the travel goal");
    let spec = marta_sim::env::RewardSpec {
        ball_goal_m: Some(1.0),
        ..thesis.clone()
    };
    let r = reference_state(&model, &reference, Compare::Angles, torso, 0.3);
    let toe = r.points[marta_sim::motion::keypoints::Keypoint::RightToe.index()];
    let at = |hit: bool, travel: f64, spec: &marta_sim::env::RewardSpec| {
        let goal = GoalState {
            ball_start: toe + Vector3::new(0.2, 0.0, 0.0),
            hit,
            ball_travel_m: travel,
        };
        reward(spec, &r, &r, &goal)
    };
    // Before the hit the travel does not count (a ball rolled by anything else).
    assert_eq!(at(false, 0.5, &spec).goal, at(false, 0.5, &thesis).goal);
    // After it: 1 plus the travel over the goal distance, at most 2; the thesis's 1 without.
    let mut last = 0.0;
    for (travel, want) in [(0.0, 1.0), (0.25, 1.25), (0.5, 1.5), (1.0, 2.0), (3.0, 2.0)] {
        let g = at(true, travel, &spec);
        assert!((g.goal - want).abs() < 1e-12, "{travel} m: {}", g.goal);
        assert!(g.total >= last, "the total never falls with the travel");
        last = g.total;
        assert_eq!(at(true, travel, &thesis).goal, 1.0);
    }
    let wsum: f64 = spec.weights.values().iter().sum();
    assert!((at(true, 1.0, &spec).total - (wsum + spec.weights.goal)).abs() < 1e-12);
}

#[test]
fn neutral_starts_stand_at_phase_zero_and_mix_with_rsi() {
    let (cfg, reference) = setup();
    let ec = EnvConfig {
        neutral_start_prob: 0.5,
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), ec).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    let neutral = cfg.neutral_pose();
    let (mut standing, mut rsi) = (0, 0);
    for seed in 0..40 {
        env.reset_into(Some(seed), &mut a, &mut c);
        let at_neutral = (0..JOINT_COUNT).all(|j| (env.robot().joint_state(j).angle - neutral[j]).abs() < 1e-4);
        if at_neutral {
            standing += 1;
            assert_eq!(env.last_info().reference_time_s, 0.0);
            assert!(env.last_info().tilt_rad < 0.01);
            // Phase 0 in the observation: sin 0, cos 1.
            let p = marta_runtime::contract::obs_offset("phase").unwrap();
            assert_eq!((a[p], a[p + 1]), (0.0, 1.0));
        } else {
            rsi += 1;
        }
    }
    assert!(standing > 10 && rsi > 10, "{standing} standing, {rsi} RSI starts of 40");
    let bad = EnvConfig {
        neutral_start_prob: 1.5,
        ..EnvConfig::default()
    };
    assert!(KickEnv::new(cfg, reference, bad)
        .unwrap_err()
        .to_string()
        .contains("1.5"));
}

#[test]
fn the_critic_sees_the_com_velocity() {
    let (cfg, reference) = setup();
    let mut env = KickEnv::new(cfg, reference, EnvConfig::default()).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(5), &mut a, &mut c);
    let off: usize = marta_sim::env::CRITIC_LAYOUT
        .iter()
        .take_while(|(n, _)| *n != "com")
        .map(|(_, s)| s)
        .sum::<usize>()
        + 3;
    assert_eq!(&c[off..off + 3], &[0.0; 3], "zero at the start");
    let before = env.robot().com();
    let hold: [f32; ACTION_SIZE] = a[..ACTION_SIZE].try_into().unwrap();
    env.step_into(&hold, &mut a, &mut c);
    let v = (env.robot().com() - before) / env.control_period_s();
    for i in 0..3 {
        assert!(
            (f64::from(c[off + i]) - v[i]).abs() < 1e-5,
            "{i}: {} vs {}",
            c[off + i],
            v[i]
        );
    }
    assert!(v.norm() > 1e-4, "the robot moves after an RSI start");
}

/// A reference's gain schedule (the left knee at P = 200 from 0.21 s to 0.43 s) is in force
/// on the simulated servo at the clip time of each step's observation, as the deployed loop
/// writes it: one write per reset, one per change.
#[test]
fn the_references_gain_schedule_follows_the_clip_time_of_each_step() {
    use marta_runtime::gains::GainProfile;
    let (cfg, reference) = setup();
    let knee = cfg.joint_index("LeftKneePitch").unwrap();
    let mut g = GainProfile::constant(&cfg);
    let mut stiff = g.phases[0].clone();
    stiff.name = "single_support".into();
    stiff.from_s = 0.21;
    stiff.p_gain[knee] = 200;
    let mut back = g.phases[0].clone();
    back.name = "double_support".into();
    back.from_s = 0.43;
    g.phases.extend([stiff, back]);
    let mut r = (*reference).clone();
    r.set_gains(Some(g.clone())).unwrap();
    // Standing at phase 0 with neutral targets, so the episode outlasts the schedule.
    let ec = EnvConfig {
        neutral_start_prob: 1.0,
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), Arc::new(r), ec).unwrap();
    let (mut actor, mut critic) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(3), &mut actor, &mut critic);
    assert_eq!(env.robot().servo(knee).p_gain(), Some(64));
    let w0 = env.gain_writes();
    let mut a = [0f32; ACTION_SIZE];
    ActionMap::new(&cfg).to_action(&cfg.neutral_pose().map(|v| v as f32), &mut a);
    let period = env.control_period_s();
    let mut stiff_steps = 0;
    for k in 0..(0.6 / period).ceil() as u64 {
        let t = k as f64 * period;
        let info = env.step_into(&a, &mut actor, &mut critic);
        assert!(!info.terminated, "fell at {t} s");
        let want = g.at(t).p_gain[knee];
        assert_eq!(
            env.robot().servo(knee).p_gain(),
            Some(want),
            "step {k} (clip time {t} s)"
        );
        stiff_steps += u32::from(want == 200);
    }
    assert!(stiff_steps >= 2, "{stiff_steps} steps in the stiff phase");
    assert_eq!(env.gain_writes() - w0, 2, "stiffened, then relaxed");
    // A reset puts the first phase back (the servos were rebuilt at the configured gains).
    env.reset_into(Some(4), &mut actor, &mut critic);
    assert_eq!(
        (env.robot().servo(knee).p_gain(), env.gain_writes() - w0),
        (Some(64), 3)
    );
}

/// Regression (issue 11, item 1): the environment guarded each action with `guard.guard`
/// (which checks the frame) and then checked the next frame again with `guard.check`, so
/// every frame advanced the stale counters twice and a servo silent for 3 frames already
/// ended the episode (the deployed loop tolerates `max_stale_cycles` = 5). Through the
/// one cycle each frame is checked once: 5 stale frames pass, the 6th is the fault.
#[test]
fn the_guard_checks_each_frame_once_as_the_deployed_loop_does() {
    let (cfg, reference) = setup();
    let ec = EnvConfig {
        rsi: false,
        neutral_start_prob: 1.0,
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference, ec).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(0), &mut a, &mut c);
    let mut hold = [0f32; ACTION_SIZE];
    ActionMap::new(&cfg).to_action(&cfg.neutral_pose().map(|v| v as f32), &mut hold);
    env.robot_mut().set_stale_joint(Some(3));
    let tolerated = marta_runtime::safety::SafetyConfig::new(&cfg, env.control_period_s()).max_stale_cycles;
    assert_eq!(tolerated, 5);
    for frame in 1..=tolerated {
        let i = env.step_into(&hold, &mut a, &mut c);
        assert!(
            !i.guard_fault && !i.terminated,
            "stale frame {frame} of {tolerated} tolerated: {i:?}"
        );
    }
    let i = env.step_into(&hold, &mut a, &mut c);
    assert!(
        i.guard_fault && i.terminated,
        "the 6th stale frame is the comm fault: {i:?}"
    );
}

/// A robot that plays back recorded frames (the first read: `start`) and records the
/// targets written: the deployed loop fed the frames the environment read.
struct Playback {
    start: marta_runtime::boundary::SensorFrame,
    frames: Vec<marta_runtime::boundary::SensorFrame>,
    reads: usize,
    writes: Vec<[f32; JOINT_COUNT]>,
    t_ns: u64,
}

#[derive(Debug, thiserror::Error)]
#[error("playback: no frame left")]
struct NoFrame;

impl marta_runtime::boundary::RobotError for NoFrame {
    fn kind(&self) -> marta_runtime::boundary::FaultKind {
        marta_runtime::boundary::FaultKind::Io
    }
}

impl Robot for Playback {
    type Error = NoFrame;
    fn read(&mut self, f: &mut marta_runtime::boundary::SensorFrame) -> Result<(), NoFrame> {
        *f = match self.reads {
            0 => self.start,
            i => self.frames.get(i - 1).copied().ok_or(NoFrame)?,
        };
        self.reads += 1;
        Ok(())
    }
    fn write(&mut self, t: &marta_runtime::boundary::JointTargets) -> Result<(), NoFrame> {
        self.writes.push(t.position_rad);
        Ok(())
    }
    fn write_gains(&mut self, _: &marta_runtime::gains::PositionGains) -> Result<(), NoFrame> {
        Ok(())
    }
    fn enable(&mut self, _: bool) -> Result<(), NoFrame> {
        Ok(())
    }
    fn now_ns(&self) -> u64 {
        self.t_ns
    }
    fn sleep_until_ns(&mut self, d: u64) -> Result<(), NoFrame> {
        self.t_ns = self.t_ns.max(d);
        Ok(())
    }
}

/// Issue 11, item 1: training and the robot run one cycle. The shipped kick policy run in
/// the environment from its standing start (the neutral pose at phase 0), and the deployed loop fed the very frames the
/// environment read, observe the same and write the same targets, step for step.
#[test]
fn the_environment_and_the_deployed_loop_write_the_same_targets() {
    use marta_runtime::control::{ControlLoop, EndedBy, LoopConfig};
    let (cfg, reference) = setup();
    let path = root().join("policies/kick.onnx");
    let bytes = std::fs::read(&path).unwrap();
    let file = marta_runtime::policy::read_contract(&path, &bytes).unwrap();
    let period_s = file.control_period_s;
    let expected = marta_runtime::contract::Contract::for_policy_file(&cfg, period_s, &file);
    let mut policy = marta_runtime::policy::Policy::from_bytes(&path, &bytes, &expected).unwrap();
    let start: [f32; JOINT_COUNT] = std::array::from_fn(|j| policy.contract().start_pose_rad[j] as f32);

    let ec = EnvConfig {
        rsi: false,
        neutral_start_prob: 1.0,
        control_period_s: Some(period_s),
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference, ec).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(0), &mut a, &mut c);
    let reset_pose = *env.cycle().guard().last_safe();
    for j in 0..JOINT_COUNT {
        assert!(
            (reset_pose[j] - start[j]).abs() < 1e-6,
            "joint {j}: the standing start is the policy's start pose"
        );
    }
    let steps = 30;
    let (mut frames, mut targets) = (Vec::new(), Vec::new());
    let mut action = [0f32; ACTION_SIZE];
    for _ in 0..steps {
        frames.push(*env.cycle().frame());
        policy.infer(&a, &mut action).unwrap();
        let info = env.step_into(&action, &mut a, &mut c);
        targets.push(*env.cycle().targets());
        assert!(!info.terminated, "{info:?}");
    }

    let mut start_frame = frames[0];
    start_frame.joints.position_rad = reset_pose;
    let mut robot = Playback {
        start: start_frame,
        frames,
        reads: 0,
        writes: Vec::new(),
        t_ns: 0,
    };
    let lc = LoopConfig {
        period_ns: (period_s * 1e9).round() as u64,
        duration_ns: 0,
        kicks: 1,
        kick_ns: (steps as f64 * period_s * 1e9).round() as u64,
        recover_s: 0.0,
        settle_s: 0.0,
        stand_pose: marta_runtime::control::StandPose::Neutral,
        stand_s: 0.0,
        stand_after: false,
        ramp_s: 0.0,
        hold_s: 0.0,
        dry_run: false,
        clip_duration_s: policy.contract().clip_duration_s,
        wall_clock: false,
    };
    let guard = marta_runtime::safety::Guard::new(
        &cfg,
        marta_runtime::safety::SafetyConfig::new(&cfg, period_s),
        &cfg.neutral_pose().map(|v| v as f32),
    );
    // The ball where the policy's contract (and the environment, from the reference) has it.
    let builder = marta_runtime::contract::ObservationBuilder::new(&cfg, policy.contract().ball_offset_f32());
    let report = ControlLoop::new(&cfg, &mut policy, builder, guard, None, lc)
        .run(&mut robot, &std::sync::atomic::AtomicBool::new(false))
        .unwrap();
    assert_eq!(report.ended_by, EndedBy::Completed, "{:?}", report.faults);
    assert_eq!(report.ramp_cycles, 0, "started on the start pose");
    assert_eq!(robot.writes.len(), steps);
    for (k, (env_t, loop_t)) in targets.iter().zip(&robot.writes).enumerate() {
        let d = env_t.iter().zip(loop_t).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(d <= 1e-5, "step {k}: the environment and the loop differ by {d} rad");
    }
    // The targets moved: the comparison is of a kick, not of a hold.
    let moved = targets[steps - 1]
        .iter()
        .zip(&reset_pose)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(moved > 0.05, "{moved}");
}

/// The deployed kick's episode (`stand_after_s`): one pass over the clip with the phase
/// input running from 0, then the stand: phase input 0 (as the deployed loop's settle),
/// the reward comparing with the neutral pose, truncation at the clip's end plus the stand.
#[test]
fn a_one_pass_episode_kicks_once_then_stands_at_phase_zero() {
    let (cfg, reference) = setup();
    let d = reference.duration_s();
    let stand = 0.4;
    let ec = EnvConfig {
        neutral_start_prob: 1.0,
        stand_after_s: Some(stand),
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), ec).unwrap();
    let looping = EnvConfig {
        neutral_start_prob: 1.0,
        sim: marta_sim::SimConfig::noiseless(),
        ..EnvConfig::default()
    };
    let mut loop_env = KickEnv::new(cfg.clone(), reference.clone(), looping).unwrap();
    let (mut a, mut c) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    let (mut la, mut lc) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    env.reset_into(Some(3), &mut a, &mut c);
    loop_env.reset_into(Some(3), &mut la, &mut lc);
    let map = ActionMap::new(&cfg);
    let mut hold = [0f32; ACTION_SIZE];
    map.to_action(&cfg.neutral_pose().map(|v| v as f32), &mut hold);
    let p = marta_runtime::contract::obs_offset("phase").unwrap();
    let period = env.control_period_s();
    let mut n = 0;
    let mut last_time_left = 1.0f32;
    let last = loop {
        let i = env.step_into(&hold, &mut a, &mut c);
        let li = loop_env.step_into(&hold, &mut la, &mut lc);
        n += 1;
        let t = n as f64 * period;
        let time_left = c[CRITIC_SIZE - 1];
        assert!(
            time_left < last_time_left,
            "time left falls every step ({time_left} at {t} s)"
        );
        last_time_left = time_left;
        if t < d {
            // The kick: the same episode as the looping one, phase t / d.
            let ph = std::f64::consts::TAU * t / d;
            assert!((f64::from(a[p]) - ph.sin()).abs() < 1e-5 && (f64::from(a[p + 1]) - ph.cos()).abs() < 1e-5);
            assert_eq!(i.reward, li.reward, "step {n}: the kick is the looping episode's");
        } else if !(i.terminated || i.truncated) {
            // The stand: phase 0, the neutral pose is the target (the robot holds it), and
            // the looping episode has begun its next kick instead.
            assert_eq!((a[p], a[p + 1]), (0.0, 1.0), "phase 0 in the stand at {t} s");
            assert!(
                i.terms.pose > 0.9,
                "holding the neutral pose in the stand scores {:?}",
                i.terms
            );
            assert!(
                i.terms.pose > li.terms.pose + 0.1,
                "{:?} vs the next kick's {:?}",
                i.terms,
                li.terms
            );
        }
        if i.terminated || i.truncated {
            break i;
        }
    };
    assert!(last.truncated && !last.terminated, "{last:?}");
    assert_eq!(
        n,
        ((d + stand) / period - 1e-9).ceil() as usize,
        "the clip ({d} s) and the stand"
    );
    assert!(last_time_left.abs() < 1e-6, "no time left at the end: {last_time_left}");

    let bad = EnvConfig {
        stand_after_s: Some(f64::NAN),
        ..EnvConfig::default()
    };
    assert!(KickEnv::new(cfg, reference, bad)
        .unwrap_err()
        .to_string()
        .contains("stand_after_s"));
}
