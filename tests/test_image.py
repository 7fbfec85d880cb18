"""The image, built and started on this machine: ``deploy/build-image.sh`` builds it with podman
(on a Debian base bootstrapped here where no registry is reachable), ``deploy/smoke-image.py``
starts ``paampc serve`` in a chroot of it, and docker-compose.yml is checked against the image's
own filesystem and CLI.

A cold build downloads ~1 GB from PyPI and takes longer than the rest of a CI run can spare, so
these tests run only with PAAMPC_TEST_IMAGE=1 (``scripts/test.sh --image``); they need root and
podman (build-image.sh installs it with apt)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.helpers import fresh_postgres_database

ROOT = Path(__file__).resolve().parents[1]
IMAGE = os.environ.get("PAAMPC_TEST_IMAGE_NAME", "localhost/paampc:latest")

pytestmark = [
    pytest.mark.image,
    pytest.mark.skipif(
        os.environ.get("PAAMPC_TEST_IMAGE") != "1",
        reason="builds the image (minutes, ~1 GB from PyPI when cold): PAAMPC_TEST_IMAGE=1 or scripts/test.sh --image",
    ),
    pytest.mark.skipif(os.geteuid() != 0, reason="podman image mount and chroot need root"),
]


def _smoke_module():
    spec = importlib.util.spec_from_file_location("smoke_image", ROOT / "deploy" / "smoke-image.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def image() -> str:
    """The image, built from this checkout (cached layers where the inputs did not change)."""
    done = subprocess.run(["bash", str(ROOT / "deploy" / "build-image.sh")], env={**os.environ, "IMAGE": IMAGE})
    assert done.returncode == 0, "deploy/build-image.sh failed"
    assert shutil.which("podman")
    return IMAGE


@pytest.fixture(scope="module")
def mounted(image):
    """The image's filesystem (read-only), its config and its user."""
    smoke = _smoke_module()
    config = json.loads(smoke.podman("image", "inspect", image))[0]["Config"]
    root = Path(smoke.podman("image", "mount", image))
    try:
        uid, gid, home = smoke.image_user(root, config["User"])
        env = dict(e.split("=", 1) for e in config["Env"])
        env["HOME"] = home

        def run(argv: list[str], extra_env: dict[str, str] | None = None, volume: Path | None = None):
            """argv in a chroot of the image as its user (the /data volume a fresh directory)."""
            vol = volume or Path(f"/tmp/paampc-image-test-{os.getpid()}")
            vol.mkdir(exist_ok=True)
            os.chown(vol, uid, gid)
            cmd = smoke.chroot_command(root, uid, gid, {**env, **(extra_env or {})}, config["WorkingDir"], argv, vol)
            try:
                return subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            finally:
                if volume is None:
                    shutil.rmtree(vol, ignore_errors=True)

        yield {"root": root, "config": config, "uid": uid, "env": env, "run": run}
    finally:
        subprocess.run(["podman", "image", "umount", image], capture_output=True)


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _image_services() -> dict[str, dict]:
    return {n: s for n, s in _compose()["services"].items() if s.get("image") == "paampc:latest"}


def _resolve(root: Path, path: str) -> Path:
    """``path`` inside the image, its symbolic links followed inside the image too."""
    current = Path("/")
    parts = list(Path(path).parts[1:])
    for _ in range(100):
        if not parts:
            return root / current.relative_to("/")
        part = parts.pop(0)
        candidate = root / (current / part).relative_to("/")
        if candidate.is_symlink():
            target = Path(os.readlink(candidate))
            parts = list(target.parts[1:] if target.is_absolute() else target.parts) + parts
            current = Path("/") if target.is_absolute() else current
        elif part == "..":
            current = current.parent
        else:
            current = current / part
    raise AssertionError(f"symlink loop at {path}")


def _which(mounted: dict, name: str) -> Path | None:
    for directory in mounted["env"]["PATH"].split(":"):
        found = _resolve(mounted["root"], f"{directory}/{name}")
        if found.is_file() and os.access(found, os.X_OK):
            return found
    return None


def test_build_and_smoke(image):
    """serve in a chroot of the image: ready, the shipped models, a 20-sample job, --help, a clean stop."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "deploy" / "smoke-image.py"), image], capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-6000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["job"]["state"] == "succeeded"
    assert {"shipped-cartpole", "shipped-wheelbot"} <= set(result["models"])


def test_image_runs_as_its_user_with_torch_for_the_cpu(mounted):
    assert mounted["uid"] != 0
    assert mounted["config"]["User"] not in ("", "root", "0")
    done = mounted["run"](
        ["python", "-c", "import torch, sys; print(torch.__version__, torch.version.cuda, sys.version)"]
    )
    assert done.returncode == 0, done.stderr
    version, cuda, python = done.stdout.split(maxsplit=2)
    assert cuda == "None" and version.startswith("2.13.0"), done.stdout
    assert python.startswith("3.11"), python
    # no CUDA runtime was pulled in beside it
    site = _resolve(mounted["root"], "/opt/venv/lib/python3.11/site-packages")
    assert not list(site.glob("nvidia*")), "CUDA libraries in the image"


def test_every_compose_command_and_healthcheck_exists_in_the_image(mounted):
    # no ENTRYPOINT: a service's command runs as it is written, in place of the image's CMD
    assert not mounted["config"].get("Entrypoint"), mounted["config"].get("Entrypoint")
    assert _which(mounted, mounted["config"]["Cmd"][0])
    services = _image_services()
    assert set(services) == {"ray-head", "ray-worker", "api", "training"}
    for name, svc in services.items():
        argv = svc["command"]
        assert _which(mounted, argv[0]), f"{name}: {argv[0]} is not on the image's PATH"
        test = svc["healthcheck"]["test"]
        assert test[0] == "CMD" and _which(mounted, test[1]), f"{name}: healthcheck {test[1]} not in the image"


def test_compose_paampc_commands_parse_with_the_image_cli(mounted):
    for name, svc in _image_services().items():
        argv = svc["command"]
        if argv[0] != "paampc":
            continue
        code = "import sys; from api.cli import build_parser; build_parser().parse_args(sys.argv[1:])"
        done = mounted["run"](["python", "-c", code, *argv[1:]])
        assert done.returncode == 0, f"{name}: the image's paampc rejects {argv}: {done.stderr}"


def test_compose_ray_commands_use_options_ray_start_has(mounted):
    done = mounted["run"](["ray", "start", "--help"])
    assert done.returncode == 0, done.stderr
    for name, svc in _image_services().items():
        argv = svc["command"]
        if argv[0] != "ray":
            continue
        assert argv[1] == "start"
        for arg in argv[2:]:
            option = arg.split("=", 1)[0]
            assert re.search(rf"(^|\s){re.escape(option)}\b", done.stdout), f"{name}: ray start has no {option}"
        healthcheck = svc["healthcheck"]["test"][1:]
        assert healthcheck[:2] == ["ray", "status"]


def test_compose_environment_is_what_the_image_reads(mounted):
    """Every PAAMPC_* variable compose sets is a setting of the image's paampc, and they agree
    with the volumes, the ray head's port and the image's own volume and user."""
    code = (
        "import json; from api.settings import EnvSettings; "
        "print(json.dumps({n: 'PAAMPC_' + n.upper() for n in EnvSettings.model_fields}))"
    )
    done = mounted["run"](["python", "-c", code])
    assert done.returncode == 0, done.stderr
    read = set(json.loads(done.stdout).values())
    services = _image_services()
    seen = set()
    for name, svc in services.items():
        for key in svc.get("environment") or {}:
            if key.startswith("PAAMPC_"):
                assert key in read, f"{name}: {key} is not read by paampc (it reads {sorted(read)})"
                seen.add(key)
    assert {"PAAMPC_DATABASE_URL", "PAAMPC_DATA_DIR", "PAAMPC_RAY_ADDRESS"} <= seen
    env = services["api"]["environment"]
    # the data directory is the volume every paampc service mounts, owned by the image's user
    volumes = set(mounted["config"]["Volumes"])
    for name, svc in services.items():
        targets = {v.split(":")[1] for v in svc["volumes"]}
        assert env["PAAMPC_DATA_DIR"] in targets & volumes, name
    data = _resolve(mounted["root"], env["PAAMPC_DATA_DIR"])
    assert data.is_dir() and data.stat().st_uid == mounted["uid"], "the image's user cannot write the volume"
    store = services["api"]["command"][services["api"]["command"].index("--store") + 1]
    assert store.startswith(env["PAAMPC_DATA_DIR"] + "/")
    # the Ray address is the head service on the port it starts on
    host, port = env["PAAMPC_RAY_ADDRESS"].rsplit(":", 1)
    assert host in services and f"--port={port}" in services[host]["command"]
    assert f"--address={env['PAAMPC_RAY_ADDRESS']}" in services["ray-worker"]["command"]


def test_compose_ports_are_the_ones_the_image_serves(mounted):
    exposed = {p.split("/")[0] for p in mounted["config"]["ExposedPorts"]}
    services = _image_services()
    for name, svc in services.items():
        for mapping in svc.get("ports", []):
            container = str(mapping).rsplit(":", 1)[-1]
            assert container in exposed, f"{name}: port {container} is not exposed by the image ({exposed})"
    api = services["api"]["command"]
    assert api[api.index("--port") + 1] == "8000" and "8000:8000" in services["api"]["ports"]
    assert "http://127.0.0.1:8000/" in " ".join(services["api"]["healthcheck"]["test"])
    assert "--dashboard-host=0.0.0.0" in services["ray-head"]["command"]  # 8265, Ray's default dashboard port


def test_training_healthcheck_runs_in_the_image_against_postgresql(mounted):
    """compose's healthcheck of the training service, verbatim, in the image (psycopg's binary
    build) against the PostgreSQL the tests use."""
    url = fresh_postgres_database(f"paampc_image_{os.getpid()}")
    test = _compose()["services"]["training"]["healthcheck"]["test"]
    done = mounted["run"](test[1:], {"PAAMPC_DATABASE_URL": url})
    assert done.returncode == 0, done.stderr


def _kube_pods() -> list[dict]:
    pods = []
    for name in ("raycluster.yaml", "paampc.yaml"):
        for doc in yaml.safe_load_all((ROOT / "deploy" / "kuberay" / name).read_text()):
            if doc and doc["kind"] == "RayCluster":
                spec = doc["spec"]
                pods += [spec["headGroupSpec"]["template"]["spec"]]
                pods += [g["template"]["spec"] for g in spec["workerGroupSpecs"]]
            elif doc and doc["kind"] == "Deployment":
                pods.append(doc["spec"]["template"]["spec"])
    return pods


def test_kuberay_pods_run_what_the_image_holds_as_its_user(mounted):
    """The KubeRay pods: their commands (KubeRay itself runs `ray start` in the Ray pods) exist
    and parse in the image, their PAAMPC_* variables are read, /data is the image's volume, and
    they run as the image's user with the volume group-writable for it (a fresh PVC is root's)."""
    pods = _kube_pods()
    assert len(pods) == 4
    code = "import sys; from api.cli import build_parser; build_parser().parse_args(sys.argv[1:])"
    fields = mounted["run"](
        ["python", "-c", "from api.settings import EnvSettings; print(*EnvSettings.model_fields)"]
    ).stdout.split()
    assert fields
    for pod in pods:
        assert pod["securityContext"]["runAsUser"] == mounted["uid"]
        assert pod["securityContext"]["fsGroup"] == mounted["uid"]  # the user's own group (useradd)
        for c in pod["containers"]:
            argv = c.get("command", ["ray"])
            assert _which(mounted, argv[0]), f"{c['name']}: {argv[0]} is not in the image"
            if argv[0] == "paampc":
                done = mounted["run"](["python", "-c", code, *argv[1:]])
                assert done.returncode == 0, f"{c['name']}: {done.stderr}"
            for e in c.get("env", []):
                if e["name"].startswith("PAAMPC_"):
                    assert e["name"].removeprefix("PAAMPC_").lower() in fields, e["name"]
            for m in c.get("volumeMounts", []):
                assert m["mountPath"] in mounted["config"]["Volumes"]
