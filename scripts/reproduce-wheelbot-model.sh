#!/usr/bin/env bash
# Rebuilds models/wheelbot from nothing. Two datasets of the expert (the receding-horizon MPC,
# told θ_nom) through the wheelbot's task with the robot's noise, every 20 ms a sample continued
# from the one before: three whole 22 s episodes (seed 21), and short episodes of 2.4 s from
# just before one of the task's yaw steps, each on its own plant (a random instance, or the
# nominal one with probability 1/4; seed 22). Then the training and the closed-loop validation
# on 100 random instances. Every sample depends only on (seed, sample index, shard size), so these
# commands reproduce the same rows as the training views in data/wheelbot/ (which
# scripts/train-wheelbot-from-views.sh trains on in minutes). Measured on a 2-core machine:
# models/wheelbot/README.md.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1 # one BLAS thread per process: the workers already use every core
D=${PAAMPC_DATA:-./paampc-data}/datasets
TURN_SAMPLES=${TURN_SAMPLES:-5280}
.venv/bin/paampc synth --system wheelbot --sampling task --rollout-steps 1100 --shard-size 1100 \
    --workers 2 --check-fraction 0.02 --no-progress --samples 3300 --seed 21 --out "$D/wheelbot-task"
.venv/bin/paampc synth --system wheelbot --sampling task --rollout-steps 120 --shard-size 480 \
    --workers 2 --check-fraction 0.02 --no-progress --samples "$TURN_SAMPLES" --seed 22 --out "$D/wheelbot-turns"
# the model is trained on the float32 training views of the two datasets, as the committed
# ones in data/wheelbot/ are, so that both routes train on float32 inputs alike
rm -rf "$D/wheelbot-task-view" "$D/wheelbot-turns-view"
.venv/bin/paampc training-view --dataset "$D/wheelbot-task" --out "$D/wheelbot-task-view"
.venv/bin/paampc training-view --dataset "$D/wheelbot-turns" --out "$D/wheelbot-turns-view"
DATA="$D" OUT="${OUT:-models/wheelbot}" bash scripts/train-wheelbot-from-views.sh
