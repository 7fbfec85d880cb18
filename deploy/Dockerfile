# One image for every paampc role (Ray head, Ray worker, API/tuning/training service).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# CPU PyTorch from PyTorch's CPU wheel index (PyPI's default build is CUDA, several GB); point
# TORCH_INDEX_URL at a mirror where the cluster has no internet access.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /app
RUN pip install "torch==2.13.0" --index-url "${TORCH_INDEX_URL}"
COPY pyproject.toml README.md ./
COPY workers ./workers
COPY services ./services
COPY api ./api
COPY models ./models
RUN pip install .
# Shards are written by the workers themselves: every node mounts the same data volume here.
VOLUME ["/data"]
EXPOSE 8000
CMD ["paampc", "--help"]
