#!/usr/bin/env bash
# The test command: installs what it needs, lints, runs the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
bash scripts/setup-browser.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# --image: also build the container image and start it (tests/test_image.py; minutes, ~1 GB
# from PyPI when cold), which the tests otherwise skip
if [ "${1:-}" = --image ]; then
  shift
  export PAAMPC_TEST_IMAGE=1
fi
.venv/bin/python -m pytest "$@"
