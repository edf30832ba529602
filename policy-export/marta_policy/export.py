"""``marta-export``: a trained actor to ONNX with the policy contract, and parity checks.

The exported graph is the deterministic actor ``obs (batch x 103) -> action (batch x 25)``:
``tanh`` of the Gaussian mean (and for residual policies ``clip(a_ref(phase) + scale *
tanh(mean), -1, 1)``). The contract's action mapping (``q = centre + half_range * a``)
is applied by the runtime, never in the graph (DESIGN section 5).

Accepted inputs:

* a checkpoint of ``marta-train``: ``model.pt`` or ``checkpoints/sac_*_steps.pt`` of the
  default trainer (:mod:`marta_policy.fastsac`), or the ``.zip`` of ``--trainer sb3``;
* a plain torch actor: a pickled ``nn.Module`` mapping obs to ``a``, or an rlkit-style
  ``TanhGaussianPolicy`` state dict (``fcs.N.weight/bias``, ``last_fc.weight/bias``),
  given with ``--torch-actor``;
* none: ``--prior-only [--reference REF] [--rate HZ]`` writes the actor whose action is the
  reference prior alone (:mod:`marta_policy.reference`: the reference's open-loop servo goals
  with the gravity feed-forward, as ``marta motion replay`` plays them), i.e. a residual
  policy's zero residual: the baseline SAC starts from, evaluated through the deployed cycle.

Parity: torch, onnxruntime and the Rust runtime (``marta policy infer``) on the same
observations (rollouts of the simulator plus random ones); the maximum absolute
difference must be <= ``--tol`` (1e-5). ``--check FILE`` re-checks an exported file
without its torch model (onnxruntime vs the Rust runtime, and the runtime's contract
check), e.g. after a change of the runtime's evaluator or for a file from another exporter.

Re-stamp: ``--restamp IN.onnx [--out OUT.onnx]`` upgrades a contract version 1 file
(which the runtime refuses) to the current contract with the values it was actually
trained with: the robot's contract for its rate (guard, foot-force scale, phase and
``prev_action`` rules, robot-hash recipe), the ball offset of its reference motion
(``--reference``, default the shipped kick: where training and ``marta eval`` put the
ball, 0.212 m ahead of the right ankle for ``kick_ref.json``), and
``marta.sensor_sampling = "period-mean"`` (version 1's simulator averaged the
accelerometer and pads over the control period). A version 1 runtime fed the actor the
constant ``ball_offset`` (0.30, 0, 0.065) whatever the ball's placement; so that the
re-stamped file computes the same actions while its input is the one stated offset, the
difference is folded into the bias of the first layer that reads ``obs`` (exact up to
float rounding, checked with onnxruntime on random observations). The file's own start
pose, clip, gain schedule and robot hash are kept; a file for another robot, layout or
clip is refused. Without ``--out`` the file is rewritten in place.

Servo gains: the file carries the gain schedule the policy trained with
(``marta.gain_profile``, from ``marta policy contract --reference``; the runtime writes it
to the servos). The reference is the training's (``train.json``'s ``reference``) unless
``--reference`` names one; a schedule that differs from the one in ``train.json``'s
contract is refused, and a policy trained before schedules existed gets none (the
configured gains, as it trained).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch as th
from torch import nn

from .contract import DEFAULT_CONFIG, DEFAULT_REFERENCE, VIDEO_REFERENCE, Contract, run_marta
from .reference import ReferencePrior, fourier_features

OPSET = 17
# IR 8 came with opset 17; newer onnx writes IR versions onnxruntime 1.31 and tract refuse.
IR_VERSION = 8


class PriorModule(nn.Module):
    """``a_ref(phase)`` of :class:`ReferencePrior` in torch (exportable ops only)."""

    def __init__(self, prior: ReferencePrior):
        super().__init__()
        self.register_buffer("coef", th.tensor(prior.coef, dtype=th.float32))
        self.harmonics = prior.harmonics
        self.offset = prior.phase_offset

    def forward(self, obs: th.Tensor) -> th.Tensor:
        s = obs[:, self.offset]
        c = obs[:, self.offset + 1]
        with warnings.catch_warnings():
            # The doubling's picks are constant indices: constants in the trace are what is meant.
            warnings.simplefilter("ignore", th.jit.TracerWarning)
            return fourier_features(s, c, self.harmonics, xp=th) @ self.coef


class DeterministicActor(nn.Module):
    """``obs -> tanh(mean(obs))`` (optionally as a residual on the reference prior)."""

    def __init__(self, body: nn.Module, prior: ReferencePrior | None = None, residual_scale: float = 0.0):
        super().__init__()
        self.body = body
        self.prior = PriorModule(prior) if prior is not None else None
        self.residual_scale = float(residual_scale)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        a = th.tanh(self.body(obs))
        if self.prior is not None:
            a = th.clamp(self.prior(obs) + self.residual_scale * a, -1.0, 1.0)
        return a


def sb3_body(actor) -> nn.Module:
    """The mean path of an SB3 SAC actor (features are the first 103 values already)."""
    return nn.Sequential(actor.latent_pi, actor.mu)


def rlkit_body(state: dict[str, th.Tensor]) -> nn.Module:
    """An rlkit ``TanhGaussianPolicy`` mean path from its state dict (ReLU hidden layers)."""
    layers: list[nn.Module] = []
    k = 0
    while f"fcs.{k}.weight" in state:
        w, b = state[f"fcs.{k}.weight"], state[f"fcs.{k}.bias"]
        lin = nn.Linear(w.shape[1], w.shape[0])
        lin.weight.data.copy_(w)
        lin.bias.data.copy_(b)
        layers += [lin, nn.ReLU()]
        k += 1
    if "last_fc.weight" not in state:
        raise ValueError(f"not an rlkit TanhGaussianPolicy state dict: keys {sorted(state)[:6]}...")
    w, b = state["last_fc.weight"], state["last_fc.bias"]
    last = nn.Linear(w.shape[1], w.shape[0])
    last.weight.data.copy_(w)
    last.bias.data.copy_(b)
    layers.append(last)
    return nn.Sequential(*layers)


def training_metadata(model: Path) -> dict:
    """``train.json`` of a checkpoint: beside ``model.pt``/``model.zip``, or one level up from
    ``checkpoints/`` (empty without one)."""
    here = model.resolve().parent
    metas = [m for m in (here / "train.json", here.parent / "train.json") if m.is_file()]
    return json.loads(metas[0].read_text()) if metas else {}


def prior_only_actor(reference: Path, rate: float, config: Path) -> tuple[DeterministicActor, dict]:
    """``--prior-only``: the actor whose action is the reference prior alone (a residual of
    0): the reference's open-loop servo goals played through the policy contract and the
    deployed cycle, episodes as training's (neutral start, one pass, a 2 s stand). The
    baseline a residual policy starts from, and a kick that needs no training."""
    stand = 2.0
    contract = Contract.query(rate, reference, config, "neutral", stand)
    prior = ReferencePrior.fit(reference, contract, config=config)
    body = nn.Linear(contract.obs_size, contract.action_size)
    nn.init.zeros_(body.weight)
    nn.init.zeros_(body.bias)
    train = {
        "trainer": "none: the reference prior alone (marta-export --prior-only)",
        "rate_hz": rate,
        "reference": str(reference),
        "start_pose": "neutral",
        "episode": {"one_pass_then_stand_s": stand},
        "residual_scale": 0.0,
        "prior": prior.to_dict(),
        "contract": contract.metadata,
    }
    return DeterministicActor(body, prior, 0.0).eval(), train


def load_actor(args) -> tuple[DeterministicActor, dict]:
    """The deterministic actor and what is known of its training."""
    if getattr(args, "prior_only", False):
        return prior_only_actor(args.reference or VIDEO_REFERENCE, args.rate or 25.0, args.config)
    if args.model and Path(args.model).suffix == ".pt":
        from . import fastsac

        actor, _ = fastsac.load_actor(Path(args.model))
        train = training_metadata(Path(args.model))
        prior = ReferencePrior.from_dict(train["prior"]) if train.get("prior") else None
        scale = float(train.get("residual_scale", 0.0))
        return DeterministicActor(actor.body(), prior, scale).eval(), train
    if args.model:
        from stable_baselines3 import SAC

        from .sac import AsymmetricSACPolicy  # noqa: F401  (unpickling needs the class)

        model = SAC.load(args.model, device="cpu")
        train = training_metadata(Path(args.model))
        prior = ReferencePrior.from_dict(train["prior"]) if train.get("prior") else None
        scale = float(train.get("residual_scale", 0.0))
        return DeterministicActor(sb3_body(model.policy.actor), prior, scale).eval(), train
    obj = th.load(args.torch_actor, map_location="cpu", weights_only=False)
    if isinstance(obj, nn.Module):
        return DeterministicActor(_PlainModule(obj)).eval(), {"source": "torch module"}
    if isinstance(obj, dict):
        state = obj.get("state_dict", obj)
        return DeterministicActor(rlkit_body(state)).eval(), {"source": "rlkit TanhGaussianPolicy state dict"}
    raise ValueError(f"{args.torch_actor}: neither an nn.Module nor a state dict ({type(obj).__name__})")


class _PlainModule(nn.Module):
    """A user's module that already outputs ``a`` in [-1, 1]: undo the export's tanh."""

    def __init__(self, m: nn.Module):
        super().__init__()
        self.m = m

    def forward(self, obs):
        return th.atanh(th.clamp(self.m(obs), -1 + 1e-7, 1 - 1e-7))


GAIN_PROFILE = "marta.gain_profile"


def trained_gains(contract: Contract, train: dict) -> None:
    """Make ``contract`` carry the gain schedule the policy trained with, as ``train.json``'s
    contract recorded it (without one, e.g. a bare torch actor: the reference's). Raises
    ``ValueError`` when the reference's schedule is not the one trained with."""
    trained = train.get("contract")
    if trained is None:
        return
    if GAIN_PROFILE not in trained:
        # Trained before gain schedules: the configured gains, which is what no key means.
        contract.metadata.pop(GAIN_PROFILE, None)
    elif trained[GAIN_PROFILE] != contract.metadata.get(GAIN_PROFILE):
        raise ValueError(
            f"the reference's gain profile is not the one the policy trained with (train.json: "
            f"{trained[GAIN_PROFILE]}; reference: {contract.metadata.get(GAIN_PROFILE)}); "
            f"export with the training's --reference {train.get('reference', '')}".rstrip()
        )


def export_onnx(actor: DeterministicActor, contract: Contract, out: Path, extra: dict[str, str]) -> None:
    """Write ``out`` with the contract metadata."""
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = th.zeros(1, contract.obs_size)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        th.onnx.export(
            actor,
            (dummy,),
            str(raw),
            input_names=["obs"],
            output_names=["action"],
            dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
        model = onnx.load(str(raw))
    model.ir_version = IR_VERSION
    del model.metadata_props[:]
    for k, v in {**contract.metadata, **extra}.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=str(v)))
    onnx.checker.check_model(model)
    onnx.save(model, str(out))


def parity_observations(contract: Contract, n_rollout: int, n_random: int, seed: int) -> np.ndarray:
    """Observations from simulator rollouts (random actions) plus random normal ones."""
    from marta_sim import _native

    rng = np.random.default_rng(seed)
    rows = []
    env = _native.KickEnv(control_period_s=1.0 / contract.rate_hz)
    actor, _, _ = env.reset(seed)
    for _ in range(n_rollout):
        rows.append(np.asarray(actor, np.float32))
        actor, _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, contract.action_size).astype(np.float32))
        if term or trunc:
            actor, _, _ = env.reset(None)
    rows += list(rng.normal(0, 1, (n_random, contract.obs_size)).astype(np.float32))
    return np.stack(rows).astype(np.float32)


def parity(actor: DeterministicActor | None, path: Path, obs: np.ndarray, config: Path) -> dict:
    """Max |difference| between torch (when an actor is given), onnxruntime and the Rust
    runtime."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    a_ort = sess.run(["action"], {"obs": obs})[0]
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(obs.tolist(), f)
        obs_file = f.name
    rust = json.loads(run_marta("policy", "infer", "--policy", str(path), "--obs", obs_file, "--config", str(config)))
    Path(obs_file).unlink()
    a_rust = np.array(rust["actions"], np.float32)
    report = {"observations": int(obs.shape[0])}
    if actor is not None:
        with th.no_grad():
            a_torch = actor(th.from_numpy(obs)).numpy()
        report["torch_vs_onnxruntime"] = float(np.abs(a_torch - a_ort).max())
        report["torch_vs_rust"] = float(np.abs(a_torch - a_rust).max())
    report["onnxruntime_vs_rust"] = float(np.abs(a_ort - a_rust).max())
    report["rust_backend"] = rust["backend"]
    return report


def file_rate_hz(path: Path) -> float:
    """The control rate an exported file declares (its ``marta.control_period_s``)."""
    model = onnx.load(str(path), load_external_data=False)
    meta = {p.key: p.value for p in model.metadata_props}
    if "marta.control_period_s" not in meta:
        raise ValueError(f"{path}: no marta.control_period_s in the metadata (not a marta policy file)")
    return 1.0 / float(meta["marta.control_period_s"])


# What a contract version 1 runtime fed the actor as ``ball_offset`` (contract.rs
# TASK_BALL_OFFSET_M), whatever the ball's placement.
V1_BALL_INPUT = (0.30, 0.0, 0.065)
# The keys version 2 added, taken from the robot's contract when re-stamping.
V2_KEYS = (
    "marta.ball_offset_m",
    "marta.ball_offset_frame",
    "marta.phase",
    "marta.first_prev_action",
    "marta.guard",
    "marta.foot_force_scale_n",
    "marta.robot_hash_recipe",
    "marta.sensor_sampling",
)
# Keys that must agree between the old file and the robot's contract (else it is not a
# file for this robot and layout, and re-stamping would not make it one).
SAME_KEYS = (
    "marta.obs_layout",
    "marta.action_size",
    "marta.action_mapping",
    "marta.joint_order",
    "marta.joint_limits_rad",
    "marta.robot_hash",
)


def fold_input_change(model: onnx.ModelProto, offset: int, old: np.ndarray, new: np.ndarray) -> None:
    """Change ``model`` so that it computes, from ``obs`` with ``obs[offset:offset+k] = new``,
    what it computed with ``old`` there: ``bias += W[:, offset:offset+k] @ (old - new)`` in
    every ``Gemm(obs, W, b, transB=1)``. Every other reader of ``obs`` must be a ``Gather``
    of constant indices outside those ``k`` values; anything else raises ``ValueError``."""
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    consts = {n.output[0]: n for n in g.node if n.op_type == "Constant"}
    k = len(old)
    span = set(range(offset, offset + k))
    folded = 0
    for n in g.node:
        if "obs" not in n.input:
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        if n.op_type == "Gemm" and n.input[0] == "obs" and attrs.get("transB", 0) == 1 and len(n.input) == 3:
            w = onnx.numpy_helper.to_array(inits[n.input[1]]).astype(np.float64)
            b_init = inits[n.input[2]]
            b = onnx.numpy_helper.to_array(b_init).astype(np.float64)
            b = b + float(attrs.get("alpha", 1.0)) / float(attrs.get("beta", 1.0)) * (w[:, offset : offset + k] @ (old - new))
            b_init.CopyFrom(onnx.numpy_helper.from_array(b.astype(np.float32), b_init.name))
            folded += 1
        elif n.op_type == "Gather" and n.input[0] == "obs" and n.input[1] in consts:
            idx = onnx.numpy_helper.to_array(consts[n.input[1]].attribute[0].t).reshape(-1)
            if span & set(int(i) for i in idx):
                raise ValueError(f"node {n.name or n.op_type} gathers obs[{idx.tolist()}], part of the ball offset")
        else:
            raise ValueError(f"node {n.name or n.op_type} ({n.op_type}) reads obs in a way the re-stamp cannot fold")
    if folded == 0:
        raise ValueError("no Gemm reads obs: nothing to fold the ball offset into")


def restamp(path: Path, out: Path, reference: Path, config: Path) -> dict:
    """Upgrade the contract version 1 file ``path`` to the current contract (module doc);
    write ``out``; return a report. Raises ``ValueError`` for a file it must not upgrade."""
    import onnxruntime as ort

    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    version = meta.get("marta.contract_version")
    if version is None:
        raise ValueError(f"{path}: no marta.contract_version (not a marta policy file)")
    if version != "1":
        raise ValueError(f"{path}: contract version {version}; only version 1 files are re-stamped")
    rate = 1.0 / float(meta["marta.control_period_s"])
    robot = Contract.query(rate, reference, config, "neutral")
    for key in SAME_KEYS:
        if meta.get(key) != robot.metadata.get(key):
            raise ValueError(
                f"{path}: {key} is {meta.get(key)!r}, this robot's contract has {robot.metadata.get(key)!r} "
                f"(a file for another robot or layout is not re-stamped)"
            )
    clip = meta.get("marta.reference_clip", "")
    if clip != robot.metadata["marta.reference_clip"]:
        raise ValueError(
            f"{path}: the policy imitates clip {clip!r}, the reference {reference} is "
            f"{robot.metadata['marta.reference_clip']!r} (pass the training's --reference)"
        )
    ball = np.array([float(v) for v in robot.metadata["marta.ball_offset_m"].split(",")], np.float64)
    old = np.array(V1_BALL_INPUT, np.float64)
    before = model.SerializeToString()
    fold_input_change(model, robot.offset("ball_offset"), old, ball)
    new = dict(meta)
    for key in V2_KEYS:
        new[key] = robot.metadata[key]
    new["marta.sensor_sampling"] = "period-mean"
    new["marta.contract_version"] = robot.metadata["marta.contract_version"]
    new["marta.export.restamped"] = (
        f"from contract version 1 by marta_policy.export --restamp; ball_offset input {list(V1_BALL_INPUT)} "
        f"folded into the first layer's bias"
    )
    del model.metadata_props[:]
    for k, v in new.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=str(v)))
    onnx.checker.check_model(model)
    # The same actions: the old graph with the old input, the new with the stated one.
    rng = np.random.default_rng(7)
    obs = rng.normal(0, 1, (256, robot.obs_size)).astype(np.float32)
    sl = slice(robot.offset("ball_offset"), robot.offset("ball_offset") + 3)
    obs_old, obs_new = obs.copy(), obs.copy()
    obs_old[:, sl] = old.astype(np.float32)
    obs_new[:, sl] = ball.astype(np.float32)
    a_old = ort.InferenceSession(before, providers=["CPUExecutionProvider"]).run(["action"], {"obs": obs_old})[0]
    a_new = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(
        ["action"], {"obs": obs_new}
    )[0]
    diff = float(np.abs(a_old - a_new).max())
    if not diff <= 1e-5:
        raise ValueError(f"{path}: the re-stamped graph differs from the original by {diff:.2e} (> 1e-5)")
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    return {
        "onnx": str(out),
        "from": str(path),
        "contract_version": int(new["marta.contract_version"]),
        "ball_offset_m": ball.tolist(),
        "sensor_sampling": new["marta.sensor_sampling"],
        "max_action_difference": diff,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="marta-export", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", type=Path, help="a marta-train checkpoint: model.pt (or .zip of --trainer sb3)")
    src.add_argument("--torch-actor", type=Path, help="torch nn.Module or rlkit TanhGaussianPolicy state dict")
    src.add_argument("--prior-only", action="store_true",
                     help="no trained actor: the reference prior alone (the open-loop servo goals of --reference, at --rate or 25 Hz)")
    src.add_argument("--check", type=Path, help="re-check an exported .onnx (onnxruntime vs Rust, contract)")
    src.add_argument("--restamp", type=Path, help="upgrade a contract version 1 .onnx to the current contract")
    p.add_argument("--out", type=Path, help="the .onnx file to write (not with --check)")
    p.add_argument("--rate", type=float, help="control rate, Hz (default: the training's)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("--reference", type=Path, help="reference motion (default: the training's, else the shipped kick)")
    p.add_argument("--tol", type=float, default=1e-5, help="parity tolerance (max abs difference)")
    p.add_argument("--parity-rollout", type=int, default=200)
    p.add_argument("--parity-random", type=int, default=56)
    p.add_argument("--no-parity", action="store_true")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    if args.restamp is not None:
        out = args.out or args.restamp
        try:
            report = restamp(args.restamp, out, args.reference or DEFAULT_REFERENCE, args.config)
        except (ValueError, RuntimeError, OSError) as e:
            print(f"marta-export: {e}", file=sys.stderr)
            return 2
        return finish(args, out, report, True, f"re-stamped {args.restamp} -> {out} (contract v{report['contract_version']})")
    if args.check is not None:
        if args.out is not None:
            p.error("--check reads a file; --out is for --model or --torch-actor")
        return check_file(args)
    if args.out is None:
        p.error("--out is required with --model, --torch-actor or --prior-only")

    actor, train = load_actor(args)
    rate = args.rate or train.get("rate_hz")
    if not rate:
        p.error("--rate is needed when the training's rate is not known")
    reference = args.reference or Path(train.get("reference") or DEFAULT_REFERENCE)
    episode = train.get("episode", "loop")
    stand = episode.get("one_pass_then_stand_s") if isinstance(episode, dict) else None
    contract = Contract.query(rate, reference, args.config, train.get("start_pose", "clip"), stand)
    try:
        trained_gains(contract, train)
    except ValueError as e:
        print(f"marta-export: {e}", file=sys.stderr)
        return 2
    extra = {
        "marta.export.source": str(args.model or args.torch_actor or f"prior of {reference}"),
        "marta.export.trainer": train.get("trainer", train.get("source", "unknown")),
        "marta.export.preset": str(train.get("preset", "")),
        "marta.export.residual_scale": str(actor.residual_scale),
    }
    if actor.prior is not None:
        pr = train["prior"]
        extra["marta.export.prior"] = (
            f"Fourier series of the phase, {pr['harmonics']} harmonics, fitted to the reference's "
            f"{'servo goals (angles + gravity feed-forward)' if pr.get('feed_forward') else 'bare angles'}")
    # Written beside --out and checked there; --out is replaced only by a file that passed
    # parity and the runtime's check, so a failed export never clobbers a working policy.
    staged = staging_path(args.out)
    try:
        export_onnx(actor, contract, staged, extra)
        report = {"onnx": str(args.out), "rate_hz": rate, "residual": actor.prior is not None}
        ok = True
        if not args.no_parity:
            obs = parity_observations(contract, args.parity_rollout, args.parity_random, seed=1)
            par = parity(actor, staged, obs, args.config)
            report["parity"] = par
            worst = max(par["torch_vs_onnxruntime"], par["torch_vs_rust"], par["onnxruntime_vs_rust"])
            ok = worst <= args.tol
            report["parity_ok"] = ok
        rc = finish(args, staged, report, ok, f"wrote {args.out} ({rate} Hz, residual: {report['residual']})",
                    shown=args.out)
        if rc == 0:
            os.replace(staged, args.out)
        else:
            print(f"marta-export: {args.out} left as it was", file=sys.stderr)
        return rc
    finally:
        staged.unlink(missing_ok=True)


def staging_path(out: Path) -> Path:
    """Where an export is written before it passed its checks: beside ``out`` (the same
    file system, so the final rename is atomic), a hidden ``.onnx`` file."""
    return out.with_name(f".{out.stem}.partial{os.getpid()}.onnx")


def check_file(args: argparse.Namespace) -> int:
    """``--check FILE``: onnxruntime vs the Rust runtime on the parity observations at the
    file's rate, then the runtime's contract check (which refuses a mismatched file)."""
    if not args.check.is_file():
        print(f"marta-export: {args.check}: no such file", file=sys.stderr)
        return 2
    try:
        rate = file_rate_hz(args.check)
    except Exception as e:  # onnx's DecodeError for a file that is not ONNX, or no contract
        print(f"marta-export: {args.check}: {e}", file=sys.stderr)
        return 2
    contract = Contract.query(rate, args.reference or DEFAULT_REFERENCE, args.config)
    report = {"onnx": str(args.check), "rate_hz": rate}
    obs = parity_observations(contract, args.parity_rollout, args.parity_random, seed=1)
    report["parity"] = parity(None, args.check, obs, args.config)
    ok = report["parity"]["onnxruntime_vs_rust"] <= args.tol
    report["parity_ok"] = ok
    return finish(args, args.check, report, ok, f"checked {args.check} ({rate:g} Hz)")


def finish(args: argparse.Namespace, path: Path, report: dict, ok: bool, headline: str,
           shown: Path | None = None) -> int:
    """The runtime's contract check of ``path``, then the report (text or JSON), naming the
    file ``shown`` (the destination of a staged export) where given."""
    name = str(shown or path)
    try:
        check = run_marta("policy", "check", "--policy", str(path), "--config", str(args.config)).strip()
    except RuntimeError as e:  # the runtime refuses the file: say why, as the runtime said it
        print(f"marta-export: the runtime refuses {name}: {str(e).replace(str(path), name)}", file=sys.stderr)
        return 1
    check = check.replace(str(path), name)
    report["runtime_check"] = check
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(headline)
        if "parity" in report:
            par = report["parity"]
            pairs = [("torch-ort", "torch_vs_onnxruntime"), ("torch-rust", "torch_vs_rust"), ("ort-rust", "onnxruntime_vs_rust")]
            figures = ", ".join(f"{name} {par[key]:.2e}" for name, key in pairs if key in par)
            print(
                f"parity over {par['observations']} observations: {figures} "
                f"(rust backend {par['rust_backend']}) -> {'ok' if ok else 'FAILED'} (tol {args.tol:g})"
            )
        print(check)
    if not ok:
        print(f"marta-export: parity above {args.tol:g}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
