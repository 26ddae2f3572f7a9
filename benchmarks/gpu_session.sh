#!/usr/bin/env bash
# The GPU measurements benchmarks/results/NOTES.md still lacks, in parts that each end inside 10 minutes (560 s
# budgets; each step under its own timeout, so a slow one leaves the next its time):
#   bash benchmarks/gpu_session.sh A OUT   # the paper run: cold, warm, cold again; are they the same bits?;
#                                          # CPU ES workers 1/2/4/8 on the GPU host
#   bash benchmarks/gpu_session.sh B OUT   # what deterministic GPU ops cost; throughput.py at the paper's sizes;
#                                          # Ray with one GPU worker against in-process
#   bash benchmarks/gpu_session.sh M OUT   # several GPUs of one host (issue 9): generation time with 1, 2, 4 GPU
#                                          # workers; the paper run on every GPU against one GPU, bit for bit
# Run from the repository root with evoctl importable (installed, or PYTHONPATH=$PWD). Files go to OUT (at most
# 8 per part), run directories to /tmp/evoctl-runs.
set -o pipefail
part=${1:?A, B or M}
out=${2:?output folder}
runs=/tmp/evoctl-runs
mkdir -p "$out" "$runs"
t0=$(date +%s)
budget=${BUDGET_S:-560}  # a shorter part, where less device time is left
left() { echo $(( budget - ($(date +%s) - t0) )); }
nvidia-smi -L 2>/dev/null
# The paper's generation, for Ray: 512 x 16 rollouts x 1000 steps (ray_overhead.py's defaults are CPU-sized).
paper_es=(--config configs/reacher1d.yaml --set control.episode_steps=1000 --set es.pop_size=512 --set es.rollouts=16)
case "$part" in
A)
  # Cold, warm (the cold run's executables, from the cache), and cold again (compiled, and autotuned, anew).
  timeout 330 python3 benchmarks/paper_run.py --runs cold warm cold --log-compiles --keep-runs "$runs" --out "$out" \
    2>&1 | tee "$out/paper_run.out"
  echo "paper runs done after $(( $(date +%s) - t0 )) s"
  # The same bits on a GPU? Same executables (cold vs warm), and separately compiled ones (cold vs cold).
  for other in run-1-warm run-2-cold; do
    python3 benchmarks/same_params.py "$runs/run-0-cold" "$runs/$other" 2>&1 | tee -a "$out/same_params.out"
  done
  # CPU workers on the GPU host: JAX on the CPU, so the workers reserve no GPU (see ray_overhead.py).
  JAX_PLATFORMS=cpu timeout "$(left)" python3 benchmarks/ray_overhead.py --config configs/reacher1d-laptop.yaml \
    --workers 1 2 4 8 --repeats 2 --set es.chunk=8 --out "$out" 2>&1 | tee "$out/ray_cpu.out"
  ;;
B)
  # The ES generation with XLA's defaults (evoctl's: nondeterministic GPU ops allowed), with them excluded, and
  # fully deterministic (which also turns autotuning off).
  for tagged in default: exclude:--xla_gpu_exclude_nondeterministic_ops=true strict:--xla_gpu_deterministic_ops=true; do
    XLA_FLAGS=${tagged#*:} timeout 90 python3 benchmarks/profile_es.py --variants es --tag "ops-${tagged%%:*}" \
      --out "$out" 2>&1 | tee -a "$out/profile_es-determinism.out"
  done
  echo "determinism cost done after $(( $(date +%s) - t0 )) s"
  timeout 250 python3 benchmarks/throughput.py --preset paper --skip-ray --out "$out" 2>&1 | tee "$out/throughput.out"
  echo "throughput done after $(( $(date +%s) - t0 )) s"
  timeout "$(left)" python3 benchmarks/ray_overhead.py "${paper_es[@]}" --set es.chunk=512 --workers 1 --repeats 3 \
    --out "$out" 2>&1 | tee "$out/ray_gpu.out"
  ;;
M)
  gpus=$(nvidia-smi -L | wc -l)
  sizes=$(for n in 1 2 4 8; do [ "$n" -le "$gpus" ] && echo $n; done)
  # Chunks of 128 members, so 4 workers each get one (the one-GPU default, 512, is one chunk a generation).
  timeout 300 python3 benchmarks/ray_overhead.py "${paper_es[@]}" --set es.chunk=128 --workers $sizes --repeats 3 \
    --out "$out" 2>&1 | tee "$out/ray_multi_gpu.out"
  echo "generation times done after $(( $(date +%s) - t0 )) s"
  for w in 1 "$gpus"; do
    timeout 150 python3 -m evoctl train configs/reacher1d.yaml --set es.chunk=128 --workers "$w" \
      --run-dir "$runs/ray-$w" 2>&1 | tail -3 | tee -a "$out/train_multi_gpu.out"
  done
  python3 benchmarks/same_params.py "$runs/ray-1" "$runs/ray-$gpus" 2>&1 | tee "$out/same_params-multi-gpu.out"
  ;;
*) echo "part: A, B or M, got $part" >&2; exit 2 ;;
esac
echo "part $part done after $(( $(date +%s) - t0 )) s"
