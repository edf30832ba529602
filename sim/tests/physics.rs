//! The simulator behaves like Marta on her servos: she stands, servos respect their
//! torque-speed line and the joint limits, and runs are reproducible.

use std::sync::Arc;

use marta_config::{RobotConfig, JOINT_COUNT};
use marta_runtime::boundary::{JointTargets, Robot, SensorFrame};
use marta_sim::robot::{JointState, GRAVITY};
use marta_sim::stand::stand;
use marta_sim::{SimConfig, SimRobot};

fn config() -> Arc<RobotConfig> {
    Arc::new(marta_config::load(marta_config::default_config_path()).unwrap())
}

#[test]
fn holds_the_neutral_pose_for_30_seconds() {
    let mut robot = SimRobot::new(config(), SimConfig::default()).unwrap();
    let r = stand(&mut robot, 30.0, 0.01).unwrap();
    assert!(r.upright, "{r:#?}");
    assert!(r.pelvis_drift_m < 0.02, "pelvis drift {} m", r.pelvis_drift_m);
    assert!(
        (r.foot_force_ratio - 1.0).abs() < 0.05,
        "foot force sum {} N vs m g {} N",
        r.foot_force_sum_n,
        r.weight_n
    );
    let f = r.imu_specific_force_world_m_s2;
    let norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    assert!((norm - GRAVITY).abs() < 0.02 * GRAVITY, "|specific force| {norm}");
    assert!(f[2] / norm > 0.999, "specific force not pointing up: {f:?}");
}

/// Drive one joint from the neutral pose with a step goal in the world `sim`: its true
/// state after every physics step.
fn step_trace(joint: &str, goal: f64, steps: usize, sim: SimConfig) -> Vec<JointState> {
    let cfg = config();
    let j = cfg.joint_index(joint).unwrap();
    let mut robot = SimRobot::new(cfg.clone(), sim).unwrap();
    robot.enable(true).unwrap();
    let mut q = cfg.neutral_pose();
    q[j] = goal;
    robot.write(&JointTargets::from_pose(&q)).unwrap();
    (0..steps)
        .map(|_| {
            robot.step().unwrap();
            robot.joint_state(j)
        })
        .collect()
}

/// Drive one joint with a step goal and check every physics step.
fn step_response(joint: &str, goal: f64, steps: usize) -> (f64, f64, f64, f64) {
    step_trace(joint, goal, steps, SimConfig::noiseless()).iter().fold(
        (0.0f64, 0.0f64, f64::MAX, f64::MIN),
        |(speed, torque, lo, hi), s| {
            (
                speed.max(s.velocity.abs()),
                torque.max(s.torque.abs()),
                lo.min(s.angle),
                hi.max(s.angle),
            )
        },
    )
}

#[test]
fn a_step_never_exceeds_no_load_speed_or_stall_torque() {
    let cfg = config();
    for (joint, goal) in [
        ("LeftElbowPitch", 1.5),
        ("RightShoulderPitch", 1.2),
        ("NeckYaw", 1.0),
        ("LeftLegYaw", 0.8),
    ] {
        let jc = &cfg.joints[cfg.joint_index(joint).unwrap()];
        let (speed, torque, _, max_angle) = step_response(joint, goal, 1500);
        let w0 = jc.motor.no_load_speed_rad_s;
        let stall = jc.motor.stall_torque_nm;
        assert!(
            max_angle > 0.8 * goal,
            "{joint} did not move toward its goal: {max_angle}"
        );
        // The servo model never commands more than no-load speed; rapier's iterative
        // solver lets the relative speed of a fast joint exceed its motor target by up to
        // 0.2 % (measured on NeckYaw), so allow 0.5 %.
        assert!(
            speed <= w0 * 1.005,
            "{joint}: speed {speed:.3} rad/s above no-load {w0:.3}"
        );
        assert!(
            speed > 0.5 * w0,
            "{joint}: a large step should approach no-load speed, got {speed:.3}"
        );
        assert!(
            torque <= stall * 1.0001,
            "{joint}: torque {torque:.3} N m above stall {stall:.3}"
        );
        assert!(torque > 0.05, "{joint}: no torque measured");
    }
}

#[test]
fn a_joint_driven_past_its_limit_stays_inside_it() {
    let cfg = config();
    for (joint, goal) in [("LeftElbowPitch", 4.0), ("RightShoulderRoll", -3.0)] {
        let jc = &cfg.joints[cfg.joint_index(joint).unwrap()];
        let (_, _, min_angle, max_angle) = step_response(joint, goal, 2000);
        let slack = 0.5f64.to_radians();
        assert!(
            max_angle <= jc.max_rad + slack && min_angle >= jc.min_rad - slack,
            "{joint}: [{min_angle}, {max_angle}]"
        );
        let reached = if goal > 0.0 {
            max_angle - jc.max_rad
        } else {
            jc.min_rad - min_angle
        };
        assert!(
            reached > -1.0f64.to_radians(),
            "{joint} should reach its limit: {min_angle}..{max_angle}"
        );
    }
}

#[test]
fn the_mechanical_stop_holds_against_an_external_torque() {
    // The servo brings the elbow to its upper limit, then lets go (torque off) while a
    // 20 N m torque (2.7 x the stall torque) pushes the forearm past it for half a second.
    let cfg = config();
    let j = cfg.joint_index("LeftElbowPitch").unwrap();
    let jc = &cfg.joints[j];
    let mut robot = SimRobot::new(cfg.clone(), SimConfig::noiseless()).unwrap();
    let forearm = robot.model().link_index("left_forearm").unwrap();
    let mut q = cfg.neutral_pose();
    q[j] = jc.max_rad;
    robot.enable(true).unwrap();
    robot.write(&JointTargets::from_pose(&q)).unwrap();
    robot.sleep_until_ns(1_000_000_000).unwrap();
    robot.enable(false).unwrap();
    let mut max_angle = f64::MIN;
    for _ in 0..500 {
        // The elbow axis is -y in the upper arm frame: +angle is a torque about -y.
        let axis = robot.link_pose(forearm).rotation * nalgebra::Vector3::new(0.0, -1.0, 0.0);
        robot.apply_torque_impulse(forearm, axis * 20.0 * robot.sim_config().physics_dt_s);
        robot.step().unwrap();
        max_angle = max_angle.max(robot.joint_state(j).angle);
    }
    assert!(
        max_angle > jc.max_rad - 2.0f64.to_radians(),
        "the push should reach the stop: {max_angle}"
    );
    let held = robot.joint_state(j).angle;
    assert!(
        max_angle < jc.max_rad + 1.0f64.to_radians(),
        "elbow went {max_angle} past {} (held at {held})",
        jc.max_rad
    );
}

fn run(seed: u64, cycles: usize) -> Vec<SensorFrame> {
    let cfg = config();
    let mut robot = SimRobot::new(
        cfg.clone(),
        SimConfig {
            seed,
            ..SimConfig::default()
        },
    )
    .unwrap();
    robot.enable(true).unwrap();
    let mut q = cfg.neutral_pose();
    let mut frames = Vec::with_capacity(cycles);
    let mut frame = SensorFrame::default();
    for k in 1..=cycles as u64 {
        // A moving goal so the trajectory is not a fixed point.
        q[cfg.joint_index("LeftElbowPitch").unwrap()] = 0.5 * (k as f64 * 0.05).sin();
        robot.write(&JointTargets::from_pose(&q)).unwrap();
        robot.sleep_until_ns(k * 10_000_000).unwrap();
        robot.read(&mut frame).unwrap();
        frames.push(frame);
    }
    frames
}

fn bits(f: &SensorFrame) -> Vec<u32> {
    let mut v: Vec<u32> = f
        .joints
        .position_rad
        .iter()
        .chain(&f.joints.velocity_rad_s)
        .chain(&f.joints.load_nm)
        .map(|x| x.to_bits())
        .collect();
    v.extend(
        f.imu
            .specific_force_m_s2
            .iter()
            .chain(&f.imu.angular_rate_rad_s)
            .chain(&f.imu.orientation_wxyz)
            .map(|x| x.to_bits()),
    );
    v.extend(f.feet.iter().flat_map(|ft| ft.force_n).map(f32::to_bits));
    v
}

#[test]
fn same_seed_is_bit_identical_and_other_seeds_differ() {
    let a = run(7, 200);
    let b = run(7, 200);
    assert_eq!(a.len(), b.len());
    for (k, (fa, fb)) in a.iter().zip(&b).enumerate() {
        assert_eq!(bits(fa), bits(fb), "cycle {k} differs");
    }
    let c = run(8, 200);
    let differ = a
        .iter()
        .zip(&c)
        .filter(|(x, y)| x.imu.specific_force_m_s2 != y.imu.specific_force_m_s2)
        .count();
    assert!(
        differ > 190,
        "IMU noise should differ between seeds in nearly every cycle, {differ}/200"
    );
}

#[test]
fn reset_rebuilds_the_same_world() {
    let cfg = config();
    let mut robot = SimRobot::new(cfg.clone(), SimConfig::noiseless()).unwrap();
    let start = robot.link_poses();
    robot.enable(true).unwrap();
    robot.write(&JointTargets::from_pose(&[0.3; JOINT_COUNT])).unwrap();
    robot.sleep_until_ns(500_000_000).unwrap();
    robot.reset(0);
    assert_eq!(robot.now_ns(), 0);
    for (p, q) in robot.link_poses().iter().zip(&start) {
        assert!((p.translation.vector - q.translation.vector).norm() < 1e-9);
    }
}

#[test]
fn command_latency_delays_by_one_write() {
    let cfg = config();
    let j = cfg.joint_index("LeftElbowPitch").unwrap();
    let mut robot = SimRobot::new(
        cfg.clone(),
        SimConfig {
            command_latency: true,
            ..SimConfig::noiseless()
        },
    )
    .unwrap();
    robot.enable(true).unwrap();
    let mut q = cfg.neutral_pose();
    q[j] = 1.0;
    robot.write(&JointTargets::from_pose(&q)).unwrap();
    assert!(robot.servo(j).goal_rad().abs() < 1e-3, "applied too early");
    robot.write(&JointTargets::from_pose(&q)).unwrap();
    assert!((robot.servo(j).goal_rad() - 1.0).abs() < 1e-3);
}

#[test]
fn a_joint_moves_its_child_side_and_nothing_else() {
    let cfg = config();
    let model = marta_sim::model::RobotModel::new(&cfg).unwrap();
    let link = |n: &str| model.link_index(n).unwrap();
    let joint = |child: &str| model.joints.iter().position(|j| j.child == link(child)).unwrap();
    let knee = joint("left_shin");
    for (l, moved) in [
        ("left_shin", true),
        ("left_ankle_link", true),
        ("left_foot", true),
        ("left_toe", true),
        ("left_thigh", false),
        ("pelvis", false),
        ("right_foot", false),
        ("torso", false),
    ] {
        assert_eq!(model.moves(knee, link(l)), moved, "left knee, {l}");
    }
    // The waist moves the whole upper body, neither leg.
    let waist = joint("waist_yaw_link");
    for l in ["torso", "head", "left_forearm", "right_forearm"] {
        assert!(model.moves(waist, link(l)), "waist, {l}");
    }
    for l in ["pelvis", "left_foot", "right_toe"] {
        assert!(!model.moves(waist, link(l)), "waist, {l}");
    }
}

/// The engine table's servo check (README "Two engines"; MuJoCo's is `marta_mujoco.py
/// card`): the left knee steps 20 degrees from the neutral pose, the robot hung by its
/// pelvis (the leg swings free under gravity), 1 ms steps, for 1 s. It cannot move faster
/// than its no-load speed, so it needs at least 0.9 x 20 deg / no-load speed to cover 90 %
/// of its travel; a P 64 knee covers it within 0.3 s and holds the shin's weight within a
/// few degrees.
#[test]
fn the_knee_steps_20_degrees_no_faster_than_its_no_load_speed() {
    let cfg = config();
    let j = cfg.joint_index("LeftKneePitch").unwrap();
    let q0 = cfg.neutral_pose()[j];
    let step = 20f64.to_radians();
    let goal = q0 + step;
    let hung = SimConfig {
        hang_pelvis: true,
        ..SimConfig::noiseless()
    };
    let trace = step_trace("LeftKneePitch", goal, 1000, hung);
    let peak = trace.iter().map(|s| s.velocity.abs()).fold(0.0f64, f64::max);
    let angles: Vec<f64> = trace.iter().map(|s| s.angle).collect();
    let w0 = cfg.joints[j].motor.no_load_speed_rad_s;
    let end = angles[angles.len() - 1];
    let travel = end - angles[0].min(q0);
    let t90 = angles
        .iter()
        .position(|a| a - q0 >= 0.9 * (end - q0))
        .map(|k| (k + 1) as f64 * 1e-3)
        .unwrap();
    let error = (end - goal).to_degrees();
    eprintln!(
        "knee step 20 deg, hung: t90 {t90:.3} s (of the travel to {:.2} deg), peak {peak:.3} rad/s (no-load {w0:.3}), final error {error:.2} deg",
        (end - q0).to_degrees()
    );
    assert!(travel > 0.5 * step, "the knee moved {travel} rad");
    assert!(
        t90 >= 0.9 * (end - q0) / w0,
        "t90 {t90} s: faster than no-load speed allows"
    );
    assert!(t90 < 0.3, "t90 {t90} s");
    assert!(peak <= w0 * 1.005, "peak {peak} rad/s above no-load {w0}");
    assert!(error.abs() < 6.0, "final error {error} deg");
}
