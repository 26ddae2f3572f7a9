# An AWS cluster for evoctl: a CPU head (the driver: the state machine, checkpoints, metrics) and a GPU worker
# group (one ES worker per GPU; the PPO learner shares a GPU with one of them: the phases never overlap).
#
#   ray up deploy/cluster.yaml                     # from the repository root: file_mounts copies it to ~/evoctl
#   ray dashboard deploy/cluster.yaml              # forwards the head's 127.0.0.1:8265 to this machine
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- evoctl train configs/reacher1d.yaml \
#       --run-dir /home/ray/runs/reacher1d-s0
#   ray down deploy/cluster.yaml
#
# Every node mounts a shared NFS filesystem (Amazon EFS: replace EFS_DNS_NAME below with your file system's DNS
# name, e.g. fs-0123456789abcdef0.efs.us-west-2.amazonaws.com; its mount targets' security group must allow NFS,
# port 2049, from the nodes) at /mnt/evoctl-cache, and every container runs with
# JAX_COMPILATION_CACHE_DIR=/mnt/evoctl-cache/jax: all nodes load the executables (and XLA's autotuning results)
# the first compile stored there, which multi-host GPU runs need for the same bits (deploy/README.md, "GPU runs
# and determinism").
#
# See deploy/README.md. Versions match pyproject.toml: Ray 2.61.0, Python 3.11, JAX 0.10.2.
cluster_name: evoctl

# Ray's token authentication on every node: `ray up` ships this machine's token (RAY_AUTH_TOKEN, else
# RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token, created there if none) to the head, which passes it to the workers,
# and starts every node with RAY_AUTH_MODE=token. `ray job submit` here uses the same token.
auth_mode: token

max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every node runs in Ray's image of this Ray and Python; the project is installed on top (setup_commands).
docker:
  head_image: rayproject/ray:2.61.0-py311
  worker_image: rayproject/ray:2.61.0-py311-gpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - -v /mnt/evoctl-cache:/mnt/evoctl-cache
    - -e JAX_COMPILATION_CACHE_DIR=/mnt/evoctl-cache/jax

available_node_types:
  head:
    resources: {}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: latest_dlami
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  gpu_workers:
    # Scale by changing these two and running `ray up deploy/cluster.yaml` again; with `service.workers: auto`
    # the run picks up joining nodes from the next generation, and `--workers N` beyond the GPUs at hand makes
    # the autoscaler launch nodes for the pending workers.
    min_workers: 2
    max_workers: 8
    resources: {}  # GPUs are detected (1 per g5.2xlarge)
    node_config:
      InstanceType: g5.2xlarge
      ImageId: latest_dlami
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}

head_node_type: head

file_mounts:
  /home/ray/evoctl: .

rsync_exclude:
  - "**/.git"
  - "**/runs"
  - "**/__pycache__"

# On each host, before its container starts: the shared cache filesystem (NFS 4.1, as EFS documents).
initialization_commands:
  - command -v mount.nfs4 || (sudo apt-get update && sudo apt-get install -y nfs-common)
  - sudo mkdir -p /mnt/evoctl-cache
  - mountpoint -q /mnt/evoctl-cache || sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2 EFS_DNS_NAME:/ /mnt/evoctl-cache
  - sudo mkdir -p /mnt/evoctl-cache/jax && sudo chmod 1777 /mnt/evoctl-cache/jax

setup_commands:
  - pip install -c /home/ray/evoctl/constraints.txt -e /home/ray/evoctl  # the versions CI tests

worker_setup_commands:
  # JAX's CUDA plugin for the same JAX release (match it to the image's CUDA).
  - pip install "jax[cuda12]==0.10.2"

# The dashboard (and the job server behind it) stays on the head's loopback: reach it through
# `ray dashboard deploy/cluster.yaml` (an SSH tunnel), never an open port.
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
