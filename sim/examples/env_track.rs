//! Roll out the kick environment with the open-loop reference-tracking action (the
//! Procedure-1 angles of the next control instant, as goal positions) and print each
//! step's reward terms: what an untrained "follow the reference" policy gets.
//!
//! `cargo run --release -p marta-sim --example env_track -- [EXP-01] [seconds] [no-rsi]`
use std::sync::Arc;

use marta_runtime::contract::{ActionMap, ACTION_SIZE, OBS_SIZE};
use marta_sim::env::{EnvConfig, KickEnv, Preset, CRITIC_SIZE};
use marta_sim::motion::reference::ReferenceMotion;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let preset = args.get(1).and_then(|s| Preset::parse(s)).unwrap_or(Preset::Exp01);
    let seconds: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let rsi = !args.iter().any(|a| a == "no-rsi");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Arc::new(marta_config::config::load(root.join("firmware-config/marta.toml"))?);
    let reference = Arc::new(ReferenceMotion::load(&root.join("sim/data/motion/kick_ref.json"))?);
    let ec = EnvConfig {
        preset,
        timeout_s: seconds,
        rsi,
        ..EnvConfig::default()
    };
    let mut env = KickEnv::new(cfg.clone(), reference.clone(), ec)?;
    let map = ActionMap::new(&cfg);
    let (mut a_obs, mut c_obs) = ([0f32; OBS_SIZE], [0f32; CRITIC_SIZE]);
    for seed in 0..5 {
        env.reset_into(Some(seed), &mut a_obs, &mut c_obs);
        let t0 = env.last_info().reference_time_s;
        let mut ret = 0.0;
        let mut n = 0;
        let mut sums = [0.0; 6];
        loop {
            let t = t0 + (n + 1) as f64 * env.control_period_s();
            let q = reference.sample(t).q.map(|v| v as f32);
            let mut a = [0f32; ACTION_SIZE];
            map.to_action(&q, &mut a);
            let info = env.step_into(&a, &mut a_obs, &mut c_obs);
            ret += info.reward;
            for (s, v) in sums.iter_mut().zip(info.terms.values()) {
                *s += v;
            }
            n += 1;
            if info.terminated || info.truncated {
                println!(
                    "seed {seed} t0 {t0:.2}: {n} steps {:.2} s return {ret:.1} mean terms {:?} term {} trunc {} hit {} travel {:.2} min_fb {:.3} tilt {:.1} deg fall {:.2}",
                    info.time_s,
                    sums.map(|s| (s / n as f64 * 100.0).round() / 100.0),
                    info.terminated,
                    info.truncated,
                    info.hit,
                    info.ball_travel_m,
                    info.min_foot_ball_m,
                    info.tilt_rad.to_degrees(),
                    info.min_fall_ratio
                );
                break;
            }
        }
    }
    Ok(())
}
