"""The served OpenAPI document, fuzzed: schemathesis (every check, a bounded number of examples per
operation, the stateful phase following the document's links create → get/cancel and ask → tell)
against a real `paampc serve`, with auth off and on; the stateful phase reaches ask, tell and
addTrial of a study it created. Zero failures: every answer matches what the document says of
it, every schema-valid request is accepted, every invalid one refused.

Work the fuzzer starts cannot fill the machine: one shard at a time (--max-in-flight 1), one Ray
CPU, no training runner (trainings it queues stay queued), and the service is killed at the end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.helpers import ROOT, free_port, wait_up

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
CONFIG = Path(__file__).with_name("schemathesis.toml")
EXAMPLES = 15
"""Generated examples per operation and phase: the whole test stays within a few minutes on 2 cores."""


def _paampc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "api.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True
    )


@pytest.fixture(params=["auth-off", "auth-on"])
def served(request, tmp_path):
    """(base URL, headers) of a fresh `paampc serve`; with auth on, the headers carry an admin token."""
    auth = request.param == "auth-on"
    headers = []
    if auth:
        token = _paampc("token", "create", "--scope", "admin", "--data-dir", str(tmp_path)).stdout
        headers = ["-H", f"Authorization: Bearer {token.strip()}"]
    port = free_port()
    args = ["serve", "--data-dir", str(tmp_path), "--port", str(port), "--num-cpus", "1", "--max-in-flight", "1"]
    args += ["--no-training", *(["--auth"] if auth else [])]
    log = open(tmp_path / "serve.log", "w")  # noqa: SIM115 - lives with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "api.cli", *args],
        cwd=ROOT,
        env=dict(os.environ),
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_up(base, proc)
        yield base, headers
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        log.close()


@pytest.mark.slow
def test_schemathesis_finds_no_failure(served, tmp_path):
    base, headers = served
    res = subprocess.run(
        [
            str(SCHEMATHESIS),
            "--config-file",
            str(CONFIG),
            "run",
            f"{base}/openapi.json",
            "--checks",
            "all",
            "--max-examples",
            str(EXAMPLES),
            "--seed",
            # the walk follows the schema: when it grows, a seed may no longer reach a tell (14 did
            # not once head_start and continued_max_iter were added; 15 and 16 both pass)
            "15",
            "--workers",
            "1",
            "--no-shrink",
            "--report",
            "vcr",
            "--report-vcr-path",
            str(tmp_path / "cassette.yaml"),
            *headers,
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-8000:] + res.stderr[-2000:]
    assert "✅ Stateful" in res.stdout, "the stateful phase (links create → get, ask → tell) ran and passed"
    # it went on from a created study to its ask, tell and addTrial (the links of createStudy and ask)
    cassette = yaml.safe_load((tmp_path / "cassette.yaml").read_text())["http_interactions"]
    stateful = {
        (i["request"]["uri"].rsplit("/", 1)[-1], i["response"]["status"]["code"])
        for i in cassette
        if i["phase"]["name"] == "stateful" and i["request"]["method"] == "POST"
    }
    assert {("ask", "200"), ("tell", "200")} <= stateful, sorted(stateful)
    assert any(op == "trials" for op, _ in stateful), sorted(stateful)
