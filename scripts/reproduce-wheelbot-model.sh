#!/usr/bin/env bash
# Rebuilds models/wheelbot from nothing: the expert (the receding-horizon MPC, told θ_nom) run
# through the wheelbot's whole 22 s task on nominal and random plants with the robot's noise,
# every 20 ms a sample continued from the one before, then the training (Sobolev weight 0.1) and
# the closed-loop validation on 100 random instances. Every sample depends only on (seed, sample
# index, shard size), so these commands reproduce the same rows. Measured on a 2-core machine:
# 22 minutes of synthesis (0.48 core-hours of shard tasks), 3 minutes of training and about
# 5 of validation (models/wheelbot/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1 # one BLAS thread per process: the workers already use every core
D=${PAAMPC_DATA:-./paampc-data}/datasets
.venv/bin/paampc synth --system wheelbot --sampling task --rollout-steps 1100 --shard-size 1100 \
    --workers 2 --check-fraction 0.02 --no-progress --samples 3300 --seed 21 --out "$D/wheelbot-task"
.venv/bin/paampc train --dataset "$D/wheelbot-task" --out "${OUT:-models/wheelbot}" --sobolev-weight 0.1 \
    --epochs 200 --patience 30 --batch-size 128 --instances 100
