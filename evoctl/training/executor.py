"""Where a run's heavy units run. The training loop (evoctl.training.run) drives the state machine and hands an
executor the kinds of work that scale: a generation's population fitness, a PPO update of rho, and (`low_level:
ppo`, the J.1 ablation) a PPO update of beta_NN. Two executors
implement this protocol: `InProcessExecutor` below, and the Ray service (evoctl.service.driver.RayExecutor); the
loop is the same code either way."""

from __future__ import annotations

from typing import Protocol

import jax
import numpy as np

from evoctl.learn.evocontrol import EvoState
from evoctl.runtime.units import BETA, Units

PPO_UNIT, EVALUATE_UNIT, LOW_PPO_UNIT = "ppo", "evaluate", "low_ppo"


class Executor(Protocol):
    # The units this executor runs in the loop's own process (compiled there, in the background, at the start).
    local_units: frozenset[str]

    def evaluate(self, state: EvoState, population: str = BETA) -> jax.Array | np.ndarray:
        """Fitness of the generation `state` is at of `population` (evoctl.runtime.units: beta_NN's, or rho's with
        high_level: pgpe): (pop_size,), or (seeds, pop_size) for a group of seeds."""

    def ppo_update(self, state: EvoState) -> tuple[EvoState, dict]:
        """`state` after one PPO update, and the update's metrics."""

    def low_level_update(self, state: EvoState) -> tuple[EvoState, dict]:
        """`state` after one PPO update of beta_NN (low_level: ppo), and the update's metrics."""

    def metrics(self) -> dict:
        """The executor's own numbers of the last generation (logged with its ES metrics)."""

    def close(self) -> None:
        """Release what the executor holds (actors, a Ray session it started)."""


class InProcessExecutor:
    """Everything in this process; a generation's inputs and fitness stay on the device."""

    local_units = frozenset({PPO_UNIT, EVALUATE_UNIT, LOW_PPO_UNIT})

    def __init__(self, units: Units):
        self.units = units

    def evaluate(self, state: EvoState, population: str = BETA) -> jax.Array:
        return self.units.population_fitness(self.units.device_inputs(state, population), population)

    def ppo_update(self, state: EvoState) -> tuple[EvoState, dict]:
        return self.units.ppo_update(state)

    def low_level_update(self, state: EvoState) -> tuple[EvoState, dict]:
        return self.units.low_level_update(state)

    def metrics(self) -> dict:
        return {}

    def close(self) -> None:
        pass
