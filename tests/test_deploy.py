"""The compose file, checked without a Docker engine: every paampc command parses with the real
CLI, images and volumes are consistent, and no secret has a default."""

from __future__ import annotations

import re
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
        assert args.command in ("serve", "synth", "train", "token", "robot-sim")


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
    for name in ("ray-head", "ray-worker", "api"):
        assert services[name]["image"] == "paampc:latest"
        assert "paampc-data:/data" in services[name]["volumes"]  # shards are written on every node
    assert "healthcheck" in services["postgres"]
    assert services["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"


def test_no_secret_has_a_default():
    text = (ROOT / "docker-compose.yml").read_text()
    for ref in re.findall(r"\$\{([^}]+)\}", text):
        assert ":?" in ref, f"${{{ref}}} must fail when unset, not fall back to a default"
    assert "${POSTGRES_PASSWORD" in text
