"""Access control over real HTTP (uvicorn on loopback): 401, 403, scopes, body limit, and the
serve command's refusal to listen beyond loopback without auth."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import httpx
import pytest
import uvicorn

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from tests.helpers import ROOT


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    service = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("auth")), start_scheduler=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(
        uvicorn.Config(create_app(service=service, auth_required=True), port=port, log_level="warning")
    )
    threading.Thread(target=srv.run, daemon=True).start()
    base = f"http://127.0.0.1:{port}/api/v1"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            httpx.get(f"{base}/health")
            break
        except httpx.HTTPError:
            time.sleep(0.05)
    yield base, service
    srv.should_exit = True
    service.close()


def test_missing_or_wrong_tokens_are_401(server):
    base, _ = server
    assert httpx.get(f"{base}/health").status_code == 200  # the health check stays open
    res = httpx.get(f"{base}/jobs")
    assert res.status_code == 401 and res.headers["www-authenticate"] == "Bearer"
    assert httpx.get(f"{base}/jobs", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert httpx.get(f"{base}/jobs", headers={"Authorization": "Basic abc"}).status_code == 401


def test_scopes(server):
    base, service = server
    _, admin = service.tokens.create("admin", "ops")
    a = {"Authorization": f"Bearer {admin}"}
    assert httpx.get(f"{base}/jobs", headers=a).status_code == 200
    study = httpx.post(f"{base}/studies", json={"system": "cartpole", "seed": 0}, headers=a).json()["id"]
    other = httpx.post(f"{base}/studies", json={"system": "cartpole", "seed": 1}, headers=a).json()["id"]
    _, robot = service.tokens.create("robot", "cartpole-1", study)
    r = {"Authorization": f"Bearer {robot}"}
    trial = httpx.post(f"{base}/studies/{study}/ask", json={"client_id": "c1"}, headers=r)
    assert trial.status_code == 200
    told = httpx.post(f"{base}/studies/{study}/trials/{trial.json()['trial_id']}/tell", json={"reward": 0.3}, headers=r)
    assert told.status_code == 200
    assert httpx.post(f"{base}/studies/{other}/ask", json={"client_id": "c1"}, headers=r).status_code == 403
    assert httpx.get(f"{base}/jobs", headers=r).status_code == 403
    assert httpx.get(f"{base}/studies/{study}", headers=r).status_code == 403
    assert httpx.post(f"{base}/jobs", json={"system": "cartpole", "samples": 1}, headers=r).status_code == 403
    with service.jobs.session() as s:  # only the hash is stored
        from sqlalchemy import text

        stored = [row[0] for row in s.execute(text("SELECT token_hash FROM tokens"))]
    assert robot not in stored and admin not in stored and len(stored[0]) == 64


def test_request_bodies_are_size_limited(server):
    base, service = server
    _, admin = service.tokens.create("admin")
    big = b'{"system": "cartpole", "samples": 1, "pad": "' + b"x" * (2 << 20) + b'"}'
    res = httpx.post(
        f"{base}/jobs", content=big, headers={"Authorization": f"Bearer {admin}", "content-type": "application/json"}
    )
    assert res.status_code == 413


def test_serve_refuses_other_addresses_without_auth(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "api.cli", "serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "--auth" in res.stderr
    res = subprocess.run(
        [sys.executable, "-m", "api.cli", "serve", "--auth", "--data-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "admin token" in res.stderr
    made = subprocess.run(
        [sys.executable, "-m", "api.cli", "token", "create", "--scope", "admin", "--data-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0 and made.stdout.strip().startswith("paampc_")
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "api.cli",
            "token",
            "create",
            "--scope",
            "robot",
            "--study",
            "nope",
            "--data-dir",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "study 'nope' not found" in bad.stderr


def test_a_revoked_token_is_refused_from_the_next_request(server, tmp_path):
    base, service = server
    row, admin = service.tokens.create("admin", "leaving")
    a = {"Authorization": f"Bearer {admin}"}
    assert httpx.get(f"{base}/jobs", headers=a).status_code == 200
    service.tokens.revoke(row.id)
    assert httpx.get(f"{base}/jobs", headers=a).status_code == 401


def test_token_list_and_revoke_on_the_command_line(tmp_path):
    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "api.cli", "token", *args, "--data-dir", str(tmp_path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )

    made = cli("create", "--scope", "admin", "--name", "ops")
    token_id = made.stderr.split()[1]
    listed = cli("list")
    assert listed.returncode == 0 and token_id in listed.stdout and "active" in listed.stdout
    assert made.stdout.strip() not in listed.stdout  # never the token itself
    assert cli("revoke", token_id).returncode == 0
    assert "revoked" in cli("list").stdout
    missing = cli("revoke", "nope")
    assert missing.returncode == 2 and "token 'nope' not found" in missing.stderr
