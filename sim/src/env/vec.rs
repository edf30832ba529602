//! [`VecKickEnv`]: N kick environments stepped on a fixed number of threads.

use std::sync::Arc;

use marta_config::config::RobotConfig;
use marta_runtime::contract::{ACTION_SIZE, OBS_SIZE};

use super::{EnvConfig, EnvError, KickEnv, StepInfo, CRITIC_SIZE};
use crate::model::RobotModel;
use crate::motion::reference::ReferenceMotion;

/// N independent [`KickEnv`]s. `step` steps them all, `threads` at a time (scoped
/// threads over contiguous chunks), and resets an environment whose episode ended in
/// the same call (its final observations are kept in `final_*`, zero rows elsewhere). Environment `i` of a
/// vector seeded `s` is exactly a single environment seeded `s + i`.
pub struct VecKickEnv {
    envs: Vec<KickEnv>,
    threads: usize,
}

/// Output buffers of a vector step, one row per environment.
#[derive(Debug, Clone, PartialEq)]
pub struct VecBuffers {
    /// Actor observations, `n x OBS_SIZE`.
    pub actor: Vec<f32>,
    /// Critic observations, `n x CRITIC_SIZE`.
    pub critic: Vec<f32>,
    /// Per-step information.
    pub info: Vec<StepInfo>,
    /// Final actor observation of environments whose episode ended this step.
    pub final_actor: Vec<f32>,
    /// Final critic observation of environments whose episode ended this step.
    pub final_critic: Vec<f32>,
}

impl VecBuffers {
    /// Buffers for `n` environments.
    pub fn new(n: usize) -> Self {
        VecBuffers {
            actor: vec![0.0; n * OBS_SIZE],
            critic: vec![0.0; n * CRITIC_SIZE],
            info: vec![StepInfo::default(); n],
            final_actor: vec![0.0; n * OBS_SIZE],
            final_critic: vec![0.0; n * CRITIC_SIZE],
        }
    }
}

impl std::fmt::Debug for VecKickEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VecKickEnv")
            .field("n", &self.envs.len())
            .field("threads", &self.threads)
            .finish()
    }
}

fn rows<const N: usize>(v: &mut [f32]) -> impl Iterator<Item = &mut [f32; N]> {
    v.chunks_exact_mut(N).map(|c| c.try_into().expect("exact chunk"))
}

impl VecKickEnv {
    /// `n` environments sharing one model, stepped on `threads` threads (at least 1).
    pub fn new(
        cfg: Arc<RobotConfig>,
        reference: Arc<ReferenceMotion>,
        ec: EnvConfig,
        n: usize,
        threads: usize,
    ) -> Result<Self, EnvError> {
        if n == 0 {
            return Err(EnvError::Invalid(
                "a vector environment needs at least one environment".into(),
            ));
        }
        let model = Arc::new(RobotModel::new(&cfg)?);
        let envs = (0..n)
            .map(|_| KickEnv::with_model(cfg.clone(), model.clone(), reference.clone(), ec.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(VecKickEnv {
            envs,
            threads: threads.clamp(1, n),
        })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Never empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[KickEnv] {
        &self.envs
    }

    fn chunk(&self) -> usize {
        self.envs.len().div_ceil(self.threads)
    }

    /// Reset every environment; `Some(seed)` seeds environment `i` with `seed + i`.
    pub fn reset(&mut self, seed: Option<u64>, out: &mut VecBuffers) {
        let seeds: Vec<Option<u64>> = (0..self.envs.len())
            .map(|i| seed.map(|s| s.wrapping_add(i as u64)))
            .collect();
        self.reset_each(&seeds, out);
    }

    /// Reset environment `i` with `seeds[i]` (`None`: it continues its random stream).
    pub fn reset_each(&mut self, seeds: &[Option<u64>], out: &mut VecBuffers) {
        assert_eq!(seeds.len(), self.envs.len(), "one seed per environment");
        let chunk = self.chunk();
        std::thread::scope(|scope| {
            let parts = self
                .envs
                .chunks_mut(chunk)
                .zip(seeds.chunks(chunk))
                .zip(out.actor.chunks_mut(chunk * OBS_SIZE))
                .zip(out.critic.chunks_mut(chunk * CRITIC_SIZE));
            for (((envs, seeds), actor), critic) in parts {
                scope.spawn(move || {
                    for (((env, s), a), cr) in envs.iter_mut().zip(seeds).zip(rows(actor)).zip(rows(critic)) {
                        env.reset_into(*s, a, cr);
                    }
                });
            }
        });
        for (inf, env) in out.info.iter_mut().zip(&self.envs) {
            *inf = *env.last_info();
        }
        out.final_actor.fill(0.0);
        out.final_critic.fill(0.0);
    }

    /// Step every environment with its row of `actions` (`n x ACTION_SIZE`).
    pub fn step(&mut self, actions: &[f32], out: &mut VecBuffers) -> Result<(), EnvError> {
        let n = self.envs.len();
        if actions.len() != n * ACTION_SIZE {
            return Err(EnvError::Invalid(format!(
                "actions have {} values; {n} environments x {ACTION_SIZE} joints need {}",
                actions.len(),
                n * ACTION_SIZE
            )));
        }
        let chunk = self.chunk();
        std::thread::scope(|scope| {
            let parts = self
                .envs
                .chunks_mut(chunk)
                .zip(actions.chunks(chunk * ACTION_SIZE))
                .zip(out.actor.chunks_mut(chunk * OBS_SIZE))
                .zip(out.critic.chunks_mut(chunk * CRITIC_SIZE))
                .zip(out.info.chunks_mut(chunk))
                .zip(out.final_actor.chunks_mut(chunk * OBS_SIZE))
                .zip(out.final_critic.chunks_mut(chunk * CRITIC_SIZE));
            for ((((((envs, acts), actor), critic), info), fa), fc) in parts {
                scope.spawn(move || {
                    let it = envs
                        .iter_mut()
                        .zip(acts.chunks_exact(ACTION_SIZE))
                        .zip(rows(actor))
                        .zip(rows(critic))
                        .zip(info.iter_mut())
                        .zip(rows::<OBS_SIZE>(fa))
                        .zip(rows::<CRITIC_SIZE>(fc));
                    for ((((((env, act), a), cr), inf), fa), fc) in it {
                        let act: &[f32; ACTION_SIZE] = act.try_into().expect("exact chunk");
                        *inf = env.step_into(act, a, cr);
                        if env.is_done() {
                            fa.copy_from_slice(a);
                            fc.copy_from_slice(cr);
                            env.reset_into(None, a, cr);
                        } else {
                            fa.fill(0.0);
                            fc.fill(0.0);
                        }
                    }
                });
            }
        });
        Ok(())
    }
}
