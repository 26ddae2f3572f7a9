"""How long MJX's line searches run on the Brax suite, and whether capping them changes a trajectory (CPU is enough).

    python benchmarks/line_search.py [--envs halfcheetah hopper walker2d] [--drive pd random] [--cap 8]
                                     [--iterations N] [--episodes 8] [--steps 1000] [--out benchmarks/results]

Two drives, each from brax's own reset noise: `pd`, the PD position law (Kp 5) after targets sweeping 80 % of each
joint's range at 0.5-1.5 Hz; `random`, uniformly random torques over the full control range, each held 16 steps (the
walkers fall and strike the ground). For each env and drive:
  - every line search's length and whether it ended better than its start point, from MJX's solver loop
    (`mujoco.mjx._src.solver._while_loop_scan`) wrapped with a host callback, and the solver iterations each step
    ran (its `while_loop`'s count), the episodes stepped one at a time so only what an episode needs is counted
    (under vmap, every one runs all `ls_iterations` steps, and every episode as many iterations as the batch's most);
  - the episodes stepped batched with brax's settings and with `env_options.ls_iterations = CAP` (and
    `solver_iterations = N` with --iterations): bitwise equal? max |dq|, where each episode that differs first parts
    (step and size), and the seconds each takes (compiled; one process, so the ratio holds on a shared machine).
A search that does not improve leaves the solver's iterate as it was, so a cap above the longest improving search
cannot change a trajectory. Writes OUT/line_search-<device>.json for the default envs and cap, else
OUT/line_search-<envs>-<settings>-<device>.json (docs/performance.md, section 2.4).
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import device_name, write_result  # noqa: E402

from evoctl.config import EnvOptions  # noqa: E402
from evoctl.control import pd  # noqa: E402
from evoctl.envs import build_env  # noqa: E402

DEFAULT_ENVS = ["halfcheetah", "hopper", "walker2d"]
HOLD = 16  # random torques change every high-level step's worth of low-level steps


def drive_inputs(env, drive: str, episodes: int, steps: int) -> jnp.ndarray:
    """(episodes, steps, n): PD position targets, or torques, per low-level step."""
    j, rng = env.joints, np.random.default_rng(0)
    if drive == "random":
        held = rng.uniform(j.ctrl_low, j.ctrl_high, (episodes, -(-steps // HOLD), j.n))
        return jnp.asarray(np.repeat(held, HOLD, axis=1)[:, :steps], jnp.float32)
    t = np.arange(steps) * env.dt
    mid, half = (j.pos_high + j.pos_low) / 2, (j.pos_high - j.pos_low) / 2
    phase = rng.uniform(0, 2 * np.pi, (episodes, 1, j.n))
    freq = rng.uniform(0.5, 1.5, (episodes, 1, 1))
    return jnp.asarray(mid + 0.8 * half * np.sin(2 * np.pi * freq * t[None, :, None] + phase), jnp.float32)


def rollout(env, drive: str):
    """A jittable (state, inputs) -> qpos per step for one episode."""
    j, gains = env.joints, pd.make_gains(env.joints, 5.0)

    def step(s, x):
        if drive == "pd":
            ps = s.pipeline_state
            x = jnp.clip(gains.kp * (x - ps.qpos[j.qpos_idx]) - gains.kd * ps.qvel[j.qvel_idx], j.ctrl_low, j.ctrl_high)
        s = env.step(s, x)
        return s, s.pipeline_state.qpos

    return lambda s, xs: jax.lax.scan(step, s, xs)[1]


def count_searches(env, drive: str, inputs) -> dict:
    """Line-search lengths over the episodes, stepped one episode at a time."""
    from mujoco.mjx._src import solver

    seen: list[tuple[int, bool]] = []
    iterations: list[int] = []
    plain, plain_while = solver._while_loop_scan, jax.lax.while_loop

    def counted(cond_fun, body_fun, init_val, max_iter):
        out = plain(cond_fun, body_fun, init_val, max_iter)
        start = jnp.where(init_val.lo.alpha == 0, init_val.lo.cost, init_val.hi.cost)
        improved = (out.lo.cost < start) | (out.hi.cost < start)
        jax.debug.callback(lambda n, i: seen.append((int(n), bool(i))), out.ls_iter, improved)
        return out

    def counted_while(cond_fun, body_fun, init_val):
        out = plain_while(cond_fun, body_fun, init_val)
        if hasattr(out, "solver_niter"):  # the solver's loop; not written to Data, so read here
            jax.debug.callback(lambda n: iterations.append(int(n)), out.solver_niter)
        return out

    solver._while_loop_scan, jax.lax.while_loop = counted, counted_while
    try:
        run = jax.jit(rollout(env, drive))
        for e in range(inputs.shape[0]):
            jax.block_until_ready(run(env.reset(jax.random.PRNGKey(e)), inputs[e]))
    finally:
        solver._while_loop_scan, jax.lax.while_loop = plain, plain_while
    lengths, used = collections.Counter(n for n, _ in seen), collections.Counter(iterations)
    return {"searches": len(seen), "by_length": {str(n): lengths[n] for n in sorted(lengths)},
            "solver_iterations_by_step": {str(n): used[n] for n in sorted(used)},
            "longest_improving": max((n for n, i in seen if i), default=0),
            "longer_than_4_improving": sum(1 for n, i in seen if i and n > 4)}


def capped_agreement(env, drive: str, inputs, cap: int, iterations: int | None = None) -> dict:
    """The batched episodes with brax's solver settings (`env`) and with the line search capped at `cap` (and the
    solver's iterations at `iterations`)."""
    capped = build_env(env.name, inputs.shape[1], options=EnvOptions(ls_iterations=cap, solver_iterations=iterations))
    capped_name, out = capped_label(cap, iterations), {}
    for label, e in (("brax", env), (capped_name, capped)):
        run = jax.jit(jax.vmap(rollout(e, drive)))
        starts = jax.vmap(e.reset)(jax.random.split(jax.random.PRNGKey(0), inputs.shape[0]))
        jax.block_until_ready(run(starts, inputs))  # compile
        t0 = time.perf_counter()
        q = np.asarray(jax.block_until_ready(run(starts, inputs)))
        out[label] = (q, time.perf_counter() - t0)
    (q0, s0), (q1, s1) = out.values()
    apart = np.abs(q0 - q1).max(axis=2)  # (episodes, steps)
    # where each differing episode first parts, and by how much then and at its end (growth, not the source)
    parted = [{"episode": e, "step": int(np.argmax(apart[e] > 0)), "first_abs_dq": float(apart[e][apart[e] > 0][0]),
               "last_abs_dq": float(apart[e, -1])} for e in range(len(apart)) if apart[e].any()]
    return {"bitwise": bool(np.array_equal(q0, q1)), "max_abs_dq": float(apart.max()), "parted": parted,
            "seconds_brax": round(s0, 3), f"seconds_{capped_name}": round(s1, 3)}


def capped_label(cap: int, iterations: int | None) -> str:
    return f"ls_{cap}" if iterations is None else f"ls_{cap}_iterations_{iterations}"


def result_stem(envs: list[str], label: str) -> str:
    """line_search for the walkers at the default cap (the first study's file), else named by envs and settings."""
    return "line_search" if envs == DEFAULT_ENVS and label == "ls_8" else f"line_search-{'-'.join(envs)}-{label}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=DEFAULT_ENVS)
    ap.add_argument("--drive", nargs="+", default=["pd", "random"], choices=["pd", "random"])
    ap.add_argument("--cap", type=int, default=8)
    ap.add_argument("--iterations", type=int, help="also cap the solver's iterations (default: the model's)")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    result = {"device": device_name(), "jax": jax.__version__, "episodes": args.episodes, "steps": args.steps,
              "cap": args.cap, "iterations": args.iterations, "runs": []}
    for name in args.envs:
        env = build_env(name, args.steps)
        opt = env.mj_model.opt
        for drive in args.drive:
            inputs = drive_inputs(env, drive, args.episodes, args.steps)
            row = {"env": name, "drive": drive, "solver_iterations": int(opt.iterations),
                   "ls_iterations": int(opt.ls_iterations), **count_searches(env, drive, inputs),
                   **capped_agreement(env, drive, inputs, args.cap, args.iterations)}
            result["runs"].append(row)
            label = capped_label(args.cap, args.iterations)
            print(f"{name} {drive}: {row['searches']} searches, longest improving {row['longest_improving']}, "
                  f"solver iterations by step {row['solver_iterations_by_step']}, "
                  f"{label} bitwise {row['bitwise']} (max |dq| {row['max_abs_dq']:.1e}), "
                  f"{row['seconds_brax']} -> {row[f'seconds_{label}']} s", flush=True)
            write_result(args.out, result_stem(args.envs, label), result)


if __name__ == "__main__":
    main()
