"""The command line: a good run prints its result; an input it cannot use, a missing file or a
service that does not answer ends every subcommand with one line on stderr and exit status 2,
Ctrl-C with 130, never with a traceback."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def paampc(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """The CLI in a subprocess, in ``cwd`` (a test's tmp_path: relative paths and the default
    ./paampc-data land there, never in the repository)."""
    return subprocess.run(
        [sys.executable, "-m", "api.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def assert_fails_with(res: subprocess.CompletedProcess[str], status: int, *parts: str) -> None:
    """Exit ``status`` and exactly one line on stderr, ``paampc: error: ...`` holding ``parts``."""
    assert "Traceback" not in res.stderr, res.stderr
    assert res.returncode == status, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("paampc: error: "), res.stderr
    for part in parts:
        assert part in lines[0]


def closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on: bound by the OS, then released."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_solve_json_reports_inputs_sensitivities_and_check(tmp_path):
    res = paampc(
        "solve", "--system", "cartpole", "--x0", "0.1,0.3,0,0", "--theta", "M=0.8", "--check", "--json", cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["status"] == "ok" and out["theta"]["M"] == 0.8
    assert len(out["u_opt"]) == 40 and len(out["du_dtheta"][0][0]) == 5
    assert out["fd_checked"] and out["fd_max_rel_error"] < 1e-3
    assert out["kkt_residual"] < 1e-4 and out["licq"] and out["strict_complementarity"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["solve", "--x0", "0,1"], "--x0: needs 4 values"),
        (["solve", "--x0", "0,a,0,0"], "comma-separated numbers"),
        (["solve", "--x0", "0,1,0,0", "--theta", "Q=1"], "theta.Q: unknown parameter"),
        (["solve", "--x0", "0,1,0,0", "--theta", "M"], "NAME=VALUE"),
        (["solve", "--system", "segway", "--x0", "0,1,0,0"], "invalid choice: 'segway'"),
        (["synth", "--samples", "0", "--out", "x"], "--samples: Input should be greater than 0"),
        (["synth", "--samples", "10", "--out", "x", "--check-fraction", "2"], "--check-fraction: Input should be less"),
        (["synth", "--samples", "10", "--out", "x", "--region-lower", "0,0,0,0"], "go together"),
        (
            ["synth", "--samples", "10", "--out", "x", "--region-lower=1,-1,-1,-1", "--region-upper=-1,1,1,1"],
            "region.x: lower 1.0 must be below upper -1.0",
        ),
        (["synth", "--samples", "10"], "--out"),
        (
            ["synth", "--samples", "2", "--out", "x", "--sampling", "policy"],
            "policy_model: policy sampling needs the model",
        ),
        (
            ["synth", "--samples", "2", "--out", "x", "--sampling", "policy", "--policy-model", "/nowhere"],
            "cannot read a model at /nowhere",
        ),
        (["synth", "--samples", "2", "--out", "x", "--rollout-steps", "0"], "--rollout-steps: Input should be greater"),
        (["synth", "--samples", "2", "--out", "x", "--bound-residual"], "options.bound_residual: needs a system"),
        (
            ["train", "--dataset", "d", "--out", "m", "--action-hidden", "64,0"],
            "--action-hidden: Input should be greater",
        ),
        (["train", "--dataset", "d", "--out", "m", "--activation", "sigmoid"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_2_with_reason(args, message, tmp_path):
    res = paampc(*args, cwd=tmp_path)
    assert_fails_with(res, 2, message)
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_existing_dataset_with_other_arguments_is_refused(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "dataset.json").write_text(json.dumps({"samples": 5}))
    res = paampc("synth", "--samples", "4", "--shard-size", "2", "--out", str(out), "--workers", "1", cwd=tmp_path)
    assert_fails_with(res, 2, str(out), "different specification")
    assert json.loads((out / "dataset.json").read_text()) == {"samples": 5}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["synth", "--samples", "2", "--out", "{file}"], "--out: {file} is a file, not a directory"),
        (["train", "--dataset", "/nowhere", "--out", "m"], "--dataset: /nowhere is not a dataset directory"),
        (["train", "--dataset", "{file}", "--out", "m"], "--dataset: {file} is not a dataset directory (a file)"),
        (["train", "--dataset", "{tmp}", "--out", "{file}"], "--out: {file} is a file, not a directory"),
        (["train", "--dataset", "{tmp}", "--out", "m"], "has no finished shard to train on"),
        (
            ["train", "--dataset", "{view}", "--out", "m", "--sensitivity-smoothness", "-1"],
            "--sensitivity-smoothness: Input should be greater than or equal to 0",
        ),
        (["train", "--dataset", "{view}", "--out", "m", "--init-model", "/nowhere"], "cannot read a model at /nowhere"),
        (["train", "--dataset", "{view}", "--out", "m", "--init-model", "{cartpole}"], "--init-model: {cartpole}"),
        (["training-view", "--dataset", "/nowhere", "--out", "v"], "--dataset: /nowhere is not a dataset directory"),
        (["training-view", "--dataset", "{tmp}", "--out", "v"], "has no committed shards"),
        (["robot-sim", "--study", "s", "--model", "/nowhere"], "cannot read a model at /nowhere"),
        (["token", "create", "--scope", "admin", "--data-dir", "{file}"], "--data-dir: {file} is a file"),
        (["token", "list", "--data-dir", "{file}"], "--data-dir: {file} is a file"),
        (["token", "revoke", "abc", "--data-dir", "{file}"], "--data-dir: {file} is a file"),
        (["serve", "--data-dir", "{file}"], "--data-dir: {file} is a file"),
        (["serve", "--store", "{file}"], "--store: {file} is a file"),
        (["training-service", "--data-dir", "{file}"], "--data-dir: {file} is a file"),
    ],
)
def test_a_missing_or_wrong_file_exits_2(args, message, tmp_path):
    file = tmp_path / "file"
    file.write_text("not a directory")

    def fill(text: str) -> str:
        root = Path(__file__).resolve().parents[1]
        view, cartpole = root / "data" / "wheelbot" / "task-view", root / "models" / "cartpole"
        return text.format(file=file, tmp=tmp_path, view=view, cartpole=cartpole)

    res = paampc(*map(fill, args), cwd=tmp_path)
    assert_fails_with(res, 2, fill(message))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing made on the way out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["token", "create", "--scope", "admin", "--database-url", "{db}"], "database at {db} is unreachable"),
        (["token", "list", "--database-url", "{db}"], "database at {db} is unreachable"),
        (["token", "revoke", "abc", "--database-url", "{db}"], "database at {db} is unreachable"),
        (["token", "list", "--database-url", "nosuchdb://x"], "--database-url: Can't load plugin"),
        (["serve", "--database-url", "{db}"], "database at {db} is unreachable"),
        (["serve", "--ray-address", "{ray}"], "Ray cluster at {ray} is unreachable"),
        (["training-service", "--database-url", "{db}"], "database at {db} is unreachable"),
        (["training-service", "--ray-address", "{ray}"], "Ray cluster at {ray} is unreachable"),
        (["synth", "--samples", "2", "--out", "ds", "--ray-address", "{ray}"], "Ray cluster at {ray} is unreachable"),
        (["robot-sim", "--study", "s", "--url", "{url}"], "tuning service at {url} is unreachable"),
    ],
)
def test_an_unreachable_service_or_database_exits_2(args, message, tmp_path):
    port = closed_port()
    where = {
        "db": f"postgresql+psycopg://postgres@127.0.0.1:{port}/paampc",
        "ray": f"127.0.0.1:{port}",
        "url": f"http://127.0.0.1:{port}",
    }
    res = paampc(*(a.format(**where) for a in args), cwd=tmp_path)
    assert_fails_with(res, 2, message.format(**where))


@pytest.fixture(scope="module")
def service_url(tmp_path_factory) -> Iterator[str]:
    """The real app on a free port of 127.0.0.1, without a scheduler (nothing runs here)."""
    import uvicorn

    from api.app import create_app
    from services.service import ServiceSettings, SynthesisService

    service = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("serve")), start_scheduler=False)
    port = closed_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(service=service), port=port, log_level="warning"))
    threading.Thread(target=srv.run, daemon=True).start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while not srv.started:
        assert time.monotonic() < deadline, "the app did not start"
        time.sleep(0.05)
    yield url
    srv.should_exit = True
    service.close()


def test_a_refusal_of_the_service_shows_its_error_body(service_url, tmp_path):
    res = paampc("robot-sim", "--study", "nope", "--url", service_url, cwd=tmp_path)
    assert_fails_with(res, 2, "HTTP 404: Not found: study 'nope' not found")
    assert httpx.get(f"{service_url}/api/v1/health").status_code == 200  # refused, not down


def test_ctrl_c_exits_130_without_a_traceback(tmp_path):
    # a service that takes the connection and never answers: once robot-sim has connected it waits
    # for the answer (30 s timeout), so Ctrl-C lands in that wait however slowly it started (a
    # refused connection's retries end after a random 1-13 s, and a fixed sleep raced them)
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        url = f"http://127.0.0.1:{silent.getsockname()[1]}"
        # a terminal's Ctrl-C reaches a foreground process whose SIGINT is Python's: started from a
        # non-interactive shell's background job (CI under nohup … &) the child inherits SIGINT
        # ignored, and Python keeps it so; the CLI's own main runs after the handler is put back
        start = "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        start += "from api.cli import main; sys.exit(main())"
        proc = subprocess.Popen(
            [sys.executable, "-c", start, "robot-sim", "--study", "s", "--url", url],
            cwd=tmp_path,
            stderr=subprocess.PIPE,
            text=True,
        )
        silent.settimeout(120)
        connection, _ = silent.accept()  # robot-sim is past its start-up, waiting for an answer
        with connection:
            assert proc.poll() is None, "robot-sim ended before Ctrl-C"
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
    assert_fails_with(subprocess.CompletedProcess(proc.args, proc.returncode, "", stderr), 130, "interrupted")


def test_train_writes_a_model_directory(tmp_path):
    from services.dataset_store import Dataset
    from workers.job import JobSpec
    from workers.shard import run_shard

    ds = Dataset(tmp_path / "ds")
    ds.create_or_verify("cli", JobSpec("cartpole", 16, shard_size=16, seed=4, check_fraction=0.0))
    table, summary = run_shard(JobSpec("cartpole", 16, shard_size=16, seed=4, check_fraction=0.0).shard("cli", 0))
    ds.commit_shard(0, table, summary.to_json())
    res = paampc(
        "train",
        "--dataset",
        str(tmp_path / "ds"),
        "--out",
        str(tmp_path / "m"),
        "--epochs",
        "5",
        "--action-hidden",
        "8",
        "--sensitivity-hidden",
        "8",
        "--batch-size",
        "4",
        "--patience",
        "3",
        "--instances",
        "1",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout[res.stdout.index("{") :])
    assert report["metrics"]["n_train"] >= 9 and "instances_theta_true" in report["validation"]
    model = json.loads((tmp_path / "m" / "model.json").read_text())
    assert model["provenance"]["datasets"] == [str((tmp_path / "ds").resolve())]
    assert model["settings"]["batch_size"] == 4 and model["settings"]["patience"] == 3
    assert report["validation"]["instance_set"] == "test"

    # --seeds: one model per seed, the selection instances choose, the card reports the test ones
    flags = ["--epochs", "5", "--action-hidden", "8", "--sensitivity-hidden", "8", "--batch-size", "4"]
    res = paampc(
        "train", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "m2"), *flags, "--instances", "2",
        "--seeds", "3,5", cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "seed 3: selection score" in res.stdout and "seed 5: selection score" in res.stdout
    validation = json.loads((tmp_path / "m2" / "model.json").read_text())["validation"]
    selection = validation["selection"]
    assert set(selection["figures"]) == {"3", "5"} and selection["chosen_seed"] in (3, 5)
    assert validation["instance_set"] == "test" and validation["instances_theta_true"]["episodes"] == 2
    chosen = json.loads((tmp_path / "m2" / "model.json").read_text())["settings"]["seed"]
    assert chosen == selection["chosen_seed"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".m2")) == []  # candidates removed
    bad = paampc("train", "--dataset", str(tmp_path / "ds"), "--out", "m3", "--seeds", "1,1", cwd=tmp_path)
    assert_fails_with(bad, 2, "expected distinct seeds")
