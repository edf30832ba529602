"""The reference action prior of residual policies.

A residual policy commands ``a = clip(a_ref(phase) + scale * r, -1, 1)``: ``r`` in
[-1, 1] is what SAC learns, ``a_ref`` is the reference motion's joint angles (Procedure-1,
``marta motion retarget``) mapped by the contract's action mapping. ``a_ref`` is a
truncated Fourier series of the phase, evaluated from the contract's own phase input
``(sin 2 pi p, cos 2 pi p)`` by the complex-power recursion
``(c + i s)^k = (c_{k-1} + i s_{k-1}) (c + i s)``; so the exported ONNX graph needs no
look-up table, only multiplications and one matrix product, and numpy (training), torch
(export) and the ONNX file compute the same function.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .contract import Contract


def fourier_features(s, c, harmonics: int, xp=np):
    """``[1, cos p, sin p, cos 2p, sin 2p, ...]`` from ``s = sin p`` and ``c = cos p`` (last axis)."""
    feats = [xp.ones_like(c)]
    ck, sk = c, s
    for k in range(harmonics):
        feats += [ck, sk]
        if k + 1 < harmonics:
            ck, sk = ck * c - sk * s, sk * c + ck * s
    return xp.stack(feats, -1) if xp is np else xp.stack(feats, dim=-1)


@dataclass
class ReferencePrior:
    """``a_ref(phase) = features(phase) @ coef``, fitted to the reference clip."""

    coef: np.ndarray  # (1 + 2 K, 25)
    harmonics: int
    phase_offset: int  # index of sin(2 pi p) in the observation; cos follows
    fit_rmse: float  # RMS fit error, action units
    fit_max: float

    @staticmethod
    def fit(reference: Path, contract: Contract, harmonics: int = 12, samples: int = 2000) -> "ReferencePrior":
        d = json.loads(Path(reference).read_text())
        t = np.array([f["t_s"] for f in d["frames"]])
        q = np.array([f["q_rad"] for f in d["frames"]])  # (frames, 25)
        centre = np.array(contract.action_centre)
        half = np.array(contract.action_half_range)
        ts = np.linspace(0.0, t[-1], samples, endpoint=False)
        # Linear interpolation between frames (thesis Eq. 23-24), then the contract's mapping.
        qs = np.stack([np.interp(ts, t, q[:, j]) for j in range(q.shape[1])], -1)
        a = np.clip((qs - centre) / half, -1.0, 1.0)
        p = 2 * np.pi * ts / t[-1]
        X = fourier_features(np.sin(p), np.cos(p), harmonics)
        coef, *_ = np.linalg.lstsq(X, a, rcond=None)
        err = X @ coef - a
        return ReferencePrior(
            coef=coef.astype(np.float32),
            harmonics=harmonics,
            phase_offset=contract.offset("phase"),
            fit_rmse=float(np.sqrt((err**2).mean())),
            fit_max=float(np.abs(err).max()),
        )

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``a_ref`` for actor observations ``(..., 103)``, float32."""
        s = obs[..., self.phase_offset].astype(np.float32)
        c = obs[..., self.phase_offset + 1].astype(np.float32)
        return (fourier_features(s, c, self.harmonics) @ self.coef).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "coef": self.coef.tolist(),
            "harmonics": self.harmonics,
            "phase_offset": self.phase_offset,
            "fit_rmse": self.fit_rmse,
            "fit_max": self.fit_max,
        }

    @staticmethod
    def from_dict(d: dict) -> "ReferencePrior":
        return ReferencePrior(
            coef=np.array(d["coef"], dtype=np.float32),
            harmonics=int(d["harmonics"]),
            phase_offset=int(d["phase_offset"]),
            fit_rmse=float(d["fit_rmse"]),
            fit_max=float(d["fit_max"]),
        )
