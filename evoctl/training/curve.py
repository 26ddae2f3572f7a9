"""The learning curve a run records while it trains (the paper's Figures 3-12: evaluation return against rho steps).

At the points `Schedule.curve_point` names (`eval.every` PPO updates apart, the start, each section end that evolved
beta_NN, and the end), the state's controller is evaluated on `eval.curve_episodes` episodes of `eval.seed`, rho
acting with its mode. The evaluation reads the state and takes its randomness from those keys alone, so the training
is the same bits with or without it. It is dispatched (JAX runs it asynchronously) and its returns are read with the
next unit's progress, in the one device read the loop makes per unit, then logged as metrics kind `eval` at the
evaluated state's `units_done`: a resumed run finds which points it has, and evaluates only those it lacks.
"""

from __future__ import annotations

import jax
import numpy as np

from evoctl.config import Config
from evoctl.learn.evocontrol import EvoState, evaluation_keys
from evoctl.learn.schedule import PHASE_OF_NAME, Schedule
from evoctl.runtime.units import Units


class LearningCurve:
    def __init__(self, cfg: Config, units: Units, recorded: set[int]):
        """`recorded`: the `units_done` of the points the run's metrics hold already (a resumed run's)."""
        self.every = cfg.eval.every
        self.rho_per_update = cfg.ppo.num_envs * cfg.ppo.num_steps
        self.units = units
        self.schedule: Schedule = units.ec.schedule
        self.keys = evaluation_keys(cfg.eval.seed, cfg.eval.curve_episodes) if self.every else None
        self.seen = set(recorded)  # points logged or in flight
        self.pending: list[tuple[dict, jax.Array]] = []  # (progress of the evaluated state, its returns)

    def dispatch(self, state: EvoState, info: dict) -> None:
        """Start evaluating `state` (progress `info`) if it is a point not evaluated yet; returns at once."""
        at = (info["section"], PHASE_OF_NAME[info["phase"]], info["step"])
        if info["units_done"] in self.seen or not self.schedule.curve_point(self.every, *at):
            return
        self.seen.add(info["units_done"])
        self.pending.append((info, self.units.curve_returns(state, self.keys)))

    def in_flight(self) -> tuple:
        """The returns dispatched and not read yet, to read with the loop's next device read (`take`)."""
        return tuple(returns for _, returns in self.pending)

    def take(self, host_returns: tuple) -> list[tuple[dict, np.ndarray]]:
        """The points `in_flight()` gave, with their returns read (`host_returns`); they leave the pending list."""
        done = [(info, np.asarray(r)) for (info, _), r in zip(self.pending, host_returns)]
        self.pending = self.pending[len(done):]
        return done

    def drain(self) -> list[tuple[dict, np.ndarray]]:
        """Every pending point, read now (at the run's end or stop)."""
        return self.take(jax.device_get(self.in_flight())) if self.pending else []

    def values(self, info: dict, returns: np.ndarray) -> dict:
        """One point's metrics (`returns`: one seed's episodes)."""
        at = (info["section"], PHASE_OF_NAME[info["phase"]], info["step"])
        returns = np.asarray(returns, np.float64)
        return {
            "rho_steps": self.schedule.ppo_updates_done(*at) * self.rho_per_update,
            "env_steps": info["env_steps"],
            "return_mean": float(np.mean(returns)),
            "return_std": float(np.std(returns, ddof=1)) if returns.size > 1 else 0.0,
            "episodes": returns.size,
            "alpha": info["alpha"],
            "section": info["section"],
        }

