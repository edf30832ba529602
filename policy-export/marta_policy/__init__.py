"""Training, export and checking of Marta kick policies.

* :mod:`marta_policy.contract` -- the policy contract, read from ``marta policy contract``
  (one source of truth: the Rust runtime).
* :mod:`marta_policy.reference` -- the reference action prior ``a_ref(phase)`` of residual
  policies, as a Fourier series of the contract's phase input (the same in numpy, torch
  and the exported ONNX graph).
* :mod:`marta_policy.vec_env` -- Stable-Baselines3 ``VecEnv`` over the Rust vector
  environment (``marta_sim``), actor + privileged critic observation.
* :mod:`marta_policy.sac` -- SAC with an asymmetric actor-critic: the actor sees only
  the deployable observation.
* :mod:`marta_policy.train` -- ``marta-train``.
* :mod:`marta_policy.export` -- ``marta-export``: ONNX with the contract metadata and
  the torch / onnxruntime / Rust parity check.
* :mod:`marta_policy.plots` -- reward curves (thesis Fig. 28-31).
"""
