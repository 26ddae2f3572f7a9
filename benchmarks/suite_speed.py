"""ES speed on every Brax suite env at the paper's population, against the physics ceiling, in one process.

    python benchmarks/suite_speed.py [--envs ant hopper ...] [--steps 250] [--out benchmarks/results] [--set K=V]
                                     [--parts ceilings es ppo]

For each env (configs/brax/<env>.yaml, EvoControl Full State, population 512 x 16 rollouts, one evaluate call a
generation), compiled once and timed after a warm-up call:
  raw          vmapped env.step with zero torque at the generation's batch (512 x 16 episodes)
  raw+beta_NN  the same with each member's own beta_NN evaluated every step (the ceiling an ES generation can reach)
  es           one whole ES generation (512 x 16 x 1000 low-level steps; the bi-level rollout, rho and the PD law)
  ppo          one PPO update (1024 envs x 10 high-level steps), and from it and `es` the whole run's estimated time
               (7 x 8 generations + 8 x 12 updates, compiles excluded)
The ceilings scan `--steps` steps (the rate per step does not depend on the episode's length). Writes
OUT/suite_speed-<device>.json after each env, so a partial run keeps what it measured.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

from throughput import device_name, physics_loop, ppo_rate, reset_states, timed, write_result

from evoctl.config import load_config
from evoctl.envs import SUITE
from evoctl.learn.evocontrol import EvoControl
from evoctl.runtime.units import units_for


def per_member_states(ec: EvoControl):
    e = ec.cfg.es
    states = reset_states(ec, e.pop_size * e.rollouts)
    return jax.tree_util.tree_map(lambda x: x.reshape(e.pop_size, e.rollouts, *x.shape[1:]), states)


PARTS = ("ceilings", "es", "ppo")


def measure(env: str, overrides: list[str], steps: int, parts=PARTS) -> dict:
    cfg = load_config(f"configs/brax/{env}.yaml", overrides)
    units = units_for(cfg)
    ec = units.ec
    e = cfg.es
    episodes = e.pop_size * e.rollouts
    row = {"env": env, "episodes": episodes, "ceiling_steps": steps, **ec.bilevel.env.describe()}
    t0 = time.perf_counter()

    line = [f"{env:>26}:"]
    if "ceilings" in parts:
        states = reset_states(ec, episodes)
        flat = ec.bilevel.beta.init_flat(jax.random.PRNGKey(0))
        first, best = timed(physics_loop(ec, False, steps), states, flat, repeats=2)
        row["raw"] = {"steps_per_s": episodes * steps / best, "compile_s": first - best}
        flats = jax.vmap(ec.bilevel.beta.init_flat)(jax.random.split(jax.random.PRNGKey(0), e.pop_size))
        first, best = timed(physics_loop(ec, True, steps, per_member=True), per_member_states(ec), flats, repeats=2)
        row["raw_beta_nn"] = {"steps_per_s": episodes * steps / best, "compile_s": first - best}
        line.append(f"raw {row['raw']['steps_per_s'] / 1e6:6.2f}M  raw+beta_NN "
                    f"{row['raw_beta_nn']['steps_per_s'] / 1e6:6.2f}M")
    state = units.init()
    if "es" in parts:
        es_state = units.start_es(state.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1)))
        first, best = timed(lambda x: units.slice_fitness(x, 0, e.pop_size), units.es_inputs(es_state), repeats=2)
        gen_steps = episodes * ec.bilevel.episode_steps
        row["es"] = {"generation_s": best, "steps_per_s": gen_steps / best, "compile_s": first - best}
        line.append(f"ES {row['es']['steps_per_s'] / 1e6:6.2f}M steps/s ({best:.2f} s a generation)")
        if "raw" in row:
            row["es_over_raw"] = row["es"]["steps_per_s"] / row["raw"]["steps_per_s"]
            row["es_over_raw_beta_nn"] = row["es"]["steps_per_s"] / row["raw_beta_nn"]["steps_per_s"]
            line.append(f"ES/ceiling {row['es_over_raw_beta_nn']:.2f};")
    if "ppo" in parts:
        row["ppo"] = ppo_rate(units, state)
        line.append(f"PPO update {row['ppo']['update_s']:.3f} s;")
    if "es" in row and "ppo" in row:
        # The whole paper-budget run, estimated from its units (benchmarks/paper_run.py measures one end to end).
        n_ppo = ec.schedule.sections * ec.schedule.updates_per_section
        n_es = sum(ec.schedule.evolves(k) for k in range(ec.schedule.sections)) * ec.schedule.generations
        row["estimated_run_s"] = n_ppo * row["ppo"]["update_s"] + n_es * row["es"]["generation_s"]
        line.append(f"estimated run {row['estimated_run_s']:.0f} s")
    row["wall_s"] = time.perf_counter() - t0
    print("  ".join(line) + f"  [{row['wall_s']:.0f} s incl. compiles]", flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="+", default=list(SUITE), choices=list(SUITE))
    ap.add_argument("--steps", type=int, default=250, help="steps of the ceiling scans")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--name", default="suite_speed", help="the result file's stem")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to measure (default all)")
    args = ap.parse_args(argv)
    result = {"device": device_name(), "backend": jax.default_backend(), "jax": jax.__version__,
              "overrides": args.overrides, "parts": args.parts, "envs": []}
    print(f"device: {result['device']}", flush=True)
    for env in args.envs:
        result["envs"].append(measure(env, args.overrides, args.steps, args.parts))
        write_result(args.out, args.name, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
