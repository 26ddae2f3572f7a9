"""The J.1 ablation (`low_level: ppo`): beta_NN trained by PPO at 500 Hz instead of PGPE. Its budget, its config
check, its parameters moving under PPO, and a run stopped in the low level's PPO phase resuming from its Parquet
checkpoint to the bits of the run that never stopped. One tiny config: its units compile once for the module."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from bits import assert_same_bits

from evoctl.cli import main
from evoctl.config import ConfigError, load_config
from evoctl.learn.schedule import ES_PHASE, Schedule
from evoctl.runtime.units import units_for
from evoctl.training import Run, run_to_end
from evoctl.training.stop import Interrupted

TINY = "configs/ablations/ppo_low_level-tiny.yaml"
PAPER = "configs/ablations/ppo_low_level.yaml"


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


def test_stopped_in_the_low_level_phase_it_resumes_bitwise(tmp_path, units, reference):
    _, _, final = reference
    run = Run.create(tmp_path / "run", units.ec.cfg)
    low_units = []

    def stop():  # after the first of section 2's low-level updates: a checkpoint inside that phase
        return 15 if len(low_units) == units.ec.schedule.low_updates + 1 else None

    with pytest.raises(Interrupted):
        run.train(progress=lambda info: info["kind"] == "low_ppo" and low_units.append(info), should_stop=stop)
    run.units.wait_for_compiles()
    resumed, state, warnings = Run.open(tmp_path / "run")
    assert not warnings and int(state.phase) == ES_PHASE and int(state.step) == 1 and int(state.section) == 2
    assert jax.tree_util.tree_leaves(state.low_ppo), "beta_NN's PPO state is in the checkpoint"
    assert_same_bits(final, resumed.train(state))
