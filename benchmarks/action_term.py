"""Each env's return scale against the paper's: trained runs scored with and without brax's action term.

The paper removes the action-magnitude penalty from every env's reward (appendix E.1), and so does evoctl: where
brax takes a `ctrl_cost_weight` argument (Ant, HalfCheetah, Hopper, Humanoid, Walker2d) it is set to 0; Pusher,
Reacher and HumanoidStandup hard-code theirs, so evoctl rebuilds their reward from brax's other terms. evoctl's
Pusher returns are a sixth to a third of the paper's Table 24 returns, and its locomotion baselines score above the
paper's. This script replays each trained run's evaluation episodes (the run's own evaluation seed, its final
controller), records the controller's output at every low-level step, and scores the same episodes twice: evoctl's
reward, and evoctl's reward plus the action term brax's default env has (its default `ctrl_cost_weight`, or the
hard-coded weight). The policy and the dynamics do not depend on the reward, so one rollout serves both. Before it
scores, it checks its action term against the penalty brax's own default env reports, on one step.

    python benchmarks/action_term.py RUN_DIR ... [--episodes 32] [--out benchmarks/results/action_term-cpu.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import jax
import jax.numpy as jnp
import numpy as np

from brax import envs as brax_envs

from evoctl.envs.brax_suite import SUITE, mujoco_warnings_as_python_warnings
from evoctl.eval.evaluate import episode_keys, policy_and_params
from evoctl.eval.paper import TABLE3_ENVS, TABLE24_RETURN
from evoctl.rundir import open_run

ENVS = tuple(name for name, spec in SUITE.items() if spec.control_metric is not None)  # brax has an action term


def brax_default_env(env):
    """brax's env as brax builds it (its action term kept), on evoctl's model and timestep."""
    with mujoco_warnings_as_python_warnings():
        default = brax_envs.get_environment(env.name, backend="mjx", n_frames=1)
    default.sys = env.brax_env.sys
    return default


def brax_ctrl(env, u: np.ndarray) -> np.ndarray:
    """The action brax's step computes its penalty on: the clipped controller output, rescaled from [-1, 1] to the
    ctrl range where brax's step rescales it."""
    u = np.clip(u, np.asarray(env.joints.ctrl_low), np.asarray(env.joints.ctrl_high))
    if not env.spec.normalised_actions:
        return u
    lo, hi = np.asarray(env.brax_env.sys.actuator.ctrl_range, np.float64).T
    return (u + 1) * (hi - lo) * 0.5 + lo


def action_term(env, u: np.ndarray, weight: float) -> np.ndarray:
    """brax's action term of the reward per step: -weight x sum ctrl^2."""
    return -weight * (brax_ctrl(env, u) ** 2).sum(-1)


def control_weight(env) -> tuple[float, float]:
    """(w, check): the weight of -sum ctrl^2 in brax's default reward (a default `ctrl_cost_weight` that evoctl sets
    to 0, or a hard-coded weight: Pusher's 0.1, HumanoidStandup's 0.01), read off brax's default env at one random
    action, and |this script's action term - brax's| at a second action under that weight."""
    default = brax_default_env(env)
    # One compiled step from a reset (MJX's reset and step run eagerly are hundreds of one-op compiles each).
    metric = jax.jit(lambda k, a: default.step(default.reset(k), a).metrics[env.spec.control_metric])

    def brax_penalty(seed: int) -> tuple[np.ndarray, float]:
        """A random action in range, and the action term brax's reward gives it: the metric x control_weight."""
        key_reset, key_action = jax.random.split(jax.random.PRNGKey(seed))
        u = np.asarray(jax.random.uniform(key_action, (env.joints.n,), minval=jnp.asarray(env.joints.ctrl_low),
                                          maxval=jnp.asarray(env.joints.ctrl_high)))
        return u, env.spec.control_weight * float(metric(key_reset, jnp.asarray(u)))

    u, penalty = brax_penalty(0)
    weight = -penalty / float((brax_ctrl(env, u) ** 2).sum())
    u, penalty = brax_penalty(1)
    return weight, abs(float(action_term(env, u, weight)) - penalty)


def paper_return(env_name: str, row: str) -> str | None:
    values = TABLE24_RETURN.get(row)
    return values[TABLE3_ENVS.index(env_name)] if values else None


def score(run_dir: str, episodes: int) -> dict:
    opened = open_run(run_dir)
    ec, state, cfg = opened.ec, opened.state, opened.cfg
    if cfg.env not in ENVS:
        sys.exit(f"{run_dir}: env {cfg.env!r}; this script scores {', '.join(ENVS)}")
    env, bl = ec.bilevel.env, ec.bilevel
    weight, mismatch = control_weight(env)
    if mismatch > 1e-4:
        sys.exit(f"{run_dir}: the action term differs from brax's {env.spec.control_metric} by {mismatch:g}")
    policy, params = policy_and_params(ec, state)
    beta = ec.final_beta(state, cfg.eval.final_alpha)
    keys = episode_keys(int(cfg.eval.seed), episodes)
    tr = jax.jit(jax.vmap(lambda k: bl.episode_trace(k, policy, params, beta)))(keys)
    active = np.asarray(tr["active"]).astype(bool)
    u = np.asarray(tr["u"], np.float64)
    evoctl_return = (np.asarray(tr["reward"], np.float64) * active).sum(1)
    term = (action_term(env, u, weight) * active).sum(1)
    row = cfg.method if cfg.method != "evocontrol" else f"evocontrol-{cfg.variant}"
    return {
        "run": str(run_dir), "env": cfg.env, "row": row, "seed": cfg.seed, "episodes": episodes,
        "evoctl_return": float(evoctl_return.mean()),
        "with_brax_action_term": float((evoctl_return + term).mean()),
        "action_term": float(term.mean()), "control_weight": weight,
        "paper_table24": paper_return(cfg.env, row),
        "mean_abs_action": float(np.abs(u[active]).mean()),
        "saturated_fraction": float(np.mean(np.abs(u[active]) > 0.999 * np.abs(np.asarray(env.joints.ctrl_high)))),
        "check_against_brax": mismatch,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run directories (a seed's own, RUN_DIR/s<seed> for a group)")
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--out", default="benchmarks/results/action_term-cpu.json")
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        rows.append(score(run, args.episodes))
        r = rows[-1]
        print(f"{r['env']:11s} {r['row']:24s} evoctl {r['evoctl_return']:9.1f}   with brax's action term "
              f"{r['with_brax_action_term']:9.1f}   paper {r['paper_table24']}", flush=True)
    result = {"device": f"cpu {platform.machine()}", "jax": jax.__version__, "rows": rows}
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
