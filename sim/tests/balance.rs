//! The balanced retarget (issue 10, items 2, 3, 5, 9): what it must hold on every frame,
//! checked on the frames themselves (not on the retarget's own record), on a synthetic
//! kick, the DeepMimic kick and the 6_freekick video clip; and an open-loop replay.

use std::sync::Arc;

use marta_config::{RobotConfig, JOINT_COUNT};
use marta_sim::model::RobotModel;
use marta_sim::motion::balance::{
    self, retarget_balanced, BalanceOptions, Balanced, BallPlacement, Rig, BALL_PENETRATION_M, COM_MARGIN_M,
    LEG_CLEARANCE_M, SPEED_FRACTION, STRIKE_TOE_MAX_Z_M,
};
use marta_sim::motion::events::{self, Foot, KickFoot};
use marta_sim::motion::keypoints::{Keypoint, KeypointClip, KeypointFrame, KEYPOINT_COUNT};
use marta_sim::motion::{deepmimic, replay};
use marta_sim::robot::BALL_RADIUS_M;
use nalgebra::{Point3, Rotation3, Vector3};

/// Support foot tolerances: every pad within 2 mm of its stance place, flat within 2 deg
/// (the foot is a weighted term of the solve, traded against the leg clearance).
const FOOT_SLIP_TOL_M: f64 = 0.002;
const FOOT_TILT_TOL_DEG: f64 = 2.0;
/// With both feet down the kicking foot is back on its stance place within 5 mm (a
/// weighted term, the support foot is exact).
const KICK_FOOT_TOL_M: f64 = 0.005;
/// The solver's hinge terms (CoM margin, leg clearance) are penalties: they may be short
/// by this much.
const HINGE_TOL_M: f64 = 0.0015;

fn cfg() -> RobotConfig {
    marta_config::load(marta_config::default_config_path()).unwrap()
}

/// A 1.8 m human kicking with the right leg at 30 FPS: stands 0.3 s, swings the leg
/// back (knee bent) and forward through the strike at 0.6 s, puts it down at 0.9 s,
/// stands to 1.2 s. The left foot never moves.
fn synthetic_kick() -> KeypointClip {
    let fps = 30.0;
    let n = 37;
    let (lift, strike, land) = (0.3, 0.6, 0.9);
    let mut frames = Vec::new();
    let mut times = Vec::new();
    for i in 0..n {
        let t = i as f64 / fps;
        // Hip flexion: 0 -> -0.5 rad (back) -> +0.7 (strike, forward) -> 0.
        let s = ((t - lift) / (land - lift)).clamp(0.0, 1.0);
        let phi = if t <= lift || t >= land {
            0.0
        } else if t < strike {
            let u = (t - lift) / (strike - lift);
            -0.5 * (std::f64::consts::PI * u).sin() + 0.4 * u * u
        } else {
            let u = (t - strike) / (land - strike);
            0.4 * (1.0 - u) + 0.6 * (std::f64::consts::PI * u).sin()
        };
        let knee = 1.0 * (std::f64::consts::PI * s).sin().powi(2) * if t < strike { 1.0 } else { 0.4 };
        let mut kp: KeypointFrame = [Point3::origin(); KEYPOINT_COUNT];
        let set = |kp: &mut KeypointFrame, k: Keypoint, p: Point3<f64>| kp[k.index()] = p;
        set(&mut kp, Keypoint::Pelvis, Point3::new(0.0, 0.0, 1.0));
        set(&mut kp, Keypoint::LeftHip, Point3::new(0.0, 0.1, 0.95));
        set(&mut kp, Keypoint::RightHip, Point3::new(0.0, -0.1, 0.95));
        set(&mut kp, Keypoint::LeftKnee, Point3::new(0.0, 0.1, 0.52));
        set(&mut kp, Keypoint::LeftAnkle, Point3::new(0.0, 0.1, 0.09));
        set(&mut kp, Keypoint::LeftToe, Point3::new(0.16, 0.1, 0.01));
        // Right leg: thigh pitched forward by phi about the hip, shin bent back by knee.
        let hip = Point3::new(0.0, -0.1, 0.95);
        let r_thigh = Rotation3::from_axis_angle(&Vector3::y_axis(), -phi);
        let knee_p = hip + r_thigh * Vector3::new(0.0, 0.0, -0.43);
        let r_shin = r_thigh * Rotation3::from_axis_angle(&Vector3::y_axis(), knee);
        let ankle = knee_p + r_shin * Vector3::new(0.0, 0.0, -0.43);
        let toe = ankle + r_shin * Vector3::new(0.16, 0.0, -0.08);
        set(&mut kp, Keypoint::RightKnee, knee_p);
        set(&mut kp, Keypoint::RightAnkle, ankle);
        set(&mut kp, Keypoint::RightToe, toe);
        set(&mut kp, Keypoint::Chest, Point3::new(0.0, 0.0, 1.25));
        set(&mut kp, Keypoint::Neck, Point3::new(0.0, 0.0, 1.5));
        set(&mut kp, Keypoint::Head, Point3::new(0.0, 0.0, 1.8));
        for (sh, el, wr, y) in [
            (Keypoint::LeftShoulder, Keypoint::LeftElbow, Keypoint::LeftWrist, 0.2),
            (
                Keypoint::RightShoulder,
                Keypoint::RightElbow,
                Keypoint::RightWrist,
                -0.2,
            ),
        ] {
            set(&mut kp, sh, Point3::new(0.0, y, 1.45));
            set(&mut kp, el, Point3::new(0.0, y * 1.3, 1.17));
            set(&mut kp, wr, Point3::new(0.1, y * 1.3, 0.93));
        }
        frames.push(kp);
        times.push(t);
    }
    KeypointClip {
        id: "synthetic-kick".into(),
        source: "sim/tests/balance.rs".into(),
        times_s: times,
        frames,
        measured: [true; KEYPOINT_COUNT],
    }
}

fn balanced(clip: &KeypointClip) -> (RobotConfig, RobotModel, Balanced) {
    let cfg = cfg();
    let model = RobotModel::new(&cfg).unwrap();
    let b = retarget_balanced(clip, &cfg, &model, &BalanceOptions::default()).unwrap();
    (cfg, model, b)
}

fn clips() -> Vec<KeypointClip> {
    vec![synthetic_kick(), deepmimic::kick_clip()]
}

#[test]
fn synthetic_events_are_found() {
    let mut c = synthetic_kick();
    let ev = events::detect(&mut c, KickFoot::Auto).unwrap();
    assert_eq!(ev.kicking_foot_in_clip, Foot::Right);
    assert!(!ev.mirrored);
    // Lift-off just after 0.3 s (frame 9), landing just before 0.9 s (frame 27).
    assert!((8..=12).contains(&ev.lift_frame), "{ev:?}");
    assert!((24..=27).contains(&ev.land_frame), "{ev:?}");
    assert!(ev.lift_frame < ev.kick_frame && ev.kick_frame < ev.land_frame, "{ev:?}");
    assert!(ev.support_contact.iter().all(|c| *c), "the left foot never moves");
    assert!(ev.kick_contact[0] && !ev.kick_contact[ev.kick_frame]);
    // The ball is ahead of the kicking toe at the kick, on the ground.
    let toe = c.point(ev.kick_frame, Keypoint::RightToe);
    assert!(ev.ball_m[0] > toe.x && (ev.ball_m[2] - ev.ground_z_m - BALL_RADIUS_M).abs() < 1e-9);
}

#[test]
fn a_left_footed_kick_is_mirrored_to_the_same_events() {
    let mut right = synthetic_kick();
    let mut left = synthetic_kick();
    left.mirror();
    let a = events::detect(&mut right, KickFoot::Auto).unwrap();
    let b = events::detect(&mut left, KickFoot::Auto).unwrap();
    assert_eq!(b.kicking_foot_in_clip, Foot::Left);
    assert!(b.mirrored);
    assert_eq!(
        (a.lift_frame, a.kick_frame, a.land_frame),
        (b.lift_frame, b.kick_frame, b.land_frame)
    );
    for (p, q) in left.frames[a.kick_frame].iter().zip(&right.frames[a.kick_frame]) {
        assert!((p - q).norm() < 1e-12);
    }
    // Overriding the foot: a "left" kick of the right-footed clip kicks with the left
    // foot, which never leaves the ground: refused, naming why.
    let mut c = synthetic_kick();
    let e = events::detect(&mut c, KickFoot::Given(Foot::Left))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no kick found") || e.contains("off the ground"), "{e}");
}

#[test]
fn a_standing_clip_is_refused_with_a_reason() {
    let mut c = synthetic_kick();
    let still = c.frames[0];
    for f in &mut c.frames {
        *f = still;
    }
    let e = events::detect(&mut c, KickFoot::Auto).unwrap_err().to_string();
    assert!(e.contains("synthetic-kick"), "{e}");
}

#[test]
fn joint_limits_and_servo_speeds_hold_on_every_frame() {
    for clip in clips() {
        let (cfg, _, b) = balanced(&clip);
        let frames = b.reference.frames();
        for f in frames {
            for (j, joint) in cfg.joints.iter().enumerate() {
                assert!(
                    f.q[j] >= joint.min_rad && f.q[j] <= joint.max_rad,
                    "{}: {} at {} s: {} rad outside {}..{}",
                    clip.id,
                    joint.name,
                    f.t_s,
                    f.q[j],
                    joint.min_rad,
                    joint.max_rad
                );
            }
        }
        for w in frames.windows(2) {
            let dt = w[1].t_s - w[0].t_s;
            for (j, joint) in cfg.joints.iter().enumerate() {
                let v = (w[1].q[j] - w[0].q[j]).abs() / dt;
                let bound = SPEED_FRACTION * joint.motor.no_load_speed_rad_s;
                assert!(
                    v <= bound * (1.0 + 1e-9),
                    "{}: {} at {} s moves at {v:.2} rad/s, bound {bound:.2}",
                    clip.id,
                    joint.name,
                    w[0].t_s
                );
            }
        }
        let info = b.reference.meta.retarget.balance.as_ref().unwrap();
        assert!(info.time_scale >= 1.0 && info.max_speed_ratio <= 1.0 + 1e-9, "{info:?}");
    }
}

/// `BalanceOptions::strike_speed_fraction` raises the joint-speed bound from the lift-off's
/// end to the human's kick instant (the strike; with `BallPlacement::KickInstant` the
/// reference's strike time) and nowhere else: the weight shift is the same frame for
/// frame, the strike's joints move faster than the default bound allows, every joint
/// stays under the raised bound through the strike and under `SPEED_FRACTION` outside
/// it, and the lift-off's end to the strike takes less time (the DeepMimic kick, whose
/// human strike is faster than the default bound). Out-of-range fractions and
/// arm weights are refused with their name and value.
#[test]
fn a_faster_strike_bound_speeds_up_the_strike_and_nothing_else() {
    let clip = deepmimic::kick_clip();
    let (cfg, model, slow) = balanced(&clip);
    let opts = BalanceOptions {
        strike_speed_fraction: 0.7,
        ..BalanceOptions::default()
    };
    let fast = retarget_balanced(&clip, &cfg, &model, &opts).unwrap();
    let info = |b: &Balanced| b.reference.meta.retarget.balance.clone().unwrap();
    let (si, fi) = (info(&slow), info(&fast));
    assert_eq!(
        (si.speed_fraction, si.strike_speed_fraction),
        (SPEED_FRACTION, SPEED_FRACTION)
    );
    assert_eq!((fi.speed_fraction, fi.strike_speed_fraction), (SPEED_FRACTION, 0.7));
    assert!(fi.max_speed_ratio <= 1.0 + 1e-9, "{}", fi.max_speed_ratio);
    // The shift-in is the same.
    let (sf, ff) = (slow.reference.frames(), fast.reference.frames());
    let shift = sf.iter().take_while(|f| f.t_s <= si.phase_ends_s[0]).count();
    assert!(shift > 10);
    for (a, b) in sf[..shift].iter().zip(&ff[..shift]) {
        assert_eq!((a.t_s, a.q), (b.t_s, b.q));
    }
    // The bounds, per interval.
    let (lift_end, strike) = (fi.handover_s[0][1], fast.reference.meta.retarget.strike_time_s);
    let mut over_default = 0;
    for w in ff.windows(2) {
        let dt = w[1].t_s - w[0].t_s;
        let in_strike = w[0].t_s >= lift_end - 1e-9 && w[1].t_s <= strike + 1e-9;
        let f = if in_strike { 0.7 } else { SPEED_FRACTION };
        for (j, joint) in cfg.joints.iter().enumerate() {
            let v = (w[1].q[j] - w[0].q[j]).abs() / dt;
            let bound = f * joint.motor.no_load_speed_rad_s;
            assert!(
                v <= bound * (1.0 + 1e-9),
                "{} at {} s moves at {v:.2} rad/s, bound {bound:.2}",
                joint.name,
                w[0].t_s
            );
            if v > SPEED_FRACTION * joint.motor.no_load_speed_rad_s * 1.05 {
                assert!(in_strike);
                over_default += 1;
            }
        }
    }
    assert!(
        over_default > 0,
        "no joint of the strike moves faster than the default bound"
    );
    let strike_s = |b: &Balanced| b.reference.meta.retarget.strike_time_s - info(b).handover_s[0][1];
    assert!(
        strike_s(&fast) < 0.8 * strike_s(&slow),
        "lift-off to strike {:.3} s against {:.3} s",
        strike_s(&fast),
        strike_s(&slow)
    );
    // Refused.
    for (o, what) in [
        (
            BalanceOptions {
                strike_speed_fraction: 0.0,
                ..opts.clone()
            },
            "strike speed fraction 0",
        ),
        (
            BalanceOptions {
                strike_speed_fraction: 1.5,
                ..opts.clone()
            },
            "strike speed fraction 1.5",
        ),
        (
            BalanceOptions {
                strike_speed_fraction: f64::NAN,
                ..opts.clone()
            },
            "strike speed fraction NaN",
        ),
        (
            BalanceOptions {
                arm_weight: -0.1,
                ..opts.clone()
            },
            "arm weight -0.1",
        ),
        (
            BalanceOptions {
                arm_weight: f64::INFINITY,
                ..opts.clone()
            },
            "arm weight inf",
        ),
    ] {
        let e = retarget_balanced(&clip, &cfg, &model, &o).unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
}

#[test]
fn support_foot_stays_fixed_and_flat_the_com_inside_the_pads_and_the_legs_apart() {
    for clip in clips() {
        let (cfg, model, b) = balanced(&clip);
        let rig = Rig::new(&cfg, &model).unwrap();
        let info = b.reference.meta.retarget.balance.clone().unwrap();
        let [_, swing_end, _] = info.phase_ends_s;
        let swing_start = info.phase_ends_s[0];
        let (sup, both) = (rig.support_area(), rig.double_support_area());
        // The pads' span of issue 10: x -0.046..+0.110 m, y +-0.034 m about the ankle.
        assert!(
            ((sup[1] - sup[0]) - 0.156).abs() < 0.002 && ((sup[3] - sup[2]) - 0.068).abs() < 0.002,
            "{sup:?}"
        );
        let mut single = 0;
        for f in b.reference.frames() {
            let poses = model.forward_kinematics(&f.root, &f.q);
            let (slip, tilt) = rig.foot_offset(&poses, 0);
            assert!(
                slip <= FOOT_SLIP_TOL_M,
                "{}: support foot slips {slip} m at {} s",
                clip.id,
                f.t_s
            );
            assert!(
                tilt.to_degrees() <= FOOT_TILT_TOL_DEG,
                "{}: support foot tilts {} deg at {} s",
                clip.id,
                tilt.to_degrees(),
                f.t_s
            );
            let com = model.com(&poses);
            let in_swing = f.t_s > swing_start + 1e-9 && f.t_s <= swing_end + 1e-9;
            if in_swing {
                single += 1;
                let m = Rig::margin(&sup, &com);
                assert!(
                    m >= COM_MARGIN_M - HINGE_TOL_M,
                    "{}: CoM {m:.4} m inside the support pads at {} s, need {COM_MARGIN_M}",
                    clip.id,
                    f.t_s
                );
                let d = rig.leg_clearance(&poses);
                // In the lift-off and the set-down the legs go from their standing
                // distance to LEG_CLEARANCE_M (and back): never closer than standing.
                let handover = info
                    .handover_s
                    .iter()
                    .any(|[a, b]| f.t_s >= *a - 1e-9 && f.t_s <= *b + 1e-9);
                let need = if handover {
                    info.stance_leg_clearance_m.min(LEG_CLEARANCE_M)
                } else {
                    LEG_CLEARANCE_M
                };
                assert!(
                    d >= need - HINGE_TOL_M,
                    "{}: legs {d:.4} m apart at {} s, need {need:.4}",
                    clip.id,
                    f.t_s
                );
            } else {
                assert!(
                    Rig::margin(&both, &com) >= 0.0,
                    "{}: CoM outside both feet at {} s",
                    clip.id,
                    f.t_s
                );
                let (k, _) = rig.foot_offset(&poses, 1);
                assert!(
                    k <= KICK_FOOT_TOL_M,
                    "{}: kicking foot {k} m off its stance at {} s",
                    clip.id,
                    f.t_s
                );
            }
        }
        assert!(single >= 5, "{}: {single} single-support frames", clip.id);
    }
}

#[test]
fn the_kicking_foot_goes_through_the_ball() {
    for clip in clips() {
        let (_, model, b) = balanced(&clip);
        let ball = Point3::from(b.reference.meta.retarget.ball_m);
        assert!((ball.z - BALL_RADIUS_M).abs() < 1e-12, "the ball rests on the ground");
        let deepest = b
            .reference
            .frames()
            .iter()
            .map(|f| (f.robot_points[Keypoint::RightToe.index()] - ball).norm() - BALL_RADIUS_M)
            .fold(f64::INFINITY, f64::min);
        // As deep as asked, or as deep as the toe's height at the kick allows (the ball's
        // centre right under or over the toe).
        let r = &b.reference.meta.retarget;
        let kick = b
            .reference
            .frames()
            .iter()
            .find(|f| f.t_s == r.strike_time_s)
            .expect("a frame at the kick instant");
        let dz = (kick.robot_points[Keypoint::RightToe.index()].z - BALL_RADIUS_M).abs();
        let depth = BALL_PENETRATION_M.min(BALL_RADIUS_M - dz);
        assert!(
            depth > 0.02,
            "{}: the toe {dz:.3} m off the ball's centre height",
            clip.id
        );
        assert!(
            deepest <= -(depth - 0.005),
            "{}: the toe gets to {deepest:.3} m of the ball's surface, {depth:.3} m asked",
            clip.id
        );
        // ... and the ball does not touch the robot standing in the first frame.
        let f0 = &b.reference.frames()[0];
        let poses = model.forward_kinematics(&f0.root, &f0.q);
        for (l, link) in model.links.iter().enumerate() {
            let d = (poses[l].translation.vector - ball.coords).norm();
            assert!(d > BALL_RADIUS_M, "{}: link {} inside the ball", clip.id, link.name);
        }
    }
}

#[test]
fn gains_stiffen_the_support_leg_until_both_feet_are_down() {
    let (cfg, _, b) = balanced(&synthetic_kick());
    b.gains.validate(&cfg).unwrap();
    let info = b.reference.meta.retarget.balance.as_ref().unwrap();
    let single = b.gains.at(0.5 * (info.phase_ends_s[0] + info.phase_ends_s[1]));
    let relaxed = b.gains.at(b.reference.duration_s());
    for (j, joint) in cfg.joints.iter().enumerate() {
        let left_leg =
            joint.name.starts_with("Left") && !joint.name.contains("Shoulder") && !joint.name.contains("Elbow");
        if left_leg {
            assert_eq!(single.p_gain[j], marta_runtime::gains::MAX_P_GAIN, "{}", joint.name);
        }
        assert_eq!(
            relaxed.p_gain[j],
            marta_runtime::gains::configured_p_gains(&cfg)[j],
            "{}",
            joint.name
        );
    }
    assert!(info.phase_ends_s[2] < b.reference.duration_s());
    // Every phase damps every MX servo (D), none of the AX-12s (no D gain).
    let configured = marta_runtime::gains::configured_p_gains(&cfg);
    for ph in &b.gains.phases {
        let d = ph
            .d_gain
            .unwrap_or_else(|| panic!("phase {} carries no D gains", ph.name));
        for (j, joint) in cfg.joints.iter().enumerate() {
            let want = if configured[j] == 0 {
                0
            } else {
                marta_sim::motion::balance::KICK_D_GAIN
            };
            assert_eq!(d[j], want, "phase {}, {}", ph.name, joint.name);
        }
    }
}

/// Ignored until D = 192 (`KICK_D_GAIN`): at D = 128 the third seed fell in the sideways
/// sway the strike starts.
#[test]
fn open_loop_replay_of_the_balanced_synthetic_kick_stays_up_and_hits() {
    let (cfg, _, b) = balanced(&synthetic_kick());
    let rep = replay::open_loop(&b.reference, Arc::new(cfg), 3, 7, 2).unwrap();
    assert_eq!(rep.per_episode.len(), 3);
    assert_eq!(rep.upright_pct, 100.0, "{:#?}", rep.per_episode);
    assert_eq!(rep.hit_pct, 100.0, "{:#?}", rep.per_episode);
    assert!(rep.min_com_margin_m >= 0.0);
    let _ = balance::COM_MARGIN_M;
    let _ = JOINT_COUNT;
}

#[test]
fn open_loop_replay_is_seeded_and_sees_the_deepmimic_reference_fall() {
    // Today's DeepMimic reference (per-joint IK) played open-loop: measured over 50
    // seeds, 0 % upright and 100 % hit (sim/data/motion/README.md). Two seeds here, on
    // two threads and on one: the same numbers.
    let cfg = Arc::new(cfg());
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/motion/kick_ref.json");
    let r = marta_sim::motion::ReferenceMotion::load(&path).unwrap();
    let a = replay::open_loop(&r, cfg.clone(), 2, 3, 2).unwrap();
    let b = replay::open_loop(&r, cfg, 2, 3, 1).unwrap();
    assert_eq!(a.per_episode, b.per_episode);
    assert!(!a.gain_profile, "kick_ref.json carries no gain profile");
    assert_eq!(a.upright_pct, 0.0, "{:#?}", a.per_episode);
    assert_eq!(a.hit_pct, 100.0, "{:#?}", a.per_episode);
    for e in &a.per_episode {
        // Struck, not grazed: twice the hit threshold. On the turf ball (rolling
        // resistance, issue 12) seeds 3 and 4 roll it 8 and 4 cm; it went > 0.1 m under
        // the old air-acting damping.
        assert!(e.tilted_at_s.is_some() && e.ball_travel_m > 0.02, "{e:?}");
    }
}

/// The committed balanced reference is one this robot accepts: it carries the contract's
/// robot hash (the balanced retarget once wrote the whole-file fingerprint, which
/// `check_robot` refuses).
#[test]
fn the_committed_video_reference_fits_the_robot() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/motion/6_freekick_ref.json");
    marta_sim::motion::reference::ReferenceMotion::load_checked(&path, &cfg).unwrap();
}

/// `BallPlacement::FastestLow` places the ball where the swing's toe meets it low and
/// fast (module doc, 7) and changes nothing else. 6_freekick's
/// (`policies/experiments/video-strike-prior/reference.json`, `marta motion retarget
/// --method balanced --ball fastest-low`; runtime/cli/tests/from_video.rs makes it again):
/// at the strike frame the toe is between `BALL_PENETRATION_M` and `STRIKE_TOE_MAX_Z_M`
/// high (below the ball's centre), `BALL_PENETRATION_M` inside the ball, moving forward
/// at more than 0.5 m/s (0.89), in single support, and the frames and gains are the
/// committed kick-instant reference's (at the human's kick instant the solved toe is
/// 0.138 m high, above the ball's centre). The DeepMimic kick's swing has no such frame:
/// it keeps the kick instant.
#[test]
fn the_fastest_low_ball_is_met_low_and_moving_forward_and_moves_nothing_else() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let load = |p: &str| marta_sim::motion::reference::ReferenceMotion::load_checked(&dir.join(p), &cfg).unwrap();
    let fast = load("../policies/experiments/video-strike-prior/reference.json");
    let at_kick = load("data/motion/6_freekick_ref.json");
    let info = &fast.meta.retarget;
    let frames = fast.frames();
    let i = frames
        .iter()
        .position(|f| f.t_s == info.strike_time_s)
        .expect("a strike frame");
    let toe = |i: usize| frames[i].robot_points[Keypoint::RightToe.index()];
    assert!(
        (BALL_PENETRATION_M..=STRIKE_TOE_MAX_Z_M).contains(&toe(i).z),
        "the toe {:.3} m high at the strike",
        toe(i).z
    );
    let ball = Point3::from(info.ball_m);
    let depth = BALL_RADIUS_M - (toe(i) - ball).norm();
    assert!(
        (depth - BALL_PENETRATION_M).abs() < 1e-9,
        "the toe {depth:.4} m inside the ball"
    );
    let v = (toe(i + 1) - toe(i - 1)) / (frames[i + 1].t_s - frames[i - 1].t_s);
    assert!(v.x > 0.5, "the toe moves forward at {:.3} m/s at the strike", v.x);
    let b = info.balance.as_ref().expect("a balanced reference");
    assert!(
        info.strike_time_s > b.handover_s[0][1] && info.strike_time_s < b.handover_s[1][0],
        "the strike at {} s is not in the swing: {:?}",
        info.strike_time_s,
        b.handover_s
    );
    assert!(info.strike_time_s < at_kick.meta.retarget.strike_time_s);
    assert_eq!(fast.gains(), at_kick.gains());
    assert_eq!(frames.len(), at_kick.frames().len());
    for (a, b) in frames.iter().zip(at_kick.frames()) {
        assert_eq!((a.t_s, a.q), (b.t_s, b.q));
    }
    // No qualifying frame: the kick instant's ball.
    let clip = deepmimic::kick_clip();
    let (cfg, model, at_kick) = balanced(&clip);
    let opts = BalanceOptions {
        ball: BallPlacement::FastestLow,
        ..BalanceOptions::default()
    };
    let fast = retarget_balanced(&clip, &cfg, &model, &opts).unwrap();
    assert_eq!(fast, at_kick);
}

/// The committed balanced video reference, played open-loop on four seeds: a kick of a
/// few seconds' swing, not tens (the time scaling slows each moment by what it needs),
/// that stays up through the lift-off and the strike, moves the ball on every seed and
/// ends standing on all four (measured over 50 seeds in sim/data/motion/README.md: 98 %
/// upright with D = 192 through the clip; at D = 128, 80 %, and two of these four). The reference before the lift-off phase
/// and the torque bound fell within a second of lift-off and was 41.7 s long; the one
/// before the sub-stepped solve and the compliant landing ended upright on no seed.
#[test]
fn open_loop_the_committed_video_kick_stands_through_the_lift_off_and_hits() {
    let cfg = Arc::new(cfg());
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/motion/6_freekick_ref.json");
    let r = marta_sim::motion::reference::ReferenceMotion::load_checked(&path, &cfg).unwrap();
    let info = r.meta.retarget.balance.clone().expect("a balanced reference");
    assert!(r.duration_s() <= 30.0, "{} s", r.duration_s());
    assert!(info.time_scale < 10.0, "{info:?}");
    let rep = replay::open_loop(&r, cfg, 4, 0, 2).unwrap();
    let upright = rep.per_episode.iter().filter(|e| e.upright).count();
    assert_eq!(upright, 4, "{upright} of 4 upright: {:#?}", rep.per_episode);
    for e in &rep.per_episode {
        assert!(e.hit, "{e:?}");
        let strike = replay::OPEN_LOOP_RAMP_S + r.meta.retarget.strike_time_s;
        assert!(
            e.tilted_at_s.is_none_or(|t| t > strike),
            "tilted past the upright bound before the strike at {strike} s: {e:?}"
        );
    }
}

/// `marta motion replay --trace` is the tool that says why a reference falls: it traces
/// the seed it is given (it traced seed 0 whatever the command's `--seed`), prints the
/// reference's own torso tilt beside the robot's, and the support foot's roll, pitch,
/// slip and yaw on the ground (the 6_freekick strike twists the support foot 3 degrees;
/// sim/data/motion/README.md). Standing, before the clip, the support foot is flat and
/// where it stood.
#[test]
fn the_open_loop_trace_follows_its_seed_and_shows_the_support_foot() {
    let (cfg, _, b) = balanced(&synthetic_kick());
    let cfg = Arc::new(cfg);
    let trace = |seed: u64| -> String {
        let mut out = Vec::new();
        replay::trace_episode(&b.reference, &cfg, seed, &mut out).unwrap();
        String::from_utf8(out).unwrap()
    };
    let (a, other) = (trace(1), trace(2));
    assert_ne!(a, other, "the trace ignores its seed");
    let num = |line: &str, key: &str| -> f64 {
        let rest = &line[line.find(key).unwrap_or_else(|| panic!("no {key:?} in {line:?}")) + key.len()..];
        rest.split_whitespace()
            .next()
            .unwrap()
            .trim_start_matches('(')
            .parse()
            .unwrap()
    };
    let mut standing = 0;
    let mut in_clip = 0;
    for line in a.lines().filter(|l| l.starts_with("t ")) {
        let (roll, pitch) = (num(line, "support foot roll "), num(line, " pitch "));
        if line.contains("clip - ") && num(line, "t ") < 0.9 {
            standing += 1;
            assert!(roll.abs() < 0.5 && pitch.abs() < 0.5, "{line}");
            assert!(
                num(line, "slip ").abs() < 3.0 && num(line, " yaw ").abs() < 0.5,
                "{line}"
            );
        } else if !line.contains("clip - ") {
            in_clip += 1;
            let ref_tilt = num(line, " ref ");
            let ref_tilt = if line.contains(" ref (") {
                num(&line[line.find("tilt ").unwrap()..], " ref ")
            } else {
                ref_tilt
            };
            assert!((0.0..=30.0).contains(&ref_tilt), "{line}");
        }
    }
    assert!(
        standing >= 5 && in_clip >= 10,
        "{standing} standing and {in_clip} clip lines:\n{a}"
    );
}
