//! Landmark files (`marta-landmarks/1`, `motion::landmarks`) on the committed fixtures:
//! `sim/data/motion/video/<clip>.landmarks.json`, made by `tools/pose/extract_pose.py`
//! from the SoccerKicks videos (no pose model is needed here).

use std::path::PathBuf;

use marta_sim::model::RobotModel;
use marta_sim::motion::landmarks::{self, landmark_index, Landmarks, CONTACT_BAND_M, LANDMARK_COUNT};
use marta_sim::motion::{Keypoint, RetargetOptions};

fn fixture(clip: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("data/motion/video/{clip}.landmarks.json"))
}

/// The eight clips of `shared/data/soccerkicks/VideoClips/`: front, side and back views,
/// men, women and children, 25 to 121 frames.
const CLIPS: [&str; 8] = [
    "6_freekick",
    "19_freekick",
    "18_freekick",
    "12_penalty",
    "25_freekick1",
    "11_freekick",
    "5_penalty5",
    "10_penalty1",
];

fn lm(name: &str) -> usize {
    landmark_index(name).unwrap()
}

#[test]
fn the_6_freekick_fixture_has_the_shape_of_the_video() {
    let l = Landmarks::load(&fixture("6_freekick")).unwrap();
    assert_eq!(l.video_file, "6_freekick.mp4");
    // The committed video's hash (sim/data/video/PROVENANCE.md).
    assert_eq!(
        l.video_sha256,
        "2dabb1d7e0289950a021243346bb5b80d603d30849edb01d72a35f9496bffdf6"
    );
    assert_eq!((l.len(), l.width, l.height), (36, 854, 480));
    assert!((l.fps - 30000.0 / 1001.0).abs() < 1e-6, "{}", l.fps);
    assert!(l.estimator.contains("0.10.14"), "{}", l.estimator);
    assert!(l.frames.iter().all(|f| f.detected && !f.filled));
    for f in &l.frames {
        assert_eq!(f.world.len(), LANDMARK_COUNT);
        // 2D landmarks of the body inside the frame.
        for j in [lm("left_hip"), lm("right_ankle"), lm("nose")] {
            let [u, v] = f.image[j];
            assert!((0.0..854.0).contains(&u) && (0.0..480.0).contains(&v), "{u} {v}");
        }
    }
}

#[test]
fn axes_are_z_up_with_the_hips_at_the_origin_before_translation() {
    for clip in CLIPS {
        let l = Landmarks::load(&fixture(clip)).unwrap();
        for f in 0..l.len() {
            let w = l.world_z_up(f);
            let mid_hip = (w[lm("left_hip")].coords + w[lm("right_hip")].coords) * 0.5;
            assert!(mid_hip.norm() < 0.02, "{clip} frame {f}: hips at {mid_hip}");
            // The nose well above the hips, the support ankle well below (the kicking one
            // may swing up to hip height).
            let (nose, la, ra) = (w[lm("nose")].z, w[lm("left_ankle")].z, w[lm("right_ankle")].z);
            assert!(
                nose > 0.3 && la.min(ra) < -0.35,
                "{clip} frame {f}: nose {nose}, ankles {la} {ra}"
            );
        }
    }
}

#[test]
fn the_support_foot_stays_fixed_and_on_the_ground_while_it_is_the_only_contact() {
    let mut single_support = [0_usize; 2];
    for clip in CLIPS {
        let l = Landmarks::load(&fixture(clip)).unwrap();
        let t = l.root_track();
        assert_eq!(t.root.len(), l.len());
        assert!(t.root[0].x == 0.0 && t.root[0].y == 0.0, "{clip}: {}", t.root[0]);
        let world = |f: usize| l.world_z_up(f).map(|p| p + t.root[f]);
        for f in 1..l.len() {
            for (side, (heel, toe)) in [("left_heel", "left_foot_index"), ("right_heel", "right_foot_index")]
                .into_iter()
                .enumerate()
            {
                let w_side = |f: usize| {
                    if side == 0 {
                        t.left_weight[f]
                    } else {
                        1.0 - t.left_weight[f]
                    }
                };
                if w_side(f - 1) < 1.0 || w_side(f) < 1.0 {
                    continue;
                }
                single_support[side] += 1;
                let (a, b) = (world(f - 1), world(f));
                // The foot's lower point at f - 1 does not move horizontally...
                let anchor = if a[lm(heel)].z <= a[lm(toe)].z {
                    lm(heel)
                } else {
                    lm(toe)
                };
                let slip = (b[anchor] - a[anchor]).xy().norm();
                assert!(slip < 1e-9, "{clip} frame {f}: support foot {side} slipped {slip} m");
                // ...and its sole is on the ground.
                let sole = b[lm(heel)].z.min(b[lm(toe)].z);
                assert!(sole.abs() < 1e-9, "{clip} frame {f}: sole at {sole} m");
            }
        }
        // No foot goes through the ground by more than the blend band.
        for f in 0..l.len() {
            let w = world(f);
            for k in ["left_heel", "right_heel", "left_foot_index", "right_foot_index"] {
                assert!(w[lm(k)].z > -CONTACT_BAND_M, "{clip} frame {f}: {k} at {}", w[lm(k)].z);
            }
        }
    }
    // Kicks have single support on each foot somewhere in these clips.
    assert!(single_support[0] > 20 && single_support[1] > 20, "{single_support:?}");
}

#[test]
fn the_root_translation_is_continuous() {
    let feet = ["left_heel", "left_foot_index", "right_heel", "right_foot_index"].map(lm);
    for clip in CLIPS {
        let l = Landmarks::load(&fixture(clip)).unwrap();
        let t = l.root_track();
        for f in 1..l.len() {
            // Each horizontal step of the root is a blend of the feet's own steps (relative
            // to the hips), never more: no jump when the support changes feet or passes
            // from heel to toe.
            let (a, b) = (l.world_z_up(f - 1), l.world_z_up(f));
            let most = feet.iter().map(|&j| (b[j] - a[j]).xy().norm()).fold(0.0, f64::max);
            let step = (t.root[f] - t.root[f - 1]).xy().norm();
            assert!(
                step <= most + 1e-12,
                "{clip} frame {f}: root step {step} m, feet moved at most {most} m"
            );
            // The height follows the support sole, blended over the contact band: it
            // changes by at most 4 times the larger change of the two soles' heights
            // (z = -(h_R - w d), d = h_R - h_L, and w d has slope <= 1.5 in d).
            let sole =
                |p: &[nalgebra::Point3<f64>; LANDMARK_COUNT], s: usize| p[feet[2 * s]].z.min(p[feet[2 * s + 1]].z);
            let dh = (0..2).map(|s| (sole(&b, s) - sole(&a, s)).abs()).fold(0.0, f64::max);
            let dz = (t.root[f].z - t.root[f - 1].z).abs();
            assert!(
                dz <= 4.0 * dh + 1e-12,
                "{clip} frame {f}: root height changed {dz} m, soles {dh} m"
            );
        }
    }
    // 6_freekick (a clean front view): a run-up, at most a sprint's speed.
    let l = Landmarks::load(&fixture("6_freekick")).unwrap();
    let t = l.root_track();
    let fastest = t.root.windows(2).map(|w| (w[1] - w[0]).norm()).fold(0.0, f64::max) * l.fps;
    assert!(fastest < 7.0, "{fastest} m/s");
    let travel = (t.root[l.len() - 1] - t.root[0]).xy().norm();
    assert!((0.2..1.5).contains(&travel), "6_freekick travels {travel} m");
}

#[test]
fn every_fixture_converts_to_a_clip_with_the_body_upright() {
    for clip in CLIPS {
        let c = landmarks::load_clip(&fixture(clip)).unwrap();
        assert_eq!(c.id, format!("video-{clip}"));
        assert!(c.source.contains("root=support-foot-contact"), "{}", c.source);
        assert!(!c.measured[Keypoint::Chest.index()] && !c.measured[Keypoint::Head.index()]);
        for f in 0..c.len() {
            let p = |k: Keypoint| c.point(f, k);
            assert!(p(Keypoint::Head).z > p(Keypoint::Neck).z, "{clip} frame {f}");
            assert!(p(Keypoint::Neck).z > p(Keypoint::Pelvis).z, "{clip} frame {f}");
            assert!(
                p(Keypoint::Pelvis).z > p(Keypoint::LeftAnkle).z.min(p(Keypoint::RightAnkle).z) + 0.4,
                "{clip} frame {f}"
            );
        }
    }
}

#[test]
fn the_6_freekick_clip_retargets_to_a_reference() {
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let model = RobotModel::new(&cfg).unwrap();
    let c = landmarks::load_clip(&fixture("6_freekick")).unwrap();
    let r = marta_sim::motion::retarget(&c, &cfg, &model, &RetargetOptions::default()).unwrap();
    assert_eq!(r.meta.clip_id, "video-6_freekick");
    assert!(r.meta.source.contains("sha256=2dabb1d7"), "{}", r.meta.source);
}
