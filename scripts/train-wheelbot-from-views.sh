#!/usr/bin/env bash
# Trains the shipped wheelbot model again from the committed training views (data/wheelbot/:
# float32 copies of the two datasets' ok rows, only the columns training reads), without the
# synthesis: the same networks as scripts/reproduce-wheelbot-model.sh up to float32 rounding of
# the labels. To extend the data, synthesise more shards (that script, a larger TURN_SAMPLES) and
# write new views with `paampc training-view`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1
.venv/bin/paampc train --dataset data/wheelbot/task-view --dataset data/wheelbot/turns-view \
    --out "${OUT:-models/wheelbot}" --seed 1 --sobolev-weight 0.1 --epochs 200 --patience 30 --batch-size 128 --instances 100
