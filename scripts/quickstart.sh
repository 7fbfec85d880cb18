#!/usr/bin/env bash
# Fresh machine → a small cartpole dataset synthesised on a local Ray instance.
# Re-running resumes the same dataset (only missing shards are computed).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
OUT=${PAAMPC_DATA:-./paampc-data}/datasets/quickstart
.venv/bin/paampc solve --system cartpole --x0 0,3.14159,0,0 --check
.venv/bin/paampc synth --system cartpole --samples 200 --shard-size 20 --workers 2 --seed 0 --out "$OUT"
.venv/bin/python - "$OUT" <<'PY'
import sys
from services.dataset_store import Dataset
t = Dataset(sys.argv[1]).read_table().to_pandas()
print(t["status"].value_counts().to_string())
print(f"median solve time {t['solve_time_s'].median()*1e3:.0f} ms, mean starts {t['starts_used'].mean():.2f}")
PY
echo "dataset written to $(cd "$OUT" && pwd) (Parquet shards under shards/, commit records under _manifest/)"
