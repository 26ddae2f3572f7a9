"""Tests for evoctl.learn.pgpe (keyed, pure-functional PGPE)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from evosax.algorithms import PGPE as EvosaxPGPE

from evoctl.learn import pgpe

D = 100
POP = 64
CFG = pgpe.PGPEConfig(pop_size=POP)
RUN_KEY = jax.random.PRNGKey(0)

tell_jit = jax.jit(pgpe.tell, static_argnames=("cfg",))
ask_jit = jax.jit(pgpe.ask, static_argnums=2)


def sphere(x):
    """Maximised: f(x) = -||x||^2 (batched over the leading axis)."""
    return -jnp.sum(x**2, axis=-1)


def _run_pgpe(cfg, num_generations):
    """Full PGPE loop in one scan, so 300 generations compile once and run fast."""

    def step(state, g):
        key = pgpe.generation_key(RUN_KEY, 0, g)
        fit = sphere(pgpe.ask(state, key, cfg.pop_size))
        return pgpe.tell(state, key, fit, cfg)

    state0 = pgpe.init(jnp.ones(D), cfg)
    return jax.jit(lambda s: jax.lax.scan(step, s, jnp.arange(num_generations)))(state0)


# 1. Optimisation ---------------------------------------------------------------


def random_search(fitness_fn, center, cfg, run_key, num_generations, section=0):
    """Random search at PGPE's budget (pop_size * num_generations evaluations): samples around the fixed initial
    `center` with `init_std` through the same keyed sampler and keeps the best. Returns (best_params, best_fitness)."""
    center = jnp.asarray(center, dtype=jnp.float32)
    std = jnp.full(center.shape, cfg.init_std, dtype=center.dtype)
    indices = jnp.arange(cfg.pop_size, dtype=jnp.int32)

    def step(carry, g):
        best_x, best_f = carry
        pop = pgpe.member_params(center, std, pgpe.generation_key(run_key, section, g), indices, cfg.pop_size)
        f = fitness_fn(pop)
        f = jnp.where(jnp.isfinite(f), f, -jnp.inf)
        i = jnp.argmax(f)
        better = f[i] > best_f
        return (jnp.where(better, pop[i], best_x), jnp.where(better, f[i], best_f)), None

    init_carry = (center, jnp.array(-jnp.inf, dtype=jnp.float32))
    (best_x, best_f), _ = jax.lax.scan(step, init_carry, jnp.arange(num_generations))
    return best_x, best_f


def test_pgpe_maximises_sphere_and_beats_random_search():
    gens = 300
    state, metrics = _run_pgpe(CFG, gens)
    start = float(sphere(jnp.ones(D)))  # -100
    center_f = float(sphere(state.center))
    best_f = float(state.best_fitness)

    rs_x, rs_f = jax.jit(
        lambda: random_search(sphere, jnp.ones(D), CFG, RUN_KEY, gens, section=1)
    )()
    rs_f = float(rs_f)

    assert np.isfinite(center_f) and np.isfinite(best_f)
    # Much better than the start: within 1% of the initial loss.
    assert center_f > 0.01 * start, (center_f, start)
    assert best_f > 0.01 * start, (best_f, start)
    # Random search at the same budget (64 * 300 evals) stays near the start.
    assert rs_f < 0.5 * start, rs_f
    assert best_f > rs_f and center_f > rs_f
    # best_fitness really is the fitness of best_params, and is monotone.
    np.testing.assert_allclose(float(sphere(state.best_params)), best_f, rtol=1e-5)
    assert np.all(np.diff(np.asarray(metrics["best_fitness"])) >= 0)
    np.testing.assert_allclose(float(sphere(rs_x)), rs_f, rtol=1e-5)


# 2. Slice invariance -------------------------------------------------------------


@pytest.mark.parametrize("sizes", [(POP,), (23, POP - 23), (5, 40, POP - 45)])
def test_ask_slices_concatenate_to_full_population(sizes):
    state = pgpe.init(jnp.linspace(-1.0, 1.0, D), CFG)
    # Non-uniform std so a sign/indexing mistake can't hide.
    state = state.replace(std=jnp.linspace(0.05, 0.3, D))
    key = pgpe.generation_key(RUN_KEY, 3, 7)
    full = np.asarray(jax.jit(pgpe.ask, static_argnums=2)(state, key, POP))

    slice_fn = jax.jit(pgpe.ask_slice, static_argnums=(3, 4))
    parts, start = [], 0
    for n in sizes:
        parts.append(np.asarray(slice_fn(state, key, start, n, POP)))
        start += n
    assert np.array_equal(np.concatenate(parts), full)

    # Arbitrary index sets (shuffled) give the same rows too.
    idx = np.random.default_rng(0).permutation(POP)[:17]
    member_jit = jax.jit(pgpe.member_params, static_argnums=4)
    rows = member_jit(state.center, state.std, key, jnp.asarray(idx), POP)
    assert np.array_equal(np.asarray(rows), full[idx])
    # Un-jitted it may differ by an ulp (XLA fuses c + s*z into an FMA), no more.
    eager = pgpe.member_params(state.center, state.std, key, jnp.asarray(idx), POP)
    np.testing.assert_allclose(np.asarray(eager), full[idx], rtol=1e-6, atol=1e-6)

    # Antithetic layout: member i and i + P/2 are mirrored around the centre.
    half = POP // 2
    np.testing.assert_allclose(
        full[:half] - np.asarray(state.center),
        np.asarray(state.center) - full[half:],
        atol=1e-6,
    )
    # Different generation keys give different populations.
    other = pgpe.ask(state, pgpe.generation_key(RUN_KEY, 3, 8), POP)
    assert not np.allclose(np.asarray(other), full)


# 3. Same update as evosax ----------------------------------------------------------


def _evosax(cfg, center):
    es = EvosaxPGPE(
        population_size=cfg.pop_size,
        solution=jnp.zeros(center.shape[0]),
        optimizer=optax.adam(cfg.center_lr),
    )
    params = es.default_params.replace(
        std_init=cfg.init_std, std_lr=cfg.std_lr, std_max_change=cfg.std_max_change
    )
    return es, params, es.init(jax.random.PRNGKey(1), center, params)


def test_tell_matches_evosax_pgpe():
    cfg = pgpe.PGPEConfig(pop_size=POP)
    center = jnp.linspace(-2.0, 2.0, D)
    state = pgpe.init(center, cfg)
    es, params, es_state = _evosax(cfg, center)

    # Several generations so the Adam moments and std are non-trivial.
    for g in range(6):
        key = pgpe.generation_key(RUN_KEY, 0, g)
        pop = ask_jit(state, key, POP)
        fit = sphere(pop) + jnp.sin(3.0 * pop[:, 0])  # arbitrary, tie-free

        state, _ = tell_jit(state, key, fit, cfg)
        # evosax minimises, and takes the population explicitly.
        es_state, _ = es.tell(jax.random.PRNGKey(2), pop, -fit, es_state, params)

        assert np.array_equal(np.asarray(state.center), np.asarray(es_state.mean))
        assert np.array_equal(np.asarray(state.std), np.asarray(es_state.std))
        for a, b in zip(
            jax.tree_util.tree_leaves(state.opt_state),
            jax.tree_util.tree_leaves(es_state.opt_state),
        ):
            assert np.array_equal(np.asarray(a), np.asarray(b))
        # Our best (maximised) is evosax's best (minimised), negated.
        assert float(state.best_fitness) == -float(es_state.best_fitness)
        assert np.array_equal(
            np.asarray(state.best_params), np.asarray(es_state.best_solution)
        )
        assert int(state.generation) == g + 1
    # And the test really moved things.
    assert not np.allclose(np.asarray(state.center), np.asarray(center))
    assert not np.allclose(np.asarray(state.std), cfg.init_std)


# 4. Non-finite fitness ---------------------------------------------------------------


def test_nonfinite_fitness_ranks_worst_and_is_counted():
    cfg = pgpe.PGPEConfig(pop_size=8)
    state = pgpe.init(jnp.zeros(4), cfg)
    key = pgpe.generation_key(RUN_KEY, 0, 0)
    fit = jnp.array([1.0, jnp.nan, 3.0, jnp.inf, -2.0, -jnp.inf, 0.5, 2.0])
    bad = ~np.isfinite(np.asarray(fit))

    shaped = np.asarray(pgpe.shaped_fitness(fit))  # minimisation: larger = worse
    assert shaped[bad].min() > shaped[~bad].max()
    # Finite entries keep their order: higher fitness -> lower (better) shaped value.
    order = np.argsort(-np.asarray(fit)[~bad])
    assert np.all(np.diff(shaped[~bad][order]) > 0)

    new_state, m = tell_jit(state, key, fit, cfg)
    assert int(m["num_nonfinite"]) == 3
    finite = np.asarray(fit)[~bad]
    np.testing.assert_allclose(float(m["fitness_mean"]), finite.mean(), rtol=1e-6)
    np.testing.assert_allclose(float(m["fitness_std"]), finite.std(), rtol=1e-6)
    assert float(m["fitness_max"]) == 3.0 and float(m["fitness_min"]) == -2.0
    # +inf must not be taken as the best member.
    assert float(new_state.best_fitness) == 3.0 and int(m["gen_best_index"]) == 2
    pop = ask_jit(state, key, cfg.pop_size)
    assert np.array_equal(np.asarray(new_state.best_params), np.asarray(pop[2]))
    assert np.all(np.isfinite(np.asarray(new_state.center)))
    assert np.all(np.isfinite(np.asarray(new_state.std)))

    # Same update as evosax given nan for the failed members.
    es, params, es_state = _evosax(cfg, jnp.zeros(4))
    loss = jnp.where(jnp.isfinite(fit), -fit, jnp.nan)
    es_state, _ = es.tell(jax.random.PRNGKey(2), pop, loss, es_state, params)
    assert np.array_equal(np.asarray(new_state.center), np.asarray(es_state.mean))
    assert np.array_equal(np.asarray(new_state.std), np.asarray(es_state.std))

    # All members failed: nothing is "best", stats are nan, state stays finite.
    s2, m2 = tell_jit(state, key, jnp.full(8, jnp.nan), cfg)
    assert int(m2["num_nonfinite"]) == 8
    assert np.isnan(float(m2["fitness_mean"]))
    assert float(s2.best_fitness) == -np.inf
    assert np.all(np.isfinite(np.asarray(s2.center)))


# 5. Std clipping -------------------------------------------------------------------


def test_std_change_clipped_to_20_percent():
    # A huge std learning rate makes the raw step far larger than 20%.
    cfg = pgpe.PGPEConfig(pop_size=POP, std_lr=1e4)
    state = pgpe.init(jnp.ones(D), cfg)
    for g in range(3):
        key = pgpe.generation_key(RUN_KEY, 0, g)
        fit = sphere(pgpe.ask(state, key, POP))
        new_state, m = tell_jit(state, key, fit, cfg)
        ratio = np.asarray(new_state.std) / np.asarray(state.std)
        assert np.all(ratio >= 0.8 - 1e-6) and np.all(ratio <= 1.2 + 1e-6)
        # The clip is active (both bounds hit somewhere), so the test can fail.
        assert np.isclose(ratio, 0.8, atol=1e-5).any()
        assert np.isclose(ratio, 1.2, atol=1e-5).any()
        np.testing.assert_allclose(float(m["std_mean"]), new_state.std.mean(), rtol=1e-6)
        state = new_state


def test_init_and_keys():
    state = pgpe.init(jnp.ones(D))
    assert state.std.shape == (D,) and np.allclose(np.asarray(state.std), 0.1)
    assert float(state.best_fitness) == -np.inf and int(state.generation) == 0
    k = pgpe.generation_key(RUN_KEY, 2, 5)
    expected = jax.random.fold_in(jax.random.fold_in(RUN_KEY, 2), 5)
    assert k.dtype == jnp.uint32 and np.array_equal(np.asarray(k), np.asarray(expected))
    assert pgpe.PGPEConfig() == (512, 0.05, 0.1, 0.1, 0.2)
