"""Appendix J.3's equal-compute budgets as arithmetic (no compile): the steps docs/algorithm.md states, the paper's
1M x 16 + 64K x es_pop_size (J.3.1) and 1M x 16 + 64K (J.3.2), and the config's rules for the budget keys."""

from __future__ import annotations

import pytest

from evoctl.config import ConfigError, load_config
from evoctl.learn.schedule import Schedule, budget_env_steps, rho_steps

PAPER_POPS = (16, 32, 64, 128, 256)  # the es_pop_size values J.3 sweeps
EPISODE = 1000  # the paper's low-level steps per episode (configs' default)


def paper(*overrides):
    """The paper-budget defaults (1M rho steps, G = 16, K = 8, 8 generations, 1000-step episodes)."""
    return load_config(None, list(overrides))


@pytest.mark.parametrize("pop", PAPER_POPS)
def test_low_level_steps_match_evocontrol_with_one_rollout(pop):
    cfg = paper("method=pd_position", "budget=low_level_steps", f"budget_pop_size={pop}", "es.rollouts=1")
    assert budget_env_steps(cfg, EPISODE) == 1_000_000 * 16 + 64_000 * pop  # J.3.1's formula
    assert rho_steps(cfg, 16, EPISODE) == (16_000_000 + 64_000 * pop) // 16  # "dividing by G"
    # Direct torque at 500 Hz acts every low-level step: the same low-level steps are as many rho steps.
    hf = cfg.model_copy(update={"method": "torque_hf"})
    assert rho_steps(hf, 1, EPISODE) == 16_000_000 + 64_000 * pop
    # The rollouts of the matched EvoControl run count: 16 of them, 16x its ES steps.
    assert budget_env_steps(paper("method=pd_position", "budget=low_level_steps", f"budget_pop_size={pop}"),
                            EPISODE) == 16_000_000 + 16 * 64_000 * pop


@pytest.mark.parametrize("pop", PAPER_POPS)
def test_sequential_steps_do_not_depend_on_the_population(pop):
    cfg = paper("method=pd_position", "budget=sequential_steps", f"budget_pop_size={pop}")
    assert budget_env_steps(cfg, EPISODE) == 16_000_000 + 64_000  # J.3.2: members and rollouts run in parallel
    assert rho_steps(cfg, 16, EPISODE) == 1_004_000


def test_the_schedule_trains_whole_updates_within_the_budget():
    """A baseline's run is the budget's rho steps in whole PPO updates (rounded down, as ppo.total_steps is), and
    its progress counts the low-level steps it simulates; the default rule is ppo.total_steps itself."""
    cfg = paper("method=pd_position", "budget=low_level_steps", "budget_pop_size=16", "es.rollouts=1")
    s = Schedule.from_config(cfg, 16, EPISODE)
    batch = cfg.ppo.num_envs * cfg.ppo.num_steps  # 10240 rho steps an update
    assert s.sections == 1 and s.updates_per_section == 1_064_000 // batch == 103
    assert s.env_steps_total == 103 * batch * 16 <= budget_env_steps(cfg, EPISODE)
    default = Schedule.from_config(paper("method=pd_position"), 16, EPISODE)
    assert default.updates_per_section == 1_000_000 // batch == 97
    assert rho_steps(paper("method=pd_position"), 16, EPISODE) == 1_000_000


@pytest.mark.parametrize("overrides, line", [
    (["budget=low_level_steps", "budget_pop_size=16"], "budget: a budget rule sets a baseline's steps"),
    (["method=pd_position", "budget=sequential_steps"], "budget_pop_size: required with budget: sequential_steps"),
    (["method=pd_position", "budget_pop_size=16"], "budget_pop_size: only used with budget: low_level_steps"),
    (["method=pd_position", "high_level=pgpe", "budget=low_level_steps", "budget_pop_size=16"],
     "budget: a budget rule sets PPO's rho steps"),
    (["method=pd_position", "budget=everything"], "budget: unknown value 'everything'"),
])
def test_budget_keys_are_checked_one_line_naming_the_key(overrides, line):
    with pytest.raises(ConfigError) as err:
        paper(*overrides)
    assert str(err.value).startswith(line) and "\n" not in str(err.value)
