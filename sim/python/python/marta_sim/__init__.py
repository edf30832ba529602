"""Marta's kick-imitation environment (thesis 4.6) for Python and Gymnasium.

The physics is the project's Rust simulator (``marta_sim._native``, a pyo3 binding of
``marta_sim::env``); this package adds the Gymnasium wrappers:

* :class:`marta_sim.gym_env.MartaKickEnv`, registered as ``"marta/Kick-v0"``::

      import gymnasium, marta_sim
      env = gymnasium.make("marta/Kick-v0", preset="EXP-01")

* :class:`marta_sim.vector.MartaKickVectorEnv`, N environments on Rust threads with
  same-step auto-reset.

The native classes :class:`KickEnv` and :class:`VecKickEnv` are exported too, with the
environment's constants: ``OBS_SIZE`` (actor/contract observation), ``CRITIC_SIZE`` and
``CRITIC_LAYOUT`` (privileged observation), ``ACTION_SIZE``, ``TERM_NAMES`` and
``INFO_TERM_KEYS`` (the reward terms and their ``info`` keys), ``PRESETS``,
``DEFAULT_CONFIG`` and ``DEFAULT_REFERENCE`` (the files used when neither an argument
nor ``$MARTA_CONFIG`` / ``$MARTA_REFERENCE`` names one).
"""

import gymnasium

from ._native import (
    ACTION_SIZE,
    CRITIC_LAYOUT,
    CRITIC_SIZE,
    DEFAULT_CONFIG,
    DEFAULT_REFERENCE,
    INFO_TERM_KEYS,
    OBS_SIZE,
    PRESETS,
    TERM_NAMES,
    KickEnv,
    VecKickEnv,
)

__all__ = [
    "ACTION_SIZE",
    "CRITIC_LAYOUT",
    "CRITIC_SIZE",
    "DEFAULT_CONFIG",
    "DEFAULT_REFERENCE",
    "ENV_ID",
    "INFO_TERM_KEYS",
    "OBS_SIZE",
    "PRESETS",
    "TERM_NAMES",
    "KickEnv",
    "VecKickEnv",
]

#: The Gymnasium id of :class:`marta_sim.gym_env.MartaKickEnv`.
ENV_ID = "marta/Kick-v0"

if ENV_ID not in gymnasium.registry:
    # The episode ends in the environment itself (timeout_s, default 20 s): no
    # TimeLimit wrapper.
    gymnasium.register(
        id=ENV_ID,
        entry_point="marta_sim.gym_env:MartaKickEnv",
        max_episode_steps=None,
    )
