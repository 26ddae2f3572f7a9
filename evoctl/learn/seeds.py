"""Algorithm 2 for several training seeds at once: each of EvoControl's transitions vmapped over a leading seed
axis of the state (as PureJaxRL trains many seeds by vmapping its `train`).

The seeds share one schedule, so their states move in lockstep: the same section, phase and step at every unit,
and one compiled program runs them all. Seed s's state is `seed_state(state, s)`, an ordinary single-seed
EvoState (its run key is PRNGKey(seed), as in a run trained alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from evoctl.learn.evocontrol import EvoControl, EvoState


@dataclass(frozen=True, eq=False)
class SeedBatch:
    ec: EvoControl

    def init(self, seeds: jax.Array) -> EvoState:
        """Every seed's initial state; `seeds` (int32, one per seed) is an input, so one program serves any seeds."""
        return jax.vmap(self.ec.init)(jnp.asarray(seeds, jnp.int32))

    def init_rho(self, seeds: jax.Array) -> EvoState:
        return jax.vmap(self.ec.init_rho)(jnp.asarray(seeds, jnp.int32))

    def add_low_level(self, state: EvoState) -> EvoState:
        return jax.vmap(self.ec.add_low_level)(state)

    def ppo_episode_starts(self, state: EvoState) -> tuple:
        return jax.vmap(self.ec.ppo_episode_starts)(state)

    def ppo_update(self, state: EvoState, starts: tuple):
        return jax.vmap(self.ec.ppo_update)(state, starts)

    def low_level_update(self, state: EvoState):
        return jax.vmap(self.ec.low_level_update)(state)

    def start_es(self, state: EvoState) -> EvoState:
        return jax.vmap(self.ec.start_es)(state)

    def es_inputs(self, state: EvoState) -> dict:
        return jax.vmap(self.ec.es_inputs)(state)

    def chunk_fitness(self, center, std, gen_key, indices, rho_params, alpha, beta_norm=None) -> jax.Array:
        """(seeds, len(indices)): the same member indices of every seed's own generation."""
        return jax.vmap(self.ec.chunk_fitness, in_axes=(0, 0, 0, None, 0, 0, 0))(center, std, gen_key, indices,
                                                                                  rho_params, alpha, beta_norm)

    def tell(self, state: EvoState, fitness: jax.Array):
        return jax.vmap(self.ec.tell)(state, fitness)

    def rho_es_inputs(self, state: EvoState) -> dict:
        return jax.vmap(self.ec.rho_es_inputs)(state)

    def rho_chunk_fitness(self, center, std, gen_key, indices, rho_params, beta_flat, alpha,
                          beta_norm=None) -> jax.Array:
        """(seeds, len(indices)), as `chunk_fitness`."""
        return jax.vmap(self.ec.rho_chunk_fitness, in_axes=(0, 0, 0, None, 0, 0, 0, 0))(
            center, std, gen_key, indices, rho_params, beta_flat, alpha, beta_norm)

    def rho_tell(self, state: EvoState, fitness: jax.Array):
        return jax.vmap(self.ec.rho_tell)(state, fitness)

    def end_section(self, state: EvoState, evolved: bool, done: bool) -> EvoState:
        return jax.vmap(lambda s: self.ec.end_section(s, evolved, done))(state)

    def evaluation_returns(self, state: EvoState, keys: jax.Array) -> jax.Array:
        """(seeds, len(keys)): every seed's controller on the same evaluation episodes."""
        return jax.vmap(self.ec.evaluation_returns, in_axes=(0, None))(state, keys)


def seed_state(state, i: int):
    """Seed i's state (or metrics) out of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], state)


def stack(states: list):
    """Single-seed states (or metrics) stacked into a batched pytree."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
