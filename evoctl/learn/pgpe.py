"""Pure-functional PGPE with keyed per-member sampling.

The update is evosax 0.3.2's PGPE (centered-rank shaping, antithetic
mean/std gradients, optax optimiser on the centre, std change clipped to
`std_max_change`), but the population is drawn so that member `i` is a pure
function of `(gen_key, i, center, std)`.  Any slice of the population can
therefore be regenerated on any worker, and `tell` only needs the fitness
vector (not the population) to reproduce the update.

Conventions:
  * fitness is MAXIMISED (episodic return); evosax minimises, so `tell`
    feeds it the negated fitness.
  * keys are raw uint32 `jax.random.PRNGKey` arrays.
  * antithetic layout as in evosax: member `i < P/2` is `center + std*z_i`,
    member `i >= P/2` is `center - std*z_{i-P/2}`, with
    `z_j = normal(fold_in(gen_key, j), (D,))`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from evosax.core.fitness_shaping import centered_rank_fitness_shaping_fn
from flax import struct


class PGPEConfig(NamedTuple):
    """Hyper-parameters (defaults: the paper's EvoJAX settings).

    A NamedTuple so it is hashable and can be a static jit argument.
    """

    pop_size: int = 512
    center_lr: float = 0.05
    std_lr: float = 0.1
    init_std: float = 0.1
    std_max_change: float = 0.2

    @classmethod
    def from_es(cls, es) -> "PGPEConfig":
        """From the config's `es` section (evoctl.config.ESConfig)."""
        return cls(es.pop_size, es.center_lr, es.std_lr, es.init_std, es.std_max_change)


@struct.dataclass
class PGPEState:
    center: jax.Array  # (D,) search-distribution mean
    std: jax.Array  # (D,) per-dimension std
    opt_state: optax.OptState  # Adam state for the centre
    best_params: jax.Array  # (D,) best member ever seen
    best_fitness: jax.Array  # scalar, max finite fitness ever seen (-inf if none)
    generation: jax.Array  # scalar int32, number of tells done


def _optimizer(cfg: PGPEConfig) -> optax.GradientTransformation:
    # EvoJAX's PGPE uses Adam on the centre.
    return optax.adam(cfg.center_lr)


# --------------------------------------------------------------------------
# Keys and sampling
# --------------------------------------------------------------------------


def generation_key(run_key: jax.Array, section, generation) -> jax.Array:
    """Key of one generation: fold_in(fold_in(run_key, section), generation)."""
    return jax.random.fold_in(jax.random.fold_in(run_key, section), generation)


def _noise(gen_key: jax.Array, j, num_dims: int) -> jax.Array:
    """z_j: the base noise vector shared by antithetic pair (j, j + P/2)."""
    return jax.random.normal(jax.random.fold_in(gen_key, j), (num_dims,))


def member_params(
    center: jax.Array,
    std: jax.Array,
    gen_key: jax.Array,
    indices: jax.Array,
    pop_size: int,
) -> jax.Array:
    """Parameters of population members `indices` -> (len(indices), D).

    `pop_size` must be a Python int (it fixes the antithetic split).

    Bitwise reproducible for jitted calls on one backend, whatever the slice.
    Eager calls (or another backend) can differ in the last ulp, because XLA
    fuses `center + std * z` into an FMA under jit; `tell` regenerates
    under jit, so evaluate jitted too if you need exact agreement.
    """
    assert pop_size % 2 == 0, "Population size must be even (antithetic)."
    half = pop_size // 2
    indices = jnp.asarray(indices, dtype=jnp.int32)
    num_dims = center.shape[-1]

    def one(i):
        z = _noise(gen_key, i % half, num_dims)
        # Negating is exact in IEEE, so this matches evosax's
        # `mean + std * concat([z, -z])` bit for bit.
        z = jnp.where(i < half, z, -z)
        return center + std * z

    return jax.vmap(one)(indices)


def ask_slice(
    state: PGPEState, gen_key: jax.Array, start, count: int, pop_size: int
) -> jax.Array:
    """Members `start .. start+count-1` -> (count, D).

    `count` and `pop_size` must be static; `start` may be traced.
    """
    indices = start + jnp.arange(count, dtype=jnp.int32)
    return member_params(state.center, state.std, gen_key, indices, pop_size)


def ask(state: PGPEState, gen_key: jax.Array, pop_size: int) -> jax.Array:
    """Whole population -> (pop_size, D)."""
    return ask_slice(state, gen_key, 0, pop_size, pop_size)


# --------------------------------------------------------------------------
# Init / tell
# --------------------------------------------------------------------------


def init(center: jax.Array, cfg: PGPEConfig = PGPEConfig()) -> PGPEState:
    center = jnp.asarray(center, dtype=jnp.float32)
    assert center.ndim == 1, "center must be a flat (D,) vector"
    return PGPEState(
        center=center,
        std=jnp.full(center.shape, cfg.init_std, dtype=center.dtype),
        # Same as evosax: optimiser state initialised from zeros.
        opt_state=_optimizer(cfg).init(jnp.zeros_like(center)),
        best_params=center,
        best_fitness=jnp.array(-jnp.inf, dtype=jnp.float32),
        generation=jnp.array(0, dtype=jnp.int32),
    )


def shaped_fitness(fitness: jax.Array) -> jax.Array:
    """Centered ranks in evosax's *minimisation* convention (0.5 = worst).

    Fitness is maximised; non-finite values (nan, +inf, -inf) are all mapped to
    nan first, which evosax ranks worst (ties share the average rank).  Without
    this, a +inf (e.g. a broken simulation) would rank *best*.
    """
    loss = jnp.where(jnp.isfinite(fitness), -fitness, jnp.nan)
    return centered_rank_fitness_shaping_fn(None, loss, None, None)


def _pgpe_update(state: PGPEState, plus_half, shaped, cfg: PGPEConfig):
    """evosax 0.3.2 `PGPE._tell` verbatim (on already-shaped fitness), given the population's first half (the
    only part it reads)."""
    p = cfg.pop_size
    z_scaled = plus_half - state.center
    fitness_plus = shaped[: p // 2]
    fitness_minus = shaped[p // 2 :]

    grad_mean = jnp.dot(fitness_plus - fitness_minus, z_scaled) / p

    baseline = jnp.mean(shaped)
    grad_std = (
        jnp.dot(
            fitness_plus + fitness_minus - 2 * baseline,
            (z_scaled**2 - state.std**2) / state.std,
        )
        / p
    )

    updates, opt_state = _optimizer(cfg).update(
        grad_mean, state.opt_state, state.center
    )
    center = optax.apply_updates(state.center, updates)

    # Clip the per-generation std change to +-std_max_change (20%).
    std_max_change = cfg.std_max_change * state.std
    std = jnp.clip(
        state.std - cfg.std_lr * grad_std,
        min=state.std - std_max_change,
        max=state.std + std_max_change,
    )
    return center, std, opt_state


def _finite_stats(fitness: jax.Array) -> dict:
    """mean/max/min/std over finite entries (nan if there are none)."""
    finite = jnp.isfinite(fitness)
    n = jnp.sum(finite)
    safe_n = jnp.maximum(n, 1)
    f0 = jnp.where(finite, fitness, 0.0)
    mean = jnp.sum(f0) / safe_n
    var = jnp.sum(jnp.where(finite, (fitness - mean) ** 2, 0.0)) / safe_n
    none = n == 0
    nan = jnp.array(jnp.nan, fitness.dtype)
    return {
        "fitness_mean": jnp.where(none, nan, mean),
        "fitness_max": jnp.where(none, nan, jnp.max(jnp.where(finite, fitness, -jnp.inf))),
        "fitness_min": jnp.where(none, nan, jnp.min(jnp.where(finite, fitness, jnp.inf))),
        "fitness_std": jnp.where(none, nan, jnp.sqrt(var)),
        "num_nonfinite": fitness.shape[0] - n,
    }


def tell(
    state: PGPEState, gen_key: jax.Array, fitness: jax.Array, cfg: PGPEConfig
) -> tuple[PGPEState, dict]:
    """One PGPE step from the fitness (to maximise) of the `gen_key` population.

    jit with `jax.jit(tell, static_argnames=("cfg",))`.
    """
    fitness = jnp.asarray(fitness, dtype=jnp.float32)
    assert fitness.shape == (cfg.pop_size,), (fitness.shape, cfg.pop_size)
    # Rebuild the population from keys (workers only send back fitness): only its first, "+z" half, which is all
    # the update reads; the generation's best is regenerated alone. Same bits as slicing the whole population
    # (a member is a pure function of its index), at half the noise.
    half = ask_slice(state, gen_key, 0, cfg.pop_size // 2, cfg.pop_size)

    # Best of this generation / ever (non-finite can never be best).
    masked = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
    gen_best = jnp.argmax(masked)
    gen_best_fitness = masked[gen_best]
    improved = gen_best_fitness > state.best_fitness
    best_member = member_params(state.center, state.std, gen_key, gen_best[None], cfg.pop_size)[0]
    best_params = jnp.where(improved, best_member, state.best_params)
    best_fitness = jnp.where(improved, gen_best_fitness, state.best_fitness)

    center, std, opt_state = _pgpe_update(state, half, shaped_fitness(fitness), cfg)
    new_state = state.replace(
        center=center,
        std=std,
        opt_state=opt_state,
        best_params=best_params,
        best_fitness=best_fitness,
        generation=state.generation + 1,
    )
    metrics = _finite_stats(fitness) | {
        "std_mean": jnp.mean(std),
        "best_fitness": best_fitness,
        "gen_best_fitness": gen_best_fitness,
        "gen_best_index": gen_best,
        "generation": state.generation,
    }
    return new_state, metrics
