#!/usr/bin/env bash
# Simulator benchmark against MuJoCo on the same robot, timestep and standing
# controller. Creates .venv-mujoco (requirements-mujoco.txt: pinned mujoco/numpy) on first
# use and reuses it after.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh --mujoco
cargo build --release --locked -p marta-cli
./target/release/marta bench sim --mujoco --python .venv-mujoco/bin/python "$@"
