"""The compose file, checked without a Docker engine: every paampc command parses with the real
CLI, images and volumes are consistent, and no secret has a default."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

from api.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_paampc_commands_are_real_subcommands_with_accepted_options():
    services = _compose()["services"]
    commands = [s["command"] for s in services.values() if s.get("command", [""])[0] == "paampc"]
    assert commands, "the compose file runs paampc somewhere"
    for cmd in commands:
        args = build_parser().parse_args([re.sub(r"\$\{[^}]+\}", "secret", a) for a in cmd[1:]])
        assert args.command in ("serve", "training-service", "synth", "train", "token", "robot-sim")


def test_images_volumes_and_dependencies_are_consistent():
    doc = _compose()
    services = doc["services"]
    declared = set(doc["volumes"])
    for name, svc in services.items():
        for vol in svc.get("volumes", []):
            source = vol.split(":")[0]
            assert source in declared, f"{name} mounts undeclared volume {source}"
        for dep in svc.get("depends_on", {}):
            assert dep in services, f"{name} depends on unknown service {dep}"
    built = {s["image"] for s in services.values() if "build" in s}
    assert built == {"paampc:latest"}
    for name in ("ray-head", "ray-worker", "api", "training"):
        assert services[name]["image"] == "paampc:latest"
        assert "paampc-data:/data" in services[name]["volumes"]  # shards are written on every node
    assert "healthcheck" in services["postgres"]
    assert services["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    # one database and one Ray cluster for the API and the training service; the API leaves
    # trainings to the training service
    api, training = services["api"]["command"], services["training"]["command"]
    assert "--no-training" in api and training[1] == "training-service"
    assert services["api"]["environment"] == services["training"]["environment"]
    assert {"PAAMPC_DATABASE_URL", "PAAMPC_RAY_ADDRESS", "PAAMPC_DATA_DIR"} <= set(services["api"]["environment"])
    for name, svc in services.items():
        assert svc.get("restart") == "unless-stopped", name
        assert "healthcheck" in svc, name


def test_no_password_is_on_a_command_line():
    services = _compose()["services"]
    assert {"api", "training", "postgres"} <= set(services)  # the loop below reads the real file
    for svc in services.values():
        assert not any(
            "POSTGRES_PASSWORD" in str(arg) or "--database-url" in str(arg) for arg in svc.get("command", [])
        )
    containers = []
    for doc in _kube_docs():
        for pod in _pod_specs(doc):
            for c in pod["containers"]:
                assert "--database-url" not in c.get("command", []), c["name"]
                containers.append(c["name"])
    # every pod spec's containers were read: the Ray head and workers, the API and the training service
    assert {"ray-head", "ray-worker", "api", "training"} <= set(containers), containers


def test_no_secret_has_a_default():
    text = (ROOT / "docker-compose.yml").read_text()
    for ref in re.findall(r"\$\{([^}]+)\}", text):
        assert ":?" in ref, f"${{{ref}}} must fail when unset, not fall back to a default"
    assert "${POSTGRES_PASSWORD" in text


def test_env_template_names_every_variable_compose_needs():
    text = (ROOT / "docker-compose.yml").read_text()
    needed = {ref.split(":?")[0] for ref in re.findall(r"\$\{([^}]+)\}", text)}
    template = (ROOT / "deploy" / "env" / "paampc.env.example").read_text()
    given = dict(line.split("=", 1) for line in template.splitlines() if line and not line.startswith("#"))
    assert needed <= set(given), needed - set(given)
    assert all(value == "" for value in given.values()), "a template must not carry a secret value"


def _kube_docs() -> list[dict]:
    docs = []
    for name in ("raycluster.yaml", "paampc.yaml"):
        docs += [d for d in yaml.safe_load_all((ROOT / "deploy" / "kuberay" / name).read_text()) if d]
    return docs


def _pod_specs(doc: dict) -> list[dict]:
    if doc["kind"] == "RayCluster":
        spec = doc["spec"]
        return [spec["headGroupSpec"]["template"]["spec"]] + [g["template"]["spec"] for g in spec["workerGroupSpecs"]]
    if doc["kind"] == "Deployment":
        return [doc["spec"]["template"]["spec"]]
    return []


def test_kuberay_manifests_are_consistent_and_run_real_commands():
    docs = _kube_docs()
    kinds = {d["kind"] for d in docs}
    assert {"RayCluster", "Deployment", "Service", "PersistentVolumeClaim"} <= kinds
    claims = {d["metadata"]["name"] for d in docs if d["kind"] == "PersistentVolumeClaim"}
    cluster = next(d for d in docs if d["kind"] == "RayCluster")["metadata"]["name"]
    images, commands, mounted = set(), [], set()
    for doc in docs:
        for pod in _pod_specs(doc):
            volumes = {v["name"]: v for v in pod.get("volumes", [])}
            for c in pod["containers"]:
                images.add(c["image"])
                for m in c.get("volumeMounts", []):
                    assert volumes[m["name"]]["persistentVolumeClaim"]["claimName"] in claims
                    assert m["mountPath"] == "/data"
                    mounted.add(c["name"])
                env = {e["name"] for e in c.get("env", [])}
                if c.get("command", [""])[0] == "paampc":
                    for ref in re.findall(r"\$\(([A-Z_]+)\)", " ".join(c["command"])):
                        assert ref in env, f"{c['name']} uses $({ref}) without defining it"
                    commands.append(c["command"])
                for e in c.get("env", []):
                    assert "value" not in e or "postgres" not in e["value"], "credentials come from a Secret"
                if c.get("command", [""])[0] == "paampc":
                    assert "PAAMPC_DATABASE_URL" in env, c["name"]
    assert len(images) == 1, images  # one image for every role
    assert mounted == {"ray-head", "ray-worker", "api", "training"}  # shards are written on every node
    assert len(commands) == 2
    for cmd in commands:
        args = build_parser().parse_args([re.sub(r"\$\([A-Z_]+\)", "secret", a) for a in cmd[1:]])
        assert args.ray_address == f"{cluster}-head-svc:6379"  # KubeRay's name for the head service
    api = next(c for c in commands if c[1] == "serve")
    assert "--auth" in api and "--no-training" in api


def test_ray_cluster_launcher_config_parses():
    cfg = yaml.safe_load((ROOT / "deploy" / "ray-cluster.yaml").read_text())
    assert cfg["provider"]["type"] == "local" and cfg["max_workers"] == len(cfg["provider"]["worker_ips"])
    assert any("--num-cpus=0" in c for c in cfg["head_start_ray_commands"])


def test_image_installs_pinned_dependencies_before_the_code_and_runs_as_a_user():
    lines = [line for line in (ROOT / "deploy" / "Dockerfile").read_text().splitlines() if line.strip()]
    steps = [line.split()[0] for line in lines if not line.startswith(("#", " "))]
    # ARG BASE may precede the one FROM (deploy/build-image.sh passes a base bootstrapped here)
    assert steps[: steps.index("FROM")] in ([], ["ARG"]) and steps.count("FROM") == 1 and steps[-1] == "CMD"
    first_code = next(i for i, line in enumerate(lines) if line.startswith("COPY workers"))
    deps = next(i for i, line in enumerate(lines) if "-r /tmp/requirements.txt" in line)
    assert deps < first_code, "dependencies are installed before the code is copied"
    installs = [line for line in lines if "pip install" in line and "--no-deps" not in line]
    assert installs and all("-c deploy/constraints.txt" in line for line in installs)
    user = next(line for line in lines if line.startswith("USER "))
    assert user.split()[1] not in ("root", "0")
    # the image and the cluster launcher install the same pins, which name every runtime dependency
    cfg = yaml.safe_load((ROOT / "deploy" / "ray-cluster.yaml").read_text())
    assert any("-c ~/paampc/deploy/constraints.txt" in c for c in cfg["setup_commands"])
    pins = {
        line.split("==")[0] for line in (ROOT / "deploy" / "constraints.txt").read_text().splitlines() if "==" in line
    }
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert dependencies and pins  # the loop below checks real lists
    for dep in dependencies:
        name = re.split(r"[\[<>=!~; ]", dep, maxsplit=1)[0].lower().replace("_", "-")
        assert name in pins, f"{name} is not pinned in deploy/constraints.txt"


def _digest(root: Path, *args: str) -> str:
    import subprocess

    done = subprocess.run(["bash", "deploy/image-digest.sh", *args], cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_image_digest_covers_what_the_image_is_built_from():
    """deploy/image-digest.sh (CI builds the image when it differs from deploy/image-tested.sha256):
    every COPY source of the Dockerfile, deploy/, compose, pyproject; sorted; stable; not the record."""
    paths = [line.split("  ", 1)[1] for line in _digest(ROOT, "--list").splitlines()]
    assert paths == sorted(paths, key=lambda p: p.encode()) and len(paths) == len(set(paths))
    assert "deploy/image-tested.sha256" not in paths
    for must in (
        "deploy/Dockerfile",
        "deploy/constraints.txt",
        "docker-compose.yml",
        "pyproject.toml",
        "tests/test_image.py",
    ):
        assert must in paths
    for line in (ROOT / "deploy" / "Dockerfile").read_text().splitlines():
        if line.startswith("COPY "):
            for src in [w for w in line.split()[1:-1] if not w.startswith("--")]:
                assert any(p == src or p.startswith(src.rstrip("/") + "/") for p in paths), src
    assert re.fullmatch(r"[0-9a-f]{64}\n", _digest(ROOT)) and _digest(ROOT) == _digest(ROOT)


def test_image_digest_is_content_only(tmp_path):
    """Outside git too: a content change or a new COPY source changes it; time stamps, the
    record and files the image is not built from do not."""
    import os
    import shutil

    (tmp_path / "deploy").mkdir()
    (tmp_path / "tests").mkdir()
    (tmp_path / "src").mkdir()
    shutil.copy(ROOT / "deploy" / "image-digest.sh", tmp_path / "deploy")
    (tmp_path / "deploy" / "Dockerfile").write_text("FROM x\nCOPY --chown=1:1 src a.txt ./app/\n")
    for name in ("docker-compose.yml", "pyproject.toml", "tests/test_image.py", "a.txt", "src/m.py", "other.py"):
        (tmp_path / name).write_text(name)
    first = _digest(tmp_path)
    os.utime(tmp_path / "src" / "m.py", (0, 0))
    (tmp_path / "deploy" / "image-tested.sha256").write_text(first)
    (tmp_path / "other.py").write_text("changed")
    assert _digest(tmp_path) == first
    (tmp_path / "src" / "m.py").write_text("changed")
    assert _digest(tmp_path) != first
    (tmp_path / "src" / "m.py").write_text("src/m.py")
    assert _digest(tmp_path) == first
    (tmp_path / "deploy" / "Dockerfile").write_text("FROM x\nCOPY --chown=1:1 src a.txt ./app/\nCOPY other.py ./\n")
    assert _digest(tmp_path) != first
