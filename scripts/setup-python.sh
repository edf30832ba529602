#!/usr/bin/env bash
# Create (or reuse) the project's Python environment .venv with the pinned packages of
# requirements.txt (and the pose extractor's .venv-pose, see setup_pose below).
# Reinstalls only when requirements.txt changed since the last successful install
# (stamp .venv/.requirements.sha256), so torch's ~3 GB is fetched once per environment,
# not per test run.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v python3 >/dev/null || { echo "python3 not found" >&2; exit 1; }
# The pose extractor's environment (.venv-pose, requirements-pose.txt: mediapipe, opencv,
# scipy, matplotlib; `marta motion from-video` runs tools/pose from it). Same stamping as
# .venv (.venv-pose/.requirements.sha256): reinstalled only when requirements-pose.txt
# changed. `setup-python.sh --pose` makes only this one (scripts/test.sh, before the Rust
# tests: the CLI tests of `marta motion from-video` run the extractor).
setup_pose() {
  if [ ! -x .venv-pose/bin/python ]; then
    echo "setup-python: creating .venv-pose" >&2
    python3 -m venv .venv-pose
  fi
  want_pose=$(sha256sum requirements-pose.txt | cut -d' ' -f1)
  have_pose=$(cat .venv-pose/.requirements.sha256 2>/dev/null || true)
  if [ "$want_pose" != "$have_pose" ]; then
    echo "setup-python: installing requirements-pose.txt into .venv-pose" >&2
    .venv-pose/bin/python -m pip install --quiet --upgrade pip
    .venv-pose/bin/python -m pip install --quiet -r requirements-pose.txt
    echo "$want_pose" > .venv-pose/.requirements.sha256
  fi
}
# The MuJoCo environment (.venv-mujoco, requirements-mujoco.txt: mujoco, numpy; `marta eval
# --engine mujoco` and `marta bench sim --mujoco` run tools/mujoco and scripts/bench_mujoco.py
# from it). Same stamping. `setup-python.sh --mujoco` makes only this one.
setup_mujoco() {
  if [ ! -x .venv-mujoco/bin/python ]; then
    echo "setup-python: creating .venv-mujoco" >&2
    python3 -m venv .venv-mujoco
  fi
  want_mj=$(sha256sum requirements-mujoco.txt | cut -d' ' -f1)
  have_mj=$(cat .venv-mujoco/.requirements.sha256 2>/dev/null || true)
  if [ "$want_mj" != "$have_mj" ]; then
    echo "setup-python: installing requirements-mujoco.txt into .venv-mujoco" >&2
    .venv-mujoco/bin/python -m pip install --quiet --upgrade pip
    .venv-mujoco/bin/python -m pip install --quiet -r requirements-mujoco.txt
    echo "$want_mj" > .venv-mujoco/.requirements.sha256
  fi
}
if [ "${1:-}" = "--pose" ]; then
  setup_pose
setup_mujoco
  exit 0
fi
if [ "${1:-}" = "--mujoco" ]; then
  setup_mujoco
  exit 0
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup-python: creating .venv" >&2
  python3 -m venv .venv
fi
want=$(sha256sum requirements.txt | cut -d' ' -f1)
have=$(cat .venv/.requirements.sha256 2>/dev/null || true)
if [ "$want" != "$have" ]; then
  echo "setup-python: installing requirements.txt into .venv (first time can take minutes)" >&2
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -r requirements.txt
  echo "$want" > .venv/.requirements.sha256
fi
# The simulator's Python binding (sim/python: marta_sim, its Gymnasium environments), built
# in release into .venv. Skipped when the sources it is built from (the manifests and
# lock, firmware-config, runtime/src, sim, the binding's Rust and Python files; tests
# excluded) are those of the last successful install (stamp .venv/.marta-sim.sha256):
# cargo's incremental build is fast (~10 s after a change in sim), but even with nothing
# to compile maturin repackages and reinstalls the wheel (~3 s a run).
sim_stamp=$(
  { git ls-files -co --exclude-standard -- Cargo.toml Cargo.lock firmware-config runtime/src runtime/Cargo.toml sim \
      2>/dev/null || find Cargo.toml Cargo.lock firmware-config runtime/src runtime/Cargo.toml sim -type f; } \
    | grep -v -e '/tests/' -e '__pycache__' | LC_ALL=C sort \
    | while read -r f; do if [ -f "$f" ]; then sha256sum -- "$f"; fi; done | sha256sum | cut -d' ' -f1
)
have_sim=$(cat .venv/.marta-sim.sha256 2>/dev/null || true)
if [ "$sim_stamp" != "$have_sim" ] || ! .venv/bin/python -c "import marta_sim" 2>/dev/null; then
  echo "setup-python: building the simulator's Python binding (sim/python) into .venv" >&2
  .venv/bin/maturin develop --release --quiet --manifest-path sim/python/Cargo.toml
  echo "$sim_stamp" > .venv/.marta-sim.sha256
fi
# policy-export (marta_policy: marta-train, marta-export, marta-plot-training), editable, so
# the checkout's code is what runs; its dependencies are the pinned requirements above.
if ! .venv/bin/python -c "import marta_policy" 2>/dev/null; then
  echo "setup-python: installing policy-export into .venv" >&2
  .venv/bin/python -m pip install --quiet --no-deps -e policy-export
fi
setup_pose
setup_mujoco
