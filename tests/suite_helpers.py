"""What the Brax suite tests share: a small config and recorded bi-level episodes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from conftest import constant_policy

from evoctl.config import from_dict
from evoctl.control.bilevel import BetaParams

EPISODE = 40  # low-level steps: 3 high-level steps at G = 16, the last one 8 steps long
HIDDEN = 16


def config(env: str, method: str = "evocontrol", variant: str = "full_state", steps: int = EPISODE):
    return from_dict({"env": env, "method": method, "variant": variant, "control": {"episode_steps": steps},
                      "es": {"hidden": HIDDEN}})


def traces(bl, actions, beta):
    """Recorded episodes (vmapped over keys and constant actions) of the BiLevel `bl`, compiled once per call."""
    keys = jax.random.split(jax.random.PRNGKey(0), len(actions))
    run = jax.jit(jax.vmap(lambda k, a, b: bl.episode_trace(k, constant_policy, a, b), in_axes=(0, 0, None)))
    return jax.device_get(run(keys, actions, beta))


def beta_for(bl, alpha: float) -> BetaParams:
    if bl.beta is None:
        return bl.no_beta()
    return BetaParams(bl.beta.init_flat(jax.random.PRNGKey(1)), jnp.float32(alpha))
