"""Throughput against the physics ceiling, in one run on whatever device this is.

    python benchmarks/throughput.py [--preset paper|cpu] [--out benchmarks/results] [--skip-ray]

Measures (each compiled once, timed after a warm-up call, block_until_ready around every call):
  ceiling      raw vmapped mjx.step steps/s at several batch sizes; the same with the 3x256 beta_NN each step
  bilevel      whole-episode bi-level rollouts (PD only, and blended with beta_NN), low-level steps/s
  es           one ES generation (pop x rollouts x episode_steps) in-process, and through Ray with 1, 2 workers
  ppo          high-level steps/s of a full PPO update at the preset's sizes
  checkpoint   write time and size of the full training state
  compile      JIT compile time of each compiled unit
Ratios: ES generation / ceiling (with beta_NN), Ray / in-process. JSON goes to OUT/throughput-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from evoctl.config import load_config
from evoctl.control.bilevel import BetaParams
from evoctl.learn.evocontrol import EvoControl
from evoctl.runtime.units import Units, units_for

PRESETS = {
    # The paper's sizes (appendices F-G); ES chunk = the whole population so a generation is one call.
    "paper": {"overrides": [], "batches": [1024, 8192, 32768, 131072], "workers": [1]},
    # A CPU-sized run of the same code: the batch where 2 cores peak, a smaller population.
    "cpu": {
        "overrides": ["es.pop_size=64", "es.rollouts=4", "es.chunk=32", "ppo.num_envs=256", "ppo.num_minibatches=4"],
        "batches": [32, 128, 512],
        "workers": [1, 2],
    },
}


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu-{platform.processor() or platform.machine()}-{jax.local_device_count()}dev".replace(" ", "_")
    return d.device_kind.replace(" ", "_")


def write_result(out_dir: str, stem: str, result: dict) -> Path:
    """OUT/<stem>-<device>.json, and say where it went."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{stem}-{result['device']}.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
    return path


def timed(fn, *args, repeats: int = 3):
    """(compile+first-call seconds, best steady-state seconds)."""
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first, best


def physics_loop(ec: EvoControl, with_nn: bool, steps: int, per_member: bool = False):
    """jit(states, flat) -> states: raw env.step under vmap for `steps` steps, no controller logic (zero torque), or
    with beta_NN (parameters `flat`) evaluated each step: one network for the whole batch, or with `per_member`
    each member's own (`flat` (members, P), states (members, rollouts, ...)), as an ES generation has them."""
    env, beta = ec.bilevel.env, ec.bilevel.beta

    def run(states, flat):
        params = beta.unravel(flat)  # once, outside the step loop, as the bi-level rollout does

        zeros = jnp.zeros(env.action_size)

        def body(s, _):
            if with_nn:
                obs = jnp.concatenate([s.obs, jnp.zeros(beta.input_size - s.obs.shape[-1])])
                u = beta.command(params, obs, zeros, zeros)
            else:
                u = zeros
            return env.step(s, u), None

        return jax.vmap(lambda s: jax.lax.scan(body, s, None, length=steps)[0])(states)

    return jax.jit(jax.vmap(run) if per_member else run)


def replay_loop(ec: EvoControl, with_nn: bool):
    """jit(states (members, rollouts, ...), controls (members, rollouts, steps, n), flats (members, P)) -> (states,
    acc): env.step along recorded controls, nothing else; with `with_nn` each member's beta_NN is also evaluated on
    every step's observation (summed into `acc`, so XLA keeps it, but not applied: the trajectory stays the
    recorded one). The physics of an ES generation's own trajectories, with and without the network's cost."""
    env, beta = ec.bilevel.env, ec.bilevel.beta

    def member(states, controls, flat):
        params = beta.unravel(flat)
        zeros = jnp.zeros(env.action_size)

        def body(carry, u):
            s, acc = carry
            if with_nn:
                obs = jnp.concatenate([s.obs, jnp.zeros(beta.input_size - s.obs.shape[-1])])
                acc = acc + jnp.sum(beta.command(params, obs, zeros, zeros))
            return (env.step(s, u), acc), None

        return jax.vmap(lambda s, us: jax.lax.scan(body, (s, jnp.zeros(())), us)[0])(states, controls)

    return jax.jit(jax.vmap(member))


def reset_states(ec: EvoControl, batch: int):
    env = ec.bilevel.env
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), batch))


def ceiling(ec: EvoControl, batches: list[int], steps: int = 1000) -> list[dict]:
    """Raw mjx.step under vmap, no controller logic: the physics ceiling; and with beta_NN evaluated each step."""
    flat = ec.bilevel.beta.init_flat(jax.random.PRNGKey(0))
    rows = []
    for with_nn in (False, True):
        fn = physics_loop(ec, with_nn, steps)
        for b in batches:
            states = reset_states(ec, b)
            first, best = timed(fn, states, flat)
            rows.append({"beta_nn": with_nn, "batch": b, "steps_per_s": b * steps / best, "compile_s": first - best})
            print(f"  ceiling{' +beta_NN' if with_nn else ''} batch {b}: {b * steps / best:,.0f} steps/s")
    return rows


def per_member_ceiling(ec: EvoControl, steps: int = 1000) -> dict:
    """The ceiling with beta_NN as an ES generation must run it: each of a chunk's members has its own weights,
    shared only by its rollouts, so every step reads all of them (no implementation of ES can share weights).
    At one evaluate call's shape: chunk members x rollouts episodes."""
    e = ec.cfg.es
    members, rollouts = ec.chunk_size, e.rollouts
    states = jax.tree_util.tree_map(lambda x: x.reshape(members, rollouts, *x.shape[1:]),
                                    reset_states(ec, members * rollouts))
    flats = jax.vmap(ec.bilevel.beta.init_flat)(jax.random.split(jax.random.PRNGKey(0), members))
    first, best = timed(physics_loop(ec, True, steps, per_member=True), states, flats)
    rate = members * rollouts * steps / best
    print(f"  ceiling +beta_NN, each of {members} members its own weights, x {rollouts} rollouts: {rate:,.0f} steps/s")
    return {"members": members, "rollouts": rollouts, "steps_per_s": rate, "compile_s": first - best}


def bilevel_rates(ec: EvoControl, episodes: int) -> list[dict]:
    bl, policy = ec.bilevel, (lambda p, o, k: p)
    keys = jax.random.split(jax.random.PRNGKey(2), episodes)
    flat = bl.beta.init_flat(jax.random.PRNGKey(0))
    rows = []
    for name, alpha in (("pd_only", 1.0), ("blended", 0.5)):
        beta = BetaParams(flat, jnp.float32(alpha))
        # A PD-only controller still runs the network at alpha = 1 here (the same program); the `pd_only` row
        # therefore uses a controller without one.
        if name == "pd_only":
            import dataclasses

            bl_ = dataclasses.replace(bl, beta=None)
            beta = bl_.no_beta()
        else:
            bl_ = bl
        fn = jax.jit(jax.vmap(lambda k, b: bl_.episode_return(k, policy, jnp.zeros(bl.env.action_size), b), in_axes=(0, None)))
        first, best = timed(fn, keys, beta)
        rate = episodes * bl.episode_steps / best
        rows.append({"controller": name, "episodes": episodes, "steps_per_s": rate, "compile_s": first - best})
        print(f"  bi-level {name}: {rate:,.0f} low-level steps/s ({episodes} episodes)")
    return rows


def es_generation(units: Units, state, workers: list[int], skip_ray: bool) -> dict:
    ec = units.ec
    e = ec.cfg.es
    inputs = units.es_inputs(state)
    t = time.perf_counter()
    units.slice_fitness(inputs, 0, e.pop_size)
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        fitness = units.slice_fitness(inputs, 0, e.pop_size)
        best = min(best, time.perf_counter() - t)
    steps = e.pop_size * e.rollouts * ec.bilevel.episode_steps
    fitness = jnp.asarray(fitness)
    tell_first, tell_best = timed(lambda s, f: units.tell(s, f)[0], state, fitness)
    out = {"pop_size": e.pop_size, "rollouts": e.rollouts, "chunk": e.chunk, "in_process_s": best,
           "steps_per_s": steps / best, "compile_s": first - best, "tell_s": tell_best,
           "tell_compile_s": tell_first - tell_best, "ray": []}
    print(f"  ES generation in-process: {best:.3f} s ({steps / best:,.0f} steps/s); tell {tell_best * 1e3:.1f} ms")
    if skip_ray:
        return out
    try:
        import ray

        from evoctl.service.workers import ESWorkerPool
    except ImportError as err:
        out["ray_error"] = f"Ray service unavailable: {err}"
        return out
    ray.init(num_cpus=max(workers) + 1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    try:
        for n in workers:
            pool = ESWorkerPool(ec.cfg, n)
            pool.evaluate(inputs)  # warm-up: compiles in each worker
            times = []
            for _ in range(3):
                t = time.perf_counter()
                pool.evaluate(inputs)
                times.append(time.perf_counter() - t)
            pool.close()
            out["ray"].append({"workers": n, "seconds": min(times), "ratio_to_in_process": min(times) / best})
            print(f"  ES generation via Ray, {n} worker(s): {min(times):.3f} s ({min(times) / best:.2f}x in-process)")
    finally:
        ray.shutdown()
    return out


def ppo_rate(units: Units, state) -> dict:
    """A PPO update at the config's sizes, and the compile of each of its two programs (the episode starts and the
    update proper: first call less a steady one)."""
    ec = units.ec
    starts_first, starts_best = timed(units.ppo_episode_starts, state)
    starts = units.ppo_episode_starts(state)
    step_first, step_best = timed(lambda s, st: units.ppo_step(s, st)[0], state, starts)
    s, best = state, float("inf")
    for _ in range(3):
        t = time.perf_counter()
        s, _ = units.ppo_update(s)
        jax.block_until_ready(s)
        best = min(best, time.perf_counter() - t)
    p = ec.cfg.ppo
    hl = p.num_envs * p.num_steps
    print(f"  PPO update: {best:.3f} s ({starts_best:.3f} s of it the episode starts), {hl / best:,.0f} high-level "
          f"steps/s")
    return {"num_envs": p.num_envs, "num_steps": p.num_steps, "update_s": best, "episode_starts_s": starts_best,
            "hl_steps_per_s": hl / best,
            "compile_s": {"ppo_episode_starts": starts_first - starts_best, "ppo_update": step_first - step_best}}


def checkpoint_cost(ec: EvoControl, state) -> dict:
    from evoctl.training import Run

    with tempfile.TemporaryDirectory() as d:
        run = Run(Path(d), ec.cfg)
        times, on_path = [], []
        for i in range(3):
            t = time.perf_counter()
            path = run.save(state, 0.0)
            times.append(time.perf_counter() - t)
        for i in range(3):  # what the training loop waits for: the copy to the host; the write runs beside it
            run.wait_for_saves()
            t = time.perf_counter()
            run.save_in_background(state, 0.0)
            on_path.append(time.perf_counter() - t)
        run.wait_for_saves()
        size = path.stat().st_size
    print(f"  checkpoint: {min(times) * 1e3:.1f} ms to write, {min(on_path) * 1e3:.1f} ms on the loop's path, "
          f"{size / 1e6:.2f} MB")
    return {"write_s": min(times), "on_path_s": min(on_path), "bytes": size}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper" if jax.default_backend() == "gpu" else "cpu")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--skip-ray", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    preset = PRESETS[args.preset]
    cfg = load_config("configs/reacher1d.yaml", preset["overrides"] + args.overrides)
    units = units_for(cfg)
    ec = units.ec
    print(f"device: {device_name()}  backend: {jax.default_backend()}  preset: {args.preset}")

    compile_s = {}
    t = time.perf_counter()
    state = jax.block_until_ready(units.init())
    compile_s["init"] = time.perf_counter() - t
    result = {"device": device_name(), "backend": jax.default_backend(), "preset": args.preset,
              "config": cfg.model_dump(mode="json"), "jax": jax.__version__,
              "xla_flags": os.environ.get("XLA_FLAGS", "")}
    result["ceiling"] = ceiling(ec, preset["batches"])
    result["ceiling_per_member"] = per_member_ceiling(ec)
    write_result(args.out, "throughput", result)  # written as it goes: a run stopped later keeps these rows
    result["bilevel"] = bilevel_rates(ec, episodes=preset["batches"][-1] if args.preset == "cpu" else 8192)
    write_result(args.out, "throughput", result)
    result["ppo"] = ppo_rate(units, state)
    write_result(args.out, "throughput", result)
    es_state = units.start_es(state.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1)))
    result["es"] = es_generation(units, es_state, preset["workers"], args.skip_ray)
    write_result(args.out, "throughput", result)
    result["checkpoint"] = checkpoint_cost(ec, state)

    best_nn = max(r["steps_per_s"] for r in result["ceiling"] if r["beta_nn"])
    best_raw = max(r["steps_per_s"] for r in result["ceiling"] if not r["beta_nn"])
    # The ceiling at the generation's own batch (population x rollouts episodes), where the presets measure it: the
    # best batch can be larger than any generation fills.
    episodes = cfg.es.pop_size * cfg.es.rollouts
    own = [r["steps_per_s"] for r in result["ceiling"] if r["beta_nn"] and r["batch"] == episodes]
    # The checkpoints' share of a section (its PPO updates and generations), at the config's checkpoint settings:
    # every `ppo_every` updates, every generation (or none), and at the phase change and the section's end.
    section_s = ec.schedule.updates_per_section * result["ppo"]["update_s"] + ec.schedule.generations * result["es"]["in_process_s"]
    c = cfg.checkpoint
    units = ec.schedule.updates_per_section // c.ppo_every + (ec.schedule.generations if c.every == "generation" else 0) + 2
    result["ratios"] = {
        "es_over_ceiling_with_beta_nn": result["es"]["steps_per_s"] / best_nn,
        "es_over_ceiling_with_beta_nn_at_its_batch": result["es"]["steps_per_s"] / own[0] if own else None,
        "es_over_ceiling_per_member_beta_nn": result["es"]["steps_per_s"] / result["ceiling_per_member"]["steps_per_s"],
        "es_over_raw_ceiling": result["es"]["steps_per_s"] / best_raw,
        "checkpoint_on_path_over_section": units * result["checkpoint"]["on_path_s"] / section_s,
        "checkpoint_write_over_section": units * result["checkpoint"]["write_s"] / section_s,
    }
    # The whole paper-budget run, estimated from the measured units (measured end to end by benchmarks/paper_run.py).
    n_ppo = ec.schedule.sections * ec.schedule.updates_per_section
    n_es = sum(ec.schedule.evolves(k) for k in range(ec.schedule.sections)) * ec.schedule.generations
    result["estimated_run_s"] = n_ppo * result["ppo"]["update_s"] + n_es * result["es"]["in_process_s"]
    compile_s.update({**result["ppo"]["compile_s"], "es_chunk": result["es"]["compile_s"],
                      "tell": result["es"]["tell_compile_s"]})
    result["compile_s"] = compile_s
    r = result["ratios"]
    if own:
        print(f"  ES / ceiling(beta_NN, shared) at the generation's batch ({episodes} episodes) = "
              f"{r['es_over_ceiling_with_beta_nn_at_its_batch']:.2f}")
    print(f"  ES / ceiling(beta_NN, shared) = {r['es_over_ceiling_with_beta_nn']:.2f}, ES / ceiling(beta_NN, per member) "
          f"= {r['es_over_ceiling_per_member_beta_nn']:.2f}; checkpoints {100 * r['checkpoint_on_path_over_section']:.2f} % "
          f"of a section on the loop's path ({100 * r['checkpoint_write_over_section']:.2f} % to write); "
          f"estimated run ({n_ppo} PPO updates + {n_es} generations): {result['estimated_run_s']:.1f} s")
    write_result(args.out, "throughput", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
