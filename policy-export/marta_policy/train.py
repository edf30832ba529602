"""``marta-train``: SAC on the Marta kick (thesis 4.4, Table 3 defaults).

Runs N simulated worlds on Rust threads and trains SAC with the actor on the deployable
observation and the critics on the privileged one. By default the trainer is
:mod:`marta_policy.fastsac` (float32 SAC in plain torch, the worlds stepping on their own
core while the update runs: ``scripts/bench_train.py`` measures it); ``--trainer sb3`` is
the Stable-Baselines3 path the shipped ``kick.onnx`` was trained with
(:mod:`marta_policy.train_sb3`). Writes to ``--out``: ``train.json`` (settings, reference
prior, the exact command), ``progress.csv`` (losses, alpha, steps/s and updates/s every
``--log-every`` updates), ``episodes.csv`` (every episode's return, length and mean
reward terms, hit, ball travel, min foot-ball distance), ``checkpoints/sac_<steps>_steps.pt``
and ``model.pt`` (``.zip`` for ``sb3``). ``--resume`` continues from the latest checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch as th

from .contract import DEFAULT_CONFIG, VIDEO_REFERENCE, Contract
from .fastsac import SAC, Laps, ReplayBuffer, SACConfig, check_format, set_exploration_std, warm_start
from .reference import ReferencePrior
from .vec_env import INFO_KEYS, MartaVecEnv


class EpisodeCsv:
    """Every finished episode as a row of ``episodes.csv``: return, length, the mean of each
    reward term, the task figures (``INFO_KEYS``) and whether it terminated (else timed out).
    Sums are kept per world in arrays, so a step costs a few numpy operations."""

    def __init__(self, path: Path, term_names: list[str], n: int, append: bool, t0: float):
        self.terms = [f"r_{name}" for name in term_names]
        new = not (append and path.is_file())
        self.file = path.open("w" if new else "a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["episode", "timesteps", "wall_s", "return", "length", *self.terms, *INFO_KEYS, "terminated"])
        self.episodes = 0 if new else max(sum(1 for _ in path.open()) - 1, 0)
        self.sums = np.zeros((n, len(self.terms)))
        self.ret = np.zeros(n)
        self.len = np.zeros(n, int)
        self.recent: list[float] = []
        self.t0 = t0

    def record(self, out: dict, done: np.ndarray, timesteps: int) -> None:
        self.sums += out["terms"]
        self.ret += out["reward"]
        self.len += 1
        for i in np.flatnonzero(done):
            means = self.sums[i] / max(self.len[i], 1)
            self.csv.writerow(
                [self.episodes, timesteps, round(time.time() - self.t0, 1), round(float(self.ret[i]), 4), int(self.len[i]),
                 *[round(float(m), 4) for m in means], *[np.asarray(out[k])[i].item() for k in INFO_KEYS],
                 int(out["terminated"][i])]
            )
            self.recent = (self.recent + [float(self.ret[i])])[-100:]
            self.episodes += 1
            self.sums[i] = 0
            self.ret[i] = 0
            self.len[i] = 0

    def close(self) -> None:
        self.file.close()


class Trainer:
    """The fast path's loop, one vector step at a time (CleanRL-style, top to bottom in :meth:`step`).

    The worlds step on a worker thread (``native.step`` releases the GIL, so the physics runs
    on its own core) while this thread runs the SAC updates that fall due in that step; the
    transition is written to the replay buffer when the physics is back. So the updates of
    step ``t`` sample the buffer without transition ``t``, one vector step of lag an
    off-policy learner does not notice. ``async_physics=False`` steps the worlds first and
    updates after (the same work, one core at a time: the benchmark's comparison).

    :param venv: the worlds (``MartaVecEnv``: its ``native`` vector and its residual action map)
    :param sac: the learner
    :param buf: the replay buffer
    :param updates_per_step: SAC updates per vector step (``gradient_steps / train_freq``)
    :param learning_starts: environment steps of uniform random actions before the first update
    :param laps: when given, wall time is accumulated per section (the benchmark)
    """

    def __init__(self, venv: MartaVecEnv, sac: SAC, buf: ReplayBuffer, *, updates_per_step: float,
                 learning_starts: int, seed: int, async_physics: bool = True, laps: Laps | None = None):
        self.venv, self.native, self.sac, self.buf = venv, venv.native, sac, buf
        self.n = venv.num_envs
        self.actor_size = venv.actor_size
        self.updates_per_step = float(updates_per_step)
        self.random_until = learning_starts
        self.learn_after = learning_starts
        self.rng = np.random.default_rng(seed)
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="marta-physics") if async_physics else None
        self.laps = laps
        self.timesteps = 0
        self.credit = 0.0
        self.physics_s = 0.0
        self.losses: dict[str, th.Tensor] = {}
        self.obs = np.zeros((self.n, venv.actor_size + venv.critic_size), np.float32)

    def reset(self, seed: int | None) -> None:
        actor, critic = self.native.reset(seed)
        self.obs = np.concatenate([actor, critic], 1)

    def _physics(self, actions: np.ndarray) -> dict:
        t = time.perf_counter()
        out = self.native.step(actions)
        self.physics_s += time.perf_counter() - t
        return out

    def _lap(self, name: str) -> None:
        if self.laps is not None:
            self.laps.lap(name)

    def step(self) -> tuple[dict, np.ndarray]:
        """One vector step (and the updates due in it); returns the binding's output and ``done``."""
        if self.laps is not None:
            self.laps.start()
        # ALGO LOGIC: uniform random actions until learning starts (SB3's warm-up), then the
        # stochastic policy on the deployable part of the observation.
        actor_obs = self.obs[:, : self.actor_size]
        if self.timesteps < self.random_until:
            action = self.rng.uniform(-1.0, 1.0, (self.n, self.venv.action_space.shape[0])).astype(np.float32)
        else:
            action = self.sac.actor.act(th.from_numpy(actor_obs)).numpy()
        env_action = np.ascontiguousarray(self.venv.env_action(action, actor_obs), np.float32)
        self._lap("policy")
        if self.pool is not None:
            pending = self.pool.submit(self._physics, env_action)
            self._lap("submit")
        else:
            out = self._physics(env_action)
            self._lap("physics")
        if self.timesteps >= self.learn_after:
            self.credit += self.updates_per_step
            while self.credit >= 1.0:
                batch = self.buf.sample(self.sac.cfg.batch)
                self._lap("sample")
                self.losses = self.sac.update(batch, self.laps)
                self.credit -= 1.0
        if self.pool is not None:
            out = pending.result()
            self._lap("physics_wait")
        # TRY NOT TO MODIFY: a world that ended this step was reset in it; its transition's
        # next observation is the episode's last one (final_*), not the new episode's first.
        next_obs = np.concatenate([out["actor"], out["critic"]], 1)
        done = out["terminated"] | out["truncated"]
        real_next = next_obs
        if done.any():
            real_next = next_obs.copy()
            real_next[done] = np.concatenate([out["final_actor"], out["final_critic"]], 1)[done]
        self.buf.add(self.obs, action, out["reward"], real_next, out["terminated"])
        self.obs = next_obs
        self.timesteps += self.n
        self._lap("buffer")
        return out, done

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def record_resume(meta: dict, out: Path, ck: Path, steps: int, buf_path: Path, refill: int | None) -> None:
    """Say and record in ``meta`` that a run resumes from checkpoint ``ck`` at ``steps``;
    ``refill``: the steps collected before updating again because no buffer was saved at
    ``buf_path`` (``None``: it was loaded). Both trainers resume through this."""
    if refill is not None:
        meta["refill_steps"] = refill
        print(f"no replay buffer at {buf_path}: collecting {refill} steps before updating")
    print(f"resuming from {ck} at {steps} steps")
    prev = json.loads((out / "train.json").read_text()) if (out / "train.json").is_file() else {}
    meta["resumed_from"] = str(ck)
    meta["wall_s_before"] = prev.get("wall_s", 0.0) + prev.get("wall_s_before", 0.0)


def checkpoints(out: Path) -> list[Path]:
    """The fast path's checkpoints in ``out/checkpoints``, oldest first."""
    return sorted((out / "checkpoints").glob("sac_*_steps.pt"), key=lambda p: int(p.stem.split("_")[-2]))


def save_checkpoint(path: Path, trainer: Trainer, episodes: int, buffer: bool) -> None:
    state = trainer.sac.state_dict()
    state.update(timesteps=trainer.timesteps, episodes=episodes, torch_rng=th.get_rng_state())
    th.save(state, path)
    if buffer:
        th.save(trainer.buf.state_dict(), path.with_name(path.name.replace("sac_", "sac_replay_buffer_")))


def train_fast(args: argparse.Namespace, venv: MartaVecEnv, meta: dict, out: Path) -> int:
    """Train with :mod:`marta_policy.fastsac` (``args`` as ``marta-train`` parsed them)."""
    cfg = SACConfig(
        actor_size=venv.actor_size,
        obs_size=venv.actor_size + venv.critic_size,
        action_size=int(venv.action_space.shape[0]),
        actor_net=list(args.net),
        critic_net=list(args.critic_net or args.net),
        lr=args.lr,
        gamma=args.gamma,
        tau=args.tau,
        batch=args.batch,
        init_alpha=SACConfig.init_alpha if args.init_alpha is None else args.init_alpha,
        target_entropy=args.target_entropy,
        actor_delay=args.actor_delay,
        actor_lr=args.actor_lr,
        fixed_std=args.fixed_std,
    )
    meta["trainer"] = "marta_policy.fastsac (marta-train, float32 SAC in torch)"
    meta["hyper"]["critic_net"] = cfg.critic_net
    meta["hyper"]["updates_per_step"] = args.gradient_steps / args.train_freq
    meta["threads"] = {"torch": th.get_num_threads(), "rust": args.threads, "async_physics": not args.sync_physics}
    th.manual_seed(args.seed)
    ck = checkpoints(out)[-1] if args.resume and checkpoints(out) else None
    if args.resume and ck is None:
        print(f"marta-train: --resume, but {out / 'checkpoints'} holds no sac_*_steps.pt", file=sys.stderr)
        return 2
    state = None
    if ck is not None:
        state = th.load(ck, map_location="cpu", weights_only=False)
        check_format(state, ck)
        saved = SACConfig(**state["config"])
        if (saved.actor_size, saved.obs_size, saved.action_size) != (cfg.actor_size, cfg.obs_size, cfg.action_size):
            print(f"marta-train: {ck} is for observations {saved.actor_size}/{saved.obs_size} and {saved.action_size} "
                  f"actions; this environment has {cfg.actor_size}/{cfg.obs_size} and {cfg.action_size}", file=sys.stderr)
            return 2
        sac = SAC.from_state_dict(state)
        th.set_rng_state(state["torch_rng"])
    elif args.init_from is not None:
        try:
            init = th.load(args.init_from, map_location="cpu", weights_only=False)
            sac = warm_start(init, cfg, alpha=args.init_alpha)
        except (OSError, ValueError, RuntimeError, KeyError, TypeError) as e:
            print(f"marta-train: --init-from {args.init_from}: {e}", file=sys.stderr)
            return 2
        alpha = float(sac.log_alpha.detach().exp())
        meta["init_from"] = {"checkpoint": str(args.init_from), "timesteps": int(init.get("timesteps", 0)),
                             "updates": int(init["updates"]), "alpha": alpha}
        print(f"starting from {args.init_from} ({init['updates']} updates, alpha {alpha:.4f}), "
              f"new optimisers at lr {cfg.lr}")
    else:
        sac = SAC(cfg)
    if args.init_std is not None:  # a new run: main() refuses --init-std with --resume
        set_exploration_std(sac.actor, args.init_std)
    buf = ReplayBuffer(args.buffer, cfg.obs_size, cfg.action_size, seed=args.seed)
    trainer = Trainer(venv, sac, buf, updates_per_step=args.gradient_steps / args.train_freq,
                      learning_starts=args.learning_starts, seed=args.seed, async_physics=not args.sync_physics)
    if state is not None or args.init_from is not None:
        # A resumed or warm-started policy acts from the first step (a warm start's updates
        # still wait for --learning-starts).
        trainer.random_until = 0
    if state is not None:
        trainer.timesteps = int(state["timesteps"])
        buf_path = ck.with_name(ck.name.replace("sac_", "sac_replay_buffer_"))
        if buf_path.is_file():
            buf.load_state_dict(th.load(buf_path, map_location="cpu", weights_only=False))
            trainer.learn_after = trainer.timesteps
            refill = None
        else:
            # No saved buffer (--save-buffer was off): refill it (with the policy's actions)
            # before updating again, instead of fitting the first updates to a handful of
            # transitions.
            trainer.learn_after = trainer.timesteps + args.learning_starts
            refill = args.learning_starts
        record_resume(meta, out, ck, trainer.timesteps, buf_path, refill)
    (out / "train.json").write_text(json.dumps(meta, indent=2))
    (out / "checkpoints").mkdir(exist_ok=True)
    t0 = time.time()
    episodes = EpisodeCsv(out / "episodes.csv", venv.term_names, venv.num_envs, append=state is not None, t0=t0)
    progress_new = state is None or not (out / "progress.csv").is_file()
    progress_file = (out / "progress.csv").open("w" if progress_new else "a", newline="")
    progress = csv.writer(progress_file)
    loss_keys = ["critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean"]
    if progress_new:
        progress.writerow(["timesteps", "updates", "episodes", "wall_s", "steps_per_s", "updates_per_s",
                           "return_mean_100", *loss_keys])
    # Resumed runs continue each world's random stream from a new seed, not the first episodes again.
    trainer.reset(args.seed + trainer.timesteps)
    start_steps, start_updates = trainer.timesteps, sac.updates
    next_ck = (trainer.timesteps // args.checkpoint_every + 1) * args.checkpoint_every
    next_log = sac.updates + args.log_every
    try:
        while trainer.timesteps < args.steps:
            out_step, done = trainer.step()
            episodes.record(out_step, done, trainer.timesteps)
            if trainer.timesteps >= next_ck:
                save_checkpoint(out / "checkpoints" / f"sac_{trainer.timesteps}_steps.pt", trainer, episodes.episodes,
                                args.save_buffer)
                next_ck += args.checkpoint_every
            if sac.updates >= next_log or trainer.timesteps >= args.steps:
                wall = time.time() - t0
                losses = [round(float(trainer.losses[k]), 5) if k in trainer.losses else "" for k in loss_keys]
                ret = round(float(np.mean(episodes.recent)), 3) if episodes.recent else ""
                sps = (trainer.timesteps - start_steps) / max(wall, 1e-9)
                ups = (sac.updates - start_updates) / max(wall, 1e-9)
                progress.writerow([trainer.timesteps, sac.updates, episodes.episodes, round(wall, 1), round(sps, 1),
                                   round(ups, 2), ret, *losses])
                progress_file.flush()
                episodes.file.flush()
                if not args.no_progress:
                    eta = (args.steps - trainer.timesteps) / max(sps, 1e-9)
                    print(f"{trainer.timesteps} steps, {sac.updates} updates, {episodes.episodes} episodes, "
                          f"return {ret}, {sps:.0f} steps/s, {ups:.1f} updates/s, eta {eta / 60:.1f} min", flush=True)
                next_log = sac.updates + args.log_every
    finally:
        trainer.close()
        episodes.close()
        progress_file.close()
    wall = time.time() - t0
    save_checkpoint(out / "model.pt", trainer, episodes.episodes, buffer=False)
    meta["wall_s"] = round(wall, 1)
    meta["timesteps"] = int(trainer.timesteps)
    meta["updates"] = int(sac.updates)
    meta["physics_s"] = round(trainer.physics_s, 1)
    (out / "train.json").write_text(json.dumps(meta, indent=2))
    done_steps = trainer.timesteps - start_steps
    print(f"trained {trainer.timesteps} steps, {sac.updates} updates in {wall:.0f} s ({done_steps / max(wall, 1e-9):.0f} "
          f"steps/s, {(sac.updates - start_updates) / max(wall, 1e-9):.1f} updates/s); model {out / 'model.pt'}")
    return 0

# The episode timeout of a looping clip (--loop-clip), s.
LOOP_TIMEOUT_S = 20.0


def clip_duration_s(reference: Path, p: argparse.ArgumentParser) -> float:
    """The reference's clip length (its ``duration_s``), s; a file that cannot give it is one
    clear line (``p.error``, exit 2)."""
    try:
        d = float(json.loads(Path(reference).read_text())["duration_s"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        p.error(f"--reference {reference}: no clip duration ({type(e).__name__}: {e})")
    if not (d > 0 and d < float("inf")):
        p.error(f"--reference {reference}: duration_s {d} is not a positive length")
    return d


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="marta-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="EXP-01", help="reward preset EXP-01 ... EXP-04 (thesis 5.3)")
    p.add_argument("--steps", type=int, default=300_000, help="environment steps (all worlds together)")
    p.add_argument("--envs", type=int, default=2, help="simulated worlds")
    p.add_argument("--threads", type=int, default=1, help="Rust threads stepping them")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch threads of the update (1: the other core steps the worlds meanwhile)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/kick"))
    p.add_argument("--residual-scale", type=float, default=0.3,
                   help="residual actions around the reference's servo goals, this fraction of each half range (0: absolute actions)")
    p.add_argument("--no-feed-forward", action="store_true",
                   help="fit the residual prior to the bare reference angles (the policies before the gravity feed-forward)")
    p.add_argument("--prior-harmonics", type=int, default=None,
                   help="harmonics of the residual prior (default: the fewest within 1.5 deg of the goals, from 12 doubling)")
    p.add_argument("--timeout", type=float, default=None,
                   help="episode timeout, s (default: one pass over the clip and --stand-after, so that an episode "
                        "from the standing start holds the whole deployed kick; with --loop-clip, 20 s)")
    p.add_argument("--stand-after", type=float, default=2.0,
                   help="the deployed kick's episode: one pass over the clip, then this many seconds of standing in "
                        "the neutral pose at phase 0 (as the deployed loop's settle), s")
    p.add_argument("--loop-clip", action="store_true",
                   help="loop the clip over the whole episode instead (thesis 4.6.1; the shipped policies of "
                        "contract version 1 were trained so)")
    p.add_argument("--neutral-start", type=float, default=0.5,
                   help="fraction of episodes that start standing in the neutral pose at phase 0, where the "
                        "deployed loop starts the policy (its contract's start pose is then the neutral pose); "
                        "0: reference-state initialisation only, start pose the clip's first frame")
    p.add_argument("--control-period", type=float, default=None, help="s (default: the preset's)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--net", type=int, nargs="+", default=[512, 512])
    p.add_argument("--buffer", type=int, default=300_000)
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--train-freq", type=int, default=1, help="vector steps between updates")
    p.add_argument("--gradient-steps", type=int, default=1)
    p.add_argument("--checkpoint-every", type=int, default=25_000, help="environment steps")
    p.add_argument("--save-buffer", action="store_true", help="save the replay buffer with checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    p.add_argument("--init-from", type=Path, default=None, metavar="CHECKPOINT",
                   help="fast trainer: start a new run from this checkpoint's actor, critics and alpha, with new "
                        "optimisers at --lr and an empty replay buffer (a fine-tune); the networks must match --net")
    p.add_argument("--init-alpha", type=float, default=None, metavar="A",
                   help="fast trainer: the entropy coefficient to start from (default 1, as SB3's ent_coef=auto; "
                        "with --init-from, the checkpoint's)")
    p.add_argument("--target-entropy", type=float, default=None, metavar="H",
                   help="fast trainer: the policy entropy alpha steers to, nats (default -actions, as SB3); lower: "
                        "less exploration noise around the actions")
    p.add_argument("--init-std", type=float, default=None, metavar="S",
                   help="fast trainer, a new run: the actor's exploration std (before the tanh) to start from, for "
                        "every observation (default: the network's, about 1; with --init-from, the checkpoint's)")
    p.add_argument("--actor-delay", type=int, default=0, metavar="UPDATES",
                   help="fast trainer: updates of the critics alone before the actor and alpha learn too (for a "
                        "fine-tune: the critics first fit what the warm policy does)")
    p.add_argument("--actor-lr", type=float, default=None, help="fast trainer: the actor's learning rate (default --lr)")
    p.add_argument("--fixed-std", action="store_true",
                   help="fast trainer: do not train the actor's exploration std (it stays at --init-std's, or the "
                        "checkpoint's)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--reference", type=Path, default=VIDEO_REFERENCE,
                   help="reference motion (default: 6_freekick retargeted from the video, as in the thesis; the "
                        "DeepMimic kick of the first shipped policies is sim/data/motion/kick_ref.json)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("--randomize", action="store_true",
                   help="domain randomisation: each episode's world drawn from the [randomize] table of the "
                        "robot config (servos, armature, masses, friction, latency, IMU, ball); evaluate with "
                        "marta eval --randomize")
    p.add_argument("--ball-goal", type=float, default=None, metavar="M",
                   help="not in the thesis: after the hit the goal term also pays the ball's travel over M metres "
                        "(at most 1 more), each step the robot is still up; default: the thesis's goal term")
    p.add_argument("--trainer", choices=["fast", "sb3"], default="fast",
                   help="fast: marta_policy.fastsac (default); sb3: Stable-Baselines3, as kick.onnx was trained")
    p.add_argument("--critic-net", type=int, nargs="+", default=None, help="critic hidden layers (default: --net)")
    p.add_argument("--sync-physics", action="store_true",
                   help="fast trainer: step the worlds, then update (default: the update runs while they step)")
    p.add_argument("--log-every", type=int, default=1000, help="fast trainer: updates between progress.csv rows")
    args = p.parse_args(argv)
    for name in ("steps", "envs", "threads", "torch_threads", "batch", "buffer", "train_freq", "gradient_steps",
                 "checkpoint_every", "log_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1 (got {getattr(args, name)})")
    if args.learning_starts < args.batch and args.trainer == "fast":
        p.error(f"--learning-starts ({args.learning_starts}) must be at least --batch ({args.batch})")
    # The fine-tune's options (policy-export/README.md): the fast trainer's only.
    fast_only = {"--init-from": args.init_from is not None, "--init-alpha": args.init_alpha is not None,
                 "--target-entropy": args.target_entropy is not None, "--init-std": args.init_std is not None,
                 "--actor-delay": args.actor_delay != 0, "--actor-lr": args.actor_lr is not None,
                 "--fixed-std": args.fixed_std}
    if args.trainer == "sb3" and any(fast_only.values()):
        p.error(", ".join(k for k, given in fast_only.items() if given) + ": for the fast trainer only")
    if args.resume and (args.init_from is not None or args.init_std is not None):
        p.error("--init-from and --init-std start a new run (to continue a run, --resume alone)")
    for name in ("init_alpha", "init_std", "actor_lr"):
        v = getattr(args, name)
        if v is not None and not (v > 0 and math.isfinite(v)):
            p.error(f"--{name.replace('_', '-')} must be a positive number (got {v})")
    if args.target_entropy is not None and not math.isfinite(args.target_entropy):
        p.error(f"--target-entropy must be a finite number of nats (got {args.target_entropy})")
    if args.actor_delay < 0:
        p.error(f"--actor-delay must be at least 0 (got {args.actor_delay})")
    if args.critic_net is not None and args.trainer == "sb3":
        p.error("--critic-net is for the fast trainer (SB3's net_arch is --net, for both)")
    if args.timeout is None:
        args.timeout = LOOP_TIMEOUT_S if args.loop_clip else clip_duration_s(args.reference, p) + args.stand_after
    if not args.timeout > 0:
        p.error(f"--timeout must be positive (got {args.timeout})")
    if args.ball_goal is not None and not (args.ball_goal > 0 and math.isfinite(args.ball_goal)):
        p.error(f"--ball-goal must be a positive distance in metres (got {args.ball_goal})")

    th.set_num_threads(args.torch_threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = dict(
        preset=args.preset,
        timeout_s=args.timeout,
        control_period_s=args.control_period,
        neutral_start_prob=args.neutral_start,
        stand_after_s=None if args.loop_clip else args.stand_after,
        config=str(args.config),
        reference=str(args.reference),
        randomize=args.randomize,
        ball_goal_m=args.ball_goal,
    )
    venv = MartaVecEnv(args.envs, threads=args.threads, seed=args.seed, **env_kwargs)
    rate = 1.0 / float(venv.native.control_period_s)
    start_pose = "neutral" if args.neutral_start > 0 else "clip"
    contract = Contract.query(rate, args.reference, args.config, start_pose,
                              None if args.loop_clip else args.stand_after)
    prior = (ReferencePrior.fit(args.reference, contract, args.prior_harmonics, not args.no_feed_forward, args.config)
             if args.residual_scale > 0 else None)
    venv.prior, venv.residual_scale = prior, args.residual_scale
    meta = {
        "trainer": "stable-baselines3 SAC (marta-train)",
        "command": " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]),
        "preset": args.preset,
        "rate_hz": rate,
        "envs": args.envs,
        "seed": args.seed,
        "residual_scale": args.residual_scale,
        "neutral_start": args.neutral_start,
        "episode": "loop" if args.loop_clip else {"one_pass_then_stand_s": args.stand_after},
        "randomize": args.randomize,
        "ball_goal_m": args.ball_goal,
        "start_pose": start_pose,
        "reference": str(args.reference),
        "prior": prior.to_dict() if prior else None,
        "hyper": {k: getattr(args, k) for k in ("lr", "gamma", "tau", "batch", "net", "buffer", "learning_starts",
                                                 "train_freq", "gradient_steps", "timeout", "init_alpha",
                                                 "target_entropy", "init_std", "actor_delay", "actor_lr",
                                                 "fixed_std")},
        "contract": contract.metadata,
    }
    if prior:
        print(f"reference prior: {prior.harmonics} harmonics, fit to the {'servo goals (gravity feed-forward)' if prior.feed_forward else 'bare angles'}, "
              f"RMS {prior.fit_rmse:.4f}, max {prior.fit_max:.4f} (action units), {prior.fit_inner_max_deg:.2f} deg inside the clip, "
              f"{prior.fit_max_deg:.2f} deg with its ends")
    if args.trainer == "sb3":
        from .train_sb3 import train_sb3

        return train_sb3(args, venv, meta, out)
    return train_fast(args, venv, meta, out)


if __name__ == "__main__":
    sys.exit(main())
