#!/usr/bin/env bash
# The one-GPU measurements benchmarks/results/NOTES.md still lacks, in two parts that each end inside 10 minutes
# (560 s budgets, each step under its own timeout so a slow one leaves the next its time):
#   bash benchmarks/gpu_session.sh A OUT   # the paper run, cold then warm cache; CPU ES workers 1/2/4/8
#   bash benchmarks/gpu_session.sh B OUT   # throughput.py at the paper's sizes; Ray with one GPU worker
# Run from the repository root with evoctl importable (installed, or PYTHONPATH=$PWD). Files go to OUT.
set -o pipefail
part=${1:?A or B}
out=${2:?output folder}
mkdir -p "$out"
t0=$(date +%s)
left() { echo $(( 560 - ($(date +%s) - t0) )); }
nvidia-smi -L 2>/dev/null
case "$part" in
A)
  timeout 330 python3 benchmarks/paper_run.py --log-compiles --out "$out" 2>&1 | tee "$out/paper_run.out"
  echo "paper run done after $(( $(date +%s) - t0 )) s"
  # CPU workers on the GPU host: JAX on the CPU, so the workers reserve no GPU (see ray_overhead.py).
  JAX_PLATFORMS=cpu timeout "$(left)" python3 benchmarks/ray_overhead.py --config configs/reacher1d-laptop.yaml \
    --workers 1 2 4 8 --repeats 2 --set es.chunk=8 --out "$out" 2>&1 | tee "$out/ray_cpu.out"
  ;;
B)
  timeout 320 python3 benchmarks/throughput.py --preset paper --skip-ray --out "$out" 2>&1 | tee "$out/throughput.out"
  echo "throughput done after $(( $(date +%s) - t0 )) s"
  timeout "$(left)" python3 benchmarks/ray_overhead.py --config configs/reacher1d.yaml --workers 1 --repeats 3 \
    --set control.episode_steps=1000 --set es.pop_size=512 --set es.chunk=512 --set es.rollouts=16 \
    --out "$out" 2>&1 | tee "$out/ray_gpu.out"
  ;;
*) echo "part: A or B, got $part" >&2; exit 2 ;;
esac
echo "part $part done after $(( $(date +%s) - t0 )) s"
