# Ray cluster launcher config for on-premise A40 nodes: a CPU head and 8-GPU workers.
#   ray up cluster/a40.yaml          (from a checkout on the machine that runs `ray up`)
#   ray job submit --address http://HEAD_IP:8265 --working-dir . -- python jobs/stage1.py ...
# Every node mounts the same shared storage at /data (EgoDex, datasets), /models (MANO, the
# depth encoder, PaliGemma) and /runs (checkpoints, bundles); cluster/README.md walks the
# pipeline through. Resources below are what Ray advertises; tests/test_cluster.py checks
# that every job of cluster/README.md fits them.
cluster_name: empire-a40
provider:
  type: local
  head_ip: HEAD_IP                 # replace: the head node's address
  worker_ips: [WORKER_IP_1, WORKER_IP_2]   # replace: one entry per A40 node
auth:
  ssh_user: empire
  ssh_private_key: ~/.ssh/id_ed25519
min_workers: 2
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 30
available_node_types:
  head:
    resources: {CPU: 16, GPU: 0}   # the drivers and the dashboard; no training on the head
    node_config: {}
    min_workers: 0
    max_workers: 0
  a40:
    resources: {CPU: 64, GPU: 8, memory: 480000000000}
    node_config: {}
    min_workers: 2
    max_workers: 2
head_node_type: head
file_mounts:
  ~/empire: .                      # this checkout, synced to every node (run `ray up` from its root)
  # Ray 2.61 starts clusters with token authentication: every node, and every machine that
  # submits jobs, needs the same token. Make it once with `ray get-auth-token --generate`.
  ~/.ray/auth_token: ~/.ray/auth_token
rsync_exclude: [".venv", "runs", "**/__pycache__"]
setup_commands:
  # The same environment on every node (README, "GPU clusters"): torch's CUDA build first.
  - cd ~/empire && python3.11 -m venv .venv
  - cd ~/empire && .venv/bin/pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126
  - cd ~/empire && .venv/bin/pip install -e . && .venv/bin/pip install --no-deps depth-anything-3==0.1.1
head_start_ray_commands:
  - ~/empire/.venv/bin/ray stop
  - ~/empire/.venv/bin/ray start --head --port=6379 --dashboard-host=0.0.0.0 --num-cpus=16 --num-gpus=0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ~/empire/.venv/bin/ray stop
  - ~/empire/.venv/bin/ray start --address=$RAY_HEAD_IP:6379 --num-cpus=64 --num-gpus=8
