"""Stable-Baselines3 ``VecEnv`` over the Rust vector environment.

N worlds step on Rust threads with the GIL released (``marta_sim``'s ``VecKickEnv``);
this adapter only concatenates the actor and privileged observations, maps residual
actions onto the reference prior, and fills SB3's ``infos`` (``terminal_observation``,
``TimeLimit.truncated``, reward terms).
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

import marta_sim
from marta_sim import _native

from .reference import ReferencePrior

INFO_KEYS = ("hit", "ball_travel_m", "min_foot_ball_m", "time_s")


class MartaVecEnv(VecEnv):
    """``num_envs`` kick environments; observation ``[actor | critic]``, action in [-1, 1]^25.

    With ``prior`` set, the action is a residual: the environment receives
    ``clip(prior(actor_obs) + residual_scale * action, -1, 1)``.
    """

    def __init__(
        self,
        num_envs: int = 2,
        threads: int = 2,
        seed: int = 0,
        prior: ReferencePrior | None = None,
        residual_scale: float = 0.3,
        **env_kwargs: Any,
    ):
        self.native = _native.VecKickEnv(num_envs, threads=threads, **env_kwargs)
        self.actor_size = int(self.native.obs_size)
        self.critic_size = int(self.native.critic_size)
        self.term_names = list(self.native.term_names)
        obs_space = gym.spaces.Box(-np.inf, np.inf, (self.actor_size + self.critic_size,), np.float32)
        act_space = gym.spaces.Box(-1.0, 1.0, (int(self.native.action_size),), np.float32)
        super().__init__(num_envs, obs_space, act_space)
        self.prior = prior
        self.residual_scale = float(residual_scale)
        self._seed = seed
        self._actions: np.ndarray | None = None
        self._actor = np.zeros((num_envs, self.actor_size), np.float32)

    # -- SB3 VecEnv API ---------------------------------------------------------------
    def reset(self) -> np.ndarray:
        seed = self._seed
        self._seed = None  # later resets continue each environment's own stream
        actor, critic = self.native.reset(seed)
        self._actor = np.asarray(actor, np.float32)
        return np.concatenate([actor, critic], axis=1).astype(np.float32)

    def env_action(self, action: np.ndarray, actor_obs: np.ndarray) -> np.ndarray:
        """The action the environment receives for a policy action."""
        a = np.asarray(action, np.float32)
        if self.prior is None:
            return np.clip(a, -1.0, 1.0)
        return np.clip(self.prior(actor_obs) + self.residual_scale * a, -1.0, 1.0).astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = self.env_action(actions, self._actor)

    def step_wait(self):
        out = self.native.step(np.ascontiguousarray(self._actions, np.float32))
        actor = np.asarray(out["actor"], np.float32)
        critic = np.asarray(out["critic"], np.float32)
        reward = np.asarray(out["reward"], np.float32)
        term = np.asarray(out["terminated"], bool)
        trunc = np.asarray(out["truncated"], bool)
        final_actor = np.asarray(out["final_actor"], np.float32)
        final_critic = np.asarray(out["final_critic"], np.float32)
        terms = np.asarray(out["terms"], np.float32)
        self._actor = actor
        obs = np.concatenate([actor, critic], axis=1)
        dones = term | trunc
        infos = []
        for i in range(self.num_envs):
            info = {f"r_{n}": float(terms[i, k]) for k, n in enumerate(self.term_names)}
            for k in INFO_KEYS:
                info[k] = np.asarray(out[k])[i].item()
            if dones[i]:
                info["terminal_observation"] = np.concatenate([final_actor[i], final_critic[i]])
                info["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            infos.append(info)
        return obs, reward, dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        raise AttributeError(f"MartaVecEnv has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None) -> Sequence[None]:
        self._seed = seed
        return [None] * self.num_envs

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)


__all__ = ["MartaVecEnv", "marta_sim"]
