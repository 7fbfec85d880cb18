"""The Python client (api.client) and a client generated from the served OpenAPI document.

Against a real `paampc serve` on PostgreSQL: a study's whole life through TuningClient (create,
ask/tell, a θ tried by hand, the trials, the best, close), and the same through a package that
openapi-python-client generates from /openapi.json, which never saw this repository. Against a
tiny scripted HTTP server on 127.0.0.1: 429/503 retried with full jitter and Retry-After honoured,
a proxy's HTML page reported in one line."""

from __future__ import annotations

import importlib
import json
import logging
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from api.client import RetryPolicy, TuningClient, TuningError, retry_after_s
from workers.errors import InvalidInputError

PARAMETERS = [{"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5}, {"name": "m_add", "lower": 0.0, "upper": 0.02}]
GENERATOR = Path(sys.executable).with_name("openapi-python-client")
OPTIONS = ["--meta", "none", "--config", "config.yaml"]
"""A bare package (no pyproject of its own) and the generator's settings (see the test)."""


# -- the client against the service -------------------------------------------------------------


def test_a_study_from_creation_to_close(served):
    with TuningClient.create_study(served, "cartpole", "robot-1", seed=4, parameters=PARAMETERS) as client:
        assert client.study()["parameters"][0]["name"] == "M" and client.best() is None
        trial = client.ask()
        told = client.tell(trial.trial_id, 0.3)
        assert (told.trial_id, told.status, told.reward, told.client_id) == (
            trial.trial_id,
            "completed",
            0.3,
            "robot-1",
        )

        by_hand = client.add_trial({"M": 0.6, "m_add": 0.01}, 0.9)
        assert (by_hand.trial_id, by_hand.status, by_hand.theta) == (1, "completed", {"M": 0.6, "m_add": 0.01})
        crashed = client.add_trial({"M": 0.3, "m_add": 0.0}, failed=True, reason="hit the end stop")
        assert crashed.status == "failed" and crashed.failure_reason == "hit the end stop"

        assert [t.trial_id for t in client.trials()] == [0, 1, 2]
        best = client.best()
        assert best is not None and (best.trial_id, best.theta, best.reward) == (1, {"M": 0.6, "m_add": 0.01}, 0.9)
        assert len(client.study()["trust_region"]["history"]) == 3  # TuRBO counted all three

        with pytest.raises(TuningError) as outside:
            client.add_trial({"M": 0.8, "m_add": 0.0}, 0.1)
        assert outside.value.status == 422 and "theta.M" in str(outside.value) and not outside.value.retryable

        assert client.close_study()["state"] == "closed"
        with pytest.raises(TuningError) as closed:
            client.ask()
        assert closed.value.status == 409
        with pytest.raises(TuningError) as closed:
            client.add_trial({"M": 0.5, "m_add": 0.0}, 0.1)
        assert closed.value.status == 409


def test_a_study_the_service_refuses_names_the_field(served):
    with pytest.raises(TuningError) as refused:
        TuningClient.create_study(served, "cartpole", "robot-1", seed=-1)
    assert refused.value.status == 422 and "seed" in str(refused.value)


# -- a generated client ---------------------------------------------------------------------------


def test_a_client_generated_from_the_served_document_runs_a_study(served, tmp_path, monkeypatch):
    (tmp_path / "openapi.json").write_text(httpx.get(f"{served}/openapi.json").text)
    # the generator has no model for Parquet bytes (a dataset's shard file): it reads them as bytes
    (tmp_path / "config.yaml").write_text(
        "content_type_overrides:\n  application/vnd.apache.parquet: application/octet-stream\n"
    )
    env = {**os.environ, "PATH": f"{GENERATOR.parent}{os.pathsep}{os.environ['PATH']}"}  # its ruff post-hooks
    res = subprocess.run(
        [str(GENERATOR), "generate", "--path", "openapi.json", "--output-path", "paampc_generated", *OPTIONS],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0 and "warning" not in (res.stdout + res.stderr).lower(), res.stdout + res.stderr
    monkeypatch.syspath_prepend(str(tmp_path))
    gen = importlib.import_module("paampc_generated")
    studies = importlib.import_module("paampc_generated.api.studies")
    models = importlib.import_module("paampc_generated.models")
    for name in ("create_study", "ask", "tell", "add_trial", "get_study"):
        importlib.import_module(f"paampc_generated.api.studies.{name}")

    with gen.Client(base_url=served, raise_on_unexpected_status=True) as client:
        parameters = [models.StudyParameter.from_dict(p) for p in PARAMETERS]
        body = models.StudyCreate(system=models.StudyCreateSystem.CARTPOLE, parameters=parameters, seed=9)
        study = studies.create_study.sync(client=client, body=body)
        assert isinstance(study, models.StudyOut) and study.state == models.StudyOutState.OPEN

        trial = studies.ask.sync(study.id, client=client, body=models.AskIn(client_id="generated"))
        assert isinstance(trial, models.AskOut) and set(trial.theta.additional_keys) == {"M", "m_add"}
        told = studies.tell.sync(study.id, trial.trial_id, client=client, body=models.TellReward(reward=0.25))
        assert isinstance(told, models.TrialOut) and told.status == models.TrialOutStatus.COMPLETED

        theta = models.AddTrialRewardTheta.from_dict({"M": 0.4, "m_add": 0.005})
        added = studies.add_trial.sync(study.id, client=client, body=models.AddTrialReward(theta=theta, reward=0.5))
        assert isinstance(added, models.TrialOut) and added.trial_id == trial.trial_id + 1

        refused = studies.add_trial.sync(
            study.id,
            client=client,
            body=models.AddTrialReward(theta=models.AddTrialRewardTheta.from_dict({"M": 2.0}), reward=0.5),
        )
        assert isinstance(refused, models.Problem) and refused.status == 422  # the problem, typed

        got = studies.get_study.sync(study.id, client=client)
        assert isinstance(got, models.StudyOut)
        assert [(t.trial_id, t.reward) for t in got.trials] == [(trial.trial_id, 0.25), (added.trial_id, 0.5)]
        assert got.best is not None and got.best.trial_id == added.trial_id


# -- retries and foreign answers, against a scripted server ----------------------------------------


class _Scripted(ThreadingHTTPServer):
    """Answers each request with the next (status, headers, body) of ``script`` and records
    (method, path, JSON body) of every request in ``seen``."""

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _Answer)
        self.script: list[tuple[int, dict[str, str], bytes]] = []
        self.seen: list[tuple[str, str, object]] = []

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"


class _Answer(BaseHTTPRequestHandler):
    server: _Scripted

    def _answer(self) -> None:
        raw = self.rfile.read(int(self.headers.get("content-length") or 0))
        self.server.seen.append((self.command, self.path, json.loads(raw) if raw else None))
        status, headers, body = self.server.script.pop(0)
        self.send_response(status)
        for name, value in headers.items():
            self.send_header(name, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = _answer

    def log_message(self, *args: object) -> None:
        """Quiet: the test reads ``seen``."""


@pytest.fixture
def scripted() -> Iterator[_Scripted]:
    server = _Scripted()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()
    thread.join()


JSON = {"Content-Type": "application/json"}
ASKED = (200, JSON, json.dumps({"trial_id": 7, "theta": {"M": 0.5}}).encode())
TOLD = {
    "trial_id": 7,
    "theta": {"M": 0.5},
    "status": "completed",
    "reward": 0.5,
    "failure_reason": None,
    "client_id": "r",
}
PROXY_PAGE = b"<html>\r\n<head><title>502 Bad Gateway</title></head>\r\n<body>\r\n<center><h1>502 Bad Gateway</h1>"
PROXY_PAGE += b"</center>\r\n<hr><center>nginx</center>\r\n</body>\r\n</html>\r\n"


def _waits(caplog) -> list[float]:
    return [r.args[-1] for r in caplog.records if r.name == "paampc.client"]


def test_429_and_503_are_retried_honouring_retry_after(scripted, caplog):
    caplog.set_level(logging.INFO, logger="paampc.client")
    scripted.script = [(503, {"Retry-After": "1"}, b"busy"), (429, {}, b""), ASKED]
    policy = RetryPolicy(retries=3, backoff_s=0.05, max_wait_s=5)
    with TuningClient(scripted.base, "s1", "robot", retry=policy) as client:
        assert client.ask().trial_id == 7
    first, second = _waits(caplog)
    assert 1.0 <= first <= 1.0 + 0.05  # what Retry-After asked, plus at most one backoff of jitter
    assert 0.0 <= second <= 0.05 * 2  # no Retry-After: full jitter within the second backoff
    assert [path for _, path, _ in scripted.seen] == ["/api/v1/studies/s1/ask"] * 3


def test_a_retried_tell_keeps_its_request_id(scripted):
    scripted.script = [(503, {}, b""), (200, JSON, json.dumps(TOLD).encode())]
    with TuningClient(scripted.base, "s1", "robot", retry=RetryPolicy(backoff_s=0.01)) as client:
        assert client.tell(7, 0.5).reward == 0.5
    first, again = (body for _, _, body in scripted.seen)
    assert first == again and first["request_id"]  # the service sees a repeat, not a second reward


def test_a_retry_after_beyond_the_bound_gives_up_at_once(scripted):
    scripted.script = [(503, {"Retry-After": "3600"}, b"maintenance")]
    with (
        TuningClient(scripted.base, "s1", "robot", retry=RetryPolicy(max_wait_s=10)) as client,
        pytest.raises(TuningError) as err,
    ):
        client.ask()
    assert err.value.status == 503 and err.value.retryable and len(scripted.seen) == 1


def test_the_retries_are_bounded(scripted):
    scripted.script = [(429, {}, b"")] * 3
    policy = RetryPolicy(retries=2, backoff_s=0.01)
    with TuningClient(scripted.base, "s1", "robot", retry=policy) as client, pytest.raises(TuningError) as err:
        client.ask()
    assert err.value.status == 429 and len(scripted.seen) == 3


def test_a_proxy_page_is_one_clear_line(scripted):
    scripted.script = [(502, {"Content-Type": "text/html"}, PROXY_PAGE)] * 2
    policy = RetryPolicy(retries=1, backoff_s=0.01)
    with TuningClient(scripted.base, "s1", "robot", retry=policy) as client, pytest.raises(TuningError) as err:
        client.ask()
    message = str(err.value)
    assert message == (
        "HTTP 502: an HTML page, not an answer of the paampc API (a proxy in front of it, or the wrong URL?): "
        "502 Bad Gateway"
    )
    assert err.value.body == PROXY_PAGE.decode()


def test_a_login_page_that_answers_200_is_an_error_not_a_decode_traceback(scripted):
    page = b"<!DOCTYPE html><html><head><title>Sign in - Corp SSO</title></head><body>...</body></html>"
    scripted.script = [(200, {"Content-Type": "text/html"}, page)]
    with TuningClient(scripted.base, "s1", "robot") as client, pytest.raises(TuningError) as err:
        client.ask()
    assert str(err.value).endswith("Sign in - Corp SSO") and not err.value.retryable and len(scripted.seen) == 1


def test_a_refusal_is_not_retried_and_reads_as_the_problem(scripted):
    problem = {
        "type": "urn:paampc:problem:invalid-input",
        "title": "Invalid input",
        "status": 422,
        "detail": "invalid input",
        "errors": [{"field": "theta.M", "reason": "0.9 is outside the bounds [0.3, 0.7]"}],
    }
    scripted.script = [(422, {"Content-Type": "application/problem+json"}, json.dumps(problem).encode())]
    with TuningClient(scripted.base, "s1", "robot") as client, pytest.raises(TuningError) as err:
        client.add_trial({"M": 0.9}, 0.1)
    assert str(err.value) == "HTTP 422: Invalid input: theta.M: 0.9 is outside the bounds [0.3, 0.7]"
    assert len(scripted.seen) == 1 and scripted.seen[0][2]["theta"] == {"M": 0.9}


def test_full_jitter_stays_within_its_bounds():
    policy = RetryPolicy(retries=4, backoff_s=0.5, max_wait_s=3.0)
    for attempt, cap in enumerate([0.5, 1.0, 2.0, 3.0]):
        waits = [policy.wait_s(attempt, None) for _ in range(200)]
        assert all(0.0 <= w <= cap for w in waits) and len(set(waits)) > 1
    assert policy.wait_s(4, None) is None  # the retries are spent
    assert all(2.0 <= policy.wait_s(0, 2.0) <= 2.5 for _ in range(50))
    assert policy.wait_s(0, 2.9) <= 3.0 and policy.wait_s(0, 3.5) is None


def test_retry_after_reads_seconds_and_http_dates():
    now = datetime(2015, 10, 21, 7, 27, 30, tzinfo=UTC)
    assert retry_after_s("120") == 120.0
    assert retry_after_s("Wed, 21 Oct 2015 07:28:00 GMT", now=now) == 30.0
    assert retry_after_s("Wed, 21 Oct 2015 07:00:00 GMT", now=now) == 0.0  # already past
    assert retry_after_s("soon") is None and retry_after_s(None) is None


def test_the_client_needs_one_of_a_reward_or_a_crash(scripted):
    with TuningClient(scripted.base, "s1", "robot") as client:
        with pytest.raises(InvalidInputError):
            client.add_trial({"M": 0.5})
        with pytest.raises(InvalidInputError):
            client.add_trial({"M": 0.5}, 0.3, failed=True)
    assert scripted.seen == []
