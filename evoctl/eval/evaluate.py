"""The evaluation protocol of appendix H: N episodes of `episode_steps` low-level steps with distinct seeds,
undiscounted return, mean and 95 % confidence interval (`evoctl.eval.stats`).

The episode keys come from `eval.seed` alone (not the training seed), so every run of a comparison is scored on
the same episodes. rho acts with its mode (the `random` baseline samples uniformly); beta is the final controller.

Appendix J.10's ablation replaces a trained EvoControl rho by a uniformly random or an all-zero high-level action
at every high-level step (`rho`: `random`, `zero`; `trained` is rho itself): the low level then gets no
information from the high level, and the return says how much it relied on it.
"""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.eval.stats import ci95
from evoctl.learn import ppo
from evoctl.learn.evocontrol import EvoControl, EvoState, evaluation_keys
from evoctl.runtime.compile import BackgroundCompiled
from evoctl.runtime.units import program_key


RHOS = ("trained", "random", "zero")  # the high-level actions `evoctl eval --rho` evaluates a low level under
RHO_LABELS = {"trained": "trained rho", "random": "random rho (a_k ~ U[-1, 1])", "zero": "zero rho (a_k = 0)"}


def rho_refusal(cfg, rho: str) -> str | None:
    """Why `rho` cannot replace this run's high level (one line), or None where it can."""
    if rho not in RHOS:
        return f"--rho: expected one of {', '.join(RHOS)}, got {rho!r}"
    if rho != "trained" and cfg.method != "evocontrol":
        return (f"--rho {rho}: only for evocontrol runs (it ablates the high level an evolved low level was trained "
                f"with); this run's method is {cfg.method}, whose low level is a fixed law")
    return None


def ablated_policy(params, obs, key):
    """rho replaced (appendix J.10): a ~ U[-1, 1]^n (the `random` baseline's draw) where `params` is 1, a = 0 where
    it is 0. Random and zero are one program: only the parameters differ."""
    return jnp.where(params > 0, ppo.random_policy(params, obs, key), 0.0)


# Compiled evaluation programs, per EvoControl, per what they compute, per high level (`trained`, or `ablated`
# for the random and zero rho alike) and per batch: parameters, beta and keys are arguments, so a second call
# compiles nothing. Where a program cache is configured (the CLI configures one), a program's lowered form is
# stored there too, so a warm `evoctl eval` or `report` skips tracing the episode.
_PROGRAMS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
# Evaluation scores one seed's state, whatever the number of seeds trained beside it (`program_key` drops the seed).
_UNTRACED_BY_EVALUATION = ("seeds",)


def _program(ec: EvoControl, what: str, rho: str, policy, make, batch: int | None = None):
    """The jitted `make(policy)` for (ec, what, rho's kind, batch), built on first use."""
    programs = _PROGRAMS.setdefault(ec, {})
    kind = "trained" if rho == "trained" else "ablated"
    if (what, kind, batch) not in programs:
        key = f"{program_key(ec, _UNTRACED_BY_EVALUATION)} batch={batch}"  # a string: the unit must not hold `ec`
        programs[what, kind, batch] = BackgroundCompiled(make(policy), f"eval_{what}_{kind}", lambda: key)
    return programs[what, kind, batch]


def policy_and_params(ec: EvoControl, state: EvoState, rho: str = "trained"):
    if rho != "trained":
        n = ec.ppo.env.action_size
        return ablated_policy, jnp.full((n,), 1.0 if rho == "random" else 0.0, jnp.float32)
    return ec.policy_and_params(state)


def episode_keys(seed: int, episodes: int) -> jax.Array:
    return evaluation_keys(seed, episodes)


def evaluate_returns(ec: EvoControl, state: EvoState, episodes: int, seed: int, batch: int = 128,
                     final_alpha: str | None = None, rho: str = "trained") -> np.ndarray:
    """Returns of `episodes` episodes, evaluated in fixed-size batches (one compiled shape). `final_alpha`: the
    evaluated controller's alpha (`section` or `zero`; default the config's `eval.final_alpha`); `rho`: the high
    level (`RHOS`)."""
    policy, params = policy_and_params(ec, state, rho)
    beta = ec.final_beta(state, final_alpha or ec.cfg.eval.final_alpha)
    bl = ec.bilevel
    batch = min(batch, episodes)
    run = _program(ec, "returns", rho, policy, lambda pol: jax.jit(
        jax.vmap(lambda k, p, b: bl.episode_return(k, pol, p, b), in_axes=(0, None, None))), batch)
    keys = np.asarray(episode_keys(seed, episodes))
    out = []
    for lo in range(0, episodes, batch):
        chunk = keys[lo : lo + batch]
        n = len(chunk)
        if n < batch:
            chunk = np.concatenate([chunk, np.repeat(chunk[:1], batch - n, axis=0)])
        out.append(np.asarray(run(jnp.asarray(chunk), params, beta))[:n])
    return np.concatenate(out)


def trace(ec: EvoControl, state: EvoState, seed: int, final_alpha: str | None = None, rho: str = "trained") -> dict:
    """One recorded evaluation episode (the first of the evaluation seed), for trajectory plots and replays."""
    policy, params = policy_and_params(ec, state, rho)
    key = episode_keys(seed, 1)[0]
    beta = ec.final_beta(state, final_alpha or ec.cfg.eval.final_alpha)
    bl = ec.bilevel  # (the programs hold the rollout, not `ec`: _PROGRAMS' keys stay collectable)
    run = _program(ec, "trace", rho, policy, lambda pol: jax.jit(lambda k, p, b: bl.episode_trace(k, pol, p, b)))
    tr = run(key, params, beta)
    return jax.tree_util.tree_map(np.asarray, tr)


def summary(ec: EvoControl, returns: np.ndarray, final_alpha: str | None = None, rho: str = "trained") -> dict:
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
        "rho": rho,
        "returns": [float(r) for r in returns],
    }

