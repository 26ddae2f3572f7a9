"""The J.1 ablation (`low_level: ppo`): beta_NN trained by PPO at 500 Hz instead of PGPE. Its budget, its config
check, its wiring beside rho by PGPE (J.8), its parameters moving under PPO, and a run stopped in the low level's PPO
phase resuming from its Parquet checkpoint to the bits of the run that never stopped, its learning curve recorded
at the schedule's points. One tiny config (configs/tiny.yaml's shapes): its units compile once for the module, and
rho's are tiny.yaml's own programs."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from bits import assert_same_bits

from evoctl.cli import main
from evoctl.config import ConfigError, load_config
from evoctl.io.metrics import read_curve
from evoctl.learn.evocontrol import evaluation_keys
from evoctl.learn.schedule import DONE, ES_PHASE, PPO_PHASE, Schedule
from evoctl.runtime.units import RHO, populations, units_for
from evoctl.training import Run, run_to_end
from evoctl.training.stop import Interrupted

TINY = "configs/ablations/ppo_low_level-tiny.yaml"
PAPER = "configs/ablations/ppo_low_level.yaml"
CURVE = ["eval.every=2", "eval.curve_episodes=2"]
# The tiny run: 4 sections of 2 rho updates then 2 beta_NN updates (section 0's skipped at alpha = 1), 4 units a
# section. Curve points 2 rho updates apart: the start (unit 0), updates 2, 4, 6, 8 (units 2, 6, 10, 14) and the
# ends of the sections whose low level PPO trained (units 8, 12 and the end, 16); none inside a low-level phase.
CURVE_STEPS = [0, 2, 6, 8, 10, 12, 14, 16]


@pytest.fixture(scope="module")
def units():
    return units_for(load_config(TINY))


@pytest.fixture(scope="module")
def reference(units):
    """The uninterrupted run: (initial state, every unit's (kind, state, metrics), final state)."""
    initial = units.init()
    seen = []
    final = run_to_end(units, state=initial, on_unit=lambda s, kind, m: seen.append((kind, s, m)))
    return initial, seen, final


def test_the_low_level_gets_j1s_budget_of_rho_steps_times_g():
    cfg = load_config(PAPER)
    s = Schedule.from_config(cfg, cfg.control.G, cfg.control.episode_steps)
    assert (s.generations, s.low_updates, s.steps_per_low_update) == (0, 223, 1024 * 10)
    # 1M x 16 low-level steps over the 7 sections at alpha < 1, less what does not fill a whole update
    low_steps = s.env_steps_split(s.sections, 2, 0)[1]
    assert low_steps == 7 * 223 * 10240 and 16_000_000 - 7 * 10240 < low_steps <= 16_000_000
    assert s.units_total == 8 * (12 + 223)


def test_curve_points_skip_the_low_level_phase_and_take_its_section_end():
    cfg = load_config(TINY)
    s = Schedule.from_config(cfg, cfg.control.G, cfg.control.episode_steps)
    positions = [(k, PPO_PHASE, i) for k in range(s.sections) for i in range(s.updates_per_section + 1)]
    positions += [(k, ES_PHASE, i) for k in range(s.sections) for i in range(s.low_units + 1)]
    points = {s.units_done(*at) for at in positions + [(0, DONE, 0)] if s.curve_point(2, *at)}
    assert sorted(points) == CURVE_STEPS
    assert not any(s.curve_point(2, k, ES_PHASE, i) for k in range(s.sections) for i in range(1, s.low_units + 1))


def test_with_rho_by_pgpe_the_high_level_phase_is_rhos_generations_and_the_low_level_ppos():
    cfg = load_config(TINY, ["high_level=pgpe", "rho_es.generations=3"])
    s = Schedule.from_config(cfg, cfg.control.G, cfg.control.episode_steps)
    assert (s.updates_per_section, s.generations, s.low_updates) == (3, 0, 2)
    # rho's population is scored (on the ES workers under Ray), beta_NN's is not: PPO trains it
    assert populations(cfg) == (RHO,) and populations(load_config(TINY)) == ()


def test_low_level_ppo_with_a_baseline_method_is_a_config_error(capsys):
    with pytest.raises(ConfigError) as err:
        load_config(TINY, ["method=pd_position"])
    assert str(err.value).startswith("low_level: ppo trains evocontrol's beta_NN; method pd_position")
    assert main(["config", TINY, "--set", "method=torque_hf"]) == 2
    out = capsys.readouterr()
    assert out.err.count("\n") == 1 and "Traceback" not in out.err
    assert out.err.startswith("evoctl: error: low_level: ppo trains evocontrol's beta_NN; method torque_hf")


def test_ppo_trains_beta_nn_and_the_rollouts_use_it(units, reference):
    initial, seen, final = reference
    schedule = units.ec.schedule
    kinds = [kind for kind, _, _ in seen]
    assert kinds.count("low_ppo") == 3 * schedule.low_updates and "es" not in kinds
    assert all(bool(m["finite"]) for kind, _, m in seen if kind == "low_ppo")
    betas = [np.asarray(s.beta_flat) for kind, s, _ in seen if kind == "section"]
    # Section 0 (alpha = 1) trains nothing; every later section hands beta_NN the actor PPO moved.
    assert np.array_equal(betas[0], np.asarray(initial.beta_flat))
    assert all(not np.array_equal(a, b) for a, b in zip(betas, betas[1:]))
    assert np.array_equal(np.asarray(final.beta_flat), np.asarray(units.ec.low.beta_flat(final.low_ppo)))
    # PGPE's state is carried unused.
    assert_same_bits(initial.pgpe, final.pgpe)


def test_stopped_in_the_low_level_phase_it_resumes_bitwise_and_its_curve_goes_on(tmp_path, units, reference):
    _, _, final = reference
    run = Run.create(tmp_path / "run", load_config(TINY, CURVE))  # the curve is result-free: the same units
    assert run.units is units
    low_units = []

    def stop():  # after the first of section 2's low-level updates: a checkpoint inside that phase
        return 15 if len(low_units) == units.ec.schedule.low_updates + 1 else None

    with pytest.raises(Interrupted):
        run.train(progress=lambda info: info["kind"] == "low_ppo" and low_units.append(info), should_stop=stop)
    run.units.wait_for_compiles()
    resumed, state, warnings = Run.open(tmp_path / "run")
    assert not warnings and int(state.phase) == ES_PHASE and int(state.step) == 1 and int(state.section) == 2
    assert jax.tree_util.tree_leaves(state.low_ppo), "beta_NN's PPO state is in the checkpoint"
    # The same bits as the run without a curve and without a stop.
    assert_same_bits(final, resumed.train(state))
    # The curve: every point once, across the stop, none inside a low-level phase; the last is the final state's.
    c = read_curve(tmp_path / "run")
    assert c["step"].tolist() == CURVE_STEPS
    returns = np.asarray(units.curve_returns(final, evaluation_keys(run.cfg.eval.seed, 2)), np.float64)
    assert c["return_mean"][-1] == np.mean(returns)
