# One image for every paampc role (Ray head, Ray worker, synthesis driver).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY workers ./workers
COPY services ./services
COPY api ./api
RUN pip install .
# Shards are written by the workers themselves: every node mounts the same data volume here.
VOLUME ["/data"]
ENTRYPOINT []
CMD ["paampc", "--help"]
