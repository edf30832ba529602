//! The shipped `marta.toml` loads, agrees with the URDF, and every validation
//! problem is reported with its location and a message naming what is wrong.

use std::path::{Path, PathBuf};

use marta_config::{default_config_path, load, ConfigError, JOINT_COUNT};

fn shipped() -> String {
    std::fs::read_to_string(default_config_path()).unwrap()
}

fn urdf_path() -> PathBuf {
    default_config_path().parent().unwrap().join("urdf/marta.urdf")
}

/// Write `text` (with the URDF path made absolute) to a temp file and load it.
fn load_text(text: &str) -> (Result<marta_config::RobotConfig, ConfigError>, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let text = text.replace(
        "urdf = \"urdf/marta.urdf\"",
        &format!("urdf = \"{}\"", urdf_path().display()),
    );
    let path = dir.path().join("marta.toml");
    std::fs::write(&path, text).unwrap();
    (load(&path), dir)
}

/// Replace the first occurrence of `from` after the line containing `anchor`.
fn edit_after(text: &str, anchor: &str, from: &str, to: &str) -> String {
    let start = text
        .find(anchor)
        .unwrap_or_else(|| panic!("anchor {anchor:?} not in file"));
    let off = text[start..]
        .find(from)
        .unwrap_or_else(|| panic!("{from:?} not after {anchor:?}"))
        + start;
    format!("{}{}{}", &text[..off], to, &text[off + from.len()..])
}

#[test]
fn shipped_config_loads_and_matches_the_urdf() {
    let cfg = load(default_config_path()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(cfg.joints.len(), JOINT_COUNT);
    assert_eq!(cfg.buses.len(), 3);
    assert_eq!(cfg.joints[0].name, "LeftLegYaw");
    assert_eq!(
        cfg.joints
            .iter()
            .filter(|j| j.servo == marta_config::servo::ServoModel::Ax12)
            .count(),
        2
    );
    for j in &cfg.joints {
        let u = cfg.urdf.joint(&j.name).expect("in URDF");
        assert!((u.limit.lower - j.min_rad).abs() < 1e-6, "{}", j.name);
        assert!((u.limit.upper - j.max_rad).abs() < 1e-6, "{}", j.name);
        // Ticks round-trip through the joint angle within half a tick.
        let t = j.rad_to_ticks(0.3 * j.max_rad);
        assert!((j.ticks_to_rad(t) - 0.3 * j.max_rad).abs() <= 0.5 * j.servo.rad_per_tick() + 1e-12);
    }
    let mass = cfg.urdf.total_mass_kg();
    assert!((mass - 8.0).abs() < 0.05, "URDF mass {mass} kg");
    assert_eq!(cfg.urdf.root_link(), Some("pelvis"));
}

#[test]
fn fingerprint_changes_with_any_edit() {
    let a = load(default_config_path()).unwrap().fingerprint();
    let (b, _d) = load_text(&shipped().replace("rate_hz = 150", "rate_hz = 100"));
    assert_ne!(a, b.unwrap().fingerprint());
}

/// One invalid edit and the fragments its report must contain.
struct Case {
    name: &'static str,
    text: String,
    expect: &'static [&'static str],
}

fn cases() -> Vec<Case> {
    let s = shipped();
    vec![
        Case {
            name: "duplicate servo id on a bus",
            text: edit_after(&s, "name = \"LeftPelvisRoll\"", "id = 12", "id = 11"),
            expect: &["LeftPelvisRoll", "servo ID 11 is already used by joint \"LeftLegYaw\" on bus \"left_leg\""],
        },
        Case {
            name: "min >= max",
            text: edit_after(&s, "name = \"LeftKneePitch\"", "min_deg = -87.68", "min_deg = 70.0"),
            expect: &["joint \"LeftKneePitch\" (joints[3])", "min_deg 70 >= max_deg 69.2"],
        },
        Case {
            name: "AX-12 on a Protocol 2.0 bus",
            text: edit_after(&s, "name = \"upper_body\"", "protocol = 1.0", "protocol = 2.0"),
            expect: &["joint \"NeckYaw\"", "an AX-12 speaks Protocol 1.0 only, but bus \"upper_body\" is Protocol 2.0"],
        },
        Case {
            name: "bad baud",
            text: edit_after(&s, "name = \"left_leg\"", "baud = 1_000_000", "baud = 1_234_567"),
            expect: &["buses[0] \"left_leg\".baud: 1234567 bit/s is not a Dynamixel Protocol 1.0 rate"],
        },
        Case {
            name: "AX-12 above its baud",
            text: edit_after(&s, "name = \"upper_body\"", "baud = 1_000_000", "baud = 2_000_000"),
            expect: &["an AX-12 runs at most 1000000 bit/s, bus \"upper_body\" is at 2000000 bit/s"],
        },
        Case {
            name: "unknown key",
            text: edit_after(&s, "name = \"LeftKneePitch\"", "direction = -1", "direction = -1\nstiffness = 3"),
            expect: &["unknown field `stiffness`", "line"],
        },
        Case {
            name: "toml joint missing from the URDF",
            text: edit_after(&s, "name = \"HipRoll\"", "name = \"HipRoll\"", "name = \"HipTwist\""),
            expect: &[
                "joint \"HipTwist\" of marta.toml is missing from the URDF",
                "URDF joint \"HipRoll\" (Revolute) is not in marta.toml",
            ],
        },
        Case {
            name: "limits differ from the URDF",
            text: edit_after(&s, "name = \"RightKneePitch\"", "max_deg = 69.2", "max_deg = 60.0"),
            expect: &["joint \"RightKneePitch\": URDF upper limit 1.2078 rad (69.20 deg) differs from marta.toml 1.0472 rad (60.00 deg)"],
        },
        Case {
            name: "bus that does not exist",
            text: edit_after(&s, "name = \"HipYaw\"", "bus = \"upper_body\"", "bus = \"torso\""),
            expect: &["joint \"HipYaw\" (joints[14]).bus: no bus named \"torso\" (buses: left_leg, right_leg, upper_body)"],
        },
        Case {
            name: "protocol that does not exist",
            text: edit_after(&s, "name = \"right_leg\"", "protocol = 1.0", "protocol = 3.0"),
            expect: &["buses[1] \"right_leg\".protocol: 3 is not 1.0 or 2.0"],
        },
        Case {
            name: "supply voltage outside the servo's range",
            text: edit_after(&s, "name = \"upper_body\"", "supply_voltage_v = 12.0", "supply_voltage_v = 14.8"),
            expect: &["joint \"NeckYaw\"", "supply_voltage_v 14.8 V is outside the AX-12's 9..12 V"],
        },
        Case {
            name: "limit beyond the AX-12's 300 degrees",
            text: edit_after(&s, "name = \"NeckYaw\"", "max_deg = 149.7", "max_deg = 180.0"),
            expect: &["joint \"NeckYaw\" (joints[23]).max_deg: 180 deg is tick 1126, outside the AX-12's range 0..=1023"],
        },
        Case {
            name: "PID gains on an AX-12",
            text: edit_after(&s, "name = \"HeadPitch\"", "gains = { compliance_slope = 32, compliance_margin = 1 }", "gains = { p = 32 }"),
            expect: &["joint \"HeadPitch\" (joints[24]).gains: an AX-12 takes { compliance_slope, compliance_margin }, it has no PID"],
        },
        Case {
            name: "neutral outside the limits",
            text: edit_after(&s, "name = \"HipPitch\"", "neutral_deg = 0.0", "neutral_deg = 60.0"),
            expect: &["joint \"HipPitch\" (joints[15]).neutral_deg: 60 is outside [-30.5, 55.2]"],
        },
        Case {
            name: "wrong joint count",
            text: {
                let start = s.find("[[joints]]\nname = \"HeadPitch\"").unwrap();
                s[..start].to_string()
            },
            expect: &["24 [[joints]] given, Marta has 25"],
        },
        Case {
            name: "infinite IMU mounting",
            text: s.replace("mounting_rpy_deg = [0.0, 0.0, 0.0]", "mounting_rpy_deg = [inf, 0.0, 0.0]"),
            expect: &["imu.mounting_rpy_deg: inf is not a finite angle"],
        },
        Case {
            name: "NaN IMU position",
            text: s.replace("position_m = [0.0, 0.0, 0.10]", "position_m = [nan, 0.0, 0.10]"),
            expect: &["imu.position_m: NaN m is not a finite offset"],
        },
        Case {
            name: "NaN pad position",
            text: s.replacen("position_m = [-0.040, -0.028]", "position_m = [nan, -0.028]", 1),
            expect: &["foot_boards[0] (left) pad \"heel_inner\".position_m: NaN m"],
        },
        Case {
            name: "foot board at 0 baud",
            text: edit_after(&s, "side = \"left\"", "baud = 921_600", "baud = 0"),
            expect: &["foot_boards[0] (left).baud: 0 bit/s is not one of"],
        },
        Case {
            name: "empty IMU port",
            text: edit_after(&s, "[imu]", "port = \"/dev/marta-imu\"", "port = \"\""),
            expect: &["imu.port: empty"],
        },
        Case {
            name: "two buses on one port",
            text: edit_after(&s, "name = \"right_leg\"", "/dev/marta-right-leg", "/dev/marta-left-leg"),
            expect: &["bus \"right_leg\": port \"/dev/marta-left-leg\" is already bus \"left_leg\"'s"],
        },
        Case {
            name: "a bus with no joints",
            text: edit_after(
                &s,
                "supply_voltage_v = 12.0",
                "\n",
                "\n\n[[buses]]\nname = \"spare\"\nport = \"/dev/ttyUSB9\"\nbaud = 1_000_000\nprotocol = 1.0\nsupply_voltage_v = 14.8\n",
            ),
            expect: &["buses[3] \"spare\": no joint is on this bus"],
        },
        Case {
            name: "MX-64 P gain 0",
            text: edit_after(&s, "name = \"LeftKneePitch\"", "gains = { p = 64", "gains = { p = 0"),
            expect: &["joint \"LeftKneePitch\" (joints[3]).gains.p: 0 leaves the servo limp"],
        },
        Case {
            name: "no fall links",
            text: s.replace("fall_links = [\"torso\", \"head\", \"pelvis\"]", "fall_links = []"),
            expect: &["robot.fall_links: empty"],
        },
        Case {
            name: "UM7 rate that does not fit its baud",
            text: s.replace("rate_hz = 150", "rate_hz = 200"),
            expect: &["imu.rate_hz: 200 Hz of 65-byte samples (650 bits each) needs 130000 bit/s, more than imu.baud 115200 (at most 177 Hz fit)"],
        },
        Case {
            name: "NaN joint limit",
            text: edit_after(&s, "name = \"LeftKneePitch\"", "min_deg = -87.68", "min_deg = nan"),
            expect: &["joint \"LeftKneePitch\" (joints[3]).min_deg: NaN is not a finite angle"],
        },
        Case {
            name: "NaN fall tilt",
            text: s.replace("fall_tilt_deg = 50.0", "fall_tilt_deg = nan"),
            expect: &["safety.fall_tilt_deg: NaN deg is not in [1, 90]"],
        },
        Case {
            name: "upright looser than fallen",
            text: s.replace("upright_min_height_fraction = 0.8", "upright_min_height_fraction = 0.5"),
            expect: &["safety.upright_min_height_fraction: 0.5 is below fall_height_fraction 0.6"],
        },
        Case {
            name: "upright tilt beyond the guard's fall",
            text: s.replace("upright_max_tilt_deg = 20.0", "upright_max_tilt_deg = 60.0"),
            expect: &["safety.upright_max_tilt_deg: 60 deg is beyond fall_tilt_deg 50 deg"],
        },
        Case {
            name: "negative hold",
            text: s.replace("upright_hold_s = 2.0", "upright_hold_s = -1.0"),
            expect: &["safety.upright_hold_s: -1 s is not in [0, 60]"],
        },
        Case {
            name: "unknown safety key",
            text: s.replace("upright_hold_s = 2.0", "upright_hold_s = 2.0\nupright_tilt_deg = 20.0"),
            expect: &["unknown field `upright_tilt_deg`"],
        },
        Case {
            name: "no safety table",
            text: {
                let a = s.find("[safety]").unwrap();
                let b = a + s[a..].find("mx64_max_d_gain = 192").unwrap();
                let b = b + s[b..].find('\n').unwrap();
                format!("{}{}", &s[..a], &s[b..])
            },
            expect: &["missing field `safety`"],
        },
        Case {
            name: "missing link",
            text: s.replace("link = \"torso\"", "link = \"chest\""),
            expect: &["imu.link: link \"chest\" is not in the URDF"],
        },
    ]
}

#[test]
fn every_validation_problem_is_reported_with_its_location() {
    for case in cases() {
        let (res, dir) = load_text(&case.text);
        let err = match res {
            Ok(_) => panic!("case {:?}: loaded without error", case.name),
            Err(e) => e,
        };
        let msg = err.to_string();
        for want in case.expect {
            assert!(
                msg.contains(want),
                "case {:?}: message lacks {want:?}:\n{msg}",
                case.name
            );
        }
        let file = dir.path().join("marta.toml").display().to_string();
        assert!(
            msg.contains(&file),
            "case {:?}: message does not name the file:\n{msg}",
            case.name
        );
    }
}

#[test]
fn several_problems_are_all_reported() {
    let s = shipped();
    let s = edit_after(&s, "name = \"LeftPelvisRoll\"", "id = 12", "id = 11");
    let s = edit_after(&s, "name = \"LeftKneePitch\"", "min_deg = -87.68", "min_deg = 70.0");
    let (res, _d) = load_text(&s);
    let err = res.unwrap_err();
    assert!(err.problems().len() >= 2, "{err}");
    // Problems of joints point at the joint's line in the file.
    for p in err.problems() {
        let line: usize = p.location.rsplit(':').next().unwrap().parse().unwrap_or(0);
        assert!(line > 0, "no line number in {p}");
    }
}

#[test]
fn a_missing_file_is_an_io_error_naming_it() {
    let err = load(Path::new("/nonexistent/marta.toml")).unwrap_err();
    assert!(matches!(err, ConfigError::Io { .. }));
    assert!(err.to_string().contains("/nonexistent/marta.toml"));
}

#[test]
fn a_broken_urdf_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let urdf = dir.path().join("bad.urdf");
    std::fs::write(&urdf, "<robot name=\"x\"><link name=").unwrap();
    let path = dir.path().join("marta.toml");
    std::fs::write(&path, shipped().replace("urdf/marta.urdf", urdf.to_str().unwrap())).unwrap();
    let msg = load(&path).unwrap_err().to_string();
    assert!(msg.contains("bad.urdf") && msg.contains("not a valid URDF"), "{msg}");
}

#[test]
fn the_committed_urdf_is_what_the_generator_makes() {
    // The URDF is generated from marta.toml's limits and the dimension table of
    // gen_urdf.py; a hand edit of either side must be regenerated.
    let script = default_config_path().parent().unwrap().join("urdf/gen_urdf.py");
    let out = match std::process::Command::new("python3").arg(&script).output() {
        Ok(o) => o,
        Err(e) => panic!("python3 is needed to check {}: {e}", script.display()),
    };
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let committed = std::fs::read_to_string(urdf_path()).unwrap();
    assert!(
        String::from_utf8_lossy(&out.stdout) == committed,
        "firmware-config/urdf/marta.urdf is stale: run python3 firmware-config/urdf/gen_urdf.py > firmware-config/urdf/marta.urdf"
    );
}

/// The 1-based line of the first `needle` after `anchor` in `text`.
fn line_after(text: &str, anchor: &str, needle: &str) -> usize {
    let start = text.find(anchor).unwrap();
    let off = start + text[start..].find(needle).unwrap();
    text[..off].lines().count() + usize::from(text[..off].ends_with('\n'))
}

#[test]
fn problems_point_at_their_own_line() {
    let s = shipped();
    // imu.baud equal to the buses' text: located in [imu], not at the left_leg bus.
    let bad_baud = edit_after(&s, "[imu]", "baud = 115_200", "baud = 1_000_000");
    // A duplicate joint name: located at the second joint, not the first.
    let dup = edit_after(
        &s,
        "name = \"LeftPelvisRoll\"",
        "name = \"LeftPelvisRoll\"",
        "name = \"LeftLegYaw\"",
    );
    for (text, what, anchor, needle) in [
        (&bad_baud, "imu.baud", "[imu]", "baud = 1_000_000"),
        (&dup, "duplicate joint name", "name = \"LeftPelvisPitch\"", "\n"),
    ] {
        let (res, _d) = load_text(text);
        let err = res.unwrap_err();
        let p = err
            .problems()
            .iter()
            .find(|p| p.message.contains(what))
            .unwrap_or_else(|| panic!("no {what} problem: {err}"));
        let line: usize = p.location.rsplit(':').next().unwrap().parse().unwrap();
        let want = if what == "imu.baud" {
            line_after(text, anchor, needle)
        } else {
            // The renamed joint's name line: the one before its [[joints]] successor's.
            let second = text.match_indices("name = \"LeftLegYaw\"").nth(1).unwrap().0;
            text[..second].lines().count() + 1
        };
        assert_eq!(line, want, "{what}: {p}");
    }
}

/// A servo's gains read the same through `ServoGains::{p, i, d}` as from its variant: an
/// MX-64's PID registers, none for an AX-12's compliance (the shipped file has both).
#[test]
fn servo_gain_accessors_read_the_pid_registers_and_none_for_compliance() {
    use marta_config::config::ServoGains;
    let cfg = load(default_config_path()).unwrap();
    let (mut pid, mut compliance) = (0, 0);
    for j in &cfg.joints {
        match j.gains {
            ServoGains::Pid { p, i, d } => {
                pid += 1;
                assert_eq!(
                    (j.gains.p(), j.gains.i(), j.gains.d()),
                    (Some(p), Some(i), Some(d)),
                    "{}",
                    j.name
                );
            }
            ServoGains::Compliance { .. } => {
                compliance += 1;
                assert_eq!(
                    (j.gains.p(), j.gains.i(), j.gains.d()),
                    (None, None, None),
                    "{}",
                    j.name
                );
            }
        }
    }
    assert_eq!((pid, compliance), (23, 2));
}
