# paampc on a Ray cluster with PostgreSQL, from one image:
#   bash deploy/build-image.sh              # where no registry answers (else compose builds it);
#                                           # deploy/README.md#building-the-image
#   cp deploy/env/paampc.env.example .env   # then set POSTGRES_PASSWORD in it
#   docker compose up --scale ray-worker=4
#   docker compose exec api paampc token create --scope admin   # PAAMPC_DATABASE_URL is set there
# Shards are written by the Ray workers themselves: every node mounts the same data volume.
# No secret has a default: compose refuses to start without POSTGRES_PASSWORD. The database URL
# reaches paampc by environment (PAAMPC_DATABASE_URL), never on a command line.
x-paampc: &paampc
  build: {context: ., dockerfile: deploy/Dockerfile}
  image: paampc:latest
  shm_size: 2gb
  volumes: [paampc-data:/data]
  restart: unless-stopped

x-paampc-env: &paampc-env
  PAAMPC_DATABASE_URL: postgresql+psycopg://paampc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/paampc
  PAAMPC_DATA_DIR: /data
  PAAMPC_RAY_ADDRESS: ray-head:6379

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: paampc
      POSTGRES_DB: paampc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes: [postgres-data:/var/lib/postgresql/data]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "paampc", "-d", "paampc"]
      interval: 5s
      retries: 24

  ray-head:
    <<: *paampc
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--dashboard-host=0.0.0.0", "--block"]
    ports: ["8265:8265"]  # Ray's dashboard: tasks are named "synthesize_shard <job>/<shard>"
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 5s
      retries: 24

  ray-worker:
    <<: *paampc
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    depends_on:
      ray-head: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "ray", "status", "--address=ray-head:6379"]
      interval: 10s
      retries: 12

  # REST API, dashboard, tuning (ask/tell) and the synthesis scheduler; trainings are left to
  # the training service below
  api:
    <<: *paampc
    command: ["paampc", "serve", "--host", "0.0.0.0", "--port", "8000", "--auth", "--no-training",
              "--store", "/data/datasets"]
    environment: *paampc-env
    ports: ["8000:8000"]
    depends_on:
      postgres: {condition: service_healthy}
      ray-head: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health/ready')"]
      interval: 5s
      retries: 24

  # consumes queued trainings from the same database and runs them as Ray tasks (one per deployment)
  training:
    <<: *paampc
    command: ["paampc", "training-service"]
    environment: *paampc-env
    healthcheck:  # the process is alive and its database answers
      test: ["CMD", "python", "-c", "import os, sqlalchemy; sqlalchemy.create_engine(os.environ['PAAMPC_DATABASE_URL']).connect().close()"]
      interval: 30s
      retries: 3
    depends_on:
      postgres: {condition: service_healthy}
      ray-head: {condition: service_healthy}
      api: {condition: service_healthy}

volumes:
  paampc-data:
  postgres-data:
