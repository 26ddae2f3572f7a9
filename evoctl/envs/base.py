"""The environment interface evoctl builds on: a brax `PipelineEnv` (MJX backend, one physics step per env step)
that also describes its actuated joints, so controllers work for any number of joints.

An env step takes the actuator command `ctrl` (normalised units, clipped to the actuator range) and advances the
physics by one timestep. There is no termination here: episodes are truncated by the bi-level rollout after
`episode_steps` low-level steps.
"""

from __future__ import annotations

import contextlib
import re
from dataclasses import dataclass
from importlib import resources

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf


@dataclass(frozen=True)
class JointSpec:
    """Static facts about the actuated joints (one per actuator), all numpy arrays of length n."""

    qpos_idx: np.ndarray
    qvel_idx: np.ndarray
    ctrl_low: np.ndarray
    ctrl_high: np.ndarray
    gear: np.ndarray
    pos_low: np.ndarray  # joint range (or -pi..pi for an unlimited joint)
    pos_high: np.ndarray
    inertia: np.ndarray  # mass-matrix diagonal incl. armature, at the model's reference pose
    damping: np.ndarray  # passive joint damping

    @property
    def n(self) -> int:
        return len(self.qpos_idx)


def asset_xml(asset: str) -> str:
    return resources.files("evoctl.envs").joinpath("assets", asset).read_text()


def load_model(asset: str, brax_custom: bool = True) -> mujoco.MjModel:
    """Compile an asset. `brax_custom=False` drops the <custom> block: its numbers tune brax's own (non-MJX)
    pipelines only, and the paper's per-body lists are shorter than brax's loader accepts. MuJoCo ignores it."""
    xml = asset_xml(asset)
    if not brax_custom:
        xml = re.sub(r"<custom>.*?</custom>", "", xml, flags=re.S)
    return mujoco.MjModel.from_xml_string(xml)


def joint_spec(model: mujoco.MjModel) -> JointSpec:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full_m = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full_m)
    joints = model.actuator_trnid[:, 0]
    if np.any(model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT):
        raise ValueError("only joint actuators are supported")
    qpos = model.jnt_qposadr[joints]
    qvel = model.jnt_dofadr[joints]
    limited = model.jnt_limited[joints].astype(bool)
    rng = model.jnt_range[joints]
    return JointSpec(
        qpos_idx=np.asarray(qpos),
        qvel_idx=np.asarray(qvel),
        ctrl_low=model.actuator_ctrlrange[:, 0].copy(),
        ctrl_high=model.actuator_ctrlrange[:, 1].copy(),
        gear=model.actuator_gear[:, 0].copy(),
        pos_low=np.where(limited, rng[:, 0], -np.pi),
        pos_high=np.where(limited, rng[:, 1], np.pi),
        inertia=np.diag(full_m)[qvel].copy(),
        damping=model.dof_damping[qvel].copy(),
    )


class _JnpWithoutCopy:
    """brax.io.mjcf's `jp` (jax.numpy) while it loads a model, with `array` that does not copy."""

    array = staticmethod(jnp.asarray)


@contextlib.contextmanager
def loading_without_copies():
    """brax's `mjcf.load_model` ends with `jax.tree.map(jnp.array, sys)`, and `jnp.array` of a leaf that is already a
    jax.Array (all of MJX's model) compiles a copy program for each distinct shape and dtype, in every process that
    builds an environment (seconds of a start: docs/performance.md). Inside this context
    it uses `jnp.asarray`, which gives the same arrays (values, dtypes, weak types) without copying; jp.array is
    mjcf's only use of jax.numpy."""
    real = mjcf.jp
    mjcf.jp = _JnpWithoutCopy
    try:
        yield
    finally:
        mjcf.jp = real


def brax_system(model: mujoco.MjModel):
    """brax's `mjcf.load_model`, without its copies (`loading_without_copies`)."""
    with loading_without_copies():
        return mjcf.load_model(model)


class ControlEnv(PipelineEnv):
    """Base class of evoctl's environments. Subclasses implement `reset` and `_reward_and_obs`."""

    name: str = ""
    asset: str = ""
    observation_dim: int = 0  # length of State.obs

    def __init__(self, episode_steps: int = 1000, timestep: float = 0.002):
        model = load_model(self.asset, brax_custom=False)
        model.opt.timestep = timestep
        self.mj_model = model
        self.joints = joint_spec(model)
        self.episode_steps = episode_steps
        super().__init__(sys=brax_system(model), backend="mjx", n_frames=1)

    # --- the joint view controllers use -------------------------------------------------------------
    def joint_pos(self, state: State) -> jax.Array:
        return state.pipeline_state.qpos[self.joints.qpos_idx]

    def joint_vel(self, state: State) -> jax.Array:
        return state.pipeline_state.qvel[self.joints.qvel_idx]

    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jnp.clip(action, self.joints.ctrl_low, self.joints.ctrl_high)
        pipeline_state = self.pipeline_step(state.pipeline_state, ctrl)
        reward, obs = self._reward_and_obs(pipeline_state, state.info)
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward)

    def _reward_and_obs(self, pipeline_state, info) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def _initial_state(self, qpos: jax.Array, qvel: jax.Array, info: dict) -> State:
        pipeline_state = self.pipeline_init(qpos, qvel)
        reward, obs = self._reward_and_obs(pipeline_state, info)
        zero = jnp.zeros(())
        return State(pipeline_state=pipeline_state, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    @property
    def observation_size(self) -> int:
        # Declared, not derived: brax's property runs an eager reset, and even an abstract one traces MJX's forward
        # pass (over a second, in every process that builds the env). tests/test_envs.py checks it against reset.
        return self.observation_dim

    def describe(self) -> dict:
        return {
            "name": self.name,
            "observation_size": int(self.observation_size),
            "action_size": int(self.action_size),
            "joints": self.joints.n,
            "dt": float(self.mj_model.opt.timestep),
            "episode_steps": int(self.episode_steps),
        }
