"""The residual prior: fitted to the open-loop servo goals, exact enough on a long clip, the
same function in numpy, torch and the exported ONNX graph (tract and the native evaluator
run it through ``marta-export``'s parity in test_pipeline; here onnxruntime)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch as th
import torch.nn as nn

from marta_policy import export
from marta_policy.contract import REPO, Contract
from marta_policy.reference import ReferencePrior, fourier_features, servo_goals

VIDEO_REF = REPO / "sim" / "data" / "motion" / "6_freekick_ref.json"


@pytest.fixture(scope="module")
def video():
    contract = Contract.query(25.0, VIDEO_REF, start_pose="neutral", trained_stand_s=2.0)
    return contract, ReferencePrior.fit(VIDEO_REF, contract)


def phase_obs(contract: Contract, p: np.ndarray) -> np.ndarray:
    obs = np.zeros((len(p), contract.obs_size), np.float32)
    o = contract.offset("phase")
    obs[:, o], obs[:, o + 1] = np.sin(2 * np.pi * p), np.cos(2 * np.pi * p)
    return obs


def test_the_prior_plays_the_open_loop_goals_of_a_long_clip(video):
    contract, prior = video
    assert prior.feed_forward
    # 12 harmonics (the policies before) are 15.8 deg off on this 23 s clip.
    assert prior.harmonics > 12 and prior.fit_inner_max_deg <= 1.5
    g = servo_goals(VIDEO_REF)
    t, goal = np.array(g["t_s"]), np.array(g["goal_rad"])
    assert "feed-forward" in g["method"] and g["max_offset_rad"] > 0.01
    # Inside the clip (its first and last 2 % aside, where a non-periodic clip wraps).
    dur = t[-1]
    keep = (t > 0.02 * dur) & (t < 0.98 * dur)
    want = np.clip((goal[keep] - contract.action_centre) / contract.action_half_range, -1, 1)
    got = prior(phase_obs(contract, t[keep] / dur))
    err_deg = np.degrees(np.abs(got - want) * contract.action_half_range)
    assert err_deg.max() <= 1.5, err_deg.max()
    # The bare angles are a different function: the feed-forward is in the goals.
    bare = ReferencePrior.fit(VIDEO_REF, contract, prior.harmonics, feed_forward=False)
    assert np.abs(bare(phase_obs(contract, t[keep] / dur)) - got).max() > 0.005


def test_doubling_gives_the_harmonics():
    p = np.linspace(0, 2 * np.pi, 97)
    f = fourier_features(np.sin(p), np.cos(p), 200)
    k = np.arange(1, 201)
    want = np.concatenate([np.ones((97, 1)), np.cos(p[:, None] * k), np.sin(p[:, None] * k)], 1)
    assert np.abs(f - want).max() < 1e-9
    ft = fourier_features(th.from_numpy(np.sin(p)), th.from_numpy(np.cos(p)), 200, xp=th).numpy()
    assert np.abs(ft - f).max() < 1e-9


def test_a_prior_written_before_the_doubling_reads_the_same():
    rng = np.random.default_rng(0)
    k = 12
    interleaved = rng.normal(0, 0.1, (1 + 2 * k, 25)).astype(np.float32)
    old = ReferencePrior.from_dict({"coef": interleaved.tolist(), "harmonics": k, "phase_offset": 78,
                                    "fit_rmse": 0.0, "fit_max": 0.0})
    assert not old.feed_forward
    p = rng.uniform(0, 2 * np.pi, 50)
    obs = np.zeros((50, 103), np.float32)
    obs[:, 78], obs[:, 79] = np.sin(p), np.cos(p)
    # The old layout: [1, cos p, sin p, cos 2p, sin 2p, ...].
    feats = [np.ones(50)]
    for j in range(1, k + 1):
        feats += [np.cos(j * p), np.sin(j * p)]
    want = np.stack(feats, -1) @ interleaved
    assert np.abs(old(obs) - want).max() < 1e-5
    assert ReferencePrior.from_dict(old.to_dict()).coef.tolist() == old.coef.tolist()


def test_the_exported_prior_is_finite_off_the_unit_circle(video, tmp_path: Path):
    """The runtime's load check feeds any finite observation; 192 powers of an unnormalised
    phase would overflow."""
    contract, prior = video
    body = nn.Linear(contract.obs_size, contract.action_size)
    nn.init.zeros_(body.weight)
    nn.init.zeros_(body.bias)
    actor = export.DeterministicActor(body, prior, 0.15).eval()
    out = tmp_path / "prior.onnx"
    export.export_onnx(actor, contract, out, {"marta.export.source": "prior only (test)"})
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(1).normal(0, 3, (64, contract.obs_size)).astype(np.float32)
    a = sess.run(None, {"obs": obs})[0]
    assert np.isfinite(a).all()
    on = phase_obs(contract, np.linspace(0, 1, 40, endpoint=False))
    with th.no_grad():
        want = actor(th.from_numpy(on)).numpy()
    assert np.abs(sess.run(None, {"obs": on})[0] - want).max() < 1e-5
    assert np.abs(want - np.clip(prior(on), -1, 1)).max() < 1e-4
