//! The zero-moment point (ZMP) of a motion: where on flat ground the contact force must
//! act for the motion to happen, from every link's mass, CoM acceleration and rate of
//! angular momentum (Vukobratovic; Kajita et al., "Introduction to Humanoid Robotics",
//! eq. 3.43 with the links' inertia). A motion is dynamically balanced on its support
//! feet when its ZMP stays inside their pads' area: a statically balanced pose sequence
//! (CoM over the pads) played fast puts the ZMP outside them, and the foot rolls over
//! its edge even when every joint tracks.
//!
//! ```text
//! x_zmp = (sum m (z'' + g) x - sum m x'' z - sum Hdot_y) / sum m (z'' + g)
//! y_zmp = (sum m (z'' + g) y - sum m y'' z + sum Hdot_x) / sum m (z'' + g)
//! ```
//!
//! Derivatives are finite differences over the (non-uniform) frame times: accelerations by
//! the three-point formula, the angular momentum `R I R^T w` at each interval's middle
//! and its rate between the middles. The first and last frame take their neighbour's.

use marta_config::JOINT_COUNT;
use nalgebra::{Isometry3, Matrix3, Point2, Vector3};

use crate::model::RobotModel;
use crate::robot::GRAVITY;

/// One frame of a motion: time (s), floating base, joint angles (joint order).
pub type MotionFrame = (f64, Isometry3<f64>, [f64; JOINT_COUNT]);

/// The ZMP and the CoM's ground projection of every frame, world, m.
#[derive(Debug, Clone, PartialEq)]
pub struct ZmpTrack {
    /// ZMP per frame.
    pub zmp: Vec<Point2<f64>>,
    /// CoM ground projection per frame.
    pub com: Vec<Point2<f64>>,
}

/// The ZMP of `frames` (at least 3, times increasing).
pub fn zmp_track(model: &RobotModel, frames: &[MotionFrame]) -> ZmpTrack {
    let n = frames.len();
    let poses: Vec<Vec<Isometry3<f64>>> = frames
        .iter()
        .map(|(_, root, q)| model.forward_kinematics(root, q))
        .collect();
    let nl = model.links.len();
    // Link CoMs, world.
    let com_l: Vec<Vec<Vector3<f64>>> = poses
        .iter()
        .map(|p| (0..nl).map(|l| (p[l] * model.links[l].com).coords).collect())
        .collect();
    // Angular momentum of each link about its CoM over each interval (i, i + 1).
    let h_mid: Vec<Vector3<f64>> = (0..n.saturating_sub(1))
        .map(|i| {
            let dt = (frames[i + 1].0 - frames[i].0).max(1e-9);
            let mut h = Vector3::zeros();
            for ((p0, p1), link) in poses[i].iter().zip(&poses[i + 1]).zip(&model.links) {
                let (r0, r1) = (p0.rotation, p1.rotation);
                let w = (r1 * r0.inverse()).scaled_axis() / dt;
                let r = r0.slerp(&r1, 0.5).to_rotation_matrix();
                let i_world: Matrix3<f64> = r.matrix() * link.inertia * r.matrix().transpose();
                h += i_world * w;
            }
            h
        })
        .collect();
    let mut zmp = Vec::with_capacity(n);
    let mut com = Vec::with_capacity(n);
    let total: f64 = model.links.iter().map(|l| l.mass).sum();
    for i in 0..n {
        let c: Vector3<f64> = (0..nl).map(|l| com_l[i][l] * model.links[l].mass).sum::<Vector3<f64>>() / total;
        com.push(Point2::new(c.x, c.y));
        if n < 3 {
            zmp.push(Point2::new(c.x, c.y));
            continue;
        }
        let k = i.clamp(1, n - 2);
        let (h1, h2) = (
            (frames[k].0 - frames[k - 1].0).max(1e-9),
            (frames[k + 1].0 - frames[k].0).max(1e-9),
        );
        let hdot = (h_mid[k] - h_mid[k - 1]) / (0.5 * (h1 + h2));
        let (mut num_x, mut num_y, mut den) = (0.0, 0.0, 0.0);
        for (l, link) in model.links.iter().enumerate() {
            let m = link.mass;
            let p = com_l[i][l];
            let a =
                2.0 * (com_l[k + 1][l] * h1 - com_l[k][l] * (h1 + h2) + com_l[k - 1][l] * h2) / (h1 * h2 * (h1 + h2));
            let fz = m * (a.z + GRAVITY);
            num_x += fz * p.x - m * a.x * p.z;
            num_y += fz * p.y - m * a.y * p.z;
            den += fz;
        }
        num_x -= hdot.y;
        num_y += hdot.x;
        zmp.push(if den > 1e-6 {
            Point2::new(num_x / den, num_y / den)
        } else {
            // The contact cannot push: the motion asks for a free fall.
            Point2::new(f64::NAN, f64::NAN)
        });
    }
    ZmpTrack { zmp, com }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> (marta_config::config::RobotConfig, RobotModel) {
        let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
        let m = RobotModel::new(&cfg).unwrap();
        (cfg, m)
    }

    #[test]
    fn a_still_pose_has_its_zmp_at_its_com() {
        let (cfg, m) = model();
        let q = cfg.neutral_pose();
        let root = m.standing_root(&q);
        let frames: Vec<MotionFrame> = (0..5).map(|i| (0.02 * i as f64, root, q)).collect();
        let z = zmp_track(&m, &frames);
        for (a, b) in z.zmp.iter().zip(&z.com) {
            assert!((a - b).norm() < 1e-9, "{a} {b}");
        }
    }

    #[test]
    fn accelerating_the_body_forward_moves_the_zmp_back() {
        // The whole robot translated with x = a t^2 / 2: the ground must push it forward,
        // so the ZMP lies behind the CoM by a * z_com / g.
        let (cfg, m) = model();
        let q = cfg.neutral_pose();
        let root = m.standing_root(&q);
        let acc = 1.0;
        let frames: Vec<MotionFrame> = (0..5)
            .map(|i| {
                let t = 0.05 * i as f64;
                (t, Isometry3::translation(0.5 * acc * t * t, 0.0, 0.0) * root, q)
            })
            .collect();
        let z = zmp_track(&m, &frames);
        let c = m.com(&m.forward_kinematics(&root, &q));
        let expect = -acc * c.z / GRAVITY;
        for (a, b) in z.zmp.iter().zip(&z.com) {
            assert!(((a.x - b.x) - expect).abs() < 1e-6, "{} vs {expect}", a.x - b.x);
            assert!((a.y - b.y).abs() < 1e-9);
        }
    }
}
