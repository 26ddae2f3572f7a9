"""ES speed on every Brax suite env at the paper's population, against the physics ceiling, in one process.

    python benchmarks/suite_speed.py [--envs ant hopper ...] [--out benchmarks/results] [--set K=V]
                                     [--parts ceilings es ppo]

For each env (configs/brax/<env>.yaml, EvoControl Full State, population 512 x 16 rollouts, one evaluate call a
generation), compiled once and timed after a warm-up call:
  raw          the generation's own episodes as physics alone: vmapped env.step from their start states along the
               torques beta applied in them (recorded once), 512 x 16 x 1000 steps
  raw+beta_NN  the same with each member's beta_NN evaluated every step (the ceiling an ES generation can reach:
               all it adds is the PD law, the blend, rho every G steps and the reward's masking)
  es           one whole ES generation (512 x 16 x 1000 low-level steps; the bi-level rollout, rho and the PD law)
  ppo          one PPO update (1024 envs x 10 high-level steps), and from it and `es` the whole run's estimated time
               (7 x 8 generations + 8 x 12 updates, compiles excluded)
The ceilings replay the ES's trajectories because MJX's solver work depends on the state (a batched while loop
runs until its slowest episode converges): zero torque, or a random network's, lays the walkers on the ground and
costs something else (docs/performance.md, section 2.4). Writes OUT/suite_speed-<device>.json after each env, so
a partial run keeps what it measured.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

from throughput import device_name, ppo_rate, replay_loop, timed, write_result

from evoctl.config import load_config
from evoctl.control.bilevel import BetaParams
from evoctl.envs import SUITE
from evoctl.learn import pgpe
from evoctl.learn.evocontrol import EvoControl
from evoctl.runtime.units import units_for


def generation_controls(ec: EvoControl, inputs: dict):
    """An ES generation's episodes as physics alone: (start states (members, rollouts, ...), the torques beta
    applied at each of their low-level steps (members, rollouts, episode_steps, n), the members' parameters)."""
    bl, policy, pop = ec.bilevel, ec.ppo.policy(deterministic=True), ec.cfg.es.pop_size
    members = pgpe.member_params(inputs["center"], inputs["std"], inputs["gen_key"], jnp.arange(pop), pop)
    keys = ec.episode_keys(inputs["gen_key"])

    def torques(flat):
        beta = BetaParams(flat, inputs["alpha"])
        return jax.vmap(lambda k: bl.episode_trace(k, policy, inputs["rho_params"], beta)["u"])(keys)

    controls = jax.jit(jax.vmap(torques))(members)
    starts = jax.jit(jax.vmap(lambda k: bl.init(jax.random.split(k)[0]).env_state))(keys)  # as _episode begins
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (pop, *x.shape)), starts)
    return states, controls, members


PARTS = ("ceilings", "es", "ppo")


def measure(env: str, overrides: list[str], parts=PARTS) -> dict:
    cfg = load_config(f"configs/brax/{env}.yaml", overrides)
    units = units_for(cfg)
    ec = units.ec
    e = cfg.es
    episodes = e.pop_size * e.rollouts
    row = {"env": env, "episodes": episodes, **ec.bilevel.env.describe()}
    t0 = time.perf_counter()

    line = [f"{env:>26}:"]
    state = units.init()
    es_inputs = units.device_inputs(units.start_es(state.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1))))
    if "ceilings" in parts:
        states, controls, members = generation_controls(ec, es_inputs)
        steps = controls.shape[2]
        for key, with_nn in (("raw", False), ("raw_beta_nn", True)):
            first, best = timed(replay_loop(ec, with_nn), states, controls, members, repeats=2)
            row[key] = {"steps_per_s": episodes * steps / best, "compile_s": first - best}
        del states, controls
        line.append(f"raw {row['raw']['steps_per_s'] / 1e6:6.2f}M  raw+beta_NN "
                    f"{row['raw_beta_nn']['steps_per_s'] / 1e6:6.2f}M")
    if "es" in parts:
        first, best = timed(lambda x: units.slice_fitness(x, 0, e.pop_size), jax.device_get(es_inputs), repeats=2)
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
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--name", default="suite_speed", help="the result file's stem")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to measure (default all)")
    args = ap.parse_args(argv)
    result = {"device": device_name(), "backend": jax.default_backend(), "jax": jax.__version__,
              "overrides": args.overrides, "parts": args.parts, "ceilings": "replay", "envs": []}
    print(f"device: {result['device']}", flush=True)
    for env in args.envs:
        result["envs"].append(measure(env, args.overrides, args.parts))
        write_result(args.out, args.name, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
