#!/usr/bin/env bash
# Trains the shipped wheelbot model from the training views (float32 copies of the two datasets'
# ok rows, only the columns training reads): the committed ones in data/wheelbot/ by default,
# without the synthesis, or those that scripts/reproduce-wheelbot-model.sh writes (DATA=its
# datasets folder). To extend the data, synthesise more shards (that script, a larger
# TURN_SAMPLES) and write new views with `paampc training-view`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1
if [ -n "${DATA:-}" ]; then
    TASK="$DATA/wheelbot-task-view" TURNS="$DATA/wheelbot-turns-view"
else
    TASK=data/wheelbot/task-view TURNS=data/wheelbot/turns-view
fi
.venv/bin/paampc train --dataset "$TASK" --dataset "$TURNS" --out "${OUT:-models/wheelbot}" --seed 1 \
    --sobolev-weight 0.1 --sensitivity-smoothness 1 --epochs 200 --patience 30 --batch-size 128 --instances 100
