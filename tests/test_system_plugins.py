"""Systems are plugins: every registered system is complete, an incomplete one fails when it is
registered, a system from outside paampc (tests/plugins) goes through the whole pipeline
of a real `paampc serve`: synthesis, training, a study and the simulated robot, and the API it
is written against pulls in no import circle."""

from __future__ import annotations

import ast
import graphlib
import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.helpers import ROOT, free_port, serve, wait_for, wait_training, wait_up
from workers.errors import SystemRegistrationError
from workers.systems import (
    BenchmarkSizes,
    EpisodeTask,
    NetworkDefaults,
    StudyDefaults,
    check_system,
    get_system,
    system_names,
)


def test_the_outside_system_is_found_through_its_entry_point():
    from importlib.metadata import entry_points

    (ep,) = [ep for ep in entry_points(group="paampc.systems") if ep.name == "pointmass"]
    assert ep.dist is not None and ep.dist.name == "paampc-pointmass"  # not paampc's own entry
    assert {"cartpole", "wheelbot", "pointmass"} <= set(system_names())


@pytest.mark.parametrize("name", system_names())
def test_every_registered_system_has_what_the_pipeline_needs(name):
    system = get_system(name)
    check_system(type(system), name)
    assert isinstance(system.networks, NetworkDefaults) and isinstance(system.study, StudyDefaults)
    assert isinstance(system.benchmark, BenchmarkSizes)
    task = system.task()
    assert isinstance(task, EpisodeTask) and task.initial_state().shape == (system.nx,)
    assert system.theta_nominal.shape == (system.n_theta,)
    assert system.default_region.contains(system.default_region.sample(np.random.default_rng(0)))


def test_an_incomplete_system_fails_at_registration():
    cartpole = type(get_system("cartpole"))

    class NoStudy(cartpole):  # everything but the study defaults
        study = None

    with pytest.raises(SystemRegistrationError) as err:
        check_system(NoStudy, "cartpole")
    assert err.value.name == "cartpole" and any("study" in p for p in err.value.problems)

    class Misnamed(cartpole):
        name = "cart"

    with pytest.raises(SystemRegistrationError, match="differs from the entry point"):
        check_system(Misnamed, "cartpole")
    with pytest.raises(SystemRegistrationError, match="not a subclass"):
        check_system(dict, "dict")


def _workers_modules() -> dict[str, Path]:
    """Every module of the ``workers`` package by its dotted name (a package by its ``__init__``)."""
    modules = {}
    for path in sorted((ROOT / "workers").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _imported_modules(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The workers modules that importing ``name`` runs, read off every import statement in its
    source (those under TYPE_CHECKING and inside functions too): each module named, and the
    packages above it, whose ``__init__`` runs first, unless ``name`` is inside them itself."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    named: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            named.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.rsplit(".", node.level - 1)[0] if node.level else ""
            module = ".".join(part for part in (base, node.module) if part)
            named.add(module)
            named.update(f"{module}.{alias.name}" for alias in node.names)  # from a package import a module
    imported = set()
    for module in named:
        parts = module.split(".")
        above = {".".join(parts[:i]) for i in range(1, len(parts))}
        imported.update(p for p in above if not name.startswith(p + "."))
        imported.add(module)
    return {m for m in imported if m in modules and m != name}


def test_the_workers_modules_import_one_another_without_a_circle():
    modules = _workers_modules()
    graph = {name: _imported_modules(name, path, modules) for name, path in modules.items()}
    assert graph["workers.systems.cartpole"] >= {"workers.systems"}  # the scan sees the plugin API
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as err:
        pytest.fail(f"import circle: {' → '.join(reversed(err.args[1]))}")


def test_the_workers_modules_import_in_any_order():
    names = sorted(_workers_modules())
    seed = random.randrange(2**32)
    random.Random(seed).shuffle(names)
    code = "import importlib, sys\nfor name in sys.argv[1:]:\n    importlib.import_module(name)"
    run = subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"importing in the order {names} (seed {seed}):\n{run.stderr[-3000:]}"


def test_the_outside_system_imports_only_the_plugin_api():
    import paampc_pointmass

    tree = ast.parse(Path(paampc_pointmass.__file__).read_text())
    imported = {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert {m for m in imported if m.split(".")[0] == "workers"} == {"workers.systems"}


@pytest.mark.slow
def test_an_outside_system_goes_through_the_whole_pipeline(tmp_path):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(tmp_path, port, f"sqlite:///{tmp_path / 'jobs.db'}")
    try:
        wait_up(base, proc)
        api = httpx.Client(base_url=base, timeout=30)
        systems = api.get("/api/v1/systems").json()
        names = [s["system"] for s in systems]
        assert "pointmass" in names
        body = {"system": "pointmass", "samples": 400, "shard_size": 100, "seed": 3, "check_fraction": 0.05}
        job = wait_for(api, api.post("/api/v1/jobs", json=body).json()["id"], {"succeeded", "failed"})
        assert job["state"] == "succeeded", job
        dataset = api.get(f"/api/v1/datasets/{job['id']}").json()
        assert dataset["metadata"]["parameter_names"] == ["m", "c"]
        assert dataset["status_counts"]["ok"] >= 390  # a convex OCP: (almost) every solve regular

        training = api.post(
            "/api/v1/trainings",
            json={"dataset_id": job["id"], "epochs": 300, "batch_size": 64, "validation_instances": 5},
        ).json()
        assert training["options"]["action_hidden"] == [32, 32]  # the plugin's network defaults
        training = wait_training(api, training["id"], {"succeeded", "failed"})
        assert training["state"] == "succeeded", training
        model = api.get(f"/api/v1/models/{training['model_id']}").json()
        assert model["system"] == "pointmass"
        assert model["validation"]["nominal_offset"]["success_rate"] == 1.0  # the plugin's own task
        model_json = tmp_path / "model.json"
        model_json.write_bytes(api.get(model["artifacts"]["json"]).content)

        study = api.post("/api/v1/studies", json={"system": "pointmass", "seed": 1}).json()
        assert study["settings"]["length_init"] == 0.8  # the plugin's study defaults
        robot = ["robot-sim", "--study", study["id"], "--url", base, "--model", str(model_json)]
        sim = subprocess.run(
            [sys.executable, "-m", "api.cli", *robot, "--instance-seed", "4", "--episodes", "5"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
            env=dict(os.environ),
        )
        assert sim.returncode == 0, sim.stderr
        episodes = [json.loads(line) for line in sim.stdout.splitlines() if line.startswith("{")]
        assert len(episodes) == 5 and all(-1.0 <= e["reward"] <= 0.0 for e in episodes)
        after = api.get(f"/api/v1/studies/{study['id']}").json()
        assert len([t for t in after["trials"] if t["status"] in ("completed", "failed")]) == 5
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
