# evoctl on machines you already have (Ray's "local" provider: a fixed list of hosts reachable over SSH).
#
#   ray up deploy/cluster-local.yaml               # from the repository root
#   ray attach deploy/cluster-local.yaml           # a shell on the head; or `ray dashboard` + `ray job submit`
#   ray exec deploy/cluster-local.yaml 'evoctl train ~/evoctl/configs/reacher1d.yaml --run-dir ~/runs/r1' --tmux
#   ray down deploy/cluster-local.yaml
#
# Each host needs Python 3.11 and SSH access for `auth.ssh_user`. Nodes with GPUs need the CUDA plugin of JAX
# (pip install "jax[cuda12]==0.10.2" in the venv) and get one ES worker per GPU; CPU nodes one per core.
cluster_name: evoctl-local

# Ray's token authentication on every node (see deploy/cluster.yaml and deploy/README.md).
auth_mode: token

provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips:
    - 10.0.0.11
    - 10.0.0.12

auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519

min_workers: 2  # = len(worker_ips): every listed host joins
max_workers: 2

file_mounts:
  ~/evoctl: .

rsync_exclude:
  - "**/.git"
  - "**/runs"
  - "**/__pycache__"

setup_commands:
  - test -d ~/evoctl-venv || python3.11 -m venv ~/evoctl-venv
  - ~/evoctl-venv/bin/pip install -c ~/evoctl/constraints.txt -e ~/evoctl  # the versions CI tests
  - grep -q evoctl-venv ~/.bashrc || echo 'export PATH=$HOME/evoctl-venv/bin:$PATH' >> ~/.bashrc

# The dashboard stays on the head's loopback (`ray dashboard deploy/cluster-local.yaml` tunnels to it).
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
