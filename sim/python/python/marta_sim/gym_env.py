"""``MartaKickEnv``: the kick-imitation environment as a :class:`gymnasium.Env`.

Observation: with ``privileged=True`` (the default) the concatenation of the actor
observation (the deployable policy contract, ``OBS_SIZE`` float32) and the critic's
privileged simulator state (``CRITIC_SIZE`` float32, ``CRITIC_LAYOUT``); with
``privileged=False`` the actor observation only. An asymmetric actor-critic splits the
privileged observation at :attr:`MartaKickEnv.actor_obs_size`.

Action: ``ACTION_SIZE`` values in [-1, 1] (the contract's map to joint goal positions,
through the runtime's safety guard).

``info`` of ``reset`` and ``step``: the six reward terms ``r_pose``, ``r_root``,
``r_vel``, ``r_ee``, ``r_com``, ``r_goal`` (each in [0, 1]; the reward is their weighted
sum), ``time_s``, ``reference_time_s``, ``hit``, ``ball_travel_m``, ``min_foot_ball_m``,
``tilt_rad``, ``min_fall_ratio``, ``diverged``, ``guard_fault`` (the runtime's safety guard
would fault: the episode terminates where the deployed loop would stop).

Rendering: ``render_mode="rgb_array"`` makes :meth:`MartaKickEnv.render` return the present
state as ``uint8[height, width, 3]``: the simulated robot from the side and from above, the
ball, and the reference's pose at the present reference time ghosted (the rasteriser of
``marta log render``; ``render_panel`` px per view, 640 x 360 by default).

Seeding follows Gymnasium: ``reset(seed=s)`` seeds the simulator with ``s`` (the same
seed gives the same episode bit for bit); ``reset()`` continues the environment's random
stream, and a first ``reset()`` without a seed draws one from :attr:`np_random`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ._native import ACTION_SIZE, CRITIC_SIZE, OBS_SIZE, KickEnv


class MartaKickEnv(gymnasium.Env):
    """Marta kicking a ball by imitating a reference motion (thesis 4.6).

    Args:
        preset: reward preset ``"EXP-01"`` ... ``"EXP-04"`` (thesis 5.3); it also sets the
            control period and the torque limit unless overridden.
        privileged: observation = actor + critic observations (True) or actor only.
        render_mode: ``None`` or ``"rgb_array"``.
        render_panel: width of each of the two views of a rendered frame, px, in [100, 2000].
        **kwargs: forwarded to :class:`marta_sim.KickEnv`: ``config``, ``reference``,
            ``control_period_s``, ``timeout_s``, ``rsi``, ``fall_fraction``,
            ``torque_scale``, ``noise``, ``randomize`` (domain randomisation: each
            episode's world drawn from the ``[randomize]`` table of ``marta.toml``),
            ``ball_goal_m`` (the goal term also pays the ball's travel after the hit).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        preset: str = "EXP-01",
        privileged: bool = True,
        render_mode: str | None = None,
        render_panel: int = 320,
        **kwargs: Any,
    ):
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']} (or None)")
        self.render_mode = render_mode
        self.render_panel = int(render_panel)
        self.native = KickEnv(preset=preset, **kwargs)
        self.privileged = bool(privileged)
        #: Size of the actor (contract) part of the observation.
        self.actor_obs_size = OBS_SIZE
        #: Size of the critic (privileged) part; 0 when not privileged.
        self.critic_obs_size = CRITIC_SIZE if self.privileged else 0
        size = self.actor_obs_size + self.critic_obs_size
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_SIZE,), dtype=np.float32)
        #: Control period, s (one step).
        self.control_period_s = self.native.control_period_s
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.control_period_s}
        self._seeded = False

    def _obs(self, actor: np.ndarray, critic: np.ndarray) -> np.ndarray:
        return np.concatenate((actor, critic)) if self.privileged else actor

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; see the module documentation for the seeding."""
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = int(self.np_random.integers(0, 2**63))
        if seed is not None:
            self._seeded = True
        actor, critic, info = self.native.reset(seed)
        return self._obs(actor, critic), info

    def step(self, action):
        """Step one control period; returns ``(obs, reward, terminated, truncated, info)``."""
        actor, critic, reward, terminated, truncated, info = self.native.step(action)
        return self._obs(actor, critic), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The present state as ``uint8[height, width, 3]`` with ``render_mode="rgb_array"``
        (``None`` without a render mode, as Gymnasium does)."""
        if self.render_mode is None:
            return None
        return self.native.render(self.render_panel)

    def split(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(actor, critic)`` parts of a (batch of) privileged observation(s)."""
        return obs[..., : self.actor_obs_size], obs[..., self.actor_obs_size :]
