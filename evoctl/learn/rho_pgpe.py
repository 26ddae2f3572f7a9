"""rho trained by PGPE instead of PPO (`high_level: pgpe`, appendix J.8): rho's actor as PGPE's search space.

rho keeps PPO's network (the paper: "the same high-level policy architecture"). PGPE searches the part of it the
deterministic policy reads, the shared trunk and the mean head (`ACTOR`); the critic and log_std stay as
initialised, read by nobody. A member is a pure function of (generation key, index, centre, std) (evoctl.learn.pgpe),
its fitness the mean return of `rollouts` bi-level episodes (evoctl.control.bilevel) with rho acting with its mode,
the same episode keys for every member of a generation (common random numbers), as the low level's ES does.

rho reads raw observations: its observation normaliser is the identity (PPO's statistics come from PPO's own
rollouts, which a PGPE-trained rho has none of).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from evoctl.control.bilevel import BetaParams, BiLevel
from evoctl.learn import pgpe
from evoctl.learn.ppo import RunningStats

ACTOR = ("Dense_0", "Dense_1", "Dense_2")  # ActorCritic's trunk and mean head, in flax's creation order


def actor_flat(params: dict) -> jax.Array:
    """The actor's parameters of PPO's network `params` as one flat float32 vector (the search space)."""
    return ravel_pytree({name: params["params"][name] for name in ACTOR})[0].astype(jnp.float32)


def with_actor(params: dict, flat: jax.Array) -> dict:
    """`params` with the actor's parameters taken from `flat` (`actor_flat`'s layout); the rest unchanged."""
    _, unravel = ravel_pytree({name: params["params"][name] for name in ACTOR})
    return {**params, "params": {**params["params"], **unravel(flat)}}


def identity_normalizer(observation_size: int) -> RunningStats:
    """Mean 0, variance 1: `normalize` returns the observation bit for bit (1 + 1e-8 rounds to 1 in float32)."""
    return RunningStats.create((observation_size,))


def chunk_fitness(bilevel: BiLevel, policy: Callable, cfg: pgpe.PGPEConfig, center, std, gen_key, indices,
                  rho_params, beta: BetaParams, episode_keys) -> jax.Array:
    """Fitness of rho members `indices` with the low level `beta`: a vmap over members of a vmap over episodes of
    one whole-episode scan. `rho_params`: (network parameters, normaliser) whose actor the members replace."""
    params, obs_norm = rho_params
    beta = bilevel.unravel(beta)  # once, outside the members and the low-level loop

    def member_fitness(flat):
        member = (with_actor(params, flat), obs_norm)
        return jnp.mean(jax.vmap(lambda k: bilevel.episode_return(k, policy, member, beta))(episode_keys))

    members = pgpe.member_params(center, std, gen_key, indices, cfg.pop_size)
    return jax.vmap(member_fitness)(members)
