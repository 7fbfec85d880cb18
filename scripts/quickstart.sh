#!/usr/bin/env bash
# Fresh machine → the paampc service with its embedded defaults (local Ray, SQLite and Parquet
# under ./paampc-data) on http://127.0.0.1:8000, with a small cartpole demo job submitted once.
# Ctrl-C stops it; running shards are queued again and resume at the next start.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
exec .venv/bin/paampc serve --data-dir "${PAAMPC_DATA:-./paampc-data}" --demo "$@"
