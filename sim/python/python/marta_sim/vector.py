"""``MartaKickVectorEnv``: N kick environments as a :class:`gymnasium.vector.VectorEnv`.

The environments step in Rust on a fixed number of threads (:class:`marta_sim.VecKickEnv`,
the GIL released), with Gymnasium's ``SAME_STEP`` auto-reset: an environment whose
episode ends is reset in the same ``step``; the observation returned is its new
episode's first one and the last one is in ``infos["final_obs"]`` (an object array,
``None`` where no episode ended; mask ``infos["_final_obs"]``), its info in
``infos["final_info"]``.

``reset(seed=s)`` seeds environment ``i`` with ``s + i``, so environment ``i`` is exactly a
:class:`marta_sim.gym_env.MartaKickEnv` reset with seed ``s + i`` and given the same
actions. ``infos`` holds the per-environment info of :mod:`marta_sim.gym_env` as arrays
(each key with its all-true ``_key`` mask).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ._native import ACTION_SIZE, CRITIC_SIZE, INFO_TERM_KEYS, OBS_SIZE, VecKickEnv

#: Per-environment scalar info keys of a native vector step (beside the terms).
_INFO_KEYS = (
    "time_s",
    "reference_time_s",
    "hit",
    "ball_travel_m",
    "min_foot_ball_m",
    "tilt_rad",
    "min_fall_ratio",
    "diverged",
    "guard_fault",
)


class MartaKickVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` Marta kick environments stepped on ``threads`` Rust threads.

    Args:
        num_envs: number of environments.
        threads: threads a step uses (contiguous chunks of environments).
        preset, privileged: as :class:`marta_sim.gym_env.MartaKickEnv`.
        **kwargs: forwarded to :class:`marta_sim.VecKickEnv` (the ``KickEnv`` keyword
            arguments).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        threads: int = 2,
        preset: str = "EXP-01",
        privileged: bool = True,
        **kwargs: Any,
    ):
        self.native = VecKickEnv(num_envs, threads, preset=preset, **kwargs)
        self.num_envs = int(num_envs)
        self.privileged = bool(privileged)
        self.actor_obs_size = OBS_SIZE
        self.critic_obs_size = CRITIC_SIZE if self.privileged else 0
        size = self.actor_obs_size + self.critic_obs_size
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_SIZE,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.control_period_s = self.native.control_period_s
        self._seeded = False

    def _obs(self, actor: np.ndarray, critic: np.ndarray) -> np.ndarray:
        return np.concatenate((actor, critic), axis=1) if self.privileged else actor

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every environment: ``seed`` an int (environment ``i`` gets ``seed + i``),
        a list of ``num_envs`` seeds, or None (a first reset draws a seed from
        :attr:`np_random`; later ones continue each environment's stream)."""
        if isinstance(seed, (int, np.integer)):
            seed = int(seed)
            super().reset(seed=seed)  # seeds np_random
        elif seed is None and not self._seeded:
            seed = int(self.np_random.integers(0, 2**63 - self.num_envs))
        if seed is not None:
            self._seeded = True
        actor, critic = self.native.reset(seed)
        return self._obs(actor, critic), {}

    def step(self, actions):
        """Step every environment; returns ``(obs, rewards, terminations, truncations, infos)``."""
        out = self.native.step(actions)
        obs = self._obs(out["actor"], out["critic"])
        terminated, truncated = out["terminated"], out["truncated"]
        infos: dict[str, Any] = {}
        everyone = np.ones(self.num_envs, dtype=bool)
        for j, key in enumerate(INFO_TERM_KEYS):
            infos[key] = out["terms"][:, j]
            infos["_" + key] = everyone
        for key in _INFO_KEYS:
            infos[key] = out[key]
            infos["_" + key] = everyone
        done = terminated | truncated
        if done.any():
            final = self._obs(out["final_actor"], out["final_critic"])
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = final[i]
            # The step's info is the ended episode's last (it was taken before the reset).
            final_info = {k: (done if k.startswith("_") else v) for k, v in infos.items()}
            infos["final_obs"] = final_obs
            infos["_final_obs"] = done
            infos["final_info"] = final_info
            infos["_final_info"] = done
        return obs, out["reward"], terminated, truncated, infos
