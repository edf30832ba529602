//! The URDF's joint limits are what the servos deliver on their own bus: effort = stall
//! torque and velocity = no-load speed at the bus's supply voltage (the simulator's
//! `JointConfig::motor`), so a URDF importer (MuJoCo, a second simulator) gets the same
//! servos as the project's simulator. The 12 V upper-body MX-64s give 6.0 N m and
//! 6.6 rad/s, not the 14.8 V figures (7.3 N m, 8.17 rad/s).

use marta_config::{default_config_path, load};

#[test]
fn urdf_effort_and_velocity_are_each_bus_voltages_motor_line() {
    let cfg = load(default_config_path()).unwrap();
    let mut checked = 0;
    for joint in &cfg.joints {
        let u = cfg
            .urdf
            .robot
            .joints
            .iter()
            .find(|j| j.name == joint.name)
            .unwrap_or_else(|| panic!("joint {} is not in the URDF", joint.name));
        // The URDF writes 3 decimals.
        assert!(
            (u.limit.effort - joint.motor.stall_torque_nm).abs() < 1e-3,
            "{}: URDF effort {} N m, servo at its bus voltage {} N m",
            joint.name,
            u.limit.effort,
            joint.motor.stall_torque_nm
        );
        assert!(
            (u.limit.velocity - joint.motor.no_load_speed_rad_s).abs() < 1e-3,
            "{}: URDF velocity {} rad/s, servo at its bus voltage {} rad/s",
            joint.name,
            u.limit.velocity,
            joint.motor.no_load_speed_rad_s
        );
        checked += 1;
    }
    assert_eq!(checked, marta_config::JOINT_COUNT);
    // The hand-worked case the issue names: an upper-body MX-64 at 12 V.
    let sp = cfg.joint_index("LeftShoulderPitch").unwrap();
    assert!((cfg.joints[sp].motor.stall_torque_nm - 6.0).abs() < 1e-9);
    assert!((cfg.joints[sp].motor.no_load_speed_rad_s - 63.0 * std::f64::consts::TAU / 60.0).abs() < 1e-9);
}
