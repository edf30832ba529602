//! Retarget clips with the balanced optimisation and replay each open-loop over seeded
//! episodes: one line per clip (the table of `sim/data/motion/README.md`).
//!
//! `cargo run -p marta-sim --example feasibility -- [--episodes 50] [--seed 0]
//!     [--out-dir DIR] [--ik-deepmimic] CLIP...` where CLIP is `deepmimic-kick` or a
//! landmark file (`sim/data/motion/video/*.landmarks.json`, when the loader is built in).
use std::path::{Path, PathBuf};
use std::sync::Arc;

use marta_sim::model::RobotModel;
use marta_sim::motion::balance::{retarget_balanced, BalanceOptions};
use marta_sim::motion::{deepmimic, replay, KeypointClip, ReferenceMotion};

fn load(arg: &str) -> Result<KeypointClip, String> {
    if arg == deepmimic::KICK_ID {
        return Ok(deepmimic::kick_clip());
    }
    load_file(Path::new(arg))
}

fn load_file(p: &Path) -> Result<KeypointClip, String> {
    marta_sim::motion::landmarks::load_clip(p).map_err(|e| e.to_string())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut take = |name: &str| -> Option<String> {
        let i = args.iter().position(|a| a == name)?;
        let v = args.get(i + 1).cloned();
        args.drain(i..(i + 2).min(args.len()));
        v
    };
    let episodes: usize = take("--episodes").and_then(|s| s.parse().ok()).unwrap_or(50);
    let seed: u64 = take("--seed").and_then(|s| s.parse().ok()).unwrap_or(0);
    let out_dir = take("--out-dir").map(PathBuf::from);
    let ik = args
        .iter()
        .position(|a| a == "--ik-deepmimic")
        .map(|i| args.remove(i))
        .is_some();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Arc::new(marta_config::config::load(root.join("firmware-config/marta.toml"))?);
    let model = RobotModel::new(&cfg)?;
    if ik {
        let r = ReferenceMotion::load(&root.join("sim/data/motion/kick_ref.json"))?;
        let rep = replay::open_loop(&r, cfg.clone(), episodes, seed, 2)?;
        println!(
            "| kick_ref.json (DeepMimic, per-joint IK) | given | right | {:.2} s | 1 | {:.0} % | {:.0} % | {:.3} m | pose RMSE {:.1} deg |",
            r.duration_s(),
            rep.upright_pct,
            rep.hit_pct,
            rep.ball_travel_m,
            rep.pose_rmse_deg
        );
    }
    for a in &args {
        let started = std::time::Instant::now();
        let clip = match load(a) {
            Ok(c) => c,
            Err(e) => {
                println!("| {a} | refused: {e} | | | | | | | |");
                continue;
            }
        };
        let b = match retarget_balanced(&clip, &cfg, &model, &BalanceOptions::default()) {
            Ok(b) => b,
            Err(e) => {
                println!("| {} | refused: {e} | | | | | | | |", clip.id);
                continue;
            }
        };
        let solve_s = started.elapsed().as_secs_f64();
        if let Some(d) = &out_dir {
            b.reference.save(&d.join(format!("{}_ref.json", clip.id)))?;
        }
        if std::env::var("FEAS_DEBUG").is_ok() {
            debug_episode(&b.reference, &cfg)?;
        }
        let info = b.reference.meta.retarget.balance.clone().expect("a balanced reference");
        let rep = replay::open_loop(&b.reference, cfg.clone(), episodes, seed, 2)?;
        println!(
            "| {} | given | {}{} | {:.2} s | {:.2} | {:.0} % | {:.0} % | {:.3} m | min CoM margin {:.1} mm, legs {:.1} mm apart, pose RMSE {:.1} deg, solve {:.1} s |",
            clip.id,
            info.events.kicking_foot_in_clip.name(),
            if info.events.mirrored { " (mirrored)" } else { "" },
            b.reference.duration_s(),
            info.time_scale,
            rep.upright_pct,
            rep.hit_pct,
            rep.ball_travel_m,
            rep.min_com_margin_m * 1e3,
            info.min_leg_clearance_m * 1e3,
            rep.pose_rmse_deg,
            solve_s
        );
        for e in rep.per_episode.iter().filter(|e| !e.upright || !e.hit).take(3) {
            eprintln!(
                "  {}: seed {} upright {} hit {} tilt {:.1} max tilt {:.1} fall ratio {:.2} tilted at {:?} s (clip from {} s)",
                clip.id,
                e.seed,
                e.upright,
                e.hit,
                e.tilt_deg,
                e.max_tilt_deg,
                e.min_fall_ratio,
                e.tilted_at_s,
                replay::OPEN_LOOP_RAMP_S
            );
        }
    }
    Ok(())
}

/// `FEAS_DEBUG=1`: one episode's CoM and tilt every 0.1 s beside the reference's CoM.
pub fn debug_episode(
    r: &ReferenceMotion,
    cfg: &Arc<marta_config::RobotConfig>,
) -> Result<(), Box<dyn std::error::Error>> {
    let model = Arc::new(RobotModel::new(cfg)?);
    let probe = marta_sim::eval_support::EvalProbe::new(cfg, &model)?;
    let mut k = 0;
    replay::open_loop_episode_with(r, cfg, &model, &probe, 0, 0, &mut |robot, clip_t| {
        if k % 25 == 0 {
            if let Some(t) = clip_t {
                let rq = r.sample(t.min(r.duration_s() - 1e-9)).q;
                let errs: Vec<String> = (0..rq.len())
                    .map(|j| (j, robot.joint_state(j).angle - rq[j]))
                    .filter(|(_, e)| e.abs() > 0.01)
                    .map(|(j, e)| format!("{}:{:.1}", cfg.joints[j].name, e.to_degrees()))
                    .collect();
                eprintln!("   joint errors (deg): {}", errs.join(" "));
            }
        }
        if k % 5 == 0 {
            let c = robot.com();
            let s = probe.snapshot(robot);
            let rc = clip_t.map(|t| r.sample(t.min(r.duration_s() - 1e-9)).com);
            let pel = robot.link_pose(0).rotation.euler_angles();
            eprintln!(
                "t {:.2} clip {:?} com ({:.3} {:.3} {:.3}) ref {:?} tilt {:.1} pelvis rpy ({:.1} {:.1} {:.1})",
                robot.time_s(),
                clip_t.map(|t| (t * 100.0).round() / 100.0),
                c.x,
                c.y,
                c.z,
                rc.map(|p| [(p.x * 1e3).round() / 1e3, (p.y * 1e3).round() / 1e3]),
                s.tilt_rad.to_degrees(),
                pel.0.to_degrees(),
                pel.1.to_degrees(),
                pel.2.to_degrees()
            );
        }
        k += 1;
    })?;
    Ok(())
}
