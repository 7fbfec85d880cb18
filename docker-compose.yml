# A Ray cluster that synthesises a cartpole dataset onto a shared volume.
#   docker compose up --scale ray-worker=4
# The synth service is the driver: it joins the head, dispatches the missing shards and exits;
# run it again to resume. (The REST service, PostgreSQL and training join in later versions.)
services:
  ray-head:
    build: {context: ., dockerfile: deploy/Dockerfile}
    image: paampc:latest
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--block"]
    shm_size: 2gb
    volumes: [paampc-data:/data]
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 5s
      retries: 24
  ray-worker:
    image: paampc:latest
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    shm_size: 2gb
    volumes: [paampc-data:/data]
    depends_on:
      ray-head: {condition: service_healthy}
  synth:
    image: paampc:latest
    command: ["paampc", "synth", "--system", "cartpole", "--samples", "10000", "--shard-size", "100",
              "--workers", "8", "--seed", "0", "--out", "/data/datasets/cartpole-10k",
              "--ray-address", "ray-head:6379", "--no-progress"]
    volumes: [paampc-data:/data]
    depends_on:
      ray-head: {condition: service_healthy}
      ray-worker: {condition: service_started}
volumes:
  paampc-data:
