"""The whole export path for real: a tiny SAC run (the default fast trainer, and SB3's) -> ONNX
export -> parity -> the Rust runtime loads it and runs it on the simulated robot (``marta eval``)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch as th

from marta_policy import export, fastsac, train
from marta_policy.contract import VIDEO_REFERENCE, Contract, run_marta
from marta_policy.reference import ReferencePrior


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    rc = train.main(
        ["--steps", "300", "--learning-starts", "100", "--envs", "2", "--threads", "2", "--batch", "64",
         "--checkpoint-every", "200", "--out", str(out), "--no-progress", "--timeout", "2"]
    )
    assert rc == 0
    return out


def test_training_writes_logs_checkpoints_and_model(tiny_run: Path):
    assert (tiny_run / "model.pt").is_file()
    assert [p.name for p in train.checkpoints(tiny_run)] == ["sac_200_steps.pt"]
    meta = json.loads((tiny_run / "train.json").read_text())
    assert meta["timesteps"] >= 300 and meta["rate_hz"] == pytest.approx(25.0)
    # 2 worlds, one update per vector step once 100 random-action transitions are in.
    assert meta["updates"] == (meta["timesteps"] - 100) // 2 and meta["trainer"].startswith("marta_policy.fastsac")
    progress = (tiny_run / "progress.csv").read_text().splitlines()
    assert progress[0].startswith("timesteps,updates,") and len(progress) >= 2
    assert meta["prior"]["fit_rmse"] < 0.05
    rows = (tiny_run / "episodes.csv").read_text().splitlines()
    header = rows[0].split(",")
    for t in ("r_pose", "r_root", "r_vel", "r_ee", "r_com", "r_goal", "ball_travel_m", "min_foot_ball_m"):
        assert t in header
    assert len(rows) > 1, "2 s episodes: some ended within 300 steps"


def test_resume_continues_from_the_checkpoint(tiny_run: Path):
    rc = train.main(["--steps", "400", "--learning-starts", "100", "--envs", "2", "--batch", "64", "--out", str(tiny_run), "--no-progress",
                     "--timeout", "2", "--resume", "--checkpoint-every", "200"])
    assert rc == 0
    meta = json.loads((tiny_run / "train.json").read_text())
    assert meta["resumed_from"].endswith("sac_200_steps.pt")
    assert meta["timesteps"] >= 400
    assert meta["refill_steps"] == 100, "no buffer was saved: it is refilled before updating"
    # From 200 steps: 100 refill steps, then one update per vector step of 2 worlds, on top of
    # the 50 updates the checkpoint had.
    assert meta["updates"] == 50 + (meta["timesteps"] - 300) // 2, meta
    episodes = (tiny_run / "episodes.csv").read_text().splitlines()
    assert episodes[0].startswith("episode,") and episodes[1:] and not any(r.startswith("episode,") for r in episodes[1:])


def test_resume_with_the_saved_buffer_updates_at_once(tmp_path: Path):
    common = ["--learning-starts", "100", "--envs", "2", "--batch", "64", "--checkpoint-every", "200", "--out",
              str(tmp_path), "--no-progress", "--timeout", "2", "--save-buffer"]
    assert train.main(["--steps", "200", *common]) == 0
    assert (tmp_path / "checkpoints" / "sac_replay_buffer_200_steps.pt").is_file()
    assert train.main(["--steps", "300", "--resume", *common]) == 0
    meta = json.loads((tmp_path / "train.json").read_text())
    # 50 updates before the checkpoint, then one per vector step from the first: no refill.
    assert "refill_steps" not in meta and meta["updates"] == 50 + 100 // 2, meta


def test_resume_without_checkpoint_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    rc = train.main(["--steps", "300", "--out", str(tmp_path), "--no-progress", "--resume"])
    assert rc == 2 and "holds no sac_*_steps.pt" in capsys.readouterr().err


def test_init_from_starts_a_new_run_from_a_checkpoint(tiny_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]):
    ck = tiny_run / "checkpoints" / "sac_200_steps.pt"
    common = ["--learning-starts", "100", "--envs", "2", "--batch", "64", "--no-progress", "--timeout", "2",
              "--init-from", str(ck)]
    out = tmp_path / "ft"
    assert train.main(["--steps", "200", "--lr", "1e-5", "--init-alpha", "0.01", "--init-std", "0.1", "--out", str(out),
                       *common]) == 0
    meta = json.loads((out / "train.json").read_text())
    start = th.load(ck, weights_only=False)
    assert meta["init_from"]["checkpoint"] == str(ck) and meta["init_from"]["updates"] == start["updates"]
    assert meta["init_from"]["alpha"] == pytest.approx(0.01) and meta["hyper"]["init_alpha"] == 0.01
    assert meta["hyper"]["init_std"] == 0.1
    # A new run: its own step count, the policy acting from the first step, updates after 100.
    assert meta["timesteps"] >= 200 and meta["updates"] == (meta["timesteps"] - 100) // 2, meta
    done = th.load(out / "model.pt", weights_only=False)
    assert done["actor_opt"]["param_groups"][0]["lr"] == pytest.approx(1e-5)
    # 50 small steps from the checkpoint's actor, not from a new one; its std head from log 0.1.
    moved = max((done["actor"][k] - v).abs().max().item() for k, v in start["actor"].items() if "log_std" not in k)
    assert 0 < moved < 0.01
    assert done["actor"]["log_std.bias"].sub(math.log(0.1)).abs().max().item() < 0.01
    capsys.readouterr()
    assert train.main(["--steps", "200", "--net", "64", "64", "--out", str(tmp_path / "bad"), *common]) == 2
    err = capsys.readouterr().err
    assert str(ck) in err and "actor_net [512, 512] (here [64, 64])" in err
    with pytest.raises(SystemExit):
        train.main(["--steps", "200", "--out", str(out), "--resume", *common])
    assert train.main(["--steps", "200", "--out", str(tmp_path / "none"), *common[:-1], str(tmp_path / "no.pt")]) == 2
    assert "no.pt" in capsys.readouterr().err
    for bad in (["--init-alpha", "0"], ["--init-alpha", "nan"], ["--target-entropy", "inf"], ["--init-std", "-1"], ["--actor-delay", "-1"], ["--actor-lr", "0"], ["--trainer", "sb3", "--fixed-std"],
                ["--trainer", "sb3", "--target-entropy", "-30"]):
        with pytest.raises(SystemExit):
            train.main(["--steps", "200", "--out", str(tmp_path / "bad2"), *bad])
        err = capsys.readouterr().err
        if "sb3" in bad:
            assert "for the fast trainer" in err, err
        else:
            assert any(f"(got {v})" in err for v in (bad[-1], float(bad[-1]))), err


def test_export_parity_and_runtime(tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "kick.onnx"
    assert export.main(["--model", str(tiny_run / "model.pt"), "--out", str(out), "--json"]) == 0
    exported = json.loads(capsys.readouterr().out)
    assert exported["parity_ok"] and exported["parity"]["rust_backend"] == "native", exported
    # Re-checked from the file alone (no torch model), as a user of another exporter would.
    assert export.main(["--check", str(out), "--json", "--parity-rollout", "30", "--parity-random", "10"]) == 0
    checked = json.loads(capsys.readouterr().out)
    assert checked["parity"]["observations"] == 40 and "torch_vs_rust" not in checked["parity"]
    assert checked["parity"]["onnxruntime_vs_rust"] <= 1e-5 and checked["rate_hz"] == 25.0, checked
    m = onnx.load(str(out))
    md = {p.key: p.value for p in m.metadata_props}
    meta = json.loads((tiny_run / "train.json").read_text())
    assert meta["start_pose"] == "neutral", "half the episodes start standing by default"
    # One pass over the clip, then a 2 s stand, by default: the file says so, and the
    # runtime's settle after the kick defaults to it.
    assert meta["episode"] == {"one_pass_then_stand_s": 2.0}
    assert md["marta.trained_stand_s"] == "2"
    # The training default is the video reference (issue 10, item 8), and the file says so.
    assert meta["reference"] == str(VIDEO_REFERENCE) and md["marta.reference_clip"] == "video-6_freekick", md
    contract = Contract.query(25.0, VIDEO_REFERENCE, start_pose=meta["start_pose"])
    # "neutral": the runtime ramps to the neutral stance (every joint at 0 in marta.toml's
    # neutral pose), which is also where the balanced video reference starts.
    assert [float(v) for v in md["marta.start_pose_rad"].split(",")] == [0.0] * 25, md["marta.start_pose_rad"]
    for k, v in contract.metadata.items():
        assert md[k] == v, k
    # The deterministic actor is exactly the trained actor's deterministic action.
    trained, _ = fastsac.load_actor(tiny_run / "model.pt")
    actor, _ = export.load_actor(type("A", (), {"model": tiny_run / "model.pt", "torch_actor": None})())
    obs = export.parity_observations(contract, 20, 10, seed=3)
    prior = ReferencePrior.from_dict(json.loads((tiny_run / "train.json").read_text())["prior"])
    want = np.clip(prior(obs) + 0.3 * trained.act(th.from_numpy(obs), deterministic=True).numpy(), -1, 1)
    with th.no_grad():
        got = actor(th.from_numpy(obs)).numpy()
    assert np.abs(got - want).max() < 1e-5
    # The runtime loads it and runs it through the loop on the simulated robot.
    r = json.loads(run_marta("eval", "--policy", str(out), "--episodes", "2", "--json"))
    assert r["episodes"] == 2 and 0.0 <= r["upright_pct"] <= 100.0
    assert r["settle_s"] == 2.0, "eval settles for the stand the policy trained on"


def test_sb3_trainer_trains_and_exports(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """``--trainer sb3``, the path the shipped policies were trained with, still trains and exports."""
    out = tmp_path / "sb3"
    rc = train.main(["--trainer", "sb3", "--steps", "200", "--learning-starts", "100", "--envs", "2", "--batch", "64",
                     "--checkpoint-every", "200", "--out", str(out), "--no-progress", "--timeout", "2"])
    assert rc == 0 and (out / "model.zip").is_file()
    assert json.loads((out / "train.json").read_text())["trainer"].startswith("stable-baselines3")
    capsys.readouterr()  # the training's own lines
    onnx_out = tmp_path / "sb3.onnx"
    assert export.main(["--model", str(out / "model.zip"), "--out", str(onnx_out), "--json", "--parity-rollout", "20",
                        "--parity-random", "8"]) == 0
    assert json.loads(capsys.readouterr().out)["parity_ok"]
    from stable_baselines3 import SAC

    model = SAC.load(out / "model.zip", device="cpu")
    actor, _ = export.load_actor(type("A", (), {"model": out / "model.zip", "torch_actor": None})())
    obs = np.random.default_rng(0).normal(0, 1, (16, 103)).astype(np.float32)
    full = np.concatenate([obs, np.zeros((len(obs), model.observation_space.shape[0] - obs.shape[1]), np.float32)], 1)
    sb3_a, _ = model.predict(full, deterministic=True)
    prior = ReferencePrior.from_dict(json.loads((out / "train.json").read_text())["prior"])
    with th.no_grad():
        got = actor(th.from_numpy(obs)).numpy()
    assert np.abs(got - np.clip(prior(obs) + 0.3 * sb3_a, -1, 1)).max() < 1e-5


def test_rlkit_state_dict_exports(tmp_path: Path):
    th.manual_seed(0)
    state = {
        "fcs.0.weight": th.randn(64, 103) * 0.1, "fcs.0.bias": th.zeros(64),
        "fcs.1.weight": th.randn(64, 64) * 0.1, "fcs.1.bias": th.zeros(64),
        "last_fc.weight": th.randn(25, 64) * 0.1, "last_fc.bias": th.zeros(25),
        "last_fc_log_std.weight": th.randn(25, 64), "last_fc_log_std.bias": th.zeros(25),
    }
    src = tmp_path / "actor.pt"
    th.save(state, src)
    out = tmp_path / "rlkit.onnx"
    assert export.main(["--torch-actor", str(src), "--rate", "25", "--out", str(out), "--parity-rollout", "30"]) == 0
    check = run_marta("policy", "check", "--policy", str(out))
    assert "ok at 25 Hz" in check and "backend native" in check, check


def test_bad_inputs_are_refused(tmp_path: Path):
    bad = tmp_path / "bad.pt"
    th.save({"weights": th.zeros(3)}, bad)
    with pytest.raises(ValueError, match="rlkit"):
        export.main(["--torch-actor", str(bad), "--rate", "25", "--out", str(tmp_path / "x.onnx")])
    with pytest.raises(RuntimeError, match="no-such"):
        run_marta("policy", "check", "--policy", str(tmp_path / "no-such.onnx"))
    # --check: a missing file and a file that is not a policy are errors (exit 2), not tracebacks.
    assert export.main(["--check", str(tmp_path / "no-such.onnx")]) == 2
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\x08\x01not an onnx model")
    assert export.main(["--check", str(garbage)]) == 2
    with pytest.raises(SystemExit):
        export.main(["--check", str(garbage), "--out", str(tmp_path / "y.onnx")])


def test_the_episode_defaults_to_one_pass_over_the_video_clip_and_the_stand(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture[str]):
    """Issue 10, item 8: the training default is the video reference, and the episode's
    timeout (absent --timeout) is its clip plus the trained stand, read from the file."""
    duration = json.loads(VIDEO_REFERENCE.read_text())["duration_s"]
    assert duration > 20.0, "6_freekick's balanced reference is the slowed 23 s clip"
    assert train.clip_duration_s(VIDEO_REFERENCE, argparse.ArgumentParser()) == pytest.approx(duration)
    # A reference that cannot say its length: one line, exit 2, before any training.
    bad = tmp_path / "ref.json"
    bad.write_text('{"frames": []}')
    with pytest.raises(SystemExit) as e:
        train.main(["--reference", str(bad), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"--reference {bad}: no clip duration" in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


def test_a_failed_export_leaves_the_existing_policy_as_it_was(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """The file is staged beside --out and replaced only once parity and the runtime's check
    passed: an export that fails (here parity at a tolerance of 0) keeps the working policy."""
    out = tmp_path / "kick.onnx"
    out.write_bytes(b"the policy that flew yesterday")
    args = ["--prior-only", "--reference", str(VIDEO_REFERENCE), "--out", str(out), "--parity-rollout", "10",
            "--parity-random", "5"]
    assert export.main([*args, "--tol", "0"]) == 1
    err = capsys.readouterr().err
    assert "parity above 0" in err and f"{out} left as it was" in err, err
    assert out.read_bytes() == b"the policy that flew yesterday"
    assert [p.name for p in tmp_path.iterdir()] == ["kick.onnx"], "no staged file left behind"
    # The same export at the default tolerance replaces it with the checked file.
    assert export.main(args) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert onnx.load(str(out)).graph.input[0].name and [p.name for p in tmp_path.iterdir()] == ["kick.onnx"]
