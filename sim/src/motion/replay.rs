//! Kinematic replay: teleport the simulated Marta through a reference, frame by frame,
//! and measure what the reference asks of her.
//!
//! Each sample rebuilds the rapier world at the reference's root pose and joint angles
//! ([`SimRobot::reset_to`], bodies at rest; no physics step), then reads the bodies'
//! poses back from rapier. So the figures are those of the simulator's own bodies (f32),
//! not of the model's forward kinematics: the ankle error against the model's forward
//! kinematics of the sampled angles checks that the two agree; the error against the
//! reference's `points` is the embodiment mismatch plus what the joint limits cut off.

use std::sync::Arc;

use marta_config::config::RobotConfig;
use marta_runtime::gains::GainProfile;
use marta_runtime::safety::min_jerk;
use serde::Serialize;

use super::keypoints::{Keypoint, MartaPoints};
use super::reference::ReferenceMotion;
use super::MotionError;
use crate::{SimConfig, SimRobot};

/// What a replay measured. Pairs are `[left, right]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    /// Clip id of the reference.
    pub clip: String,
    /// Replayed time span, s.
    pub seconds: f64,
    /// Sample period, s.
    pub dt_s: f64,
    /// Samples taken.
    pub samples: usize,
    /// Lowest point of any pad over the replay (below 0: a foot goes into the ground), m.
    pub min_pad_z_m: f64,
    /// Per foot, the lowest pad's height: its minimum over the replay, m.
    pub foot_min_z_m: [f64; 2],
    /// Per foot, the lowest pad's height: its maximum (how high the foot is lifted), m.
    pub foot_max_z_m: [f64; 2],
    /// Lowest origin of the links whose fall ends an episode (`fall_links`), m.
    pub min_fall_link_z_m: f64,
    /// Largest distance between a replayed ankle and the reference's retargeted human
    /// ankle (`points`), m.
    pub max_ankle_error_vs_points_m: [f64; 2],
    /// Time at which that happened, s.
    pub max_ankle_error_vs_points_at_s: [f64; 2],
    /// Largest distance between a replayed ankle and the model's forward kinematics of
    /// the same root pose and angles, m: rapier's bodies against the model.
    pub max_ankle_error_vs_fk_m: [f64; 2],
    /// Largest difference between a joint angle read back from the simulator and the
    /// reference's, rad.
    pub max_joint_readback_error_rad: f64,
    /// Pelvis position at the first and the last sample, m.
    pub pelvis_start_m: [f64; 3],
    /// See `pelvis_start_m`.
    pub pelvis_end_m: [f64; 3],
    /// Where the simulator put the ball at the first sample, m (where the reference has it).
    pub sim_ball_m: Option<[f64; 3]>,
    /// Where the reference says the ball is, m.
    pub reference_ball_m: [f64; 3],
}

/// Replay `reference` from t = 0 for `seconds` (one cycle if `None`) every `dt_s`.
pub fn replay(
    reference: &ReferenceMotion,
    cfg: Arc<RobotConfig>,
    dt_s: f64,
    seconds: Option<f64>,
) -> Result<ReplayReport, MotionError> {
    reference.check_robot(&cfg)?;
    let seconds = seconds.unwrap_or_else(|| reference.duration_s());
    if !(dt_s > 0.0 && seconds >= 0.0 && seconds.is_finite()) {
        return Err(MotionError::format(
            "replay",
            format!("dt {dt_s} s and span {seconds} s must be positive"),
        ));
    }
    let model = Arc::new(crate::model::RobotModel::new(&cfg).map_err(|e| MotionError::Model(e.to_string()))?);
    let [bx, by, _] = reference.meta.retarget.ball_m;
    let sc = SimConfig {
        // The ball where the reference has it (the contract's ball offset).
        ball_offset_m: crate::robot::ball_offset_at(&model, &cfg, [bx, by]),
        ..SimConfig::noiseless()
    };
    let mut sim = SimRobot::with_model(cfg, model.clone(), sc).map_err(|e| MotionError::Model(e.to_string()))?;
    let marta = MartaPoints::new(&model)?;
    let steps = (seconds / dt_s + 1e-9).floor() as usize;
    let (la, ra) = (Keypoint::LeftAnkle.index(), Keypoint::RightAnkle.index());
    let mut r = ReplayReport {
        clip: reference.meta.clip_id.clone(),
        seconds,
        dt_s,
        samples: steps + 1,
        min_pad_z_m: f64::INFINITY,
        foot_min_z_m: [f64::INFINITY; 2],
        foot_max_z_m: [f64::NEG_INFINITY; 2],
        min_fall_link_z_m: f64::INFINITY,
        max_ankle_error_vs_points_m: [0.0; 2],
        max_ankle_error_vs_points_at_s: [0.0; 2],
        max_ankle_error_vs_fk_m: [0.0; 2],
        max_joint_readback_error_rad: 0.0,
        pelvis_start_m: [0.0; 3],
        pelvis_end_m: [0.0; 3],
        sim_ball_m: None,
        reference_ball_m: reference.meta.retarget.ball_m,
    };
    for i in 0..=steps {
        let t = i as f64 * dt_s;
        let s = reference.sample(t);
        sim.reset_to(0, &s.root, &s.q);
        let poses = sim.link_poses();
        let pts = marta.points(&poses);
        let fk = marta.at_pose(&model, &s.root, &s.q);
        for (side, k) in [la, ra].into_iter().enumerate() {
            let e = (pts[k] - s.points[k]).norm();
            if e > r.max_ankle_error_vs_points_m[side] {
                r.max_ankle_error_vs_points_m[side] = e;
                r.max_ankle_error_vs_points_at_s[side] = t;
            }
            let e = (pts[k] - fk[k]).norm();
            r.max_ankle_error_vs_fk_m[side] = r.max_ankle_error_vs_fk_m[side].max(e);
            let foot = model.pads[side]
                .iter()
                .map(|p| (poses[p.link] * p.centre).z)
                .fold(f64::INFINITY, f64::min);
            r.foot_min_z_m[side] = r.foot_min_z_m[side].min(foot);
            r.foot_max_z_m[side] = r.foot_max_z_m[side].max(foot);
        }
        r.min_pad_z_m = r.min_pad_z_m.min(model.lowest_pad_z(&poses));
        for &l in &model.fall_links {
            r.min_fall_link_z_m = r.min_fall_link_z_m.min(poses[l].translation.z);
        }
        for j in 0..s.q.len() {
            let e = (sim.joint_state(j).angle - s.q[j]).abs();
            r.max_joint_readback_error_rad = r.max_joint_readback_error_rad.max(e);
        }
        let pelvis = poses[0].translation.vector.into();
        if i == 0 {
            r.pelvis_start_m = pelvis;
            r.sim_ball_m = sim.ball_pose().map(|b| b.translation.vector.into());
        }
        r.pelvis_end_m = pelvis;
    }
    Ok(r)
}

// ---- open-loop feasibility -----------------------------------------------------------

/// Control period of the open-loop replay, s (the deployed loop's 50 Hz).
pub const OPEN_LOOP_PERIOD_S: f64 = 0.02;
/// Min-jerk ramp from standing to the first frame, and from the last back to standing, s.
pub const OPEN_LOOP_RAMP_S: f64 = 1.0;
/// Initial-state spread: each joint starts off its neutral angle by a normal draw of this
/// standard deviation, rad (0.5 degree), on top of the simulator's sensor noise.
pub const INITIAL_JOINT_SPREAD_RAD: f64 = 0.0087;

/// One open-loop episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OpenLoopEpisode {
    /// Episode index.
    pub episode: usize,
    /// Simulator seed.
    pub seed: u64,
    /// Upright after the hold (`[safety] upright_hold_s`,
    /// [`crate::eval_support::EvalProbe::is_upright`]).
    pub upright: bool,
    /// The ball moved more than [`crate::env::HIT_DISPLACEMENT_M`].
    pub hit: bool,
    /// Ball's horizontal travel at the end, m.
    pub ball_travel_m: f64,
    /// Joint-angle RMSE against the reference over the clip, deg.
    pub pose_rmse_deg: f64,
    /// Torso tilt at the end, deg.
    pub tilt_deg: f64,
    /// Lowest fall-link height ratio at the end.
    pub min_fall_ratio: f64,
    /// Largest torso tilt over the episode, deg.
    pub max_tilt_deg: f64,
    /// Episode time at which the torso first tilted past the upright bound, s.
    pub tilted_at_s: Option<f64>,
    /// The clip as played, from its first frame to its last, s.
    pub cycle_s: f64,
    /// Clip time of the first foot-ball contact (the right foot within
    /// [`crate::eval::CONTACT_DISTANCE_M`] of the ball, or the ball moved more than
    /// [`crate::env::HIT_DISPLACEMENT_M`]), s; `None`: never.
    pub contact_s: Option<f64>,
}

/// What [`open_loop`] measured over its episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OpenLoopReport {
    /// Clip id.
    pub clip: String,
    /// Episodes.
    pub episodes: usize,
    /// Seed of episode 0 (episode i: seed + i).
    pub seed: u64,
    /// Per cent of episodes upright after the hold.
    pub upright_pct: f64,
    /// Per cent of episodes that moved the ball.
    pub hit_pct: f64,
    /// Mean ball travel, m.
    pub ball_travel_m: f64,
    /// Mean joint-angle RMSE over the clip, deg.
    pub pose_rmse_deg: f64,
    /// The clip's duration as played, s ([`OpenLoopEpisode::cycle_s`]).
    pub cycle_s: f64,
    /// Mean first foot-ball contact, s of the clip, over the episodes with one.
    pub contact_s: Option<f64>,
    /// The reference's CoM margin per frame (from its retarget record; empty for a
    /// reference without one), m.
    pub com_margin_m: Vec<f64>,
    /// Smallest of `com_margin_m` (NaN without one), m.
    pub min_com_margin_m: f64,
    /// The reference's swing time scale (1 without a balance record).
    pub time_scale: f64,
    /// Whether the reference's gain profile was applied (else the configured gains).
    pub gain_profile: bool,
    /// Simulated seconds per episode.
    pub episode_s: f64,
    /// Per episode.
    pub per_episode: Vec<OpenLoopEpisode>,
}

/// One open-loop episode: the reference's joint angles as servo targets at
/// [`OPEN_LOOP_PERIOD_S`]: standing -> min-jerk ramp to the first frame -> the clip ->
/// ramp back to the neutral pose -> hold; the reference's gain profile written to the
/// servos at each phase change inside the clip, the configured gains outside it.
pub fn open_loop_episode(
    reference: &ReferenceMotion,
    cfg: &Arc<RobotConfig>,
    model: &Arc<crate::model::RobotModel>,
    probe: &crate::eval_support::EvalProbe,
    episode: usize,
    seed: u64,
) -> Result<OpenLoopEpisode, MotionError> {
    open_loop_episode_with(reference, cfg, model, probe, episode, seed, &mut |_, _| {})
}

/// [`open_loop_episode`], calling `each` after every control cycle with the robot and the
/// clip time of the cycle's target (`None` in the ramps and the hold).
pub fn open_loop_episode_with(
    reference: &ReferenceMotion,
    cfg: &Arc<RobotConfig>,
    model: &Arc<crate::model::RobotModel>,
    probe: &crate::eval_support::EvalProbe,
    episode: usize,
    seed: u64,
    each: &mut dyn FnMut(&SimRobot, Option<f64>),
) -> Result<OpenLoopEpisode, MotionError> {
    use marta_config::JOINT_COUNT;
    use marta_runtime::boundary::{JointTargets, Robot};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    let sim_err = |e: crate::SimError| MotionError::Model(e.to_string());
    let [bx, by, _] = reference.meta.retarget.ball_m;
    let sc = SimConfig {
        seed,
        ball_offset_m: crate::robot::ball_offset_at(model, cfg, [bx, by]),
        ..SimConfig::default()
    };
    let mut robot = SimRobot::with_model(cfg.clone(), model.clone(), sc).map_err(sim_err)?;
    let neutral = cfg.neutral_pose();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
    let spread = Normal::new(0.0, INITIAL_JOINT_SPREAD_RAD).expect("a positive spread");
    let q0: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
        (neutral[j] + spread.sample(&mut rng)).clamp(cfg.joints[j].min_rad, cfg.joints[j].max_rad)
    });
    let root = model.standing_root(&q0) * nalgebra::Isometry3::translation(0.0, 0.0, 0.0005);
    robot.reset_to(seed, &root, &q0);
    robot.enable(true).map_err(sim_err)?;
    // The deployed loop's and the training environment's mechanism: the phase in force at
    // each clip time, the configured gains outside the clip, written on a change.
    let mut gains = marta_runtime::gains::GainWriter::new(reference.gain_profile(cfg), cfg);
    let period_ns = (OPEN_LOOP_PERIOD_S * 1e9).round() as u64;
    let d = reference.duration_s();
    let first = reference.sample(0.0).q;
    let last = reference.frames()[reference.frames().len() - 1].q;
    let n_ramp = (OPEN_LOOP_RAMP_S / OPEN_LOOP_PERIOD_S).round() as u64;
    let n_clip = (d / OPEN_LOOP_PERIOD_S).ceil() as u64;
    let n_hold = (cfg.safety.upright_hold_s / OPEN_LOOP_PERIOD_S).round() as u64;
    let total = 2 * n_ramp + n_clip + n_hold;
    let start = probe.snapshot(&robot);
    let ball0 = start.ball.unwrap_or_default();
    let (mut hit, mut sq, mut nq, mut max_tilt) = (false, 0.0, 0usize, 0.0_f64);
    let mut tilted_at = None;
    let mut contact_s = None;
    for k in 0..=total {
        let target: [f64; JOINT_COUNT] = if k <= n_ramp {
            let s = min_jerk(k as f64 / n_ramp as f64);
            std::array::from_fn(|j| q0[j] + (first[j] - q0[j]) * s)
        } else if k <= n_ramp + n_clip {
            let t = ((k - n_ramp) as f64 * OPEN_LOOP_PERIOD_S).min(d);
            gains.apply(&mut robot, Some(t)).map_err(sim_err)?;
            servo_goal_at(model, cfg, reference, gains.profile(), t)
        } else {
            gains.apply(&mut robot, None).map_err(sim_err)?;
            let s = min_jerk((k - n_ramp - n_clip) as f64 / n_ramp as f64);
            std::array::from_fn(|j| last[j] + (neutral[j] - last[j]) * s)
        };
        robot.write(&JointTargets::from_pose(&target)).map_err(sim_err)?;
        robot.sleep_until_ns((k + 1) * period_ns).map_err(sim_err)?;
        let in_clip = k > n_ramp && k <= n_ramp + n_clip;
        each(
            &robot,
            in_clip.then(|| ((k - n_ramp) as f64 * OPEN_LOOP_PERIOD_S).min(d)),
        );
        let s = probe.snapshot(&robot);
        max_tilt = max_tilt.max(s.tilt_rad.to_degrees());
        if tilted_at.is_none()
            && s.tilt_rad.partial_cmp(&probe.limits().upright_max_tilt_rad) != Some(std::cmp::Ordering::Less)
        {
            tilted_at = Some(s.t_s);
        }
        if let Some(b) = s.ball {
            let dd = ((b[0] - ball0[0]).powi(2) + (b[1] - ball0[1]).powi(2) + (b[2] - ball0[2]).powi(2)).sqrt();
            hit |= dd > crate::env::HIT_DISPLACEMENT_M;
            if contact_s.is_none()
                && in_clip
                && (s.foot_ball_m < crate::eval::CONTACT_DISTANCE_M || dd > crate::env::HIT_DISPLACEMENT_M)
            {
                // The sample after cycle k: clip time (k + 1 - n_ramp) periods.
                contact_s = Some(((k + 1 - n_ramp) as f64 * OPEN_LOOP_PERIOD_S).min(d));
            }
        }
        if k > n_ramp && k <= n_ramp + n_clip {
            let t = ((k + 1 - n_ramp) as f64 * OPEN_LOOP_PERIOD_S).min(d - 1e-9);
            let r = reference.sample(t);
            sq += s.q.iter().zip(&r.q).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
            nq += JOINT_COUNT;
        }
    }
    let end = probe.snapshot(&robot);
    let b = end.ball.unwrap_or(ball0);
    Ok(OpenLoopEpisode {
        episode,
        seed,
        upright: probe.is_upright(&end),
        hit,
        ball_travel_m: (b[0] - ball0[0]).hypot(b[1] - ball0[1]),
        pose_rmse_deg: if nq > 0 {
            (sq / nq as f64).sqrt().to_degrees()
        } else {
            0.0
        },
        tilt_deg: end.tilt_rad.to_degrees(),
        min_fall_ratio: end.min_fall_ratio,
        max_tilt_deg: max_tilt,
        tilted_at_s: tilted_at,
        cycle_s: d,
        contact_s,
    })
}

/// Play `reference` open-loop ([`open_loop_episode`]) over `episodes` seeds (`seed + i`)
/// on `threads` threads with the gain profile it carries (none: the configured gains);
/// results in episode order, the same seed the same numbers.
pub fn open_loop(
    reference: &ReferenceMotion,
    cfg: Arc<RobotConfig>,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Result<OpenLoopReport, MotionError> {
    reference.check_robot(&cfg)?;
    if episodes == 0 {
        return Err(MotionError::format("replay", "--episodes must be at least 1"));
    }
    let model = Arc::new(crate::model::RobotModel::new(&cfg).map_err(|e| MotionError::Model(e.to_string()))?);
    let probe = crate::eval_support::EvalProbe::new(&cfg, &model).map_err(|e| MotionError::Model(e.to_string()))?;
    let threads = threads.clamp(1, episodes);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: std::sync::Mutex<Vec<Option<Result<OpenLoopEpisode, MotionError>>>> =
        std::sync::Mutex::new((0..episodes).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= episodes {
                    break;
                }
                let r = open_loop_episode(reference, &cfg, &model, &probe, i, seed.wrapping_add(i as u64));
                results.lock().expect("no thread panics holding the lock")[i] = Some(r);
            });
        }
    });
    let per_episode = results
        .into_inner()
        .expect("no thread panicked")
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .collect::<Result<Vec<_>, _>>()?;
    let n = per_episode.len() as f64;
    let pct = |f: fn(&OpenLoopEpisode) -> bool| 100.0 * per_episode.iter().filter(|e| f(e)).count() as f64 / n;
    let balance = reference.meta.retarget.balance.as_ref();
    let com_margin_m = balance.map(|b| b.com_margin_per_frame_m.clone()).unwrap_or_default();
    let min_com_margin_m = com_margin_m.iter().copied().reduce(f64::min).unwrap_or(f64::NAN);
    Ok(OpenLoopReport {
        clip: reference.meta.clip_id.clone(),
        episodes,
        seed,
        upright_pct: pct(|e| e.upright),
        hit_pct: pct(|e| e.hit),
        ball_travel_m: per_episode.iter().map(|e| e.ball_travel_m).sum::<f64>() / n,
        pose_rmse_deg: per_episode.iter().map(|e| e.pose_rmse_deg).sum::<f64>() / n,
        cycle_s: reference.duration_s(),
        contact_s: {
            let c: Vec<f64> = per_episode.iter().filter_map(|e| e.contact_s).collect();
            (!c.is_empty()).then(|| c.iter().sum::<f64>() / c.len() as f64)
        },
        com_margin_m,
        min_com_margin_m,
        time_scale: balance.map_or(1.0, |b| b.time_scale),
        gain_profile: reference.gains().is_some(),
        episode_s: 2.0 * OPEN_LOOP_RAMP_S + reference.duration_s() + cfg.safety.upright_hold_s,
        per_episode,
    })
}

/// One open-loop episode (simulator seed `seed`) traced to `w`, every 0.1 s: the CoM's
/// ground projection beside the reference's, the torso tilt beside the reference's, the
/// support (left) foot's roll and pitch off flat and its slip (mm) and yaw (deg) from
/// where it stands in the neutral stance, the kicking foot's lowest pad; every 0.5 s (and
/// every 0.1 s in the first second of single support) the joints more than 0.5 degree
/// off the reference and the joints above 80 % of their stall torque.
pub fn trace_episode(
    r: &ReferenceMotion,
    cfg: &Arc<RobotConfig>,
    seed: u64,
    w: &mut dyn std::io::Write,
) -> Result<(), MotionError> {
    let model = Arc::new(crate::model::RobotModel::new(cfg).map_err(|e| MotionError::Model(e.to_string()))?);
    let probe = crate::eval_support::EvalProbe::new(cfg, &model).map_err(|e| MotionError::Model(e.to_string()))?;
    let phase_ends = r
        .meta
        .retarget
        .balance
        .as_ref()
        .map_or([f64::NAN; 3], |b| b.phase_ends_s);
    if let Some(b) = &r.meta.retarget.balance {
        writeln!(
            w,
            "phase ends {:?} s, time scale {:.2}, duration {:.2} s",
            b.phase_ends_s,
            b.time_scale,
            r.duration_s()
        )
        .map_err(|e| MotionError::Model(format!("trace: {e}")))?;
    }
    let left_foot = model.pads[0][0].link;
    let stand = model.forward_kinematics(&model.standing_root(&cfg.neutral_pose()), &cfg.neutral_pose());
    let foot0 = stand[left_foot];
    let foot0_yaw = {
        let fx = foot0.rotation * nalgebra::Vector3::x();
        fx.y.atan2(fx.x)
    };
    // The reference's own ZMP as the replay plays it (sampled at its control period).
    let d = r.duration_s();
    let grid: Vec<super::zmp::MotionFrame> = (0..=((d / OPEN_LOOP_PERIOD_S).floor() as usize))
        .map(|i| {
            let t = (i as f64 * OPEN_LOOP_PERIOD_S).min(d - 1e-9);
            let s = r.sample(t);
            (t, s.root, s.q)
        })
        .collect();
    let ref_zmp = super::zmp::zmp_track(&model, &grid).zmp;
    let mut k = 0;
    let mut lines: Vec<String> = Vec::new();
    // Leg-to-leg contacts seen since the last traced line (link names).
    let mut touching: std::collections::BTreeSet<String> = std::collections::BTreeSet::new();
    open_loop_episode_with(r, cfg, &model, &probe, 0, seed, &mut |robot, clip_t| {
        let t = robot.time_s();
        for (a, b) in robot.leg_contacts() {
            touching.insert(format!("{}-{}", model.links[a].name, model.links[b].name));
        }
        let near_lift = clip_t.is_some_and(|c| c >= phase_ends[0] - 0.2 && c <= phase_ends[0] + 1.0);
        if k % 5 == 0 {
            let c = robot.com();
            let s = probe.snapshot(robot);
            let smp = clip_t.map(|ct| r.sample(ct.min(r.duration_s() - 1e-9)));
            let poses = robot.link_poses();
            let rz = model.pads[1]
                .iter()
                .map(|p| (poses[p.link] * p.centre).z)
                .fold(f64::INFINITY, f64::min);
            // The reference's own torso tilt (its IMU link), and the support foot's roll
            // and pitch off flat: a foot rocking on its pads' edges shows here while every
            // joint tracks.
            let ref_tilt = smp.as_ref().map_or("-".into(), |s| {
                let p = model.forward_kinematics(&s.root, &s.q);
                let z = (p[model.imu.0] * model.imu.1).rotation * nalgebra::Vector3::z();
                format!("{:.1}", z.z.clamp(-1.0, 1.0).acos().to_degrees())
            });
            let fz = poses[left_foot].rotation * nalgebra::Vector3::z();
            let fx = poses[left_foot].rotation * nalgebra::Vector3::x();
            let dp = poses[left_foot].translation.vector - foot0.translation.vector;
            let slip = format!(
                "slip ({:+.1} {:+.1}) mm yaw {:+.1}",
                1e3 * dp.x,
                1e3 * dp.y,
                (fx.y.atan2(fx.x) - foot0_yaw).to_degrees()
            );
            lines.push(format!(
                "t {t:.2} clip {} com ({:.3} {:.3}) ref {} zmp {} tilt {:.1} ref {ref_tilt} support foot roll {:+.1} pitch {:+.1} {slip} right foot z {:.3}{}",
                clip_t.map_or("-".into(), |c| format!("{c:.2}")),
                c.x,
                c.y,
                smp.as_ref()
                    .map_or("-".into(), |s| format!("({:.3} {:.3})", s.com.x, s.com.y)),
                clip_t.map_or("-".into(), |ct| {
                    let z = ref_zmp[((ct / OPEN_LOOP_PERIOD_S).round() as usize).min(ref_zmp.len() - 1)];
                    format!("({:.3} {:.3})", z.x, z.y)
                }),
                s.tilt_rad.to_degrees(),
                (-fz.y).atan2(fz.z).to_degrees(),
                fz.x.atan2(fz.z).to_degrees(),
                rz,
                if touching.is_empty() {
                    String::new()
                } else {
                    format!(" legs touch: {}", touching.iter().cloned().collect::<Vec<_>>().join(" "))
                },
            ));
            touching.clear();
        }
        if (k % 25 == 0 || (near_lift && k % 5 == 0)) && clip_t.is_some() {
            let ct = clip_t.unwrap_or(0.0);
            let rq = r.sample(ct.min(r.duration_s() - 1e-9)).q;
            let errs: Vec<String> = (0..rq.len())
                .map(|j| (j, robot.joint_state(j).angle - rq[j]))
                .filter(|(_, e)| e.abs() > 0.0087)
                .map(|(j, e)| format!("{}:{:+.1}", cfg.joints[j].name, e.to_degrees()))
                .collect();
            let sat: Vec<String> = (0..rq.len())
                .filter_map(|j| {
                    let f = robot.joint_state(j).torque.abs() / robot.servo(j).stall_torque();
                    (f > 0.8).then(|| format!("{}:{:.0}%", cfg.joints[j].name, 100.0 * f))
                })
                .collect();
            lines.push(format!("   errors vs reference (deg): {}", errs.join(" ")));
            if !sat.is_empty() {
                lines.push(format!("   torque > 80 % of stall: {}", sat.join(" ")));
            }
        }
        k += 1;
    })?;
    for l in lines {
        writeln!(w, "{l}").map_err(|e| MotionError::Model(format!("trace: {e}")))?;
    }
    Ok(())
}

/// Static stiffness of a position-mode MX servo at P gain `p`, N m/rad: at rest the servo
/// model gives `tau = stall * (P / 8) * error_ticks / 1023` ([`crate::servo`]).
pub fn servo_stiffness_nm_per_rad(joint: &marta_config::config::JointConfig, p: u8) -> f64 {
    joint.motor.stall_torque_nm * (f64::from(p) / 8.0) / (1023.0 * joint.servo.rad_per_tick())
}

/// The right foot's share of the robot's weight in a pose (0: all on the left): nothing
/// on a foot whose lowest pad is over 1 cm up, else by where the CoM's ground projection
/// lies on the line between the feet.
pub fn right_foot_share(model: &crate::model::RobotModel, poses: &[nalgebra::Isometry3<f64>]) -> f64 {
    let feet = [model.pads[0][0].link, model.pads[1][0].link];
    let foot_z = |s: usize| {
        model.pads[s]
            .iter()
            .map(|p| (poses[p.link] * p.centre).z)
            .fold(f64::INFINITY, f64::min)
    };
    let com = model.com(poses);
    let (c0, c1) = (poses[feet[0]].translation.vector, poses[feet[1]].translation.vector);
    let d = (c1 - c0).xy();
    if foot_z(1) > 0.01 {
        0.0
    } else if foot_z(0) > 0.01 {
        1.0
    } else {
        ((com.coords.xy() - c0.xy()).dot(&d) / d.norm_squared().max(1e-9)).clamp(0.0, 1.0)
    }
}

/// Static joint torques of a pose, N m about each joint's axis (joint order): what each
/// motor applies to its child side to hold the pose against gravity, with the ground
/// carrying the whole weight, the right foot `w_right` of it, the left the rest.
pub fn static_joint_torques(
    model: &crate::model::RobotModel,
    poses: &[nalgebra::Isometry3<f64>],
    w_right: f64,
) -> [f64; marta_config::JOINT_COUNT] {
    use nalgebra::{Point3, Vector3};
    let g = Vector3::new(0.0, 0.0, -crate::robot::GRAVITY);
    let n = model.links.len();
    // Each link's centre of mass in the world and its weight, once for all joints.
    let (centres, weights): (Vec<Point3<f64>>, Vec<Vector3<f64>>) = model
        .links
        .iter()
        .enumerate()
        .map(|(l, link)| (poses[l] * link.com, g * link.mass))
        .unzip();
    let feet = [model.pads[0][0].link, model.pads[1][0].link];
    let mut out = [0.0; marta_config::JOINT_COUNT];
    for (ji, spec) in model.joints.iter().enumerate() {
        let child_side = |l: usize| model.moves(ji, l);
        let pivot = Point3::from(poses[spec.child].translation.vector);
        let axis = poses[spec.child].rotation * spec.axis.into_inner();
        let moment = |l: usize| (centres[l] - pivot).cross(&weights[l]);
        let mut m_child = Vector3::zeros();
        for l in (0..n).filter(|&l| child_side(l)) {
            m_child += moment(l);
        }
        // The motor balances the child side's gravity and the ground's push on the feet
        // below it (each foot its share of the weight; its moment about the pivot is
        // -share * total). The whole body's moment only where a foot is on the child side.
        let mut tau = -m_child;
        if child_side(feet[0]) || child_side(feet[1]) {
            let mut m_total = Vector3::zeros();
            for l in 0..n {
                m_total += moment(l);
            }
            for (s, share) in [(0, 1.0 - w_right), (1, w_right)] {
                if child_side(feet[s]) {
                    tau += m_total * share;
                }
            }
        }
        out[spec.order] = tau.dot(&axis);
    }
    out
}

/// The open-loop servo goal at clip time `t_s` (clamped into the clip): the reference's
/// angles there with the [`gravity_feed_forward`] at the P gains of `profile`'s phase in
/// force. What the open-loop replay writes inside the clip, and what the action prior of a
/// residual policy is fitted to (`marta motion goals`), so that a policy's zero residual
/// plays the replay's goals.
pub fn servo_goal_at(
    model: &crate::model::RobotModel,
    cfg: &RobotConfig,
    reference: &ReferenceMotion,
    profile: &GainProfile,
    t_s: f64,
) -> [f64; marta_config::JOINT_COUNT] {
    servo_goal_and_angles_at(model, cfg, reference, profile, t_s).0
}

/// [`servo_goal_at`] and the reference's angles it starts from (one sample of the clip).
fn servo_goal_and_angles_at(
    model: &crate::model::RobotModel,
    cfg: &RobotConfig,
    reference: &ReferenceMotion,
    profile: &GainProfile,
    t_s: f64,
) -> ([f64; marta_config::JOINT_COUNT], [f64; marta_config::JOINT_COUNT]) {
    let d = reference.duration_s();
    let t = t_s.clamp(0.0, d);
    let smp = reference.sample(t.min(d - 1e-9));
    let goal = gravity_feed_forward(model, cfg, &smp.root, &smp.q, &profile.at(t).p_gain);
    (goal, smp.q)
}

/// The open-loop servo goals of a clip ([`servo_goal_at`]) sampled at a fixed rate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ServoGoals {
    /// Clip id.
    pub clip: String,
    /// Samples per second.
    pub rate_hz: f64,
    /// The clip's length, s (the last sample is at this time).
    pub duration_s: f64,
    /// How the goals were made from the reference's angles.
    pub method: &'static str,
    /// Sample times, s, from 0 to `duration_s`.
    pub t_s: Vec<f64>,
    /// The goal per sample, rad, joint order.
    pub goal_rad: Vec<[f64; marta_config::JOINT_COUNT]>,
    /// Largest |goal - reference angle| over the samples, rad (the feed-forward's size).
    pub max_offset_rad: f64,
}

/// [`servo_goal_at`] every `1 / rate_hz` s over the clip, its end included.
pub fn servo_goals(reference: &ReferenceMotion, cfg: &RobotConfig, rate_hz: f64) -> Result<ServoGoals, MotionError> {
    reference.check_robot(cfg)?;
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(MotionError::format(
            "goals",
            format!("the rate must be positive, not {rate_hz}"),
        ));
    }
    let model = crate::model::RobotModel::new(cfg).map_err(|e| MotionError::Model(e.to_string()))?;
    let profile = reference.gain_profile(cfg);
    let d = reference.duration_s();
    let n = (d * rate_hz).ceil().max(1.0) as usize;
    let (mut t_s, mut goal_rad, mut max_offset) = (Vec::with_capacity(n + 1), Vec::with_capacity(n + 1), 0.0_f64);
    for k in 0..=n {
        let t = (k as f64 / rate_hz).min(d);
        let (g, q) = servo_goal_and_angles_at(&model, cfg, reference, &profile, t);
        max_offset = g.iter().zip(&q).fold(max_offset, |m, (a, b)| m.max((a - b).abs()));
        t_s.push(t);
        goal_rad.push(g);
    }
    Ok(ServoGoals {
        clip: reference.meta.clip_id.clone(),
        rate_hz,
        duration_s: d,
        method: "reference angles + gravity feed-forward (q + tau_gravity / K_servo at the gain profile's P)",
        t_s,
        goal_rad,
        max_offset_rad: max_offset,
    })
}

/// Feed-forward for position servos (open loop): the goal that makes a P-controlled servo
/// hold `q` against gravity, `q + tau / K` per MX joint, with `tau`
/// [`static_joint_torques`] of the pose (the weight shared by [`right_foot_share`]) and
/// `K` [`servo_stiffness_nm_per_rad`] at the gains `p_gain` (0: compliance servo, no
/// offset).
pub fn gravity_feed_forward(
    model: &crate::model::RobotModel,
    cfg: &RobotConfig,
    root: &nalgebra::Isometry3<f64>,
    q: &[f64; marta_config::JOINT_COUNT],
    p_gain: &[u8; marta_config::JOINT_COUNT],
) -> [f64; marta_config::JOINT_COUNT] {
    let poses = model.forward_kinematics(root, q);
    let tau = static_joint_torques(model, &poses, right_foot_share(model, &poses));
    let mut out = *q;
    for j in 0..marta_config::JOINT_COUNT {
        let p = p_gain[j];
        if p == 0 {
            continue;
        }
        let k = servo_stiffness_nm_per_rad(&cfg.joints[j], p);
        let off = tau[j] / k;
        if off.is_finite() {
            out[j] = (q[j] + off).clamp(cfg.joints[j].min_rad, cfg.joints[j].max_rad);
        }
    }
    out
}
