"""Stepping Algorithm 2's state machine: which unit runs next, decided on the host from the state's counters.

Each `advance` runs one unit: a PPO update (or, with `high_level: pgpe`, a generation of rho's PGPE), a unit of
the low level's phase (an ES generation of beta_NN: fitness from the executor, then PGPE's tell; or, under
`low_level: ppo`, a PPO update of beta_NN), a phase change or a section end. The units are pure
(evoctl.learn.evocontrol), so whatever runs them, and however often the run is stopped and resumed between two of
them, the states are the same bits.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from evoctl.learn.evocontrol import EvoState
from evoctl.learn.schedule import DONE, PPO_PHASE, first
from evoctl.runtime.units import RHO, Units
from evoctl.training.executor import Executor, InProcessExecutor


# The kinds of unit whose metrics a run logs (a table each): PPO updates, rho's and beta_NN's generations, beta_NN's
# PPO updates (low_level: ppo), sections.
LOGGED_KINDS = ("ppo", "rho_es", "es", "low_ppo", "section")


def counters(state: EvoState) -> tuple[int, int, int]:
    """(section, phase, step) as Python ints, in one transfer from the device (a group's seeds move in lockstep:
    the first seed's)."""
    section, phase, step = jax.device_get((state.section, state.phase, state.step))
    return first(section), first(phase), first(step)


def advance(units: Units, state: EvoState, executor: Executor, at: tuple[int, int, int] | None = None):
    """Run one unit of work. Returns (state, kind, metrics), kind one of "ppo", "rho_es", "es", "low_ppo", "phase",
    "section", "done".
    `at`: the state's (section, phase, step) where the caller has them already (a device read fewer)."""
    schedule = units.ec.schedule
    section, phase, step = counters(state) if at is None else at
    if phase == DONE:
        return state, "done", {}
    if phase == PPO_PHASE:
        if step < schedule.updates_per_section:
            if units.ec.rho_by_pgpe:
                fitness = executor.evaluate(state, RHO)
                state, metrics = units.rho_tell(state, jnp.asarray(fitness, jnp.float32))
                return state, "rho_es", metrics
            state, metrics = executor.ppo_update(state)
            return state, "ppo", metrics
        return units.start_es(state), "phase", {}
    if step < schedule.low_units and schedule.evolves(section):
        if schedule.low_ppo:
            state, metrics = executor.low_level_update(state)
            return state, "low_ppo", metrics
        fitness = executor.evaluate(state)
        state, metrics = units.tell(state, jnp.asarray(fitness, jnp.float32))
        return state, "es", metrics
    done = section + 1 >= schedule.sections
    metrics = {"section_best_fitness": state.section_best_fitness}
    return units.end_section(state, schedule.evolves(section), done), "section", metrics


def run_to_end(units: Units, executor: Executor | None = None, state: EvoState | None = None,
               on_unit: Callable | None = None) -> EvoState:
    """Advance from `state` (default: the initial state) until done, without checkpoints or metrics (tests and
    benchmarks; `evoctl.training.run.Run.train` is the run with both). `on_unit(state, kind, metrics)` sees every
    unit."""
    executor = InProcessExecutor(units) if executor is None else executor
    state = units.init() if state is None else state
    while counters(state)[1] != DONE:
        state, kind, metrics = advance(units, state, executor)
        if on_unit is not None:
            on_unit(state, kind, metrics)
    return state
