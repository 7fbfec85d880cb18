#!/usr/bin/env bash
# Rebuilds models/wheelbot from nothing: the campaign that made it (docs/campaigns.md, run 7),
# then its best model validated on the card's test plants and written with every artifact.
# Round 0 labels 8,800 states along the expert's task runs on random plants and trains 2 seeds;
# round 1 labels 2,200 states along the chosen model's runs (DAgger) and trains 2 seeds from it;
# the seed is picked on 40 selection plants. Every sample depends only on (seed, sample index,
# shard size) and the trainings are deterministic, so the same commit repeats the same model.
# Measured on a 2-core machine: 4.60 recorded core-hours, about 2.5 hours (models/wheelbot/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
export OMP_NUM_THREADS=1 # one BLAS thread per process: the workers already use every core
D=${PAAMPC_DATA:-./paampc-data}/campaign-wheelbot-seed8
OUT=${OUT:-models/wheelbot}
mkdir -p "$D"
# a campaign left unfinished in $D resumes where it stopped
.venv/bin/python bench/campaign.py --system wheelbot --seed 8 --max-rounds 2 --core-hours 5 \
    --selection-instances 40 --data-dir "$D" | tee "$D/campaign.jsonl"
best=$(tail -n 1 "$D/campaign.jsonl" | .venv/bin/python -c 'import json, sys; print(json.load(sys.stdin)["best_model_id"])')
rm -rf "$OUT.new"
.venv/bin/python scripts/revalidate-card.py "$D/models/$best" --instances 100 --out "$OUT.new"
if [ -f "$OUT/README.md" ]; then cp "$OUT/README.md" "$OUT.new/"; fi # the figures it reports stay
rm -rf "$OUT" && mv "$OUT.new" "$OUT"
