"""The evaluation protocol of appendix H: N episodes of `episode_steps` low-level steps with distinct seeds,
undiscounted return, mean and 95 % confidence interval (`evoctl.eval.stats`).

The episode keys come from `eval.seed` alone (not the training seed), so every run of a comparison is scored on
the same episodes. rho acts with its mode (the `random` baseline samples uniformly); beta is the final controller.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.eval.stats import ci95
from evoctl.learn.evocontrol import EvoControl, EvoState, evaluation_keys


def policy_and_params(ec: EvoControl, state: EvoState):
    return ec.policy_and_params(state)


def episode_keys(seed: int, episodes: int) -> jax.Array:
    return evaluation_keys(seed, episodes)


def evaluate_returns(ec: EvoControl, state: EvoState, episodes: int, seed: int, batch: int = 128,
                     final_alpha: str | None = None) -> np.ndarray:
    """Returns of `episodes` episodes, evaluated in fixed-size batches (one compiled shape). `final_alpha`: the
    evaluated controller's alpha (`section` or `zero`; default the config's `eval.final_alpha`)."""
    policy, params = policy_and_params(ec, state)
    beta = ec.final_beta(state, final_alpha or ec.cfg.eval.final_alpha)
    bl = ec.bilevel
    run = jax.jit(jax.vmap(lambda k, p, b: bl.episode_return(k, policy, p, b), in_axes=(0, None, None)))
    keys = np.asarray(episode_keys(seed, episodes))
    batch = min(batch, episodes)
    out = []
    for lo in range(0, episodes, batch):
        chunk = keys[lo : lo + batch]
        n = len(chunk)
        if n < batch:
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], batch - n, axis=0)])
        out.append(np.asarray(run(jnp.asarray(chunk), params, beta))[:n])
    return np.concatenate(out)


def trace(ec: EvoControl, state: EvoState, seed: int, final_alpha: str | None = None) -> dict:
    """One recorded evaluation episode (the first of the evaluation seed), for trajectory plots."""
    policy, params = policy_and_params(ec, state)
    key = episode_keys(seed, 1)[0]
    beta = ec.final_beta(state, final_alpha or ec.cfg.eval.final_alpha)
    tr = jax.jit(lambda k: ec.bilevel.episode_trace(k, policy, params, beta))(key)
    return jax.tree_util.tree_map(np.asarray, tr)


def summary(ec: EvoControl, returns: np.ndarray, final_alpha: str | None = None) -> dict:
    cfg = ec.cfg
    final_alpha = final_alpha or cfg.eval.final_alpha
    zero = final_alpha == "zero" and ec.schedule.evocontrol
    return {
        "env": cfg.env,
        "method": cfg.method,
        "variant": cfg.variant if cfg.method == "evocontrol" else None,
        "seed": cfg.seed,
        "kp": cfg.control.kp,
        "episodes": int(returns.size),
        "mean_return": float(np.mean(returns)),
        "ci95": ci95(returns),
        "std_return": float(np.std(returns, ddof=1)) if returns.size > 1 else 0.0,
        "alpha": 0.0 if zero else ec.schedule.final_alpha,
        "final_alpha": final_alpha,
        "returns": [float(r) for r in returns],
    }

