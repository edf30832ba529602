"""SAC with an asymmetric actor-critic (Stable-Baselines3).

The environment's observation is ``[actor (the contract's 103 values) | privileged]``.
The actor's feature extractor keeps only the first ``actor_size`` values, so the trained
actor -- the part that is exported and runs on the robot -- never sees simulator-only
state; the twin critics (used only in training) see all of it (thesis 4.6.1.2).
"""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import Actor, SACPolicy


class ActorSlice(BaseFeaturesExtractor):
    """The first ``actor_size`` values of the observation (the deployable part)."""

    def __init__(self, observation_space: gym.spaces.Box, actor_size: int):
        super().__init__(observation_space, features_dim=actor_size)
        self.actor_size = actor_size

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return obs[..., : self.actor_size]


class AsymmetricSACPolicy(SACPolicy):
    """:class:`SACPolicy` whose actor sees ``obs[..., :actor_size]`` only."""

    def __init__(self, *args, actor_size: int, **kwargs):
        self.actor_size = actor_size
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        fe = ActorSlice(self.observation_space, self.actor_size)
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, fe)
        return Actor(**actor_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["actor_size"] = self.actor_size
        return data
