"""What Ray costs per ES generation: one generation's population evaluated in-process (`Units.slice_fitness`
over the whole population, the default `evaluate`) and through ESWorkerPools of `--workers` sizes (1 and 2 by
default), on the same inputs. All are timed in turn, `--repeats` times, on a warm local Ray; medians are compared,
and the fitness must be bitwise the same in all. Scaling efficiency of n workers = t(1 worker) / (n * t(n workers)).

    python benchmarks/ray_overhead.py [--repeats 7] [--workers 1 2 4 8] [--set es.pop_size=64 ...]

On a GPU host, JAX_PLATFORMS=cpu measures CPU workers: the workers then reserve no GPU (else each would ask for
its share of the host's GPU, and one GPU would hold one worker) and run JAX on the CPU. GPU workers hold a GPU
each, so where all the pools together would need more GPUs than the host has (1, 2 and 4 workers on 4 GPUs), each
pool is started and timed alone, against in-process; `--one-at-a-time` asks for that anywhere.

Prints a table and writes benchmarks/results/ray_overhead-<device>.json. The state is the initial one moved to
section 1's ES phase (alpha = 1 - 1/K), so the fitness depends on every member's parameters.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import ray

from evoctl.config import load_config
from evoctl.learn.schedule import ES_PHASE
from evoctl.runtime.units import units_for
from evoctl.service.workers import ESWorkerPool

ROOT = Path(__file__).resolve().parents[1]
# A modest population: seconds per generation on two CPU cores, so a few ms of Ray would show.
DEFAULTS = ["es.pop_size=64", "es.chunk=32", "es.rollouts=4", "control.episode_steps=500"]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_name() -> str:
    d = jax.devices()[0]
    name = d.device_kind if d.platform != "cpu" else f"cpu-{cpu_model()}"
    return re.sub(r"[^A-Za-z0-9.]+", "-", name).strip("-")


def timed(fn, inputs):
    t = time.perf_counter()
    out = np.asarray(fn(inputs))
    return time.perf_counter() - t, out


def label(n: int) -> str:
    return f"ray, {n} worker{'s' * (n > 1)}"


def summarise(times, sizes, cfg, args, same, moved) -> dict:
    """The JSON result of the rounds timed so far (`moved`: the largest pool's byte counts, once known)."""
    pop = cfg.es.pop_size
    base = statistics.median(times["in-process"])
    rows = {name: {"median_s": statistics.median(t), "min_s": min(t), "times_s": t,
                   "vs_in_process": statistics.median(t) / base} for name, t in times.items() if t}
    one = rows[label(1)]["median_s"] if label(1) in rows else None
    for n in sizes:
        if label(n) not in rows:  # not timed yet
            continue
        row = rows[label(n)]
        row["workers"] = n
        if one is not None:
            row["scaling_efficiency"] = one / (n * row["median_s"])
    result = {
        "device": device_name(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "ray": ray.__version__,
        "config": os.path.relpath(args.config, ROOT),
        "overrides": DEFAULTS + args.overrides,
        "pop_size": pop,
        "chunk": cfg.es.chunk,
        "rollouts": cfg.es.rollouts,
        "episode_steps": cfg.control.episode_steps,
        "env_steps_per_generation": pop * cfg.es.rollouts * cfg.control.episode_steps,
        "repeats": args.repeats,
        "bitwise_equal": same,
        "jax_platform": jax.default_backend(),
        "workers": sizes,
        **({f"bytes_to_workers_{sizes[-1]}": moved["bytes_to_workers"],
            f"bytes_from_workers_{sizes[-1]}": moved["bytes_from_workers"]} if moved else {}),
        "results": rows,
    }
    return result


def write(result: dict, out_dir: str, sizes: list[int]) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"ray_overhead-{result['device']}{'-' + '-'.join(map(str, sizes)) + 'w' if sizes != [1, 2] else ''}.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "tiny.yaml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--one-at-a-time", action="store_true",
                    help="start and time each pool alone (the default where GPU workers would not all fit at once)")
    args = ap.parse_args(argv)

    cfg = load_config(args.config, DEFAULTS + args.overrides)
    units = units_for(cfg)
    ec = units.ec
    state = units.init()
    state = state.replace(section=jnp.int32(1), phase=jnp.int32(ES_PHASE), alpha=ec.schedule.alpha(1))
    inputs = units.es_inputs(state)
    pop = cfg.es.pop_size

    # Ray runs workers at nice 15 (its own services stay responsive); on a shared machine that would time the
    # neighbours, not Ray, so the workers here run at the driver's priority.
    os.environ.setdefault("RAY_worker_niceness", "0")
    sizes = sorted(set(args.workers))
    # The driver compiles first, so the workers load its stored program and compiled executable (through a cache
    # directory they inherit) instead of all tracing and compiling the same chunk at once.
    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="evoctl-ray-overhead-"))
    t = time.perf_counter()
    units.slice_fitness(inputs, 0, pop)
    print(f"in-process compile and first generation: {time.perf_counter() - t:.1f} s", flush=True)
    ray.init(num_cpus=max(sum(sizes) + 1, os.cpu_count()), include_dashboard=False)  # every pool at once
    cpu = jax.default_backend() == "cpu"
    # GPU workers hold a GPU each (no two fit on one): where the pools together need more GPUs than the cluster has,
    # the pools are timed one after another, each against in-process, instead of all at once.
    gpus = int(ray.cluster_resources().get("GPU", 0))
    alone = args.one_at_a_time or (not cpu and sum(sizes) > gpus)
    groups = [[n] for n in sizes] if alone else [sizes]
    in_process = lambda x: units.slice_fitness(x, 0, pop)
    times: dict[str, list[float]] = {"in-process": []}
    same, moved, reference = True, None, None
    try:
        for group in groups:
            pools = {n: ESWorkerPool(cfg, workers=n, num_gpus=0.0 if cpu else None) for n in group}
            try:
                started = time.perf_counter()
                for p in pools.values():
                    assert p.wait_ready(timeout_s=900) == p.target(), "workers did not start"
                print(f"{sum(group)} workers ready after {time.perf_counter() - started:.1f} s", flush=True)
                runners = {"in-process": in_process, **{label(n): p.evaluate for n, p in pools.items()}}
                for fn in runners.values():  # warm-up: compile in-process, first transfers
                    _, out = timed(fn, inputs)
                    reference = out if reference is None else reference
                for name in runners:
                    times.setdefault(name, [])
                for r in range(args.repeats):  # interleaved, so a busy machine slows all of them alike
                    for name, fn in runners.items():
                        dt, out = timed(fn, inputs)
                        times[name].append(dt)
                        same &= bool(np.array_equal(out, reference))
                    print(f"round {r + 1}/{args.repeats}: " + ", ".join(f"{n} {times[n][-1]:.3f} s" for n in runners),
                          flush=True)
                    # Written after every round: a run cut short keeps the rounds it finished.
                    write(summarise(times, sizes, cfg, args, same, None), args.out, sizes)
                if sizes[-1] in pools:
                    moved = pools[sizes[-1]].metrics()
            finally:
                for p in pools.values():
                    p.close()
    finally:
        ray.shutdown()

    result = summarise(times, sizes, cfg, args, same, moved)
    path = write(result, args.out, sizes)

    print(f"one ES generation: pop {pop} x {cfg.es.rollouts} rollouts x {cfg.control.episode_steps} steps, "
          f"chunk {cfg.es.chunk}, {result['device']}, {os.cpu_count()} CPUs, load {result['load_average'][0]:.1f}")
    print(f"{'':<18}{'median s':>10}{'min s':>10}{'vs in-process':>15}{'scaling eff.':>14}")
    for name, r in result["results"].items():
        eff = f"{r['scaling_efficiency']:>13.2f}" if "scaling_efficiency" in r else ""
        print(f"{name:<18}{r['median_s']:>10.3f}{r['min_s']:>10.3f}{r['vs_in_process']:>14.2f}x{eff}")
    print(f"fitness bitwise equal: {same}; {sizes[-1]} workers moved {moved['bytes_to_workers']} B out, "
          f"{moved['bytes_from_workers']} B back per generation")
    print(f"wrote {path}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
