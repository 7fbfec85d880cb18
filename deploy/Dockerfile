# One image for every paampc role (Ray head, Ray worker, API/tuning/training service).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# CPU PyTorch: set PIP_EXTRA_INDEX_URL to a CPU wheel index at build time
# (docker build --build-arg PIP_EXTRA_INDEX_URL=...), otherwise pip may choose a CUDA build.
ARG PIP_EXTRA_INDEX_URL
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL}
WORKDIR /app
RUN pip install "torch==2.13.0"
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
