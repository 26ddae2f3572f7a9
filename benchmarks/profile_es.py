"""Where an ES generation's time goes: the generation's rollout timed in variants that each remove one cost,
and a device trace of it summarised by kernel.

    python benchmarks/profile_es.py [--set es.pop_size=64 ...] [--trace] [--out benchmarks/results]

Variants (same episodes, same shapes as one generation of the config: pop_size x rollouts episodes):
  es               the generation as evoctl runs it (EvoControl._evaluate_chunk, one chunk = the population)
  pre_unravelled   each member's flat vector turned into layer matrices once per generation, before the episode
                   vmap (evoctl does it once per episode since this profile; before, at every low-level step)
  shared_weights   every member given the centre's weights (a plain, unbatched matmul per step)
  no_network       the same bi-level episodes with the PD law alone (the floor for this rollout structure)
  precision_*      `es` under jax.default_matmul_precision (how much the network's matmul precision costs)
Writes OUT/profile_es-<device>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.config import load_config
from evoctl.control.bilevel import BetaParams
from evoctl.learn import pgpe
from evoctl.learn.evocontrol import EvoControl

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import device_name, timed, write_result  # noqa: E402


def fitness_fn(ec: EvoControl, bl, members_of):
    """jit(center, std, gen_key, rho_params, alpha) -> fitness, with `members_of(center, std, gen_key)` giving
    what each member's BetaParams.flat holds (and its vmap axis)."""
    policy = ec.ppo.policy(deterministic=True)

    def member_fitness(params, keys, rho_params, alpha):
        beta = BetaParams(params, alpha)
        return jnp.mean(jax.vmap(lambda k: bl.episode_return(k, policy, rho_params, beta))(keys))

    def run(center, std, gen_key, rho_params, alpha):
        params, axis = members_of(center, std, gen_key)
        # The same episodes for every member, as in `es`, but batched explicitly: with unbatched parameters and
        # keys vmap would compute one member and broadcast it.
        keys = jnp.broadcast_to(ec.episode_keys(gen_key), (ec.cfg.es.pop_size, ec.cfg.es.rollouts, 2))
        return jax.vmap(member_fitness, in_axes=(axis, 0, None, None))(params, keys, rho_params, alpha)

    return jax.jit(run)


def summarise_trace(trace_dir: Path, top: int = 25) -> dict:
    """Device kernels by total time from the perfetto JSON jax.profiler writes."""
    files = sorted(trace_dir.rglob("*.trace.json.gz"))
    if not files:
        return {"error": "no perfetto trace written"}
    events = json.loads(gzip.decompress(files[-1].read_bytes()))["traceEvents"]
    pids = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    total, count = defaultdict(float), defaultdict(int)
    for e in events:
        if e.get("ph") == "X" and "GPU" in pids.get(e.get("pid"), "") and "dur" in e:
            total[e["name"]] += e["dur"]
            count[e["name"]] += 1
    busy = sum(total.values())
    rows = sorted(total, key=total.get, reverse=True)[:top]
    return {"device_busy_us": busy, "kernels": len(total), "launches": sum(count.values()),
            "top": [{"name": n[:120], "us": total[n], "launches": count[n], "share": total[n] / busy} for n in rows]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--trace", action="store_true", help="also record and summarise a device trace of `es`")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    cfg = load_config("configs/reacher1d.yaml", args.overrides)
    ec = EvoControl.from_config(cfg)
    e = cfg.es
    state = ec.init()
    state = ec._to_es_jit(state.replace(section=jnp.int32(1), alpha=ec.alpha_for_section(1)))
    x = ec.es_inputs(state)
    idx = np.arange(e.pop_size, dtype=np.int32)
    args5 = (x["center"], x["std"], x["gen_key"], x["rho_params"], x["alpha"])
    bl, beta = ec.bilevel, ec.bilevel.beta
    members = lambda c, s, k: pgpe.member_params(c, s, k, idx, e.pop_size)

    variants = {
        "es": lambda *a: ec._evaluate_chunk(a[0], a[1], a[2], idx, a[3], a[4]),
        "pre_unravelled": fitness_fn(ec, bl, lambda c, s, k: (jax.vmap(beta.unravel)(members(c, s, k)), 0)),
        "shared_weights": fitness_fn(ec, bl, lambda c, s, k: (c, None)),
        "no_network": fitness_fn(ec, dataclasses.replace(bl, beta=None), lambda c, s, k: (jnp.zeros((0,)), None)),
    }
    steps = e.pop_size * e.rollouts * bl.episode_steps
    result = {"device": device_name(), "jax": jax.__version__, "pop_size": e.pop_size, "rollouts": e.rollouts,
              "episode_steps": bl.episode_steps, "variants": {}}
    print(f"device {result['device']}: one generation = {e.pop_size} x {e.rollouts} episodes x {bl.episode_steps} steps")
    reference = np.asarray(variants["es"](*args5))
    for name, fn in variants.items():
        first, best = timed(fn, *args5)
        same = bool(np.allclose(np.asarray(fn(*args5)), reference, rtol=1e-4, atol=1e-4)) if name != "shared_weights" else None
        result["variants"][name] = {"seconds": best, "steps_per_s": steps / best, "compile_s": first - best,
                                    "matches_es": same}
        print(f"  {name:<16} {best:8.3f} s  {steps / best:14,.0f} steps/s  (compile {first - best:.1f} s)")
    for precision in ("bfloat16", "tensorfloat32", "float32"):
        with jax.default_matmul_precision(precision):
            fn = jax.jit(lambda *a: ec._evaluate_chunk.__wrapped__(a[0], a[1], a[2], idx, a[3], a[4]))
            first, best = timed(fn, *args5)
            diff = float(np.max(np.abs(np.asarray(fn(*args5)) - reference)))
        result["variants"][f"precision_{precision}"] = {"seconds": best, "steps_per_s": steps / best,
                                                      "max_abs_fitness_diff": diff}
        print(f"  precision {precision:<14} {best:8.3f} s  max |fitness - es| {diff:.2e}")
    if args.trace:
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                jax.block_until_ready(variants["es"](*args5))
            result["trace"] = summarise_trace(Path(d))
        t = result["trace"]
        if "top" in t:
            print(f"  trace: {t['launches']} launches of {t['kernels']} kernels, {t['device_busy_us'] / 1e6:.3f} s busy")
            for row in t["top"][:12]:
                print(f"    {row['share']:6.1%} {row['launches']:7d}x  {row['name']}")
    write_result(args.out, "profile_es", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
