"""How often the kick stays up under SAC's exploration noise (the measurement behind
``marta-train --init-std``): a checkpoint's actor plays 12 deployed-start episodes on the
nominal world, its mean plus Gaussian noise of std SIGMA before the tanh (SIGMA < 0: the
actor's own std), around the reference prior as in training.

    OMP_NUM_THREADS=1 .venv/bin/python policies/experiments/video16-ft-fixed-std/noise_probe.py SIGMA [CHECKPOINT]
"""

import sys

import numpy as np
import torch as th

from marta_policy.contract import DEFAULT_CONFIG, Contract
from marta_policy.fastsac import load_actor
from marta_policy.reference import ReferencePrior
from marta_policy.vec_env import MartaVecEnv

REF = "sim/data/motion/6_freekick_strike_ref.json"
sigma = float(sys.argv[1])
ck = sys.argv[2] if len(sys.argv) > 2 else "runs/video8-fast-strike-dr-goal-s1/checkpoints/sac_25000_steps.pt"
actor, _ = load_actor(ck)
env = MartaVecEnv(4, threads=1, seed=7, preset="EXP-01", timeout_s=23.9, neutral_start_prob=1.0,
                  stand_after_s=2.0, reference=REF, ball_goal_m=1.2, randomize=False)
contract = Contract.query(1.0 / float(env.native.control_period_s), REF, DEFAULT_CONFIG, "neutral", 2.0)
env.prior, env.residual_scale = ReferencePrior.fit(REF, contract, None, True, DEFAULT_CONFIG), 0.03
obs = env.reset()
g = th.Generator().manual_seed(0)
falls, balls = 0, []
while len(balls) < 12:
    o = th.tensor(obs[:, : env.actor_size])
    with th.no_grad():
        z = actor.trunk(o)
        mu = actor.mu(z)
        std = actor.log_std(z).clamp(-20, 2).exp() if sigma < 0 else th.full_like(mu, sigma)
        a = th.tanh(mu + std * th.randn(mu.shape, generator=g)).numpy()
    env.step_async(a)
    obs, _, done, info = env.step_wait()
    for i in np.flatnonzero(done):
        falls += int(not info[i]["TimeLimit.truncated"])
        balls.append(info[i]["ball_travel_m"])
print(f"sigma {sigma}: {len(balls)} episodes, {falls} fell, ball {np.mean(balls):.3f} m")
