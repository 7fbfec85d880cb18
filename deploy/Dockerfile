# One image for every paampc role (Ray head, Ray worker, API/tuning/training service).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# CPU PyTorch from PyTorch's CPU wheel index (PyPI's default build is CUDA, several GB); point
# TORCH_INDEX_URL at a mirror where the cluster has no internet access.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /app
# Dependencies first, at the versions the tests ran with (deploy/constraints.txt, shared with
# deploy/ray-cluster.yaml), so that an edit of the code rebuilds only the layers below.
COPY deploy/constraints.txt ./deploy/constraints.txt
RUN pip install -c deploy/constraints.txt "torch==2.13.0" --index-url "${TORCH_INDEX_URL}"
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -c deploy/constraints.txt -r /tmp/requirements.txt
COPY README.md ./
COPY workers ./workers
COPY services ./services
COPY api ./api
COPY models ./models
RUN pip install --no-deps . \
    && useradd --create-home --uid 10001 paampc \
    && mkdir -p /data && chown paampc /data
# Shards are written by the workers themselves: every node mounts the same data volume here.
VOLUME ["/data"]
USER paampc
EXPOSE 8000 8265
CMD ["paampc", "--help"]
