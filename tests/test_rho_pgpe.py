"""rho trained by PGPE instead of PPO (appendix J.8, `high_level: pgpe`): the search space is rho's actor, a
member's fitness is a pure function of the generation's inputs and its index (so the population can be split
anywhere), the parameters change and rho acts with the PGPE centre, and a run checkpointed mid-phase resumes to the
bits of the run that never stopped. One tiny config (a fixed PD position controller, 2 sections x 2 generations of
8 members) compiled once for the module."""

from __future__ import annotations

import signal
from pathlib import Path

import jax
import numpy as np
import pytest
from bits import assert_same_bits

from evoctl import cli
from evoctl.config import load_config
from evoctl.io.metrics import read_metrics
from evoctl.learn import rho_pgpe
from evoctl.learn.rho_pgpe import ACTOR
from evoctl.runtime.units import RHO, units_for
from evoctl.training import Run, run_to_end
from evoctl.training.stop import Interrupted

TINY = Path(__file__).resolve().parents[1] / "configs" / "ablations" / "tiny-rho_pgpe.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(TINY)


@pytest.fixture(scope="module")
def units(cfg):
    return units_for(cfg)


@pytest.fixture(scope="module")
def reference(units):
    """The uninterrupted run: (initial state, final state, every unit's (kind, metrics))."""
    seen = []
    final = run_to_end(units, on_unit=lambda s, kind, m: seen.append((kind, jax.device_get(m))))
    return units.init(), final, seen


def test_the_search_space_is_the_actor_and_nothing_else(reference):
    params = reference[0].ppo.params
    flat = rho_pgpe.actor_flat(params)
    assert flat.shape == (sum(x.size for name in ACTOR for x in jax.tree_util.tree_leaves(params["params"][name])),)
    moved = rho_pgpe.with_actor(params, flat + 1.0)
    assert np.array_equal(rho_pgpe.actor_flat(moved), flat + 1.0)
    for name, layer in params["params"].items():  # the critic and log_std are kept; every actor layer moved
        same = all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(layer),
                                                        jax.tree_util.tree_leaves(moved["params"][name])))
        assert same == (name not in ACTOR), name


def test_rho_is_trained_by_pgpe_and_acts_with_the_centre(cfg, reference):
    init, final, seen = reference
    generations = cfg.es.sections * cfg.rho_es.generations
    assert [kind for kind, _ in seen] == ["rho_es", "rho_es", "phase", "section"] * cfg.es.sections
    assert int(final.rho_pgpe.generation) == generations
    fitness = [m for kind, m in seen if kind == "rho_es"]
    assert all(np.isfinite(m["fitness_mean"]) and m["fitness_max"] > m["fitness_min"] for m in fitness)
    # rho's actor is the PGPE centre, which moved; the rest of the network is as initialised.
    assert np.array_equal(rho_pgpe.actor_flat(final.ppo.params), final.rho_pgpe.center)
    assert not np.allclose(final.rho_pgpe.center, init.rho_pgpe.center)
    assert np.array_equal(final.ppo.params["params"]["Dense_3"]["kernel"], init.ppo.params["params"]["Dense_3"]["kernel"])
    # Raw observations: the normaliser is the identity, and no PPO update ran.
    assert np.all(final.ppo.obs_norm.mean == 0) and np.all(final.ppo.obs_norm.var == 1)
    assert int(final.ppo.update_step) == 0


def test_rho_fitness_is_the_same_however_the_population_is_split(cfg, units, reference):
    inputs = units.es_inputs(reference[0], RHO)
    P = cfg.rho_es.pop_size
    whole = units.slice_fitness(inputs, 0, P, RHO)
    parts = np.concatenate([units.slice_fitness(inputs, 0, 3, RHO), units.slice_fitness(inputs, 3, 4, RHO),
                            units.slice_fitness(inputs, 7, 1, RHO)])
    assert whole.shape == (P,) and np.ptp(whole) > 0
    assert np.array_equal(whole, parts)
    first = reference[2][0][1]  # the first generation's metrics: the in-process population's fitness
    assert (first["fitness_max"], first["fitness_min"]) == (whole.max(), whole.min())


def test_a_run_stopped_mid_phase_resumes_bitwise(cfg, reference, tmp_path):
    run_dir = tmp_path / "run"
    asked = []

    def stop_after_one_unit():  # asked before the initial state, then before each unit
        asked.append(1)
        return signal.SIGTERM if len(asked) == 3 else None

    with pytest.raises(Interrupted):
        Run.create(run_dir, cfg).train(should_stop=stop_after_one_unit)
    run, state, warnings = Run.open(run_dir)
    assert state is not None and not warnings
    assert run.progress(state)["units_done"] == 1 and int(state.rho_pgpe.generation) == 1  # inside rho's phase
    final = run.train(state)
    assert_same_bits(reference[1], final)
    _, opened, _ = Run.open(run_dir)
    assert_same_bits(reference[1], opened)  # the last checkpoint holds rho's PGPE state too
    logged = {r["step"] for r in read_metrics(run_dir, kind="rho_es", name="fitness_mean")}
    assert logged == {1, 2, 3, 4}, "each of rho's generations logged once, also across the resume"


def test_a_pgpe_trained_baseline_goes_to_the_ray_service(cfg, monkeypatch):
    """A fixed-controller baseline has a population to farm out once rho is PGPE's (a PPO one runs in-process)."""
    started = []
    from evoctl.service import driver

    monkeypatch.setattr(driver.RayExecutor, "start", classmethod(lambda c, cfg, **kw: started.append(cfg) or "ray"))
    args = type("Args", (), {})()
    assert cli.executor_for(cfg, args) == "ray" and started == [cfg]
    ppo = cfg.model_copy(update={"high_level": "ppo"})
    assert cli.executor_for(ppo, args) != "ray"


@pytest.mark.slow
def test_inside_evocontrol_each_section_evolves_rho_then_beta_nn():
    """EvoControl with a PGPE-trained rho (Table 27): each section evolves rho with beta frozen, then (alpha < 1)
    beta_NN with rho acting with its centre; the low level's ES is EvoControl's own. Slow: two more compiles (rho's
    chunk with beta_NN in the loop, and beta_NN's); the fast tests above cover rho's PGPE over a fixed controller."""
    cfg = load_config(TINY, ["method=evocontrol", "es.generations=1", "es.pop_size=4", "es.rollouts=1", "es.chunk=4",
                             "es.hidden=8"])
    units = units_for(cfg)
    seen = []
    final = run_to_end(units, on_unit=lambda s, kind, m: seen.append(kind))
    assert seen == ["rho_es", "rho_es", "phase", "section", "rho_es", "rho_es", "phase", "es", "section"]
    init = units.init()
    assert not np.array_equal(final.beta_flat, init.beta_flat), "beta_NN evolved in section 1 (alpha = 0.5)"
    assert np.array_equal(rho_pgpe.actor_flat(final.ppo.params), final.rho_pgpe.center)
    assert int(final.rho_pgpe.generation) == 4 and int(final.pgpe.generation) == 1


@pytest.mark.slow
def test_ray_workers_split_rhos_population_to_the_in_process_bits(cfg, units, reference, tmp_path):
    """rho's population farmed out to two ES workers (a local Ray): the same fitness bits as in-process, and a whole
    run through the Ray executor ends at the in-process run's state. Slow: Ray and two workers' compiles."""
    import ray

    from evoctl.service.driver import RayExecutor
    from evoctl.service.workers import ESWorkerPool

    ray.init(num_cpus=2, include_dashboard=False)
    pool = ESWorkerPool(cfg, workers=2)
    try:
        assert pool.wait_ready(2, 300) == 2
        inputs = units.es_inputs(reference[0], RHO)
        assert np.array_equal(pool.evaluate(inputs, RHO), units.slice_fitness(inputs, 0, cfg.rho_es.pop_size, RHO))
        assert pool.metrics()["workers"] == 2
        final = Run.create(tmp_path / "ray", cfg).train(executor=RayExecutor(pool))
        assert_same_bits(reference[1], final)
    finally:
        pool.close()
        ray.shutdown()
