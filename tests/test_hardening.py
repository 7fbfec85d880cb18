"""The defects outside probes found (issue 25), each kept fixed: control characters and
non-finite widths refused at the schema, the access log written, one lease rule and one close
rule on both backends, formulas escaped in trials.csv, bounded error bodies, auth before the
body, and the stateful fuzz phase reaching the study operations (tests/test_api_fuzz.py)."""

from __future__ import annotations

import csv
import io
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from tests.helpers import ROOT, free_port, wait_up

PARAMETERS = [{"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5}, {"name": "m_add", "lower": 0.0, "upper": 0.2}]


def _study(client: TestClient, **over) -> str:
    res = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 3, "parameters": PARAMETERS, **over})
    assert res.status_code == 201, res.text
    return res.json()["id"]


def _fields(res: httpx.Response) -> list[str]:
    return [e["field"] for e in res.json()["errors"]]


# -- 1. control characters -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("ask", {"client_id": "ro\u0000bot"}, "client_id"),
        ("ask", {"client_id": "robot", "robots": ["a\u0000", "b"]}, "robots.0"),
        ("ask", {"client_id": "ro\nbot"}, "client_id"),
        ("tell", {"failed": True, "reason": "fell\u0000over"}, "TellFailed.reason"),
        ("tell", {"reward": 0.5, "request_id": "r\u0000"}, "TellReward.request_id"),
        ("tell", {"reward": 0.5, "request_id": "r\u007f"}, "TellReward.request_id"),
        ("trials", {"theta": {"M": 0.5, "m_add": 0.1}, "reward": 0.1, "client_id": "x\u0000"}, "client_id"),
    ],
)
def test_control_characters_are_refused_at_the_schema(client, path, body, field):
    sid = _study(client)
    trial = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "robot"}).json()["trial_id"]
    url = {
        "ask": f"/api/v1/studies/{sid}/ask",
        "tell": f"/api/v1/studies/{sid}/trials/{trial}/tell",
        "trials": f"/api/v1/studies/{sid}/trials",
    }[path]
    res = client.post(url, json=body)
    assert res.status_code == 422, res.text
    errors = {e["field"]: e["reason"] for e in res.json()["errors"]}
    assert any(f.endswith(field) and "control character" in r for f, r in errors.items()), errors


def test_a_reason_may_span_lines(client):
    sid = _study(client)
    trial = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "robot"}).json()["trial_id"]
    res = client.post(f"/api/v1/studies/{sid}/trials/{trial}/tell", json={"failed": True, "reason": "fell\n\tover"})
    assert res.status_code == 200 and res.json()["failure_reason"] == "fell\n\tover"


# -- 2., 3. widths that overflow ---------------------------------------------------------------------


def test_a_parameter_range_of_infinite_width_is_refused(client):
    wide = [{"name": "M", "lower": -1e308, "upper": 1e308}]
    res = client.post("/api/v1/studies", json={"system": "cartpole", "parameters": wide})
    assert res.status_code == 422
    assert res.json()["errors"][0]["field"].startswith("parameters.0")
    assert "finite" in res.json()["errors"][0]["reason"]


def test_a_job_region_of_infinite_width_is_refused(client):
    (cartpole,) = (s for s in client.get("/api/v1/systems").json() if s["system"] == "cartpole")
    n = len(cartpole["state_names"])
    region = {"lower": [-1e308] * n, "upper": [1e308] * n}
    res = client.post("/api/v1/jobs", json={"system": "cartpole", "samples": 10, "shard_size": 10, "region": region})
    assert res.status_code == 422
    assert res.json()["errors"][0]["field"].startswith("region")
    assert "finite" in res.json()["errors"][0]["reason"]


# -- 4. the access log -------------------------------------------------------------------------------


def _serve_stderr(tmp_path, *extra: str) -> str:
    """The stderr of a `paampc serve` that answered three requests, then was stopped."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    err = open(tmp_path / "stderr.log", "w")  # noqa: SIM115 - lives with the process
    args = ["serve", "--data-dir", str(tmp_path), "--port", str(port), "--num-cpus", "1", "--no-training", *extra]
    proc = subprocess.Popen(
        [sys.executable, "-m", "api.cli", *args],
        cwd=ROOT,
        env=dict(os.environ),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=err,
    )
    try:
        wait_up(base, proc)
        for path in ("/api/v1/systems", "/api/v1/jobs/nope", "/api/v1/studies"):
            httpx.get(base + path)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
        err.close()
    return (tmp_path / "stderr.log").read_text()


@pytest.mark.slow
def test_serve_logs_every_request_on_stderr(tmp_path):
    (tmp_path / "on").mkdir()
    (tmp_path / "off").mkdir()
    logged = _serve_stderr(tmp_path / "on")
    for line in ('"GET /api/v1/systems HTTP/1.1" 200', '"GET /api/v1/jobs/nope HTTP/1.1" 404'):
        assert sum(line in row for row in logged.splitlines()) == 1, logged
    assert "/api/v1/studies HTTP/1.1" in logged
    quiet = _serve_stderr(tmp_path / "off", "--no-access-log")
    assert "/api/v1/systems" not in quiet and "dashboard" in quiet, quiet


# -- 5. the lease rule -------------------------------------------------------------------------------


def test_a_tell_after_lease_and_grace_is_refused_whatever_happened_in_between(client):
    # a lease that the requests after an ask fit in even on a loaded machine (at 0.5 s, b's tell
    # below could come after its own lease had run out)
    sid = _study(client, lease_s=2.0, grace_s=0)
    alone = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "a"}).json()["trial_id"]
    time.sleep(2.5)
    # nobody asked in between: the trial is still stored as pending, its lease over all the same
    late = client.post(f"/api/v1/studies/{sid}/trials/{alone}/tell", json={"reward": 0.5})
    assert late.status_code == 409, late.text
    assert "lease" in late.json()["detail"]
    # someone asked in between (the trial abandoned): the same answer
    other = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "b"}).json()["trial_id"]
    assert client.post(f"/api/v1/studies/{sid}/trials/{alone}/tell", json={"reward": 0.5}).status_code == 409
    assert client.post(f"/api/v1/studies/{sid}/trials/{other}/tell", json={"reward": 0.2}).status_code == 200
    study = client.get(f"/api/v1/studies/{sid}").json()
    assert study["best"]["trial_id"] == other and study["trials"][alone]["status"] == "abandoned"


def test_a_tell_within_lease_and_grace_is_taken_whatever_happened_in_between(client):
    # the lease outlasts the two asks even on a loaded machine (with 0.5 s, c's ask could come after
    # a's lease expired and be handed a's trial), and has expired before the tells
    sid = _study(client, lease_s=3.0, grace_s=60)
    first = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "a"}).json()["trial_id"]
    second = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "c"}).json()["trial_id"]
    assert first != second
    time.sleep(3.5)
    assert client.post(f"/api/v1/studies/{sid}/trials/{first}/tell", json={"reward": 0.5}).status_code == 200
    client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "b"})  # abandons the second
    assert client.post(f"/api/v1/studies/{sid}/trials/{second}/tell", json={"reward": 0.7}).status_code == 200
    assert client.get(f"/api/v1/studies/{sid}").json()["best"]["trial_id"] == second


# -- 6. the close rule -------------------------------------------------------------------------------


def test_a_closed_study_takes_no_tell_and_keeps_its_best(client):
    sid = _study(client)
    told = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "a"}).json()["trial_id"]
    assert client.post(f"/api/v1/studies/{sid}/trials/{told}/tell", json={"reward": 0.1}).status_code == 200
    pending = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "b"}).json()["trial_id"]
    closed = client.post(f"/api/v1/studies/{sid}/close").json()
    res = client.post(f"/api/v1/studies/{sid}/trials/{pending}/tell", json={"reward": 0.9})
    assert res.status_code == 409 and "closed" in res.json()["detail"]
    after = client.get(f"/api/v1/studies/{sid}").json()
    assert after["best"] == closed["best"] and after["best"]["trial_id"] == told
    assert after["trust_region"] == closed["trust_region"]
    assert after["trials"][pending]["status"] == "abandoned"
    # a repeat of a tell made before the close is still the no-op it always was
    assert client.post(f"/api/v1/studies/{sid}/trials/{told}/tell", json={"reward": 0.1}).status_code == 200


# -- 7. formulas in trials.csv ----------------------------------------------------------------------


def test_trials_csv_escapes_formulas(client):
    sid = _study(client)
    hostile = '=HYPERLINK("http://evil.example","x")'
    body = {"theta": {"M": 0.5, "m_add": 0.1}, "failed": True, "reason": "@SUM(1)", "client_id": hostile}
    assert client.post(f"/api/v1/studies/{sid}/trials", json=body).status_code == 201
    for client_id in ("+cmd", "-2+3"):
        body = {"theta": {"M": 0.5, "m_add": 0.1}, "reward": -0.5, "client_id": client_id}
        assert client.post(f"/api/v1/studies/{sid}/trials", json=body).status_code == 201
    body = {"theta": {"M": 0.5, "m_add": 0.1}, "failed": True, "reason": "\tfell", "client_id": "ok"}
    assert client.post(f"/api/v1/studies/{sid}/trials", json=body).status_code == 201
    rows = list(csv.DictReader(io.StringIO(client.get(f"/api/v1/studies/{sid}/trials.csv").text)))
    assert [r["client_id"] for r in rows] == ["'" + hostile, "'+cmd", "'-2+3", "ok"]
    assert [r["robot_id"] for r in rows] == ["'" + hostile, "'+cmd", "'-2+3", "ok"]
    assert [r["failure_reason"] for r in rows] == ["'@SUM(1)", "", "", "'\tfell"]
    assert rows[1]["reward"] == "-0.5"  # numbers are no formulas: left as they are


# -- 8. bounded error bodies ------------------------------------------------------------------------


def test_error_bodies_echo_a_bounded_part_of_the_input(client):
    many = {f"k{i:05d}": 0 for i in range(60_000)}
    res = client.post("/api/v1/studies", json={"system": "cartpole", **many})
    assert res.status_code == 422 and len(res.content) < 20_000, len(res.content)
    errors = res.json()["errors"]
    assert 0 < len(errors) <= 20 and errors[0]["field"] == "k00000"
    assert "more" in res.json()["detail"]
    long_name = [{"name": "M" * 500_000, "lower": 0.0, "upper": 1.0}]
    res = client.post("/api/v1/studies", json={"system": "cartpole", "parameters": long_name})
    assert res.status_code == 422 and len(res.content) < 20_000, len(res.content)


# -- 9. auth before the body ------------------------------------------------------------------------


@pytest.fixture
def guarded(tmp_path):
    service = SynthesisService(ServiceSettings(data_dir=tmp_path), start_scheduler=False)
    with TestClient(create_app(service=service, auth_required=True), base_url="http://127.0.0.1") as c:
        _, token = service.tokens.create("admin")
        yield c, {"Authorization": f"Bearer {token}"}
    service.close()


def test_a_malformed_body_is_401_without_a_token_and_names_the_body_with_one(guarded):
    client, admin = guarded
    broken = {"content": b'{"system": ', "headers": {"content-type": "application/json"}}
    for path in ("/api/v1/studies", "/api/v1/studies/abc/ask", "/api/v1/jobs"):
        res = client.post(path, **broken)
        assert res.status_code == 401, (path, res.text)
        res = client.post(path, content=broken["content"], headers={**broken["headers"], "Authorization": "Bearer x"})
        assert res.status_code == 401, (path, res.text)
    res = client.post("/api/v1/studies", content=b'{"system": ', headers={**broken["headers"], **admin})
    assert res.status_code == 422
    (error,) = res.json()["errors"]
    assert error["field"] == "" and "JSON" in error["reason"] and "character 11" in error["reason"]
