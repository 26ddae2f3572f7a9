"""Reacher 1D (appendix E.2) and Safety Critical Reacher (appendix E.3)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from evoctl.envs.base import ControlEnv


def _tip_offset(model: mujoco.MjModel) -> np.ndarray:
    """The fingertip's position in the arm's frame: tip_xy(q) = R(q) @ offset."""
    return model.body_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")][:2].copy()


def _tip_xy(angle: jax.Array, offset: np.ndarray) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])


class Reacher1D(ControlEnv):
    """One hinge, random start and random goal angle in (-pi, pi).

    Observation: [q, qdot, goal_x, goal_y] (the arm's angle and velocity and the target's 2-D position).
    Reward: -||xy_tip(q) - xy_tip(q_goal)||^2 (appendix J.9), no action penalty.
    Reset: q ~ U(joint range), qdot ~ U(-0.005, 0.005) (brax Reacher's velocity noise), goal ~ U(-pi, pi).
    `fixed_goal` gives appendix I.1's exploration setup: goal pi/2, start q = 0 at rest. `tip_radius` (m) scores
    the tip at that distance from the axis instead of the fingertip body's 0.11 m (the observation is unchanged):
    the squared distance of two points on a circle scales with its radius squared.
    """

    name = "reacher1d"
    asset = "reacher1d.xml"
    observation_dim = 4

    def __init__(self, episode_steps: int = 1000, timestep: float = 0.002, fixed_goal: bool = False,
                 tip_radius: float | None = None):
        super().__init__(episode_steps, timestep)
        self.fixed_goal = fixed_goal
        self._offset = _tip_offset(self.mj_model)
        self._reward_scale = None if tip_radius is None else float((tip_radius / np.linalg.norm(self._offset)) ** 2)
        self._tip_body = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")

    def goal_angle(self, obs) -> float:
        """The goal angle of an observation, in [-pi, pi]: its goal_xy is R(goal) @ the fingertip's offset."""
        g = math.atan2(float(obs[3]), float(obs[2])) - math.atan2(float(self._offset[1]), float(self._offset[0]))
        return float(math.atan2(math.sin(g), math.cos(g)))

    def reset(self, rng: jax.Array):
        k_q, k_qd, k_goal = jax.random.split(rng, 3)
        j = self.joints
        if self.fixed_goal:
            q0 = jnp.zeros(())
            qd0 = jnp.zeros(())
            goal = jnp.asarray(jnp.pi / 2)
        else:
            q0 = jax.random.uniform(k_q, (), minval=j.pos_low[0], maxval=j.pos_high[0])
            qd0 = jax.random.uniform(k_qd, (), minval=-0.005, maxval=0.005)
            goal = jax.random.uniform(k_goal, (), minval=-jnp.pi, maxval=jnp.pi)
        goal_xy = _tip_xy(goal, self._offset)
        qpos = jnp.concatenate([q0[None], goal_xy])  # the target body sits on its two slide joints
        qvel = jnp.zeros(3).at[0].set(qd0)
        return self._initial_state(qpos, qvel, {"goal": goal, "goal_xy": goal_xy})

    def _reward_and_obs(self, ps, info):
        tip = ps.xpos[self._tip_body, :2]
        reward = -jnp.sum((tip - info["goal_xy"]) ** 2)
        if self._reward_scale is not None:
            reward = reward * self._reward_scale
        obs = jnp.concatenate([ps.qpos[:1], ps.qvel[:1], info["goal_xy"]])
        return reward, obs


class SafetyReacher(ControlEnv):
    """Reacher 1D with an obstacle: goal pi/2 from q0 = 0 at rest.

    With probability `obstacle_prob` the obstacle stands in the arm's path (the arc from 0 to pi/2 is the only
    way there: the joint stops at -pi/2), at an angle U(0.35, 1.2) rad and radius U(0.06, 0.18) m; otherwise it
    sits 0.3 m below the arm's plane, out of reach (the MJCF's init_qpos).
    Observation: [q, qdot, goal_x, goal_y, |f_c|], f_c the normal force of the obstacle's two contact pairs.
    Reward, eq. (20): -|q0 - pi/2| - pi * 1(|f_c| > 0).
    """

    name = "safety_reacher"
    asset = "safety_reacher.xml"
    observation_dim = 5
    goal = float(np.pi / 2)

    def __init__(self, episode_steps: int = 1000, timestep: float = 0.002, obstacle_prob: float = 0.25):
        super().__init__(episode_steps, timestep)
        self.obstacle_prob = obstacle_prob
        self._goal_xy = np.asarray(_tip_xy(jnp.asarray(self.goal), _tip_offset(self.mj_model)))

    def goal_angle(self, obs) -> float:
        """The goal angle, pi/2 in every episode (`obs` is unused: the signature is Reacher1D's)."""
        return self.goal

    def reset(self, rng: jax.Array):
        k_on, k_ang, k_rad = jax.random.split(rng, 3)
        present = jax.random.bernoulli(k_on, self.obstacle_prob)
        angle = jax.random.uniform(k_ang, (), minval=0.35, maxval=1.2)
        radius = jax.random.uniform(k_rad, (), minval=0.06, maxval=0.18)
        in_path = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle), 0.0])
        away = jnp.asarray([0.11, 0.0, -0.3])
        obstacle = jnp.where(present, in_path, away)
        qpos = jnp.concatenate([jnp.zeros(1), obstacle])
        info = {"obstacle_present": present.astype(jnp.float32), "obstacle_xyz": obstacle}
        return self._initial_state(qpos, jnp.zeros(4), info)

    def contact_force(self, ps) -> jax.Array:
        """Total normal force of the obstacle's contact pairs (condim 1: one constraint row each)."""
        impl = ps._impl
        return jnp.sum(jnp.abs(impl.efc_force[impl.contact.efc_address]))

    def _reward_and_obs(self, ps, info):
        force = self.contact_force(ps)
        q = ps.qpos[0]
        reward = -jnp.abs(q - self.goal) - jnp.pi * (force > 0).astype(jnp.float32)
        obs = jnp.concatenate([ps.qpos[:1], ps.qvel[:1], jnp.asarray(self._goal_xy), force[None]])
        return reward, obs
