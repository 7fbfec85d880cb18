#!/usr/bin/env bash
# Rebuilds models/wheelbot from nothing: the expert (the receding-horizon MPC) run through the
# wheelbot's 22 s task on nominal and random plants, a first model trained on it, one DAgger
# round along the task driven by that model (told θ_nom or the plant's true θ), and the training
# of the shipped model on both. Every sample depends only on (seed, sample index, shard size), so
# these commands reproduce the same rows. See models/wheelbot/README.md for the measured cost
# (about an hour of wall time on a 2-core machine).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1 # one BLAS thread per process: the workers already use every core
P=${PAAMPC_DATA:-./paampc-data}
D=$P/datasets
synth() {
    .venv/bin/paampc synth --system wheelbot --sampling task --rollout-steps 1100 --shard-size 1100 \
        --workers 2 --check-fraction 0.02 --no-progress "$@"
}
train() {
    .venv/bin/paampc train --sobolev-weight 0.1 --epochs 200 --patience 30 --batch-size 128 "$@"
}
synth --samples 3300 --seed 21 --out "$D/wheelbot-task"
train --dataset "$D/wheelbot-task" --out "$P/models/wheelbot-round0" --instances 5
synth --samples "${DAGGER_SAMPLES:-2200}" --seed 22 --policy-model "$P/models/wheelbot-round0" \
    --out "$D/wheelbot-dagger"
train --dataset "$D/wheelbot-task" --dataset "$D/wheelbot-dagger" --out "${OUT:-models/wheelbot}" --instances 100
