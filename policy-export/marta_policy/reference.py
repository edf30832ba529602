"""The reference action prior of residual policies.

A residual policy commands ``a = clip(a_ref(phase) + scale * r, -1, 1)``: ``r`` in
[-1, 1] is what SAC learns, ``a_ref`` is the reference motion's open-loop servo goals
(``marta motion goals``: the reference angles of ``marta motion retarget`` plus the gravity
feed-forward at the reference's gain profile, exactly what ``marta motion replay`` writes)
mapped by the contract's action mapping. So a zero residual plays the open-loop replay,
whose feasibility ``marta motion replay`` measures; without the feed-forward
(``feed_forward=False``, the policies trained before it) it is the bare angles, which the
servos hold sagging under gravity.

``a_ref`` is a truncated Fourier series of the phase, ``[1, cos p .. cos Kp, sin p .. sin Kp]
@ coef``, evaluated from the contract's own phase input ``(sin 2 pi p, cos 2 pi p)``: the
powers ``z^k`` of ``z = c + i s`` (normalised) for ``k = 1..2^m`` by doubling (``[z^1..z^n]`` and
``[z^1..z^n] * z^n``, each a product by one complex scalar), then the first ``K``. So the
exported ONNX graph needs no look-up table and no trigonometry, only ``m`` rounds of
scalar-broadcast products, and numpy (training), torch (export) and the ONNX file compute
the same function. ``K`` is chosen per clip: the smallest of 12, 24, 48, ... whose series is
within ``tol_deg`` of the goals inside the clip (the 23 s video kick needs 192; with the 12
of the policies before, its prior was 16 deg off the angles).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .contract import DEFAULT_CONFIG, Contract, run_marta

#: Largest number of harmonics a prior may have.
MAX_HARMONICS = 1024
#: Share of the clip at each end left out of the choice of the number of harmonics.
END_SHARE = 0.02
#: Samples per second of the goals the series is fitted to (``marta motion goals --rate``).
GOALS_RATE_HZ = 100.0


def complex_powers(s, c, n: int, xp=np):
    """``(Re z^k, Im z^k)`` for ``k = 1..n`` (last axis), ``z = (c + i s) / |c + i s|``, by
    doubling. The phase input is on the unit circle; the division keeps a graph fed any
    finite observation (the runtime's load check) from overflowing at high powers.

    With ``xp = torch`` the picks are ``index_select`` of constant indices (ONNX ``Gather``),
    so the exported graph is products, sums, one ``Sqrt``, ``Concat`` and ``Gather`` only."""
    if xp is np:
        cat, pick = np.concatenate, (lambda x, idx: x[..., idx])
    else:
        cat = lambda xs, axis: xp.cat(xs, dim=axis)  # noqa: E731
        pick = lambda x, idx: xp.index_select(x, -1, xp.tensor(idx, dtype=xp.long))  # noqa: E731
    # 1e-12 keeps z = 0 at 0 instead of NaN; a division, not a reciprocal (ONNX
    # `Reciprocal` is not one of the native evaluator's ops).
    r = xp.sqrt(s * s + c * c + 1e-12)
    re, im, m = (c / r)[..., None], (s / r)[..., None], 1
    while m < n:
        rn, inn = pick(re, [m - 1]), pick(im, [m - 1])  # z^m
        re, im, m = cat([re, re * rn - im * inn], -1), cat([im, re * inn + im * rn], -1), 2 * m
    if m > n:
        re, im = pick(re, list(range(n))), pick(im, list(range(n)))
    return re, im


def fourier_features(s, c, harmonics: int, xp=np):
    """``[1, cos p .. cos Kp, sin p .. sin Kp]`` from ``s = sin p`` and ``c = cos p`` (last axis)."""
    cat = np.concatenate if xp is np else (lambda xs, axis: xp.cat(xs, dim=axis))
    re, im = complex_powers(s, c, harmonics, xp)
    return cat([xp.ones_like(c)[..., None], re, im], -1)


def servo_goals(reference: Path, config: Path = DEFAULT_CONFIG, rate_hz: float = GOALS_RATE_HZ) -> dict:
    """``marta motion goals`` of a reference: ``t_s``, ``goal_rad`` (samples x 25), ``method``."""
    return json.loads(run_marta("motion", "goals", "--ref", str(reference), "--config", str(config),
                                "--rate", repr(float(rate_hz))))


@dataclass
class ReferencePrior:
    """``a_ref(phase) = features(phase) @ coef``, fitted to the reference clip."""

    coef: np.ndarray  # (1 + 2 K, 25): constant, K cosines, K sines
    harmonics: int
    phase_offset: int  # index of sin(2 pi p) in the observation; cos follows
    fit_rmse: float  # RMS fit error, action units
    fit_max: float  # largest fit error, action units
    feed_forward: bool = False  # fitted to the open-loop servo goals (else the bare angles)
    fit_max_deg: float = float("nan")  # largest fit error, deg, on a dense grid
    fit_inner_max_deg: float = float("nan")  # the same without the clip's first and last END_SHARE

    @staticmethod
    def fit(reference: Path, contract: Contract, harmonics: int | None = None, feed_forward: bool = True,
            config: Path = DEFAULT_CONFIG, tol_deg: float = 1.5) -> "ReferencePrior":
        """Fit the prior to the reference's open-loop servo goals (``feed_forward``) or its
        bare angles, with ``harmonics`` given or (``None``) the smallest of 12, 24, 48, ...
        within ``tol_deg`` inside the clip (a warning, and the closest, if none is)."""
        if feed_forward:
            g = servo_goals(reference, config)
            t, q, method = np.array(g["t_s"]), np.array(g["goal_rad"]), g["method"]
        else:
            d = json.loads(Path(reference).read_text())
            t = np.array([f["t_s"] for f in d["frames"]])
            q = np.array([f["q_rad"] for f in d["frames"]])
            method = "reference angles"
        centre = np.array(contract.action_centre)
        half = np.array(contract.action_half_range)
        dur = float(t[-1])

        def grid(n):
            ts = np.linspace(0.0, dur, n, endpoint=False)
            # Linear interpolation between samples (thesis Eq. 23-24), then the contract's mapping.
            qs = np.stack([np.interp(ts, t, q[:, j]) for j in range(q.shape[1])], -1)
            p = 2 * np.pi * ts / dur
            return np.clip((qs - centre) / half, -1.0, 1.0), np.sin(p), np.cos(p)

        # The check grid is 4x denser than the samples, so a series ringing between them
        # fails. The first and last END_SHARE of the clip are left out of the choice of K: a
        # clip that does not end where it starts is not periodic, and no series is exact at
        # its wrap (the recorded fit_max_deg includes them).
        a_chk, s_chk, c_chk = grid(max(8000, 4 * len(t)))
        n_chk = len(a_chk)
        inner = slice(int(END_SHARE * n_chk), int((1.0 - END_SHARE) * n_chk))
        candidates = [harmonics] if harmonics is not None else [12 * 2**k for k in range(8) if 12 * 2**k <= MAX_HARMONICS]
        best = None
        for k in candidates:
            a, s, c = grid(max(2000, 8 * k + 100, 2 * len(t)))
            X = fourier_features(s, c, k)
            coef, *_ = np.linalg.lstsq(X, a, rcond=None)
            err = X @ coef - a
            chk = np.abs(fourier_features(s_chk, c_chk, k) @ coef - a_chk) * half
            fit = (float(np.degrees(chk[inner].max())), k, coef, err, float(np.degrees(chk.max())))
            if best is None or fit[0] < best[0]:
                best = fit
            if fit[0] <= tol_deg:
                best = fit
                break
        inner_deg, k, coef, err, max_deg = best
        if inner_deg > tol_deg:
            warnings.warn(f"{reference}: the best Fourier series ({k} harmonics) is {inner_deg:.2f} deg off the "
                          f"{method} inside the clip (tolerance {tol_deg} deg)", stacklevel=2)
        return ReferencePrior(
            coef=coef.astype(np.float32),
            harmonics=k,
            phase_offset=contract.offset("phase"),
            fit_rmse=float(np.sqrt((err**2).mean())),
            fit_max=float(np.abs(err).max()),
            feed_forward=feed_forward,
            fit_max_deg=max_deg,
            fit_inner_max_deg=inner_deg,
        )

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``a_ref`` for actor observations ``(..., 103)``, float32."""
        s = obs[..., self.phase_offset].astype(np.float32)
        c = obs[..., self.phase_offset + 1].astype(np.float32)
        return (fourier_features(s, c, self.harmonics) @ self.coef).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "layout": "cos-then-sin",
            "coef": self.coef.tolist(),
            "harmonics": self.harmonics,
            "phase_offset": self.phase_offset,
            "fit_rmse": self.fit_rmse,
            "fit_max": self.fit_max,
            "fit_max_deg": self.fit_max_deg,
            "fit_inner_max_deg": self.fit_inner_max_deg,
            "feed_forward": self.feed_forward,
        }

    @staticmethod
    def from_dict(d: dict) -> "ReferencePrior":
        coef = np.array(d["coef"], dtype=np.float32)
        k = int(d["harmonics"])
        if d.get("layout", "interleaved") == "interleaved":
            # Priors written before the doubling scheme: [1, cos p, sin p, cos 2p, sin 2p, ...].
            coef = coef[[0, *range(1, 2 * k, 2), *range(2, 2 * k + 1, 2)]]
        elif d["layout"] != "cos-then-sin":
            raise ValueError(f"unknown prior layout {d['layout']!r}")
        return ReferencePrior(
            coef=coef,
            harmonics=k,
            phase_offset=int(d["phase_offset"]),
            fit_rmse=float(d["fit_rmse"]),
            fit_max=float(d["fit_max"]),
            feed_forward=bool(d.get("feed_forward", False)),
            fit_max_deg=float(d.get("fit_max_deg", float("nan"))),
            fit_inner_max_deg=float(d.get("fit_inner_max_deg", float("nan"))),
        )
