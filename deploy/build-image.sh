#!/usr/bin/env bash
# Builds the paampc image (deploy/Dockerfile) with podman, here or anywhere:
#
#   bash deploy/build-image.sh            # -> localhost/paampc:latest
#
# The base: $BASE if set; else the official python:3.11-slim where Docker Hub answers; else (no
# registry reachable, as on the development machines) a Debian bookworm base bootstrapped here
# from deb.debian.org with debootstrap (bookworm's python3 is 3.11), imported once as
# localhost/debian:bookworm and reused. Torch: the CPU wheel $TORCH_WHEEL, else the one pip's
# find-links hold on this machine (/opt/wheels here), linked into deploy/wheels/ for the build;
# with none, PyTorch's CPU index (TORCH_INDEX_URL). Everything else comes from PyPI.
#
# Environment: IMAGE (default localhost/paampc:latest), BASE, TORCH_WHEEL, TORCH_INDEX_URL,
# PIP_CERT (a CA bundle for pip during the build; default pip's own `global.cert` setting),
# NO_CACHE=1 (rebuild every layer), ROOTFS_DIR (where debootstrap works; default under /tmp).
# Installs podman and debootstrap with apt where they are missing (as root).
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-localhost/paampc:latest}
LOCAL_BASE=localhost/debian:bookworm
DEBIAN_MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

log() { printf '[build-image] %s\n' "$*" >&2; }

need=()
command -v podman >/dev/null 2>&1 || need+=(podman)
if [ "${#need[@]}" -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    log "podman is missing: apt-get install podman (as root)"; exit 1
  fi
  log "installing ${need[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" >/dev/null 2>&1 || {
    apt-get update -q >/dev/null; DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}" >/dev/null; }
fi

bootstrap_base() {
  # a Debian bookworm root with Python 3.11, venv, CA certificates and useradd
  if podman image exists "$LOCAL_BASE"; then
    log "base $LOCAL_BASE exists (podman rmi it to bootstrap again)"; return
  fi
  if ! command -v debootstrap >/dev/null 2>&1; then
    log "installing debootstrap"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null 2>&1 || {
      apt-get update -q >/dev/null; DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap >/dev/null; }
  fi
  local rootfs
  rootfs=$(mktemp -d "${ROOTFS_DIR:-/tmp}/paampc-rootfs.XXXXXX")
  trap 'rm -rf "$rootfs"' RETURN
  log "debootstrap bookworm into $rootfs from $DEBIAN_MIRROR"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates,passwd \
    bookworm "$rootfs" "$DEBIAN_MIRROR" >"$rootfs.log" 2>&1 || { tail -20 "$rootfs.log" >&2; exit 1; }
  rm -f "$rootfs.log"
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
  tar -C "$rootfs" -c . | podman import --change 'CMD ["python3"]' - "$LOCAL_BASE" >/dev/null
  log "imported $LOCAL_BASE ($(chroot "$rootfs" python3 --version 2>&1 || true))"
}

if [ -z "${BASE:-}" ]; then
  if curl -fsS -o /dev/null --max-time 5 https://registry-1.docker.io/v2/ 2>/dev/null \
     || [ "$(curl -s -o /dev/null -w '%{http_code}' --max-time 5 https://registry-1.docker.io/v2/ 2>/dev/null)" = 401 ]; then
    BASE=docker.io/library/python:3.11-slim
  else
    log "no registry reachable: bootstrapping a Debian base"
    bootstrap_base
    BASE=$LOCAL_BASE
  fi
fi

# the CPU torch wheel of this machine, if it has one, into the build context
torch_version=$(sed -n 's/^torch==//p' deploy/constraints.txt)
rm -f deploy/wheels/*.whl
wheel=${TORCH_WHEEL:-}
if [ -z "$wheel" ]; then
  dirs="${PIP_FIND_LINKS:-} $(pip config get global.find-links 2>/dev/null || true) /opt/wheels"
  for d in $dirs; do
    d=${d#file://}
    for f in "$d"/torch-"$torch_version"+cpu-cp311-*.whl; do
      [ -f "$f" ] && { wheel=$f; break 2; }
    done
  done
fi
if [ -n "$wheel" ]; then
  log "torch from $wheel"
  ln "$wheel" deploy/wheels/ 2>/dev/null || cp "$wheel" deploy/wheels/
else
  log "no local CPU torch wheel: torch from ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"
fi

args=(--isolation chroot --network host -f deploy/Dockerfile --ignorefile deploy/Dockerfile.dockerignore
      --build-arg "BASE=$BASE" -t "$IMAGE")
[ -n "${TORCH_INDEX_URL:-}" ] && args+=(--build-arg "TORCH_INDEX_URL=$TORCH_INDEX_URL")
# the CA bundle this machine's pip trusts (a TLS-intercepting proxy's CA here), for the build only
cert=${PIP_CERT:-$(pip config get global.cert 2>/dev/null || true)}
if [ -n "$cert" ] && [ -f "$cert" ]; then
  log "pip trusts $cert during the build"
  args+=(-v "$cert:/run/paampc-build-ca.crt:ro" --build-arg PIP_CERT=/run/paampc-build-ca.crt)
fi
[ "${NO_CACHE:-0}" = 1 ] && args+=(--no-cache)
log "podman build ${args[*]} ."
start=$(date +%s)
status=0
podman build "${args[@]}" . || status=$?
rm -f deploy/wheels/*.whl
[ "$status" -eq 0 ] || { log "build failed"; exit "$status"; }
log "built $IMAGE in $(( $(date +%s) - start )) s, $(podman image inspect --format '{{.Size}}' "$IMAGE" | awk '{printf "%.2f GB", $1/1e9}')"
