#!/usr/bin/env bash
# Reproduce the shipped kick policy: train (SAC, EXP-01, residual actions), export to
# ONNX with the contract and the parity check, evaluate 50 episodes through the runtime
# and write the plots into policies/. Takes about an hour on 2 cores; the training logs
# go to runs/<name>.log. Usage: bash scripts/train_kick.sh [steps] [residual-scale] [seed] [policy name]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-400000}
scale=${2:-0.3}
seed=${3:-0}
out=${4:-kick}
name=kick-exp01-r${scale}-s${seed}
bash scripts/setup-python.sh
cargo build --release --locked -p marta-cli
mkdir -p runs policies
# One torch thread and one Rust thread per run: two processes share 2 cores without the
# OpenMP spin-waits that made a 2-thread torch 5x slower next to the simulator.
OMP_NUM_THREADS=1 .venv/bin/marta-train --preset EXP-01 --steps "$steps" --envs 4 --threads 1 --torch-threads 1 \
  --seed "$seed" --residual-scale "$scale" --out "runs/$name" --no-progress 2>&1 | tee "runs/$name.log"
.venv/bin/marta-export --model "runs/$name/model.zip" --out "policies/$out.onnx" --json > "policies/$out-export.json"
.venv/bin/marta-plot-training "runs/$name" --out "policies/$out-training"
./target/release/marta eval --policy "policies/$out.onnx" --episodes 50 --json --plots "policies/$out-eval" > "policies/$out-eval.json"
cp "runs/$name/train.json" "policies/$out-train.json"
cp "runs/$name/episodes.csv" "policies/$out-episodes.csv"
