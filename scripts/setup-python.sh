#!/usr/bin/env bash
# Create (or reuse) the project's Python environment .venv with the pinned packages of
# requirements.txt (and the pose extractor's .venv-pose, see setup_pose below).
# Reinstalls only when requirements.txt changed since the last successful install
# (stamp .venv/.requirements.sha256), so torch's ~3 GB is fetched once per environment,
# not per test run.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v python3 >/dev/null || { echo "python3 not found" >&2; exit 1; }
# setup_venv DIR REQUIREMENTS [NOTE]: create DIR (a venv) if missing and install the pinned
# REQUIREMENTS into it, only when they changed since its last successful install (stamp
# DIR/.requirements.sha256).
setup_venv() {
  local dir=$1 reqs=$2 note=${3:-}
  if [ ! -x "$dir/bin/python" ]; then
    echo "setup-python: creating $dir" >&2
    python3 -m venv "$dir"
  fi
  local want have
  want=$(sha256sum "$reqs" | cut -d' ' -f1)
  have=$(cat "$dir/.requirements.sha256" 2>/dev/null || true)
  if [ "$want" != "$have" ]; then
    echo "setup-python: installing $reqs into $dir$note" >&2
    "$dir/bin/python" -m pip install --quiet --upgrade pip
    "$dir/bin/python" -m pip install --quiet -r "$reqs"
    echo "$want" > "$dir/.requirements.sha256"
  fi
}
# The pose extractor's environment (.venv-pose, requirements-pose.txt: mediapipe, opencv,
# scipy, matplotlib; `marta motion from-video` runs tools/pose from it).
# `setup-python.sh --pose` makes only this one (scripts/test.sh, before the Rust tests: the
# CLI tests of `marta motion from-video` run the extractor).
setup_pose() { setup_venv .venv-pose requirements-pose.txt; }
# The MuJoCo environment (.venv-mujoco, requirements-mujoco.txt: mujoco, numpy; `marta eval
# --engine mujoco` and `marta bench sim --mujoco` run tools/mujoco and scripts/bench_mujoco.py
# from it). `setup-python.sh --mujoco` makes only this one.
setup_mujoco() { setup_venv .venv-mujoco requirements-mujoco.txt; }
if [ "${1:-}" = "--pose" ]; then
  setup_pose
  exit 0
fi
if [ "${1:-}" = "--mujoco" ]; then
  setup_mujoco
  exit 0
fi
setup_venv .venv requirements.txt " (first time can take minutes)"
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
