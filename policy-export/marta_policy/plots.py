"""``marta-plot-training``: reward curves of a training run (thesis Fig. 28-31 style).

Reads ``episodes.csv`` of ``marta-train`` and writes ``reward_total.png`` (episode return
and its 100-episode moving average), ``reward_terms.png`` (each term's per-episode mean,
weighted as in the reward, stacked) and ``reward_terms_grid.png`` (one panel per term)
and ``task.png`` (ball travel, min foot-ball distance, episode length).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

# Term weights W of thesis 5.3 (EXP-01 ... EXP-04 share them).
WEIGHTS = {"r_pose": 0.5, "r_root": 0.2, "r_vel": 0.05, "r_ee": 0.15, "r_com": 0.1, "r_goal": 0.3}


def moving(x: np.ndarray, n: int = 100) -> np.ndarray:
    n = max(1, min(n, len(x)))
    c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
    out = (c[n:] - c[:-n]) / n
    return np.concatenate([np.full(n - 1, np.nan), out])


def plot(run: Path, out: Path | None = None) -> list[Path]:
    out = out or run
    out.mkdir(parents=True, exist_ok=True)
    df = pd.read_csv(run / "episodes.csv")
    if df.empty:
        raise ValueError(f"{run / 'episodes.csv'} has no episodes yet")
    terms = [c for c in df.columns if c.startswith("r_")]
    files = []

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(df["episode"], df["return"], lw=0.5, alpha=0.4, label="episode return")
    ax.plot(df["episode"], moving(df["return"]), lw=2, label="moving average (100)")
    ax.set_xlabel("episode")
    ax.set_ylabel("total reward")
    ax.set_title("Total reward per episode")
    ax.legend()
    ax.grid(alpha=0.3)
    files.append(out / "reward_total.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    stack = [moving(df[t] * WEIGHTS.get(t, 1.0) * df["length"]) for t in terms]
    ax.stackplot(df["episode"], *[np.nan_to_num(s) for s in stack], labels=[f"{t[2:]} (W={WEIGHTS.get(t, 1.0)})" for t in terms])
    ax.set_xlabel("episode")
    ax.set_ylabel("weighted reward per episode (moving average 100)")
    ax.set_title("Contribution of each reward term")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    files.append(out / "reward_terms.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 3, figsize=(11, 6), sharex=True)
    for ax, t in zip(axes.flat, terms):
        ax.plot(df["episode"], df[t], lw=0.4, alpha=0.35)
        ax.plot(df["episode"], moving(df[t]), lw=1.8)
        ax.set_title(f"R_{t[2:]} (mean per step)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("episode")
    files.append(out / "reward_terms_grid.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for ax, (col, label) in zip(
        axes, [("ball_travel_m", "ball travel, m"), ("min_foot_ball_m", "min foot-ball distance, m"), ("time_s", "episode length, s")]
    ):
        ax.plot(df["episode"], df[col], lw=0.4, alpha=0.35)
        ax.plot(df["episode"], moving(df[col]), lw=1.8)
        ax.set_title(label)
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    files.append(out / "task.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="marta-plot-training", description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="the --out directory of marta-train")
    p.add_argument("--out", type=Path, help="where to write the PNGs (default: the run directory)")
    args = p.parse_args(argv)
    for f in plot(args.run, args.out):
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
