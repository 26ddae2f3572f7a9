"""Algorithm 2 as a state machine: schedule, slice-invariant fitness, alpha = 1 semantics, learning, variants."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax.flatten_util import ravel_pytree

from evoctl.config import ConfigError, load_config
from evoctl.control.lowlevel import VARIANTS, InputNorm
from evoctl.learn import pgpe
from evoctl.learn.evocontrol import EvoControl
from evoctl.learn.schedule import DONE, ES_PHASE, Schedule, read_progress
from evoctl.runtime.units import units_for
from evoctl.training import InProcessExecutor, advance, run_to_end


def tiny(*overrides):
    return load_config("configs/tiny.yaml", list(overrides))


def step(units, state):
    return advance(units, state, InProcessExecutor(units))


@pytest.fixture(scope="module")
def units():
    return units_for(tiny())


@pytest.fixture(scope="module")
def es_state(units):
    """A state at the start of section 1's ES phase (alpha = 0.75), after the real PPO phases before it."""
    state = units.init()
    while not (int(state.section) == 1 and int(state.phase) == ES_PHASE):
        state, _, _ = step(units, state)
    return state


def test_alpha_schedule():
    def schedule(*overrides):
        return Schedule.from_config(tiny(*overrides), 16, 96)

    ec8 = schedule("es.sections=8")
    assert [float(ec8.alpha(k)) for k in range(8)] == pytest.approx([1 - k / 8 for k in range(8)])
    assert ec8.alphas == pytest.approx([1 - k / 8 for k in range(8)])
    assert ec8.final_alpha == pytest.approx(1 / 8)
    none = schedule("es.anneal=none")
    assert float(none.alpha(0)) == 0.0 and none.final_alpha == 0.0
    assert float(schedule("method=pd_position").alpha(0)) == 1.0


def test_under_before_es_ppo_keeps_the_blend_the_last_es_evolved(units, es_state):
    """`es.alpha_step: before_es` (line 21's beta, built before line 22 steps alpha): section k's PPO acts with
    alpha_{k-1}, the blend section k-1's ES evolved beta_NN at, and its ES steps to alpha_k; the default steps alpha
    at the section's start, so PPO meets each new alpha first. The ES phases and the final controller are the same."""
    default = EvoControl.from_config(tiny())
    before = EvoControl.from_config(tiny("es.alpha_step=before_es"))
    K = before.schedule.sections
    assert before.schedule.alphas == default.schedule.alphas and before.schedule.final_alpha == pytest.approx(1 / K)
    # es_state: section 1's ES, at alpha_1. The PPO phase before it: alpha_1 by default, alpha_0 = 1 under before_es.
    ppo_end = es_state.replace(phase=jnp.int32(0), step=jnp.int32(default.schedule.updates_per_section))
    assert np.array_equal(default.start_es(ppo_end).alpha, es_state.alpha)
    started = before.start_es(ppo_end.replace(alpha=jnp.float32(1.0)))
    assert np.array_equal(started.alpha, es_state.alpha) and float(started.alpha) == pytest.approx(1 - 1 / K)
    # Section 2's PPO: alpha_2 by default; under before_es alpha_1, to the bit.
    assert float(default.end_section(es_state, True, False).alpha) == pytest.approx(1 - 2 / K)
    assert np.array_equal(before.end_section(started, True, False).alpha, started.alpha)
    # Section 0 (alpha = 1, no ES) hands section 1's PPO alpha = 1 under before_es.
    # tiny()'s initial state, compiled: alpha_step plays no part in it, and init_rho run eagerly compiles its env
    # resets op by op (about 40 s of CPU)
    at_start = units.init()
    assert float(before.end_section(at_start, False, False).alpha) == 1.0


def test_init_center_zeros_starts_pgpe_at_zero_and_ppo_from_the_network(units):
    """`es.init_center: zeros` (EvoJAX's PGPE without initial parameters): PGPE's centre and beta_NN start at 0, so
    the centre's command is the middle of the actuator range; beta_NN's PPO (J.1) keeps flax's initialisers."""
    zeros = EvoControl.from_config(tiny("es.init_center=zeros"))
    state = jax.jit(zeros.init_rho)()
    assert not np.any(np.asarray(state.beta_flat)) and not np.any(np.asarray(state.pgpe.center))
    beta, joints = zeros.bilevel.beta, zeros.bilevel.beta.joints
    obs = jnp.ones(beta.input_size)
    e = jnp.ones(joints.n)
    middle = (np.asarray(joints.ctrl_low) + np.asarray(joints.ctrl_high)) / 2
    assert np.allclose(beta.command(beta.unravel(state.beta_flat), obs, e, e), middle)
    network = units.init()  # tiny()'s init_rho, compiled
    assert np.any(np.asarray(network.beta_flat))
    j1 = jax.jit(EvoControl.from_config(tiny("es.init_center=zeros", "low_level=ppo")).init_rho)()
    assert np.array_equal(np.asarray(j1.beta_flat), np.asarray(network.beta_flat))


def test_obs_norm_takes_the_pd_statistics_once_and_beta_nn_reads_standardised_inputs(units, es_state):
    """`es.obs_norm: first_es`: the first ES phase that evolves beta_NN (alpha < 1) takes the mean and variance of
    beta_NN's observation over its first generation's episodes under the PD law, once; beta_NN then reads
    (obs - mean) / std, which for inputs inside the clip is the raw-input network with its first layer folded."""
    ec = EvoControl.from_config(tiny("es.obs_norm=first_es"))
    bl, G, steps = ec.bilevel, ec.bilevel.G, ec.bilevel.episode_steps
    start_es = jax.jit(ec.start_es)
    initial = jax.jit(ec.init_rho)()
    assert float(initial.beta_norm.count) == 0
    at_one = start_es(initial)  # section 0: alpha = 1 evolves nothing, no statistics yet
    assert float(at_one.beta_norm.count) == 0
    before = es_state.replace(phase=jnp.zeros((), jnp.int32), beta_norm=InputNorm.empty(bl.beta.input_size))
    norm = start_es(before).beta_norm
    assert float(norm.count) == ec.cfg.es.rollouts * steps  # Reacher 1D never terminates: every step counts
    # the last input is i/G, uniform over a window's G steps (96 steps: 6 whole windows of 16)
    assert float(norm.mean[-1]) == pytest.approx((G - 1) / (2 * G), rel=1e-6)
    assert float(norm.var[-1]) == pytest.approx((G * G - 1) / (12 * G * G), rel=1e-5)
    again = start_es(es_state.replace(phase=jnp.zeros((), jnp.int32), beta_norm=norm, section=es_state.section + 1))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(again.beta_norm),
                                                      jax.tree_util.tree_leaves(norm)))  # taken once, kept

    # Standardised inputs = the folded first layer on raw ones (a wide std keeps every input inside the clip), on the
    # paths the product takes: the ES members' fitness (Units, as a worker scores a chunk; std 0, so every member is
    # the centre) and the evaluation (the trained controller).
    mean = jnp.linspace(-0.3, 0.3, bl.beta.input_size)
    wide = InputNorm(mean, jnp.full_like(mean, 400.0), jnp.ones(()))
    params = bl.beta.unravel(es_state.beta_flat)
    first = params["params"]["Dense_0"]
    kernel = first["kernel"] / 20.0
    folded = {"params": {**params["params"], "Dense_0": {"kernel": kernel, "bias": first["bias"] - mean @ kernel}}}
    folded_flat = ravel_pytree(folded)[0]
    P = ec.cfg.es.pop_size
    centre = dict(units.es_inputs(es_state), std=np.zeros_like(es_state.pgpe.std))
    normed = units_for(tiny("es.obs_norm=first_es")).slice_fitness(
        dict(centre, center=np.asarray(es_state.beta_flat), beta_norm=jax.device_get(wide)), 0, P)
    raw_folded = units.slice_fitness(dict(centre, center=np.asarray(folded_flat)), 0, P)
    np.testing.assert_allclose(normed, raw_folded, rtol=1e-4)
    assert not np.allclose(normed, units.slice_fitness(dict(centre, center=np.asarray(es_state.beta_flat)), 0, P))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    evaluate = jax.jit(ec.evaluation_returns)
    np.testing.assert_allclose(evaluate(es_state.replace(beta_norm=wide), keys),
                               evaluate(es_state.replace(beta_flat=folded_flat), keys), rtol=1e-4)


@pytest.mark.parametrize("overrides", [["method=pd_position"], ["low_level=ppo"]])
def test_obs_norm_is_refused_where_pgpe_evolves_no_beta_nn(overrides):
    with pytest.raises(ConfigError) as err:
        tiny("es.obs_norm=first_es", *overrides)
    assert str(err.value).startswith("es.obs_norm: ") and "\n" not in str(err.value)


def test_state_machine_follows_the_schedule(units):
    seen = []
    state = run_to_end(units, on_unit=lambda s, kind, m: seen.append((int(s.section), kind, float(s.alpha))))
    assert int(state.phase) == DONE
    schedule = units.ec.schedule
    K, N, G = schedule.sections, schedule.updates_per_section, schedule.generations
    for k in range(K):
        kinds = [kind for (sec, kind, _) in seen if sec == k and kind in ("ppo", "es")]
        alphas = [a for (sec, kind, a) in seen if sec == k and kind in ("ppo", "es")]
        assert alphas == pytest.approx([1 - k / K] * len(alphas))
        # Section 0 runs at alpha = 1: its generations are skipped (fitness cannot depend on beta_NN).
        assert kinds == ["ppo"] * N + (["es"] * G if k > 0 else [])
    assert float(state.alpha) == pytest.approx(schedule.final_alpha)
    assert read_progress(schedule, state)[0]["units_done"] == schedule.units_total


def test_fitness_is_identical_however_the_population_is_sliced(units, es_state):
    ec = units
    inputs = units.es_inputs(es_state)
    P = units.ec.cfg.es.pop_size
    one = ec.slice_fitness(inputs, 0, P)
    two = np.concatenate([ec.slice_fitness(inputs, 0, 3), ec.slice_fitness(inputs, 3, P - 3)])
    three = np.concatenate([ec.slice_fitness(inputs, 0, 1), ec.slice_fitness(inputs, 1, 5), ec.slice_fitness(inputs, 6, P - 6)])
    assert np.isfinite(one).all() and np.ptp(one) > 0
    assert np.array_equal(one, two) and np.array_equal(one, three)
    updates = [units.tell(es_state, jnp.asarray(f))[0] for f in (one, two, three)]
    for u in updates[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(updates[0].pgpe), jax.tree_util.tree_leaves(u.pgpe)):
            assert np.array_equal(np.asarray(a), np.asarray(b))


def test_member_fitness_is_a_pure_function_of_its_index(units, es_state):
    """Member i's fitness depends on (run key, section, generation, i) only: evaluate it alone and in a batch."""
    ec = units
    inputs = ec.es_inputs(es_state)
    full = ec.slice_fitness(inputs, 0, ec.ec.cfg.es.pop_size)
    assert ec.slice_fitness(inputs, 5, 1)[0] == full[5]


def test_at_alpha_one_beta_nn_cannot_change_the_rollout(units, es_state):
    ec = units
    inputs = dict(ec.es_inputs(es_state), alpha=np.float32(1.0))
    fitness = ec.slice_fitness(inputs, 0, ec.ec.cfg.es.pop_size)
    assert np.all(fitness == fitness[0]), fitness
    at_075 = ec.slice_fitness(ec.es_inputs(es_state), 0, ec.ec.cfg.es.pop_size)
    assert np.ptp(at_075) > 0


def test_pick_best_takes_the_best_member_and_center_the_centre(es_state):
    """From section 1's ES phase to its end (the shared state: no PPO phase replayed): `best` hands the next
    section the best noisy member of the section's generations, `center` the PGPE centre."""
    final = {}
    for pick in ("best", "center"):
        units = units_for(tiny(f"es.pick={pick}"))
        state = es_state
        while int(state.section) == 1:
            before_end = state
            state, kind, _ = step(units, state)
            assert kind in ("es", "section")  # its generations, then the section's end
        expected = before_end.section_best if pick == "best" else before_end.pgpe.center
        assert np.array_equal(np.asarray(state.beta_flat), np.asarray(expected))
        final[pick] = np.asarray(state.beta_flat)
    assert not np.array_equal(final["best"], final["center"])


def test_evolution_raises_mean_fitness():
    """Two sections: section 0 trains rho over the PD controller, section 1 evolves beta_NN at alpha = 0.5.

    The fixed-goal episodes (appendix I.1's setup) make every generation score the same episode, so the change
    in mean fitness is the population's doing, not a luckier draw of goals (with random goals and 2 rollouts a
    generation's mean moves by +-2 from the episodes alone)."""
    units = units_for(tiny("es.sections=2", "es.generations=12", "seed=1", "env_options.fixed_goal=true"))
    fitness = []
    run_to_end(units, on_unit=lambda s, kind, m: fitness.append(float(m["fitness_mean"])) if kind == "es" else None)
    assert len(fitness) == 12
    first, last = np.mean(fitness[:3]), np.mean(fitness[-3:])
    print(f"mean fitness: first generations {first:.3f}, last {last:.3f}")
    assert last > first


# CI runs Full State here (PGPE's update is the same for every variant); every variant's beta_NN also drives a
# suite env's bilevel rollout in CI (test_brax_suite's COMBOS). The others: -m slow.
@pytest.mark.parametrize("variant", [v if v == "full_state" else pytest.param(v, marks=pytest.mark.slow)
                                     for v in VARIANTS])
def test_every_variant_runs_one_generation(variant):
    units = units_for(tiny(f"variant={variant}"))
    ec = units.ec
    # Jump straight to section 1's ES phase (alpha = 0.75): PPO is not what this test is about. rho's state does not
    # depend on the variant, so the shared tiny state is reused with this variant's beta_NN (saves a compile each).
    flat = ec.bilevel.beta.init_flat(jax.random.PRNGKey(2))
    base = units_for(tiny()).init()
    state = base.replace(section=jnp.int32(1), alpha=ec.schedule.alpha(1), beta_flat=flat, section_best=flat,
                         pgpe=pgpe.init(flat, ec.pgpe_cfg))
    state = units.start_es(state)
    state, kind, metrics = step(units, state)
    assert kind == "es" and int(state.step) == 1
    assert np.isfinite(float(metrics["fitness_mean"])) and int(metrics["num_nonfinite"]) == 0
    assert not np.array_equal(np.asarray(state.pgpe.center), np.asarray(flat))
    assert state.beta_flat.shape == (ec.num_params,) and ec.num_params > 0


def test_generation_key_layout(units, es_state):
    k = units.ec.generation_key(es_state)
    expected = pgpe.generation_key(jax.random.fold_in(es_state.run_key, 3), 1, 0)
    assert np.array_equal(np.asarray(k), np.asarray(expected))
