#!/usr/bin/env bash
# Rebuilds models/cartpole from nothing: the two datasets it was trained on, then the training.
# Every sample depends only on (seed, sample index), so these commands reproduce the same rows.
# Cost measured on a 2-core machine: 0.84 core-hours of synthesis (~25 min), 1 minute of training.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
D=${PAAMPC_DATA:-./paampc-data}/datasets
.venv/bin/paampc synth --system cartpole --samples 6400 --shard-size 200 --workers 2 --seed 2026 \
    --check-fraction 0.02 --out "$D/cartpole-uniform"
.venv/bin/paampc synth --system cartpole --samples 6000 --shard-size 200 --workers 2 --seed 7 \
    --check-fraction 0.02 --sampling closed_loop --out "$D/cartpole-closed-loop"
.venv/bin/paampc train --dataset "$D/cartpole-uniform" --dataset "$D/cartpole-closed-loop" \
    --out "${OUT:-models/cartpole}" --seed 0 --epochs 1500 --instances 20
