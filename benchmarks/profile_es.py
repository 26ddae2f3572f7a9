"""Where an ES generation's time goes: the generation's rollout timed in variants that each remove one cost,
and a device trace of it summarised by kernel.

    python benchmarks/profile_es.py [--set es.pop_size=64 ...] [--variants es,no_network] [--precision]
                                    [--trace] [--tag NAME] [--out benchmarks/results]

Variants (same episodes, same shapes as one generation of the config: pop_size x rollouts episodes):
  es               the generation as evoctl runs it (Units.evaluate_chunk, one chunk = the population)
  held_state       the physics state held (copied) every step past the episode's end, as evoctl did before
  solver_loop      the asset's solver at MuJoCo's default of 100 iterations (a while loop), as evoctl had before
  sparse_jacobian  the asset with jacobian="sparse": MJX factors the mass matrix with plain array ops instead of
                   a batched Cholesky (cuSOLVER on a GPU) and two triangular solves per step
  cg_solver        the asset with solver="CG": no Cholesky of the constraint Hessian (Newton's) per step; not
                   MuJoCo's default solver, so not bitwise (the fitness difference is reported)
  unroll_2/4       the low-level loop unrolled 2 / 4 steps per compiled iteration
  pre_unravelled   each member's flat vector turned into layer matrices once per generation, before the episode
                   vmap (evoctl does it once per episode)
  shared_weights   every member given the centre's weights (a plain, unbatched matmul per step)
  no_network       the same bi-level episodes with the PD law alone (the floor for this rollout structure)
  physics_only     env.step with zero torque, vmapped over the generation's episodes (throughput.py's ceiling at
                   this batch)
  ppo              not a generation: one PPO update at the config's sizes (Units.ppo_update), for comparing
                   XLA flags on both units in one process (its seconds are per update)
  loop             not a variant: one section (its PPO updates, then its generations) run by the training loop
                   (`Run.train`, in a temporary run directory), each unit's wall time taken from the loop's progress,
                   beside the loop's pieces timed alone with a barrier after each: what the loop adds per unit
  precision_*      (--precision) `es` under jax.default_matmul_precision
Writes OUT/profile_es-<device>[-TAG].json after every variant (a run cut off keeps what was done).
XLA flags (e.g. XLA_FLAGS=--xla_gpu_enable_command_buffer=...) are recorded in the JSON; use --tag to keep runs apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evoctl.config import load_config
from evoctl.control.bilevel import BetaLayers, BetaParams, BiLevel
from evoctl.learn import pgpe
from evoctl.learn.evocontrol import EvoControl
from evoctl.runtime.units import Units, units_for

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import device_name, physics_loop, reset_states, timed, write_result  # noqa: E402


def fitness_fn(ec: EvoControl, bl, members_of):
    """jit(center, std, gen_key, rho_params, alpha) -> fitness, with `members_of(center, std, gen_key)` giving
    each member's flat parameters or, already unravelled, its layers (and their vmap axis)."""
    policy = ec.ppo.policy(deterministic=True)

    def member_fitness(params, keys, rho_params, alpha):
        beta = BetaParams(params, alpha) if isinstance(params, jax.Array) else BetaLayers(params, alpha)
        return jnp.mean(jax.vmap(lambda k: bl.episode_return(k, policy, rho_params, beta))(keys))

    def run(center, std, gen_key, rho_params, alpha):
        params, axis = members_of(center, std, gen_key)
        # The same episodes for every member, as in `es`, but batched explicitly: with unbatched parameters and
        # keys vmap would compute one member and broadcast it.
        keys = jnp.broadcast_to(ec.episode_keys(gen_key), (ec.cfg.es.pop_size, ec.cfg.es.rollouts, 2))
        return jax.vmap(member_fitness, in_axes=(axis, 0, None, None))(params, keys, rho_params, alpha)

    return jax.jit(run)


class HeldStateBiLevel(BiLevel):
    """evoctl's rollout as it was before whole-episode returns stopped holding the state past the end."""

    def high_level_step(self, carry, action, beta, record=False, hold=True):
        return super().high_level_step(carry, action, beta, record, hold=True)


def with_model_options(ec: EvoControl, **options) -> BiLevel:
    """The config's BiLevel with its environment rebuilt (same env options) from the asset with other `mjOption`s."""
    from evoctl.envs import base, make_env

    load = base.load_model

    def patched(asset, brax_custom=True):
        model = load(asset, brax_custom)
        for name, value in options.items():
            setattr(model.opt, name, value)
        return model

    base.load_model = patched
    try:
        env = make_env(ec.cfg)
    finally:
        base.load_model = load
    return dataclasses.replace(ec.bilevel, env=env)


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
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in events
             if e.get("ph") == "X" and "GPU" in pids.get(e.get("pid"), "") and "dur" in e]
    wall = (max(b for _, b in spans) - min(a for a, _ in spans)) if spans else 0.0
    memcpy = {n: count[n] for n in count if "memcpy" in n.lower()}
    return {"device_busy_us": busy, "device_span_us": wall, "kernels": len(total), "launches": sum(count.values()),
            "memcpy_launches": memcpy,
            "top": [{"name": n[:120], "us": total[n], "launches": count[n], "share": total[n] / busy} for n in rows]}


ALL_VARIANTS = ("es", "held_state", "solver_loop", "sparse_jacobian", "cg_solver", "unroll_2", "unroll_4", "pre_unravelled", "shared_weights", "no_network",
                "physics_only", "ppo", "loop")


class _SectionDone(Exception):
    pass


def median(xs):
    return float(np.median(xs)) if xs else None


def loop_breakdown(units: Units, state, repeats: int = 5) -> dict:
    """Section 1 through `Run.train` (every unit as a user's run does it: checkpoints, metrics, progress), then the
    same generation's pieces alone. `state` is section 1's start (PPO phase)."""
    from evoctl.io.metrics import MetricsLogger
    from evoctl.learn.schedule import read_progress
    from evoctl.training.run import Run, scalars

    ec = units.ec
    times: dict[str, list] = {"ppo": [], "es": []}
    with tempfile.TemporaryDirectory() as d:
        run = Run.create(Path(d) / "run", ec.cfg)
        last = [time.perf_counter()]

        def progress(info):
            now = time.perf_counter()
            times.setdefault(info["kind"], []).append(now - last[0])
            last[0] = now
            if info["kind"] == "section":
                raise _SectionDone

        try:
            run.train(state, progress=progress)
        except _SectionDone:
            pass
        es_state = units.start_es(jax.block_until_ready(state))
        pieces: dict[str, list] = defaultdict(list)
        metrics = MetricsLogger(Path(d) / "metrics-alone")

        def clock(name, fn, *a):
            t = time.perf_counter()
            out = jax.block_until_ready(fn(*a))
            pieces[name].append(time.perf_counter() - t)
            return out

        for i in range(repeats + 1):  # the first round warms the pieces' own small compiles
            inputs = clock("es_inputs", ec.es_inputs, es_state)  # as the loop, in-process
            fitness = clock("evaluate", units.population_fitness, inputs)
            after, m = clock("tell", units.tell, es_state, jnp.asarray(fitness, jnp.float32))
            values = clock("progress_and_scalars", lambda: scalars(read_progress(ec.schedule, after, m)[1]))  # as the loop
            clock("checkpoint_copy", jax.device_get, after)
            clock("checkpoint_copy_and_write", run._write, after, 0.0)  # the writer thread's work
            clock("metrics_log_and_flush", lambda: (metrics.log("es", i, values), metrics.flush()))
            clock("ppo_update", lambda: units.ppo_update(state)[0])
            if i == 0:
                pieces.clear()
        metrics.close()
    alone = {k: median(v) for k, v in pieces.items()}
    es_alone = sum(alone[k] for k in ("es_inputs", "evaluate", "tell", "progress_and_scalars", "metrics_log_and_flush"))
    return {"in_loop": {"ppo_median_s": median(times["ppo"][1:]), "ppo_count": len(times["ppo"]),
                        "es_median_s": median(times["es"][1:]), "es_count": len(times["es"]),
                        "ppo_times_s": times["ppo"], "es_times_s": times["es"]},
            "alone_median_s": alone,
            # What the loop does per generation in its own thread (the checkpoint's copy and write are the writer's).
            "es_pieces_sum_s": es_alone}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--variants", default=",".join(ALL_VARIANTS), help="comma-separated, from: " + " ".join(ALL_VARIANTS))
    ap.add_argument("--precision", action="store_true", help="also time `es` at three matmul precisions")
    ap.add_argument("--trace", action="store_true", help="also record and summarise a device trace of `es` (and of the PPO update, with `ppo`)")
    ap.add_argument("--tag", default="", help="suffix of the output file's name")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    wanted = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(wanted) - set(ALL_VARIANTS))
    if unknown:
        ap.error(f"--variants: unknown {', '.join(unknown)}")
    cfg = load_config("configs/reacher1d.yaml", args.overrides)
    units = units_for(cfg)
    ec = units.ec
    e = cfg.es
    ppo_state = state = units.init()
    state = units.start_es(state.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1)))
    x = units.es_inputs(state)
    idx = np.arange(e.pop_size, dtype=np.int32)
    args5 = (x["center"], x["std"], x["gen_key"], x["rho_params"], x["alpha"])
    bl, beta = ec.bilevel, ec.bilevel.beta
    members = lambda c, s, k: pgpe.member_params(c, s, k, idx, e.pop_size)
    own = lambda c, s, k: (members(c, s, k), 0)
    fields = {f.name: getattr(bl, f.name) for f in dataclasses.fields(bl)}

    builders = {
        "es": lambda: lambda *a: units.evaluate_chunk(a[0], a[1], a[2], idx, a[3], a[4]),
        "held_state": lambda: fitness_fn(ec, HeldStateBiLevel(**fields), own),
        "solver_loop": lambda: fitness_fn(ec, with_model_options(ec, iterations=100), own),
        "sparse_jacobian": lambda: fitness_fn(ec, with_model_options(ec, jacobian=mujoco.mjtJacobian.mjJAC_SPARSE), own),
        "cg_solver": lambda: fitness_fn(ec, with_model_options(ec, solver=mujoco.mjtSolver.mjSOL_CG), own),
        "unroll_2": lambda: fitness_fn(ec, dataclasses.replace(bl, unroll=2), own),
        "unroll_4": lambda: fitness_fn(ec, dataclasses.replace(bl, unroll=4), own),
        "pre_unravelled": lambda: fitness_fn(ec, bl, lambda c, s, k: (jax.vmap(beta.unravel)(members(c, s, k)), 0)),
        "shared_weights": lambda: fitness_fn(ec, bl, lambda c, s, k: (c, None)),
        "no_network": lambda: fitness_fn(ec, dataclasses.replace(bl, beta=None), lambda c, s, k: (jnp.zeros((0,)), None)),
    }
    steps = e.pop_size * e.rollouts * bl.episode_steps
    result = {"device": device_name(), "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "pop_size": e.pop_size, "rollouts": e.rollouts, "episode_steps": bl.episode_steps,
              "solver": {"iterations": int(bl.env.mj_model.opt.iterations),
                         "ls_iterations": int(bl.env.mj_model.opt.ls_iterations)}, "variants": {}}
    stem = "profile_es" + (f"-{args.tag}" if args.tag else "")
    print(f"device {result['device']}: one generation = {e.pop_size} x {e.rollouts} episodes x {bl.episode_steps} steps")
    es = builders["es"]()
    reference = np.asarray(es(*args5))
    for name in wanted:
        if name == "loop":
            result["loop"] = r = loop_breakdown(units, ppo_state.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1)))
            print(f"  loop: in the loop PPO {r['in_loop']['ppo_median_s']:.4f} s, ES {r['in_loop']['es_median_s']:.4f} s; "
                  f"pieces alone (median s): " + ", ".join(f"{k} {v:.4f}" for k, v in r["alone_median_s"].items()))
            write_result(args.out, stem, result)
            continue
        if name == "physics_only":  # throughput.py's ceiling, at this generation's batch
            states = reset_states(ec, e.pop_size * e.rollouts)
            first, best = timed(physics_loop(ec, with_nn=False, steps=bl.episode_steps), states, x["center"])
            same = diff = None
        elif name == "ppo":
            first, best = timed(lambda s: units.ppo_update(s)[0], ppo_state)
            p = cfg.ppo
            result["variants"][name] = {"seconds": best, "hl_steps_per_s": p.num_envs * p.num_steps / best,
                                        "low_level_steps": p.num_envs * p.num_steps * bl.G, "compile_s": first - best}
            print(f"  {name:<16} {best:8.3f} s per update ({p.num_envs} envs x {p.num_steps} x {bl.G} steps; "
                  f"compile {first - best:.1f} s)")
            write_result(args.out, stem, result)
            continue
        else:
            fn = es if name == "es" else builders[name]()
            first, best = timed(fn, *args5)
            fitness = np.asarray(fn(*args5))
            same = None if name == "shared_weights" else bool(np.array_equal(fitness, reference))
            diff = None if same in (None, True) else float(np.max(np.abs(fitness - reference)))
        result["variants"][name] = {"seconds": best, "steps_per_s": steps / best, "compile_s": first - best,
                                    "bitwise_es": same, **({"max_abs_fitness_diff": diff} if diff is not None else {})}
        print(f"  {name:<16} {best:8.3f} s  {steps / best:14,.0f} steps/s  (compile {first - best:.1f} s)"
              + ("" if same is None else f"  bitwise = es: {same}") + (f" (max |diff| {diff:.2e})" if diff else ""))
        write_result(args.out, stem, result)
    for precision in ("bfloat16", "tensorfloat32", "float32") if args.precision else ():
        with jax.default_matmul_precision(precision):
            fn = jax.jit(lambda *a: units.evaluate_chunk.__wrapped__(a[0], a[1], a[2], idx, a[3], a[4]))
            first, best = timed(fn, *args5)
            diff = float(np.max(np.abs(np.asarray(fn(*args5)) - reference)))
        result["variants"][f"precision_{precision}"] = {"seconds": best, "steps_per_s": steps / best,
                                                      "max_abs_fitness_diff": diff}
        print(f"  precision {precision:<14} {best:8.3f} s  max |fitness - es| {diff:.2e}")
    traced = {"trace": (lambda: es(*args5), bl.horizon * bl.G)}
    if "ppo" in wanted:  # sequential low-level steps of one update: its rollout's
        traced["trace_ppo"] = (lambda: units.ppo_update(ppo_state)[0], cfg.ppo.num_steps * bl.G)
    for key, (fn, serial_steps) in traced.items() if args.trace else ():
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d, create_perfetto_trace=True):
                jax.block_until_ready(fn())
            result[key] = t = summarise_trace(Path(d))
        if "top" in t:
            print(f"  {key}: {t['launches']} launches ({t['launches'] / serial_steps:.0f} per sequential low-level "
                  f"step) of {t['kernels']} kernels, {t['device_busy_us'] / 1e6:.3f} s busy of "
                  f"{t['device_span_us'] / 1e6:.3f} s; memcpy {t['memcpy_launches']}")
            for row in t["top"][:15]:
                print(f"    {row['share']:6.1%} {row['launches']:7d}x  {row['name']}")
    write_result(args.out, stem, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
