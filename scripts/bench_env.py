"""Steps per second of the kick environment from Python versus the same loop in Rust.

The FFI overhead benchmark of the Python binding (``sim/python``): each case runs the
reset/step loop (zero actions, reset when an episode ends) through the binding from
Python, and the same loop entirely in Rust (``bench_rust``, GIL released) on the same
object; the ratio Python/Rust is what the binding keeps (target >= 0.8). Cases: the
native single environment, the Gymnasium ``MartaKickEnv`` (privileged observation
concatenated in Python), and the native and Gymnasium vector environments with 2 and 8
environments on 2 threads. Each measurement is the best of ``--repeats``, Python and
Rust interleaved, so a busy machine affects both alike.

Run with the project's environment (release build of the binding, made by
``bash scripts/setup-python.sh``)::

    .venv/bin/python scripts/bench_env.py [--steps 400] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import marta_sim
from marta_sim.gym_env import MartaKickEnv
from marta_sim.vector import MartaKickVectorEnv


def py_single(env, steps: int, seed: int, gym: bool) -> float:
    """Steps/s of a single environment driven from Python."""
    zero = np.zeros(marta_sim.ACTION_SIZE, dtype=np.float32)
    start = time.perf_counter()
    if gym:
        env.reset(seed=seed)
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(zero)
            if term or trunc:
                env.reset()
    else:
        env.reset(seed)
        for _ in range(steps):
            _, _, _, term, trunc, _ = env.step(zero)
            if term or trunc:
                env.reset()
    return steps / (time.perf_counter() - start)


def py_vector(env, n: int, steps: int, seed: int, gym: bool) -> float:
    """Environment steps/s of a vector environment driven from Python (auto-reset)."""
    zero = np.zeros((n, marta_sim.ACTION_SIZE), dtype=np.float32)
    start = time.perf_counter()
    if gym:
        env.reset(seed=seed)
    else:
        env.reset(seed)
    for _ in range(steps):
        env.step(zero)
    return steps * n / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=400, help="single-environment steps per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="measurements per case (the best is kept)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    a = ap.parse_args()

    cases = []

    def single(name, gym):
        env = MartaKickEnv() if gym else marta_sim.KickEnv()
        native = env.native if gym else env
        return name, 1, 1, lambda: py_single(env, a.steps, a.seed, gym), lambda: native.bench_rust(a.steps, a.seed)

    def vector(name, n, threads, gym):
        env = MartaKickVectorEnv(n, threads=threads) if gym else marta_sim.VecKickEnv(n, threads=threads)
        native = env.native if gym else env
        steps = max(1, a.steps * threads // n)
        return (
            name,
            n,
            threads,
            lambda: py_vector(env, n, steps, a.seed, gym),
            lambda: native.bench_rust(steps, a.seed),
        )

    cases = [
        single("KickEnv", False),
        single("gym MartaKickEnv", True),
        vector("VecKickEnv", 2, 2, False),
        vector("gym MartaKickVectorEnv", 2, 2, True),
        vector("VecKickEnv", 8, 2, False),
        vector("gym MartaKickVectorEnv", 8, 2, True),
    ]
    rows = []
    for name, n, threads, run_py, run_rust in cases:
        py, rust = 0.0, 0.0
        for _ in range(a.repeats):
            py = max(py, run_py())
            rust = max(rust, run_rust())
        rows.append(
            {
                "case": name,
                "envs": n,
                "threads": threads,
                "python_steps_per_s": round(py, 1),
                "rust_steps_per_s": round(rust, 1),
                "ratio": round(py / rust, 3),
            }
        )
    result = {
        "cpus": os.cpu_count(),
        "steps": a.steps,
        "repeats": a.repeats,
        "control_period_s": marta_sim.KickEnv().control_period_s,
        "target_ratio": 0.8,
        "cases": rows,
        "min_ratio": min(r["ratio"] for r in rows),
    }
    if a.json:
        print(json.dumps(result, indent=2))
        return
    print(f"kick environment, EXP-01 ({result['control_period_s'] * 1e3:.0f} ms control period), "
          f"{result['cpus']} CPUs, best of {a.repeats}; steps/s are environment steps")
    print(f"{'case':<24} {'envs':>4} {'thr':>3} {'python/s':>10} {'rust/s':>10} {'py/rust':>8}")
    for r in rows:
        print(f"{r['case']:<24} {r['envs']:>4} {r['threads']:>3} {r['python_steps_per_s']:>10.1f} "
              f"{r['rust_steps_per_s']:>10.1f} {r['ratio']:>8.3f}")
    ok = "meets" if result["min_ratio"] >= result["target_ratio"] else "MISSES"
    print(f"lowest FFI ratio {result['min_ratio']:.3f} ({ok} the target {result['target_ratio']})")


if __name__ == "__main__":
    main()
