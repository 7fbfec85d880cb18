#!/usr/bin/env bash
# The test command: installs what it needs, lints, runs the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-venv.sh
bash scripts/setup-browser.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# --image: also build the container image and start it (tests/test_image.py; minutes, ~1 GB
# from PyPI when cold), which the tests otherwise skip. When they all ran and passed, it records
# the digest of what the image was built from in deploy/image-tested.sha256 (commit it: .ci/run
# builds and tests the image whenever that record differs from deploy/image-digest.sh).
if [ "${1:-}" != --image ]; then
  exec .venv/bin/python -m pytest "$@"
fi
shift
export PAAMPC_TEST_IMAGE=1
before=$(bash deploy/image-digest.sh)
report=$(mktemp /tmp/paampc-image-junit.XXXXXX.xml)
trap 'rm -f "$report"' EXIT
.venv/bin/python -m pytest --junitxml="$report" "$@"
# only if every test of tests/test_image.py ran (none skipped or deselected) and passed, and
# nothing it was built from changed meanwhile
if .venv/bin/python - "$report" <<'PY'
import sys
import xml.etree.ElementTree as ET
import ast
from pathlib import Path

cases = [c for c in ET.parse(sys.argv[1]).iter("testcase") if c.get("classname", "").startswith("tests.test_image")]
tree = ast.parse(Path("tests/test_image.py").read_text())
defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}
ran = {c.get("name").split("[")[0] for c in cases if not any(x.tag in ("skipped", "failure", "error") for x in c)}
missing = sorted(defined - ran)
if missing:
    print("[test.sh] image tests not all run and passed (" + ", ".join(missing) + "): deploy/image-tested.sha256 left as it is")
    sys.exit(1)
PY
then
  if [ "$(bash deploy/image-digest.sh)" = "$before" ]; then
    printf '%s\n' "$before" > deploy/image-tested.sha256
    echo "[test.sh] image tested: deploy/image-tested.sha256 = $before (commit it)"
  else
    echo "[test.sh] the image's inputs changed during the run: deploy/image-tested.sha256 left as it is"
  fi
fi
