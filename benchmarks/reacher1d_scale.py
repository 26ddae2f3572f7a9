"""Reacher 1D's return scale: which reading of the paper's reward and goal reproduces its Table 24 returns.

evoctl's Reacher 1D scores -||xy_tip(q) - xy_tip(q_goal)||^2 per low-level step, the tip being the MJCF's
fingertip body (0.11 m from the axis) and the goal on that tip's circle. The paper's Table 24 returns are several
times larger. This script rolls out untrained controllers in evoctl's own env and bi-level rollout (no training:
random actions, and PD laws given the true goal, a_k = the goal angle) on the evaluation episodes, records the arm's
angle at every low-level step, and scores the same trajectories under each reading of the reward:

  tip radius   0.11 m (the fingertip body, evoctl), 0.2 m (the end of link0, the MJCF's 0.2 m capsule),
               0.21 m (brax's two-link Reacher: body1 at 0.1 + fingertip 0.11)
  goal         on the tip's circle at the goal angle (evoctl), or at radius 0.2 U, U ~ U(0, 1), at that angle
               (brax Reacher's `_random_target`)
  metric       squared distance (appendix J.9), or distance (brax Reacher's reward_dist)

The arm's dynamics do not depend on the reading (the reward is not fed back; the goal angle is the same), so one
rollout per controller serves every reading. The paper's side is derived from its own printed numbers
(`evoctl.eval.paper`): R = 100 (J - J_random) / (J_best - J_random) solved for J_random on every Reacher 1D row
that prints both R and a return.

    python benchmarks/reacher1d_scale.py [--episodes 128] [--out benchmarks/results/reacher1d_scale-cpu.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evoctl.config import from_dict
from evoctl.control.methods import build_bilevel
from evoctl.envs import make_env
from evoctl.eval import paper
from evoctl.eval.evaluate import episode_keys
from evoctl.learn import ppo as P

OUT = pathlib.Path(__file__).parent / "results" / "reacher1d_scale-cpu.json"
ENV = "reacher1d"
TIP_RADII = {"fingertip_0.11": 0.11, "link0_end_0.2": 0.2, "brax_tip_0.21": 0.21}
GOALS = ("on_tip_circle", "brax_disk")
METRICS = ("squared", "distance")
RANDOM = "random (evoctl's: torque held G steps)"
PAPER_EPISODES = 3 * 128  # Table 3: three training seeds x 128 evaluation rollouts
BRAX_TARGET_RADIUS = 0.2  # brax Reacher: dist = 0.2 * U(0, 1)
# Held-torque feedback a = clip(kp (q_goal - q) - kd qdot): the best over this grid stands in for a trained
# direct-torque policy (a trained one may do better; it is an estimate of what the rows can reach).
FEEDBACK_KP = (0.3, 1.0, 3.0, 10.0)
FEEDBACK_KD = (0.0, 0.03, 0.1, 0.3)


# --- the paper's side -----------------------------------------------------------------------------------------
def _value(text: str) -> tuple[float, float, float]:
    """A printed 'mean±ci' cell: (mean, lowest and highest value that rounds to the printed mean)."""
    mean = text.split("±")[0]
    x = float(mean)
    mantissa = mean.split("e")[0].lstrip("-")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    exponent = int(mean.split("e")[1]) if "e" in mean else 0
    half = 0.5 * 10.0 ** (exponent - decimals)
    return x, x - half, x + half


def _random_from(r: tuple, j: tuple, best: tuple) -> tuple[float, float, float]:
    """J_random that R = 100 (J - J_random) / (J_best - J_random) implies, with its range over the roundings."""
    def solve(rv, jv, bv):
        f = rv / 100.0
        return (jv - f * bv) / (1.0 - f)

    corners = [solve(a, b, c) for a, b, c in itertools.product(r[1:], j[1:], best[1:])]
    return solve(r[0], j[0], best[0]), min(corners), max(corners)


def paper_side() -> dict:
    """The paper's Reacher 1D returns and the random return each of its rows implies."""
    col = paper.TABLE3_ENVS.index(ENV)
    returns = {row: paper.TABLE24_RETURN[row][col] for row in paper.ROWS}
    scores = {row: paper.TABLE3_R[row][col] for row in paper.ROWS}
    best_row = "torque_lf"  # R = 100: the best non-EvoControl row of Reacher 1D's column
    best = _value(returns[best_row])
    implied = {}
    for row in paper.ROWS:
        r = _value(scores[row])
        # R = 100 is the normalisation's own point; R = 0 is printed for returns at or below random (clipped).
        if row in ("random", best_row) or r[0] == 0.0:
            continue
        implied[row] = dict(zip(("point", "low", "high"), _random_from(r, _value(returns[row]), best)))
    # The rows whose rounding ranges overlap pin J_random; a row that overlaps none is reported, not used.
    usable = [row for row, v in implied.items()
              if sum(v["low"] <= w["high"] and w["low"] <= v["high"] for w in implied.values()) > len(implied) // 2]
    lo = max(implied[row]["low"] for row in usable)
    hi = min(implied[row]["high"] for row in usable)
    point = float(np.median([implied[row]["point"] for row in usable]))
    j_random = {"median_point": point, "rows_used": usable, "common_range": [lo, hi] if lo <= hi else None,
                "outliers": sorted(set(implied) - set(usable))}
    # Each printed R read back as a return on that random: where R and the printed return disagree.
    from_r = {row: j_random["median_point"] + _value(scores[row])[0] / 100.0 * (best[0] - j_random["median_point"])
              for row in paper.ROWS if row != "random"}
    return {"returns": returns, "R": scores, "best_row": best_row, "random_implied_by_row": implied,
            "random": j_random, "return_from_R": from_r}


# --- evoctl's side --------------------------------------------------------------------------------------------
def _cfg(method: str, **control):
    return from_dict({"env": ENV, "method": method, "control": control})


def _goal_angle(obs):
    # goal_xy = R(goal) @ (0.11, 0): the fingertip's offset lies on the link's x axis (checked in `main`)
    return jnp.arctan2(obs[3], obs[2])


def controllers(env) -> dict:
    """name -> (config, policy(params, obs, key), params grid or None). Every PD policy is given the true goal."""
    j = env.joints
    mid, half = float((j.pos_high[0] + j.pos_low[0]) / 2), float((j.pos_high[0] - j.pos_low[0]) / 2)
    base = _cfg("pd_position").control
    hl_seconds = base.G / base.hz

    def goal_position(params, obs, key):  # position law: q_d = mid + a * half
        return ((_goal_angle(obs) - mid) / half)[None]

    def goal_delta(params, obs, key):  # delta law: q_d = q_k + a * half
        return ((_goal_angle(obs) - obs[0]) / half)[None]

    def goal_velocity(params, obs, key):  # int_velocity: reach the goal within one high-level step, capped
        return jnp.clip((_goal_angle(obs) - obs[0]) / (base.max_velocity * hl_seconds), -1.0, 1.0)[None]

    def torque_feedback(params, obs, key):  # torque law: u = a in the ctrl range [-1, 1]
        kp, kd = params[0], params[1]
        return jnp.clip(kp * (_goal_angle(obs) - obs[0]) - kd * obs[1], -1.0, 1.0)[None]

    grid = jnp.asarray(list(itertools.product(FEEDBACK_KP, FEEDBACK_KD)), jnp.float32)
    rand = P.random_params(env.action_size)
    return {
        RANDOM: (_cfg("random"), P.random_policy, rand),
        "random rho through PD Position": (_cfg("pd_position"), P.random_policy, rand),
        "random torque at 500 Hz": (_cfg("torque_hf"), P.random_policy, rand),
        "PD Position, a_k = goal": (_cfg("pd_position"), goal_position, None),
        "PD Position Kp = 10 (Kd tuned at 1), a_k = goal": (_cfg("pd_position", kp=10.0, kd_at_kp=1.0),
                                                             goal_position, None),
        "PD Position Delta, a_k = goal - q": (_cfg("pd_delta"), goal_delta, None),
        "PD Int. Velocity, a_k toward goal": (_cfg("pd_int_velocity"), goal_velocity, None),
        "torque LF, held feedback (best of grid)": (_cfg("torque_lf"), torque_feedback, grid),
        "torque HF, feedback (best of grid)": (_cfg("torque_hf"), torque_feedback, grid),
    }


def rollout(cfg, env, policy, params, keys):
    """(the angle each low-level step's reward is scored at (E, T), goal angle (E,), evoctl's own return (E,)).
    MJX's step computes positions before it integrates, so step t's reward sees the tip at the angle the step
    started from: the trace's q (`main` checks the rebuilt returns against the env's own)."""
    bl = build_bilevel(cfg, env)

    def one(key, p):
        tr = bl.episode_trace(key, policy, p, bl.no_beta())
        return tr["q"][:, 0], _goal_angle(tr["high_level_obs"][0]), tr["reward"].sum()

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    if params is not None and params.ndim == 2:  # a gain grid: one rollout per grid point
        run = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, None)), in_axes=(None, 0)))
    return [np.asarray(a, np.float64) for a in jax.block_until_ready(run(keys, params))]


def cost(tip, rho, delta, metric):
    """||tip e(q) - rho e(q_goal)|| (or its square), delta = q - q_goal."""
    sq = np.maximum(tip**2 + rho**2 - 2.0 * tip * rho * np.cos(delta), 0.0)
    return sq if metric == "squared" else np.sqrt(sq)


def step_costs(q, goal, goal_radius, tip, metric):
    """Per-step costs for angles q (..., E, T), goal angles and goal radii (E,)."""
    return cost(tip, goal_radius[:, None], q - goal[..., None], metric)


def summary(returns: np.ndarray) -> dict:
    n = returns.shape[-1]
    std = float(returns.std(ddof=1))
    return {"mean": float(returns.mean()), "ci95": 1.96 * std / math.sqrt(n), "std": std}


def expected_random(tip, goal_kind, metric, steps, samples=1_000_000):
    """A random policy's expected return under a reading. Its arm moves independently of a goal uniform in angle,
    so the expected cost is that of independent uniform angles, whatever the arm does (Monte Carlo, fixed seed)."""
    rng = np.random.default_rng(0)
    delta = rng.uniform(-np.pi, np.pi, samples)
    rho = tip if goal_kind == "on_tip_circle" else BRAX_TARGET_RADIUS * rng.uniform(0.0, 1.0, samples)
    return -float(cost(tip, rho, delta, metric).mean()) * steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=128, help="evaluation episodes (the paper's 128)")
    ap.add_argument("--out", default=str(OUT), help="result json")
    args = ap.parse_args(argv)
    if args.episodes < 2:
        print("reacher1d_scale: --episodes must be at least 2", file=sys.stderr)
        return 2

    t0 = time.time()
    base = _cfg("pd_position")
    env = make_env(base)
    offset = env.mj_model.body_pos[mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")]
    if abs(float(offset[1])) > 1e-12:
        print("reacher1d_scale: the fingertip is off the link's axis; the goal angle reading would be wrong",
              file=sys.stderr)
        return 1
    keys = episode_keys(base.eval.seed, args.episodes)
    # brax-style goal radii, one per episode, the same for every controller (their own key: the env's goal angle
    # stays as evoctl draws it)
    disk_radius = BRAX_TARGET_RADIUS * np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (args.episodes,)),
                                                  np.float64)

    readings = {f"{tip_name}, goal {goal}, {metric}": (tip, goal, metric)
                for (tip_name, tip), goal, metric in itertools.product(TIP_RADII.items(), GOALS, METRICS)}
    measured, check = {}, {}
    for name, (cfg, policy, params) in controllers(env).items():
        q, goal, own = rollout(cfg, env, policy, params, keys)
        rows = {}
        for reading, (tip, goal_kind, metric) in readings.items():
            rho = np.full(args.episodes, tip) if goal_kind == "on_tip_circle" else disk_radius
            returns = -step_costs(q, goal, rho, tip, metric).sum(-1)
            if returns.ndim == 2:  # gain grid: keep the best grid point for this reading
                best = int(np.argmax(returns.mean(-1)))
                rows[reading] = {**summary(returns[best]), "gains_kp_kd": [float(v) for v in params[best]]}
            else:
                rows[reading] = summary(returns)
        # evoctl's own reward, summed in the rollout, against the same reading rebuilt from the angles
        rebuilt = -step_costs(q, goal, np.full(args.episodes, float(offset[0])), float(offset[0]), "squared").sum(-1)
        check[name] = float(np.max(np.abs(rebuilt - own)))
        measured[name] = rows
    max_dev = max(check.values())
    if max_dev > 1e-3:
        print(f"reacher1d_scale: the angles do not rebuild evoctl's own returns (max deviation {max_dev:.3g})",
              file=sys.stderr)
        return 1

    ref = paper_side()
    j_rand_paper = ref["random"]["median_point"]
    paper_best = _value(ref["returns"]["evocontrol-full_state"])[0]  # the best printed Reacher 1D return that R
    # confirms (Residual State's +4.69 is an outlier: `paper_side`)
    analysis = {}
    for reading, (tip, goal_kind, metric) in readings.items():
        rand = measured[RANDOM][reading]["mean"]
        best_name = max((n for n in measured if not n.startswith("random")), key=lambda n: measured[n][reading]["mean"])
        best = measured[best_name][reading]["mean"]
        rho = np.full(args.episodes, tip) if goal_kind == "on_tip_circle" else disk_radius
        floor = -float(np.mean(np.abs(tip - rho) ** (2 if metric == "squared" else 1))) * env.episode_steps
        tlf = measured["torque LF, held feedback (best of grid)"][reading]["mean"]
        pd = measured["PD Position, a_k = goal"][reading]["mean"]
        expected = expected_random(tip, goal_kind, metric, env.episode_steps)
        sem_paper = measured[RANDOM][reading]["std"] / math.sqrt(PAPER_EPISODES)
        analysis[reading] = {
            "random": rand,
            "random_expected": expected,
            # how many standard errors of a 384-episode mean the paper's random return lies from this reading's
            "paper_random_z": (j_rand_paper - expected) / sem_paper,
            "random_over_paper_random": rand / j_rand_paper,
            "best_controller": best_name, "best": best,
            "floor": floor,  # no controller scores above it: the tip never nearer the goal than |tip - rho|
            "floor_below_paper_best": floor < paper_best,  # no reading may cap returns below what the paper got
            "random_over_best": rand / best,
            # R of PD Position (true goal) with 0 = random, 100 = the torque LF feedback: the same under every
            # reading that only rescales the cost, different where the reading changes the cost's shape
            "R_pd_position_vs_torque_lf": 100.0 * (pd - rand) / (tlf - rand),
        }
    result = {
        "benchmark": "reacher1d_scale",
        "device": f"cpu ({platform.machine()})", "jax": jax.__version__, "episodes": args.episodes,
        "eval_seed": base.eval.seed, "episode_steps": env.episode_steps,
        "fingertip_offset_m": float(offset[0]),
        "paper": {**ref, "random_over_best_evocontrol": j_rand_paper / paper_best,
                  "random_over_pd_position": j_rand_paper / _value(ref["returns"]["pd_position"])[0],
                  "random_over_torque_lf": j_rand_paper / _value(ref["returns"]["torque_lf"])[0],
                  "tip_radius_that_fits_random_squared_circle": math.sqrt(-j_rand_paper / (2 * env.episode_steps))},
        "rebuilt_vs_env_return_max_abs_dev": check,
        "measured": measured,
        "analysis": analysis,
        "feedback_grid": {"kp": FEEDBACK_KP, "kd": FEEDBACK_KD},
        "wall_s": time.time() - t0,
    }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(f"paper: J_random implied by its rows {j_rand_paper:.1f} (rows {', '.join(ref['random']['rows_used'])}; "
          f"outliers {', '.join(ref['random']['outliers']) or 'none'}); PD Position "
          f"{ref['returns']['pd_position']}, torque LF {ref['returns']['torque_lf']}, EvoControl (Full State) "
          f"{ref['returns']['evocontrol-full_state']}; random/best EvoControl {j_rand_paper / paper_best:.1f}")
    short = {RANDOM: "random", "PD Position, a_k = goal": "PD goal",
             "PD Position Kp = 10 (Kd tuned at 1), a_k = goal": "PD Kp10", "PD Position Delta, a_k = goal - q": "Delta",
             "PD Int. Velocity, a_k toward goal": "IntVel", "torque LF, held feedback (best of grid)": "tq LF",
             "torque HF, feedback (best of grid)": "tq HF"}
    head = f"{'reading':<46}" + "".join(f"{s:>9}" for s in short.values()) + f"{'floor':>9}{'E rnd':>9}{'z ppr':>7}{'rnd/best':>9}"
    print(head)
    for reading, a in analysis.items():
        cells = "".join(f"{measured[n][reading]['mean']:>9.2f}" for n in short)
        print(f"{reading:<46}{cells}{a['floor']:>9.2f}{a['random_expected']:>9.2f}"
              f"{a['paper_random_z']:>7.1f}{a['random_over_best']:>9.1f}")
    print(f"wrote {out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
