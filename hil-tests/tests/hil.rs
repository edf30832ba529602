//! The hardware-in-the-loop suite (see the crate doc for the two targets).
//!
//! 1. scan finds every configured servo on its bus, with the right model;
//! 2. provision, then verify;
//! 3. full read/write cycles through `DynamixelRobot` (`Robot` trait);
//! 4. the robot stands for 10 s through the drivers;
//! 5. every injected fault is detected and reported with bus and servo ID (virtual only);
//! 6. the same on a Protocol 2.0 bus (virtual only: needs MX-64(2.0) firmware);
//! 7. P and D gains written while running through `Robot::write_gains` read back from
//!    every MX-64 over the wire (AX-12s untouched; a 2.0 bus takes P only and refuses a D
//!    change); virtually also on 2.0 buses, and the simulated servos' gains follow.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use marta_config::config::RobotConfig;
use marta_config::config::ServoGains;
use marta_config::servo::Protocol;
use marta_hil_tests::{
    driver_options, imu_tilt_deg, scan_ids, scan_options, serial, shipped_config, virtual_options, Target,
};
use marta_runtime::boundary::{FaultKind, JointTargets, Robot, RobotError, SensorFrame};
use marta_runtime::drivers::provision::{provision_bus, verify_bus};
use marta_runtime::drivers::servo_bus::{p2_position_p_gain, ServoBus, POSITION_P_GAIN_V2};
use marta_runtime::drivers::{DriverCause, DynamixelRobot};
use marta_runtime::dynamixel::table::{ax12, mx64_v1, Register, Variant};
use marta_runtime::gains::PositionGains;

fn skip(what: &str) {
    eprintln!("skipped on hardware: {what} needs the virtual devices");
}

/// Scan every bus in parallel; check the IDs and models against the config.
fn scan_and_check(t: &Target) {
    let cfg = t.cfg();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..cfg.buses.len())
            .map(|b| {
                s.spawn(move || {
                    let mut bus = t.open_bus(b, scan_options()).expect("open bus");
                    (b, bus.scan(scan_ids(cfg)).expect("scan"))
                })
            })
            .collect();
        for h in handles {
            let (b, found) = h.join().expect("scan thread");
            let bus = &cfg.buses[b];
            let want: BTreeSet<u8> = cfg.joints.iter().filter(|j| j.bus == b).map(|j| j.id).collect();
            let got: BTreeSet<u8> = found.iter().map(|i| i.id).collect();
            assert_eq!(got, want, "bus {} ({}): IDs found", bus.name, bus.port);
            for i in &found {
                let j = cfg.joints.iter().find(|j| j.bus == b && j.id == i.id).unwrap();
                assert_eq!(
                    i.variant(),
                    Variant::new(j.servo, bus.protocol),
                    "bus {} servo {}: model {}",
                    bus.name,
                    i.id,
                    i.model_number
                );
            }
        }
    });
}

#[test]
fn scan_finds_every_servo_on_its_bus() {
    let _g = serial();
    let t = Target::new();
    scan_and_check(&t);
}

/// Provision and verify every bus; on a factory-fresh virtual robot verify must fail first.
fn provision_and_verify(t: &Target) {
    let cfg = t.cfg();
    for b in 0..cfg.buses.len() {
        let mut bus = t.open_bus(b, driver_options().bus).expect("open bus");
        if t.devices().is_some() {
            let before = verify_bus(&mut bus, cfg, b);
            let mismatches: Vec<_> = before.iter().flat_map(|r| &r.problems).collect();
            assert!(
                mismatches.iter().any(|e| matches!(
                    e.cause,
                    DriverCause::Mismatch {
                        register: "Return Delay Time",
                        expected: 0,
                        actual: 250
                    }
                )),
                "a factory servo has return delay 250: {mismatches:?}"
            );
            // Every mismatch names its bus and servo.
            for e in &mismatches {
                assert_eq!(&*e.bus, cfg.buses[b].name.as_str());
                assert!(e.servo.is_some(), "{e}");
            }
        }
        for r in provision_bus(&mut bus, cfg, b) {
            assert!(r.ok(), "provision {} ({}): {:?}", r.joint, r.id, r.problems);
        }
        for r in verify_bus(&mut bus, cfg, b) {
            assert!(r.ok(), "verify {} ({}): {:?}", r.joint, r.id, r.problems);
        }
    }
}

#[test]
fn provision_then_verify() {
    let _g = serial();
    let t = Target::new();
    provision_and_verify(&t);
}

/// Open the drivers, torque on, goals at the neutral pose.
fn start(cfg: &Arc<RobotConfig>) -> (DynamixelRobot, JointTargets) {
    let mut robot = DynamixelRobot::open(cfg.clone(), driver_options()).expect("drivers start");
    let neutral = JointTargets::from_pose(&cfg.neutral_pose());
    let mut frame = SensorFrame::default();
    // Goals at the present pose first (no jump), then torque on, then the neutral pose.
    robot.read(&mut frame).expect("first read");
    robot
        .write(&JointTargets {
            position_rad: frame.joints.position_rad,
        })
        .expect("hold");
    robot.enable(true).expect("torque on");
    robot.write(&neutral).expect("neutral");
    (robot, neutral)
}

/// Cycles at `period` for `seconds`, writing `targets(k)`; returns the last frame.
fn cycles(
    robot: &mut DynamixelRobot,
    seconds: f64,
    period: Duration,
    mut targets: impl FnMut(u64) -> JointTargets,
    mut check: impl FnMut(u64, &SensorFrame, &DynamixelRobot),
) -> SensorFrame {
    let mut frame = SensorFrame::default();
    let n = (seconds / period.as_secs_f64()).round() as u64;
    let t0 = robot.now_ns();
    for k in 1..=n {
        robot.write(&targets(k)).expect("write");
        robot.read(&mut frame).expect("read");
        check(k, &frame, robot);
        robot.sleep_until_ns(t0 + k * period.as_nanos() as u64).expect("sleep");
    }
    frame
}

#[test]
fn full_read_write_cycles() {
    let _g = serial();
    let t = Target::new();
    let cfg = t.cfg().clone();
    let (mut robot, neutral) = start(&cfg);
    let arm = cfg.joint_index("LeftElbowPitch").unwrap();
    let mut stale_reads = 0;
    let frame = cycles(
        &mut robot,
        2.0,
        Duration::from_millis(10),
        |k| {
            // Swing one elbow slowly; everything else holds.
            let mut tg = neutral;
            tg.position_rad[arm] += (0.3 * (k as f64 * 0.01 * std::f64::consts::TAU).sin()) as f32;
            tg
        },
        |k, f, _| {
            if k > 2 {
                stale_reads += f.joints.status.iter().filter(|s| s.stale).count();
            }
        },
    );
    assert_eq!(stale_reads, 0, "every servo answers every cycle");
    assert!(frame.joints.status.iter().all(|s| s.ok()), "{:?}", frame.joints.status);
    assert!(frame.joints.torque_on.iter().all(|&on| on));
    assert!(!frame.imu.status.stale, "IMU fresh");
    assert!(frame.feet.iter().all(|f| !f.status.stale), "feet fresh");
    assert!(robot.shutdown().is_empty());
    // The gains of marta.toml went to the 1.0 servos with the torque (RAM registers).
    for (b, bus_cfg) in cfg.buses.iter().enumerate() {
        if bus_cfg.protocol != marta_config::servo::Protocol::V1 {
            continue;
        }
        let mut bus = t.open_bus(b, driver_options().bus).expect("open bus");
        for j in cfg.joints.iter().filter(|j| j.bus == b) {
            let (reg, want) = match j.gains {
                ServoGains::Pid { p, .. } => (&mx64_v1::P_GAIN, p),
                ServoGains::Compliance { slope, .. } => (&ax12::CW_COMPLIANCE_SLOPE, slope),
            };
            let (got, _) = bus.read_register(j.id, reg).expect("read gain");
            assert_eq!(got, i64::from(want), "{}: {}", j.name, reg.name);
        }
    }
    // Joints hold their goals (the elbow lags its moving goal a little).
    for (j, joint) in cfg.joints.iter().enumerate() {
        if j == arm {
            continue;
        }
        let e = (f64::from(frame.joints.position_rad[j]) - joint.neutral_rad).abs();
        assert!(e < 0.1, "{}: {e} rad off its goal", joint.name);
    }
}

#[test]
fn stands_for_10_s_through_the_drivers() {
    let _g = serial();
    let t = Target::new();
    let cfg = t.cfg().clone();
    let (mut robot, neutral) = start(&cfg);
    let weight = cfg.urdf.total_mass_kg() * 9.81;
    let mut feet_sum = 0.0;
    let mut feet_n = 0;
    let frame = cycles(
        &mut robot,
        10.0,
        Duration::from_millis(10),
        |_| neutral,
        |k, f, _| {
            if k > 500 {
                feet_sum += f.feet.iter().flat_map(|p| p.force_n).map(f64::from).sum::<f64>();
                feet_n += 1;
            }
        },
    );
    let tilt = imu_tilt_deg(&frame.imu);
    assert!(!frame.imu.status.stale);
    assert!(tilt < 10.0, "IMU tilt {tilt:.1} deg");
    if let Some(d) = t.devices() {
        let s = d.snapshot();
        assert!(s.released && s.time_s > 9.5, "the simulation ran: {:.2} s", s.time_s);
        assert!(
            s.upright(),
            "upright: tilt {:.1} deg, chest {:.3} of {:.3} m",
            s.tilt_deg,
            s.chest_height_m,
            s.chest_height_start_m
        );
        // The feet carry the robot (the pads through the foot-board protocol).
        let mean = feet_sum / f64::from(feet_n.max(1));
        assert!(
            (mean / weight - 1.0).abs() < 0.2,
            "feet {mean:.1} N, weight {weight:.1} N"
        );
        eprintln!(
            "stand: sim {:.2} s, tilt {:.2} deg, chest {:.3} m, feet {mean:.1} N / {weight:.1} N, physics lag skips {}",
            s.time_s, s.tilt_deg, s.chest_height_m, s.lag_skips
        );
    }
    assert!(robot.shutdown().is_empty());
}

/// Run `n` cycles at 10 ms holding `targets`, return the last frame.
fn run(robot: &mut DynamixelRobot, n: u64, targets: JointTargets) -> SensorFrame {
    cycles(
        robot,
        n as f64 * 0.01,
        Duration::from_millis(10),
        |_| targets,
        |_, _, _| {},
    )
}

#[test]
fn every_injected_fault_is_detected_and_named() {
    let _g = serial();
    if marta_hil_tests::hardware_config().is_some() {
        skip("fault injection");
        return;
    }
    let t = Target::virtual_with(shipped_config(&[]), virtual_options());
    let devices = t.devices().unwrap();
    let cfg = t.cfg().clone();
    let (mut robot, neutral) = start(&cfg);
    run(&mut robot, 20, neutral);
    let joint = |bus: &str, id: u8| {
        let b = cfg.buses.iter().position(|x| x.name == bus).unwrap();
        cfg.joints.iter().position(|j| j.bus == b && j.id == id).unwrap()
    };
    // (spec, bus, servo, accepted kinds, check on the frame). A late answer (delay)
    // occupies the line when it finally comes, so its neighbours may fail with it.
    type Check = fn(&SensorFrame, usize) -> bool;
    let stale: Check = |f, j| f.joints.status[j].stale && f.joints.status[j].comm_errors > 0;
    let cases: [(&str, &str, u8, &[FaultKind], Check); 8] = [
        ("silent:left_leg:13", "left_leg", 13, &[FaultKind::Timeout], stale),
        ("silent:upper_body:41", "upper_body", 41, &[FaultKind::Timeout], stale),
        (
            "corrupt:right_leg:23:1",
            "right_leg",
            23,
            &[FaultKind::Corrupt, FaultKind::Timeout],
            stale,
        ),
        (
            "drop:upper_body:31:1",
            "upper_body",
            31,
            &[FaultKind::Timeout, FaultKind::Corrupt],
            stale,
        ),
        ("delay:left_leg:12:250", "left_leg", 12, &[FaultKind::Timeout], stale),
        (
            "hw-error:right_leg:22:0x04",
            "right_leg",
            22,
            &[FaultKind::DeviceFault],
            |f, j| f.joints.status[j].hw_error & 0x04 != 0 && !f.joints.status[j].stale,
        ),
        (
            "hw-error:upper_body:42:0x01",
            "upper_body",
            42,
            &[FaultKind::DeviceFault],
            |f, j| f.joints.status[j].hw_error & 0x01 != 0,
        ),
        (
            "stuck:upper_body:33",
            "upper_body",
            33,
            &[FaultKind::DeviceFault],
            |f, j| f.joints.status[j].hw_error & 0x20 != 0,
        ),
    ];
    for (spec, bus, id, kinds, check) in cases {
        let j = joint(bus, id);
        devices.faults().inject(spec.parse().unwrap()).unwrap();
        let frame = run(&mut robot, 8, neutral);
        let e = robot
            .last_error(j)
            .unwrap_or_else(|| panic!("{spec}: no error reported for joint {}", cfg.joints[j].name));
        assert_eq!((&*e.bus, e.servo), (bus, Some(id)), "{spec}: {e}");
        assert!(kinds.contains(&e.kind()), "{spec}: {:?} ({e})", e.kind());
        assert!(check(&frame, j), "{spec}: frame status {:?}", frame.joints.status[j]);
        assert!(
            e.to_string().contains(&format!("bus \"{bus}\"")) && e.to_string().contains(&format!("servo {id}")),
            "{spec}: message names bus and servo: {e}"
        );
        // Every other servo still answers (a silent servo must not take its bus down).
        for (k, s) in frame.joints.status.iter().enumerate() {
            if k != j && !spec.starts_with("delay") {
                assert!(!s.stale, "{spec}: joint {} went stale too", cfg.joints[k].name);
            }
        }
        devices.faults().clear();
        // Recovery: the servo answers again (it is re-polled every few cycles); a stuck
        // joint's torque went off, so switch it back on.
        if spec.starts_with("stuck") {
            robot.enable(true).expect("torque back on");
        }
        let frame = run(&mut robot, 25, neutral);
        assert!(
            frame.joints.status[j].ok(),
            "{spec}: not recovered: {:?}",
            frame.joints.status[j]
        );
    }

    // Sensor boards.
    for (spec, check) in [
        (
            "silent:imu",
            (|f: &SensorFrame| f.imu.status.stale) as fn(&SensorFrame) -> bool,
        ),
        ("silent:left_foot", |f| f.feet[0].status.stale),
    ] {
        // Stale after 200 ms without a sample (`driver_options`).
        devices.faults().inject(spec.parse().unwrap()).unwrap();
        let frame = run(&mut robot, 40, neutral);
        assert!(check(&frame), "{spec}: not detected");
        devices.faults().clear();
        let frame = run(&mut robot, 20, neutral);
        assert!(!check(&frame), "{spec}: not recovered");
    }
    let before = run(&mut robot, 1, neutral).feet[1].status.comm_errors;
    devices
        .faults()
        .inject("corrupt:right_foot:1".parse().unwrap())
        .unwrap();
    let frame = run(&mut robot, 10, neutral);
    assert!(frame.feet[1].status.comm_errors > before, "corrupt foot frames counted");
    assert!(robot.foot_error(1).is_some_and(|e| e.contains("bad frame")));
    devices.faults().clear();
    assert!(robot.shutdown().is_empty());
}

#[test]
fn protocol_2_bus_scan_provision_cycles_and_faults() {
    let _g = serial();
    if marta_hil_tests::hardware_config().is_some() {
        skip("the Protocol 2.0 bus");
        return;
    }
    // Both legs on MX-64(2.0) firmware; the upper body (AX-12s) stays 1.0.
    let t = Target::virtual_with(shipped_config(&["left_leg", "right_leg"]), virtual_options());
    scan_and_check(&t);
    provision_and_verify(&t);
    let cfg = t.cfg().clone();
    let (mut robot, neutral) = start(&cfg);
    let frame = run(&mut robot, 50, neutral);
    assert!(frame.joints.status.iter().all(|s| s.ok()), "{:?}", frame.joints.status);
    let knee = cfg.joint_index("LeftKneePitch").unwrap();
    let e = (f64::from(frame.joints.position_rad[knee]) - cfg.joints[knee].neutral_rad).abs();
    assert!(e < 0.1, "left knee holds its goal: {e} rad off");
    let devices = t.devices().unwrap();
    devices
        .faults()
        .inject("hw-error:left_leg:13:0x04".parse().unwrap())
        .unwrap();
    devices.faults().inject("silent:right_leg:24".parse().unwrap()).unwrap();
    let frame = run(&mut robot, 8, neutral);
    let j13 = cfg.joint_index("LeftPelvisPitch").unwrap();
    let j24 = cfg.joint_index("RightKneePitch").unwrap();
    assert_eq!(
        frame.joints.status[j13].hw_error, 0x04,
        "Hardware Error Status read on the alert"
    );
    let e = robot.last_error(j13).expect("alarm reported");
    assert_eq!(
        (&*e.bus, e.servo, e.kind()),
        ("left_leg", Some(13), FaultKind::DeviceFault)
    );
    assert!(frame.joints.status[j24].stale);
    let e = robot.last_error(j24).expect("silent servo reported");
    assert_eq!(
        (&*e.bus, e.servo, e.kind()),
        ("right_leg", Some(24), FaultKind::Timeout)
    );
    devices.faults().clear();
    let frame = run(&mut robot, 15, neutral);
    assert!(frame.joints.status.iter().all(|s| s.ok()), "{:?}", frame.joints.status);
    assert!(robot.shutdown().is_empty());
}

#[test]
fn enable_false_reaches_every_servo_and_names_the_ones_it_cannot() {
    let _g = serial();
    if marta_hil_tests::hardware_config().is_some() {
        skip("a silent servo at shutdown");
        return;
    }
    let t = Target::virtual_with(shipped_config(&[]), virtual_options());
    let cfg = t.cfg().clone();
    let (mut robot, neutral) = start(&cfg);
    run(&mut robot, 5, neutral);
    let devices = t.devices().unwrap();
    devices.faults().inject("silent:right_leg:25".parse().unwrap()).unwrap();
    let failures = robot.shutdown();
    assert_eq!(failures.len(), 1, "{failures:?}");
    assert_eq!((&*failures[0].bus, failures[0].servo), ("right_leg", Some(25)));
    // Every servo's torque is off in the simulator: the silent one (an answer line that
    // is broken) still obeyed, only its acknowledgement is missing.
    let c = devices.world().commands();
    for (j, on) in c.torque_on.iter().enumerate() {
        assert!(!on, "{}", cfg.joints[j].name);
    }
}

/// The registers a joint's gains read back from and the values that P and D (1.0 units)
/// read as: an MX-64's P Gain and D Gain on 1.0, its Position P Gain on 2.0 (16 x P; its D
/// is not written there); an AX-12's address-28 register (CW Compliance Slope), its
/// configured slope.
fn gain_registers(
    j: &marta_config::config::JointConfig,
    protocol: Protocol,
    p: u8,
    d: u8,
) -> Vec<(&'static Register, i64)> {
    match (j.gains, protocol) {
        (ServoGains::Compliance { slope, .. }, _) => vec![(&ax12::CW_COMPLIANCE_SLOPE, i64::from(slope))],
        (ServoGains::Pid { .. }, Protocol::V1) => {
            vec![(&mx64_v1::P_GAIN, i64::from(p)), (&mx64_v1::D_GAIN, i64::from(d))]
        }
        (ServoGains::Pid { .. }, Protocol::V2) => vec![(&POSITION_P_GAIN_V2, i64::from(p2_position_p_gain(p)))],
    }
}

/// Read every joint's gain registers of `t` over the wire (the drivers closed): joint,
/// register, value.
fn read_gains(t: &Target) -> Vec<(usize, &'static Register, i64)> {
    let cfg = t.cfg();
    let mut out = Vec::new();
    for (b, bus_cfg) in cfg.buses.iter().enumerate() {
        let mut bus: ServoBus<_> = t.open_bus(b, driver_options().bus).expect("open bus");
        for j in cfg.joints.iter().filter(|j| j.bus == b) {
            for (reg, _) in gain_registers(j, bus_cfg.protocol, 0, 0) {
                let (got, _) = bus
                    .read_register(j.id, reg)
                    .unwrap_or_else(|e| panic!("bus {} servo {}: read {}: {e}", bus_cfg.name, j.id, reg.name));
                out.push((j.index, reg, got));
            }
        }
    }
    out
}

/// Write a schedule's phase through `DynamixelRobot` while it holds the neutral pose, then
/// read every servo's gain registers back over the wire and put the originals back. The
/// phase: every MX-64 a little stiffer than configured, by a different amount per joint
/// (so a servo answering for another would show), at most +8 in P and +5 in D on 1.0 buses
/// (brief on hardware); a 2.0 bus keeps its configured D, and a D change there is refused.
fn gains_round_trip(t: &Target) {
    let cfg = t.cfg().clone();
    let before = read_gains(t);
    let configured = PositionGains::configured(&cfg);
    let v2 = |j: usize| cfg.buses[cfg.joints[j].bus].protocol == Protocol::V2;
    let phase = PositionGains {
        p: std::array::from_fn(|j| match configured.p[j] {
            0 => 0,
            p => p + 1 + (j % 8) as u8,
        }),
        d: std::array::from_fn(|j| match configured.p[j] {
            0 => 0,
            _ if v2(j) => configured.d[j],
            _ => configured.d[j] + 1 + (j % 5) as u8,
        }),
    };
    let (mut robot, neutral) = start(&cfg);
    run(&mut robot, 10, neutral);
    robot.write_gains(&phase).expect("write gains");
    let frame = run(&mut robot, 20, neutral);
    assert!(frame.joints.status.iter().all(|s| s.ok()), "{:?}", frame.joints.status);
    if let Some(d) = t.devices() {
        // The simulated servos run the written gains (their stiffness and damping), AX-12s
        // none; on a 2.0 bus the D the servo started with.
        let s = d.snapshot();
        assert_eq!(s.p_gain, phase.p, "simulated servos' P gains");
        assert_eq!(s.d_gain, phase.d, "simulated servos' D gains");
    }
    // A value no MX-64 takes is refused before anything is sent, naming bus and servo.
    let knee = cfg.joint_index("LeftKneePitch").unwrap();
    let refused = |bad: PositionGains, robot: &mut DynamixelRobot, what: &str| {
        let e = robot.write_gains(&bad).expect_err(what);
        assert_eq!(
            (&*e.bus, e.servo, e.kind()),
            (
                cfg.buses[cfg.joints[knee].bus].name.as_str(),
                Some(cfg.joints[knee].id),
                FaultKind::Config
            )
        );
        assert!(e.to_string().contains(what), "{e}");
    };
    let mut bad = phase;
    bad.p[knee] = 255;
    refused(bad, &mut robot, "P gain 255");
    let mut bad = phase;
    bad.d[knee] = 255;
    refused(bad, &mut robot, "D gain 255");
    if v2(knee) {
        let mut bad = phase;
        bad.d[knee] = configured.d[knee] + 1;
        refused(bad, &mut robot, "Protocol 2.0 servo keeps its configured D");
    }
    assert!(robot.shutdown().is_empty());
    let written = read_gains(t);
    for &(j, reg, got) in &written {
        let joint = &cfg.joints[j];
        let want = gain_registers(joint, cfg.buses[joint.bus].protocol, phase.p[j], phase.d[j])
            .into_iter()
            .find(|(r, _)| r.name == reg.name)
            .map(|(_, v)| v);
        assert_eq!(
            Some(got),
            want,
            "{} (bus {}, servo {}): {}",
            joint.name,
            cfg.buses[joint.bus].name,
            joint.id,
            reg.name
        );
    }
    // Put the servos back as they were.
    for (b, _) in cfg.buses.iter().enumerate() {
        let mut bus = t.open_bus(b, driver_options().bus).expect("open bus");
        for &(j, reg, value) in before.iter().filter(|(j, _, _)| cfg.joints[*j].bus == b) {
            bus.write_register(cfg.joints[j].id, reg, value).expect("restore gain");
        }
    }
}

#[test]
fn gains_written_while_running_read_back_from_every_servo() {
    let _g = serial();
    gains_round_trip(&Target::new());
}

#[test]
fn gains_written_while_running_read_back_on_protocol_2_buses() {
    let _g = serial();
    if marta_hil_tests::hardware_config().is_some() {
        skip("the Protocol 2.0 buses");
        return;
    }
    gains_round_trip(&Target::virtual_with(
        shipped_config(&["left_leg", "right_leg"]),
        virtual_options(),
    ));
}

/// `text` with `key = ...` of joint `name`'s table set to `value`.
fn edit_joint(text: &str, name: &str, key: &str, value: &str) -> String {
    let at = text
        .find(&format!("name = \"{name}\""))
        .unwrap_or_else(|| panic!("no joint {name}"));
    let k = at
        + text[at..]
            .find(&format!("\n{key} = "))
            .unwrap_or_else(|| panic!("{name}: no {key}"))
        + 1;
    let end = k + text[k..].find('\n').unwrap();
    format!("{}{key} = {value}{}", &text[..k], &text[end..])
}

/// What the drivers read is the simulator's true joint angle, and a goal lands where it
/// was sent, for reversed joints with moved zero offsets on both protocols and both servo
/// models: the virtual servos convert with their own encoder model, so a sign or offset
/// error in the host's conversion shows here instead of cancelling out (virtual only).
#[test]
fn positions_read_and_written_are_the_simulated_joint_angles() {
    let _g = serial();
    if marta_hil_tests::hardware_config().is_some() {
        skip("true joint angles");
        return;
    }
    let path = marta_config::default_config_path();
    let mut text = std::fs::read_to_string(&path).unwrap();
    text = marta_sim::virtual_bus::with_protocol(&text, &path, "left_leg", Protocol::V2);
    // A reversed MX-64(2.0) at 2300, a reversed MX-64 1.0 at 1900, an AX-12 turned
    // round (its zero stays at 512: its limits, the URDF's, take all of its 300 deg).
    text = edit_joint(&text, "LeftPelvisPitch", "zero_offset_ticks", "2300");
    text = edit_joint(&text, "RightLegYaw", "zero_offset_ticks", "1900");
    text = edit_joint(&text, "HeadPitch", "direction", "-1");
    let cfg = marta_config::load_str(&text, &path).expect("edited config loads");
    let t = Target::virtual_with(cfg, virtual_options());
    let cfg = t.cfg().clone();
    let devices = t.devices().unwrap();
    let (mut robot, neutral) = start(&cfg);
    let mut goal = neutral;
    for (name, d) in [("LeftPelvisPitch", 0.15), ("RightLegYaw", 0.15), ("HeadPitch", 0.4)] {
        goal.position_rad[cfg.joint_index(name).unwrap()] += d;
    }
    let frame = run(&mut robot, 150, goal);
    let truth = devices.snapshot();
    for (j, joint) in cfg.joints.iter().enumerate() {
        let read = f64::from(frame.joints.position_rad[j]);
        let true_q = truth.joints[j].angle;
        assert!(
            (read - true_q).abs() < 0.02,
            "{}: the drivers read {read:.4} rad, the simulated joint is at {true_q:.4} rad",
            joint.name
        );
    }
    for name in ["LeftPelvisPitch", "RightLegYaw", "HeadPitch"] {
        let j = cfg.joint_index(name).unwrap();
        let (want, got) = (f64::from(goal.position_rad[j]), truth.joints[j].angle);
        assert!(
            (want - got).abs() < 0.05,
            "{name}: sent {want:.4} rad, the joint went to {got:.4} rad"
        );
    }
}
