#!/usr/bin/env bash
# Trains the wheelbot model made by hand before the campaigns (shipped before the campaign's;
# its card: data/wheelbot/by-hand) from its training views (float32 copies of its two datasets'
# ok rows, only the columns training reads): the committed ones in data/wheelbot/ by default, or
# those made from the datasets of docs/wheelbot.md's commands (DATA=their folder). It is the
# baseline a campaign's model is compared with (scripts/compare-models.py); the shipped model is
# the campaign's (scripts/reproduce-wheelbot-model.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1
if [ -n "${DATA:-}" ]; then
    TASK="$DATA/wheelbot-task-view" TURNS="$DATA/wheelbot-turns-view"
else
    TASK=data/wheelbot/task-view TURNS=data/wheelbot/turns-view
fi
.venv/bin/paampc train --dataset "$TASK" --dataset "$TURNS" --out "${OUT:-${PAAMPC_DATA:-./paampc-data}/models/wheelbot-by-hand}" --seed 1 \
    --sobolev-weight 0.1 --sensitivity-smoothness 1 --epochs 200 --patience 30 --batch-size 128 --instances 100
