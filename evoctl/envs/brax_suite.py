"""The Brax suite of Table 3 (appendix E.1) at 500 Hz, built on brax's own environment classes with the MJX backend.

brax's classes give the MJCF, reset noise, observations, reward terms and health checks; evoctl changes three
things, all the paper's:
- dt: one physics step per env step (`n_frames=1`) at the config's timestep (0.002 s: 500 Hz);
- no action-magnitude penalty: a constructor weight set to 0 where brax has one (`ctrl_cost_weight`), else the
  reward rebuilt from the other terms brax reports in `State.metrics` (`SuiteSpec.reward`);
- episodes are 1000 low-level steps, cut by the bi-level rollout; brax's own termination (`State.done`, when a
  walker falls or a pendulum tips) ends an episode early there.

Action units. brax's `step` takes either the actuator's ctrl directly (ant, halfcheetah, hopper, walker2d, reacher,
inverted_double_pendulum) or a normalised action in [-1, 1] that it rescales to the ctrl range (humanoid,
humanoidstandup, inverted_pendulum, pusher). evoctl's controllers work in the units the env's `step` takes:
`JointSpec.ctrl_low/high` is that range and `JointSpec.gear` the joint torque per unit of it, so the PD laws' Kp = 1
is the paper's "normalised torque" gain in both kinds and the Kd rule sees the torque the joint really gets.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import warnings
from dataclasses import dataclass
from typing import Callable

import jax
import mujoco
import numpy as np
from brax import envs as brax_envs
from brax.envs.base import PipelineEnv, State

from evoctl.envs.base import ControlEnv, brax_system, joint_spec, loading_without_copies


@dataclass(frozen=True)
class SuiteSpec:
    """What evoctl needs to know about one brax env that brax does not say in its API."""

    name: str  # brax's registry name, also evoctl's
    observation_dim: int
    normalised_actions: bool  # brax's step rescales [-1, 1] to the ctrl range
    brax_kwargs: tuple = ()  # constructor arguments, e.g. (("ctrl_cost_weight", 0.0),)
    # The reward from brax's metrics where the penalty is hard-coded; None: brax's reward (its weight is zero).
    reward: Callable[[dict], jax.Array] | None = None
    control_metric: str | None = None  # the metric brax reports the action penalty in (the tests check it)
    control_weight: float = 1.0  # brax's reward holds control_weight x that metric


NO_CTRL_COST = (("ctrl_cost_weight", 0.0),)

# The rewards that remain, and each env's termination, are listed in docs/algorithm.md.
SUITE: dict[str, SuiteSpec] = {s.name: s for s in (
    SuiteSpec("ant", 27, False, NO_CTRL_COST, control_metric="reward_ctrl"),
    SuiteSpec("halfcheetah", 17, False, NO_CTRL_COST, control_metric="reward_ctrl"),
    SuiteSpec("hopper", 11, False, NO_CTRL_COST, control_metric="reward_ctrl"),
    SuiteSpec("humanoid", 244, True, NO_CTRL_COST, control_metric="reward_quadctrl"),
    SuiteSpec("humanoidstandup", 244, True, reward=lambda m: m["reward_linup"] + 1,
              control_metric="reward_quadctrl"),
    SuiteSpec("inverted_pendulum", 4, True),  # no action term in brax
    SuiteSpec("inverted_double_pendulum", 8, False),  # no action term in brax
    SuiteSpec("pusher", 23, True, reward=lambda m: m["reward_dist"] + 0.5 * m["reward_near"],
              control_metric="reward_ctrl", control_weight=0.1),
    SuiteSpec("reacher", 11, False, reward=lambda m: m["reward_dist"], control_metric="reward_ctrl"),
    SuiteSpec("walker2d", 17, False, NO_CTRL_COST, control_metric="reward_ctrl"),
)}


JACOBIANS = {"dense": mujoco.mjtJacobian.mjJAC_DENSE, "sparse": mujoco.mjtJacobian.mjJAC_SPARSE,
             "auto": mujoco.mjtJacobian.mjJAC_AUTO}


def build_brax_env(name: str, timestep: float, solver: dict | None = None, **kwargs) -> brax_envs.PipelineEnv:
    """brax's env `name` (MJX backend, one physics step a step) at `timestep`: the MJX model's and the MuJoCo model's
    option both, so native MuJoCo and `describe` see what MJX runs. `solver`: MjOption fields to override
    (`EnvOptions.solver_options`); the MJX model is then rebuilt from the MuJoCo model, since the Jacobian's layout
    is fixed when MJX takes a model."""
    with loading_without_copies(), mujoco_warnings_as_python_warnings():
        env = brax_envs.get_environment(name, backend="mjx", n_frames=1, **kwargs)
    mj_model = mirror_options(env.sys)
    mj_model.opt.timestep = timestep
    if solver:
        for field, value in solver.items():
            setattr(mj_model.opt, field, JACOBIANS[value] if field == "jacobian" else value)
        env.sys = brax_system(mj_model)
    else:
        env.sys = env.sys.tree_replace({"opt.timestep": timestep}).replace(mj_model=mj_model)
    return env


@contextlib.contextmanager
def mujoco_warnings_as_python_warnings():
    """MuJoCo's compiler warnings as Python warnings, not lines on stderr and a MUJOCO_LOG.TXT in the working
    directory (brax's halfcheetah.xml uses the deprecated `settotalmass`; MuJoCo compiles it as before)."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: warnings.warn(f"MuJoCo: {msg.strip()}", DeprecationWarning, stacklevel=2))
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def mirror_options(sys) -> mujoco.MjModel:
    """A copy of `sys.mj_model` with the solver options brax set on the MJX model only (e.g. Ant's 1 solver
    iteration, 4 line-search steps and no Euler damping)."""
    model = copy.deepcopy(sys.mj_model)
    o = sys.opt
    model.opt.solver = int(o.solver)
    model.opt.iterations = int(o.iterations)
    model.opt.ls_iterations = int(o.ls_iterations)
    model.opt.disableflags = int(o.disableflags)
    return model


class BraxSuiteEnv(ControlEnv):
    """One brax suite env behind evoctl's ControlEnv interface (see the module docstring)."""

    def __init__(self, name: str, episode_steps: int = 1000, timestep: float = 0.002, solver: dict | None = None):
        spec = SUITE[name]
        self.spec = spec
        self.name = name
        self.observation_dim = spec.observation_dim
        self.brax_env = build_brax_env(name, timestep, solver, **dict(spec.brax_kwargs))
        self.mj_model = self.brax_env.sys.mj_model
        self.joints = action_units(joint_spec(self.mj_model), self.mj_model, spec.normalised_actions)
        self.episode_steps = episode_steps
        PipelineEnv.__init__(self, sys=self.brax_env.sys, backend="mjx", n_frames=1)

    def reset(self, rng: jax.Array) -> State:
        return self.brax_env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jax.numpy.clip(action, self.joints.ctrl_low, self.joints.ctrl_high)
        # brax's step updates `state.metrics` in place: give it a copy, so the state passed in stays what it was
        # (the bi-level rollout holds it past an episode's end).
        nxt = self.brax_env.step(state.replace(metrics=dict(state.metrics)), ctrl)
        if self.spec.reward is not None:
            nxt = nxt.replace(reward=self.spec.reward(nxt.metrics))
        return nxt


def action_units(joints, model: mujoco.MjModel, normalised: bool):
    """The JointSpec in the units brax's step takes: for a normalised env, [-1, 1] and gear x half the ctrl range
    (a symmetric range, as every suite env has, so action 0 is ctrl 0)."""
    if not normalised:
        return joints
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    if not np.allclose(lo, -hi):
        raise ValueError("a normalised-action env needs symmetric ctrl ranges")
    ones = np.ones_like(lo)
    return dataclasses.replace(joints, ctrl_low=-ones, ctrl_high=ones, gear=joints.gear * hi)
