"""MJX environments behind brax's PipelineEnv, and their registry: evoctl's reachers and brax's suite (Table 3)."""

from __future__ import annotations

from evoctl.config import ENVS
from evoctl.envs import ordered_sums
from evoctl.envs.base import ControlEnv, JointSpec
from evoctl.envs.brax_suite import SUITE, BraxSuiteEnv
from evoctl.envs.reacher import Reacher1D, SafetyReacher

ordered_sums.install()  # before anything traces MJX: GPU runs of every env are the same bits each time

ENV_NAMES = ENVS  # evoctl's reachers, then brax's suite (SUITE), in the config's order


def build_env(name: str, episode_steps: int = 1000, timestep: float = 0.002, options=None) -> ControlEnv:
    """The env `name` with `episode_steps` low-level steps of `timestep` seconds; `options`: the config's
    `env_options` (the reachers' own options; a suite env's MJX solver options)."""
    if name == Reacher1D.name:
        return Reacher1D(episode_steps, timestep, fixed_goal=bool(options and options.fixed_goal),
                         tip_radius=options.tip_radius if options is not None else None)
    if name == SafetyReacher.name:
        prob = options.obstacle_prob if options is not None else 0.25
        return SafetyReacher(episode_steps, timestep, obstacle_prob=prob)
    if name in SUITE:
        return BraxSuiteEnv(name, episode_steps, timestep, options.solver_options() if options is not None else None)
    raise KeyError(f"unknown env {name!r}; known: {', '.join(ENV_NAMES)}")


def make_env(cfg) -> ControlEnv:
    """Build the environment a resolved `Config` names."""
    return build_env(cfg.env, cfg.control.episode_steps, 1.0 / cfg.control.hz, cfg.env_options)


__all__ = ["ENV_NAMES", "SUITE", "BraxSuiteEnv", "ControlEnv", "JointSpec", "build_env", "make_env"]
