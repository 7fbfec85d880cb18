# One image for every paampc role (Ray head, Ray worker, API/tuning/training service).
# BASE: any Debian-like image with Python 3.11 as python3 (the official one by default;
# deploy/build-image.sh bootstraps a Debian bookworm base where no registry is reachable).
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
# CPU PyTorch from PyTorch's CPU wheel index (PyPI's default build is CUDA, several GB); point
# TORCH_INDEX_URL at a mirror where the cluster has no internet access, or put the CPU wheel in
# deploy/wheels/ (build-image.sh does, from this machine's own wheel directory).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# PIP_CERT: a CA bundle for pip where a proxy re-signs TLS (build-image.sh mounts the host's
# for the build only; nothing of it stays in the image)
ARG PIP_CERT
WORKDIR /app
# one environment whatever the base: python, pip, paampc and ray on PATH from /opt/venv
RUN python3 -m venv /opt/venv
# Dependencies first, at the versions the tests ran with (deploy/constraints.txt, shared with
# deploy/ray-cluster.yaml), so that an edit of the code rebuilds only the layers below.
COPY deploy/constraints.txt ./deploy/constraints.txt
RUN --mount=type=bind,source=deploy/wheels,target=/tmp/wheels \
    if ls /tmp/wheels/torch-*.whl >/dev/null 2>&1; then \
        pip install -c deploy/constraints.txt /tmp/wheels/torch-*.whl; \
    else \
        pip install -c deploy/constraints.txt "torch==2.13.0" --index-url "${TORCH_INDEX_URL}"; \
    fi \
    && python -c "import torch; assert not torch.version.cuda, 'a CUDA build of torch'; print('torch', torch.__version__)"
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -c deploy/constraints.txt -r /tmp/requirements.txt
COPY README.md ./
COPY workers ./workers
COPY services ./services
COPY api ./api
COPY models ./models
# the shipped models where an installed paampc looks for them (<prefix>/share/paampc/models)
RUN pip install --no-deps . \
    && mkdir -p /opt/venv/share/paampc/models && cp -r models/. /opt/venv/share/paampc/models/ \
    && rm -rf build *.egg-info \
    && useradd --create-home --uid 10001 paampc \
    && mkdir -p /data && chown paampc /data
# Shards are written by the workers themselves: every node mounts the same data volume here.
VOLUME ["/data"]
USER paampc
EXPOSE 8000 8265
CMD ["paampc", "--help"]
