#!/usr/bin/env python3
"""Starts the built image without a container runtime and checks that it serves.

    sudo python3 deploy/smoke-image.py [IMAGE]      # default localhost/paampc:latest

Where `podman run` cannot start a container (setrlimit refused, as on the development machines),
this does what the runtime would: ``podman image mount`` the image (read-only), and in a private
mount namespace give it /proc, /dev, a 2 GB /dev/shm (compose's shm_size), /sys, a tmpfs /tmp and
home (the container's writable layer), the host's /etc/hosts and /etc/resolv.conf, and a host
directory as the /data volume; then chroot into it with the host's network, as the image's user,
with the image's environment and working directory and compose's PAAMPC_DATA_DIR=/data, and runs
``paampc serve`` on a free port of 127.0.0.1. It checks GET /api/v1/health/ready, that
GET /api/v1/models lists the shipped models (every model the image holds under
share/paampc/models, at least the EXPECT_MODELS), a 20-sample cartpole job to ``succeeded``
with its dataset written on the volume by the image's user, ``paampc --help``; then SIGTERM (what
``docker stop`` sends) stops it within 30 s (status 0, or 15 from Ray's driver handler), its
"stopped" logged, and leaves no process behind.

Needs root and podman; only the Python standard library. Prints one JSON line of what it measured
(the last line of stdout); exits non-zero on the first failed check."""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

EXPECT_MODELS = ("shipped-cartpole", "shipped-wheelbot")


def log(msg: str) -> None:
    print(f"[smoke] {msg}", file=sys.stderr, flush=True)


def podman(*args: str) -> str:
    return subprocess.run(["podman", *args], check=True, capture_output=True, text=True).stdout.strip()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(method: str, url: str, body: dict | None = None, timeout: float = 10) -> tuple[int, dict | str]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            status, text = resp.status, resp.read().decode()
    except urllib.error.HTTPError as exc:
        status, text = exc.code, exc.read().decode()
    try:
        return status, json.loads(text)
    except ValueError:
        return status, text


def image_user(root: Path, user: str) -> tuple[int, int, str]:
    """uid, gid and home of the image's USER, from the image's own /etc/passwd."""
    name, _, group = user.partition(":")
    for line in (root / "etc/passwd").read_text().splitlines():
        fields = line.split(":")
        if name in (fields[0], fields[2]):
            return int(fields[2]), int(group or fields[3]), fields[5]
    raise SystemExit(f"the image's user {user!r} is not in its /etc/passwd")


def processes_in(root: Path) -> list[int]:
    """Processes whose root directory is the mounted image (what is left of the 'container')."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.readlink(entry / "root") == str(root):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def chroot_command(root: Path, uid: int, gid: int, env: dict[str, str], workdir: str, argv: list[str], volume: Path):
    """The argv that runs ``argv`` in the image as uid:gid, in a mount namespace of its own."""
    mounts = [
        f"mount -t proc proc {root}/proc",
        f"mount --rbind /dev {root}/dev",
        f"mount -t tmpfs -o size=2g,mode=1777 shm {root}/dev/shm",
        f"mount --rbind -o ro /sys {root}/sys",
        f"mount -t tmpfs -o mode=1777 tmp {root}/tmp",
        f"mount -t tmpfs -o mode=0755,uid={uid},gid={gid} home {root}{env['HOME']}",
        f"mount --bind {volume} {root}/data",
    ]
    for name in ("hosts", "resolv.conf"):
        if (root / "etc" / name).is_file() and Path("/etc", name).is_file():
            mounts.append(f"mount --bind -o ro /etc/{name} {root}/etc/{name}")
    inner = [
        "chroot",
        f"--userspec={uid}:{gid}",
        "--groups=",
        str(root),
        "/usr/bin/env",
        "-i",
        f"--chdir={workdir}",
        *(f"{k}={v}" for k, v in env.items()),
        *argv,
    ]
    script = " && ".join([*mounts, "exec " + shlex.join(inner)])
    return ["unshare", "--mount", "--propagation", "private", "--", "sh", "-ec", script]


def main() -> int:
    image = sys.argv[1] if len(sys.argv) > 1 else "localhost/paampc:latest"
    if os.geteuid() != 0:
        raise SystemExit("the smoke test needs root (podman image mount, chroot, mounts)")
    config = json.loads(podman("image", "inspect", image))[0]["Config"]
    root = Path(podman("image", "mount", image))
    work = Path(tempfile.mkdtemp(prefix="paampc-smoke-"))
    result: dict = {"image": image, "size_bytes": int(podman("image", "inspect", "--format", "{{.Size}}", image))}
    proc = None
    try:
        user = config.get("User") or "root"
        uid, gid, home = image_user(root, user)
        assert uid != 0, "the image runs as root"
        volumes = set(config.get("Volumes") or {})
        assert "/data" in volumes, f"/data is not a volume of the image: {volumes}"
        env = dict(e.split("=", 1) for e in config.get("Env", []))
        env.update(HOME=home, PAAMPC_DATA_DIR="/data")  # as docker-compose.yml sets it
        workdir = config.get("WorkingDir") or "/"
        volume = work / "data"
        volume.mkdir()
        os.chown(volume, uid, gid)  # a fresh named volume takes the owner of the image's /data
        # the models an installed paampc finds: <prefix>/share/paampc/models
        shipped_dir = root / env.get("VIRTUAL_ENV", "/usr/local").lstrip("/") / "share/paampc/models"
        held = sorted(f"shipped-{d.name}" for d in shipped_dir.glob("*") if (d / "model.json").is_file())
        result["models_in_image"] = held

        def run(argv: list[str], **kw) -> subprocess.CompletedProcess:
            return subprocess.run(chroot_command(root, uid, gid, env, workdir, argv, volume), **kw)

        helped = run(["paampc", "--help"], capture_output=True, text=True, timeout=120)
        assert helped.returncode == 0, helped.stderr
        commands = ("serve", "training-service", "synth", "train", "token", "robot-sim")
        assert all(c in helped.stdout for c in commands), helped.stdout
        result["help"] = "ok"

        port = free_port()
        base = f"http://127.0.0.1:{port}"
        serve_log = open(work / "serve.log", "w+")  # noqa: SIM115
        argv = ["paampc", "serve", "--host", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
        log(f"{image} mounted at {root}; starting {' '.join(argv)} as {user} ({uid}:{gid})")
        started = time.monotonic()
        proc = subprocess.Popen(
            chroot_command(root, uid, gid, env, workdir, argv, volume), stdout=serve_log, stderr=subprocess.STDOUT
        )

        def serve_output() -> str:
            serve_log.flush()
            return (work / "serve.log").read_text()[-4000:]

        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None, f"serve exited with {proc.returncode}:\n{serve_output()}"
            try:
                status, body = http("GET", f"{base}/api/v1/health/ready")
                if status == 200:
                    break
            except OSError:
                status, body = None, None
            assert time.monotonic() < deadline, f"not ready in 240 s ({status} {body}):\n{serve_output()}"
            time.sleep(0.5)
        result["ready_s"] = round(time.monotonic() - started, 1)
        log(f"ready in {result['ready_s']} s: {body}")

        status, models = http("GET", f"{base}/api/v1/models")
        assert status == 200, models
        listed = sorted(m["id"] for m in models["items"] if m["shipped"])
        assert set(EXPECT_MODELS) <= set(listed) and set(held) <= set(listed), (listed, held)
        result["models"] = listed

        started = time.monotonic()
        status, job = http("POST", f"{base}/api/v1/jobs", {"system": "cartpole", "samples": 20, "seed": 0})
        assert status in (200, 201, 202), (status, job)
        deadline = time.monotonic() + 300
        while job["state"] not in ("succeeded", "failed", "cancelled"):
            assert proc.poll() is None, f"serve exited with {proc.returncode}:\n{serve_output()}"
            assert time.monotonic() < deadline, f"job {job['id']} still {job['state']} after 300 s"
            time.sleep(0.5)
            job = http("GET", f"{base}/api/v1/jobs/{job['id']}")[1]
        assert job["state"] == "succeeded", (job, serve_output())
        assert job["progress"]["samples_done"] == 20, job["progress"]
        result["job_s"] = round(time.monotonic() - started, 1)
        written = [p for p in volume.rglob("*.parquet")]
        assert written, f"no Parquet file on the volume: {sorted(volume.rglob('*'))}"
        assert all(p.stat().st_uid == uid for p in written), "the dataset is not written by the image's user"
        result["job"] = {"id": job["id"], "state": job["state"], "samples": 20, "parquet_files": len(written)}
        log(f"job {job['id']} succeeded in {result['job_s']} s, {len(written)} Parquet files on the volume")

        stop = time.monotonic()
        proc.send_signal(signal.SIGTERM)  # what `docker stop` sends first
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"serve did not stop within 30 s of SIGTERM:\n{serve_output()}") from exc
        # 15: uvicorn shuts down gracefully, then hands SIGTERM on to the handler before its own,
        # which is Ray's (ray.init's driver handler calls sys.exit(signum)); the service's own
        # clean-up has run by then ("stopped" below)
        assert code in (0, 15), f"serve exited with {code} on SIGTERM:\n{serve_output()}"
        result["exit_status"] = code
        for _ in range(20):  # Ray's own processes go down with the driver
            if not processes_in(root):
                break
            time.sleep(0.5)
        left = processes_in(root)
        assert not left, f"processes left in the image after the stop: {left}"
        assert "stopped" in serve_output(), serve_output()
        result["stop_s"] = round(time.monotonic() - stop, 1)
        log(f"stopped with status {code} in {result['stop_s']} s, nothing left running")
        proc = None
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in processes_in(root):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        subprocess.run(["podman", "image", "umount", image], capture_output=True)
        if os.environ.get("SMOKE_KEEP"):
            log(f"kept {work}")
        else:
            subprocess.run(["rm", "-rf", str(work)])
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
