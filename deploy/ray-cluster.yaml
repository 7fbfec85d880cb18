# Ray cluster launcher configuration for machines you already have (on-prem or VMs):
#   ray up deploy/ray-cluster.yaml        # starts the head and the workers over SSH
#   set -a; . deploy/env/node.env; set +a   # PAAMPC_DATABASE_URL, PAAMPC_STORE, RAY_ADDRESS
#   paampc serve --host 0.0.0.0 --auth --no-training --data-dir /shared/paampc
#   paampc training-service --data-dir /shared/paampc
# Every node needs the same paampc installed, at the versions the tests ran with
# (pip install -c deploy/constraints.txt . from this repository), and the shared filesystem
# mounted at /shared/paampc. The head runs no shards (num-cpus 0): it keeps the GCS and
# the API responsive while workers are saturated by IPOPT.
cluster_name: paampc
provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12, 10.0.0.13]
auth:
  ssh_user: paampc
  ssh_private_key: ~/.ssh/id_ed25519
min_workers: 3
max_workers: 3
file_mounts:
  "~/paampc": "."  # this repository, to every node
setup_commands:
  - test -d /shared/paampc || (echo "mount the shared filesystem at /shared/paampc" >&2; exit 1)
  # the same versions on every node as in the image: Ray refuses to mix versions
  - pip install -c ~/paampc/deploy/constraints.txt ~/paampc
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --num-cpus=0 --disable-usage-stats
worker_start_ray_commands:
  - ray stop
  # one Ray CPU per physical core: IPOPT and MUMPS are single-threaded per shard
  - ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
