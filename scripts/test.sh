#!/usr/bin/env bash
# The whole test suite: every Rust test of the workspace (unit, integration, the CLI
# end to end), then the Python tests. Dependencies are built with opt-level 3 even in
# the test profile (Cargo.toml), so the physics tests run at near-release speed.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 not found (needed by the URDF generator check)" >&2; exit 1; }
# The pose extractor's environment first: the CLI tests of `marta motion from-video` run it.
bash scripts/setup-python.sh --pose
# The MuJoCo environment too: the CLI tests of `marta eval --engine mujoco` run its world.
bash scripts/setup-python.sh --mujoco
# The pyo3 binding (sim/python, marta-sim-py) is an extension module: it is tested from
# Python below, after setup-python.sh built it into .venv.
cargo test --workspace --exclude marta-sim-py --locked "$@"
# ROBOTIS's Python SDK against the virtual servos of `marta sim serve` (Protocol 1.0 and 2.0).
# `cargo test --workspace` already built target/debug/marta for the CLI tests; building
# `-p marta-cli` alone would resolve features differently and rebuild everything.
[ -x target/debug/marta ] || cargo build -p marta-cli --locked
bash scripts/setup-python.sh
# The hil Python suite, the simulator's binding and Gymnasium environments, and the
# export path for real: a tiny SAC run -> ONNX -> parity -> the runtime loads and runs it.
# tools/pose/tests runs the pose extractor from .venv-pose (6_freekick against its committed
# landmark file, and bad input).
.venv/bin/python -m pytest -q hil-tests/python sim/python/tests policy-export/tests tools/pose/tests
# The MuJoCo world of `marta eval --engine mujoco` (tools/mujoco), from .venv-mujoco: it stands,
# weighs what the URDF says, its servos, ball roll and bounce follow their datasheets, the
# wire refuses bad requests.
.venv-mujoco/bin/python -m pytest -q tools/mujoco/tests
