#!/usr/bin/env bash
# The main job: the shipped kick policy (policies/kick-video-ft48.onnx: SAC around the human
# kick of video 6_freekick with its strike played faster, trained under domain randomisation
# and fine-tuned without exploration noise that topples it, policies/README.md) on the
# simulated robot, through the runtime's control loop (ramp to the start pose, the kick,
# hold, torque off), over 50 seeded episodes; prints the thesis Table 4 metrics (upright %,
# ball travel, min foot-ball distance) and the pose tracking error. Extra arguments go to
# `marta eval`, e.g. `bash scripts/run.sh --episodes 10 --json --plots out/eval`.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 1; }
cargo build --release --locked -p marta-cli
./target/release/marta eval --policy policies/kick-video-ft48.onnx "$@"
