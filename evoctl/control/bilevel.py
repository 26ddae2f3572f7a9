"""The bi-level rollout (Algorithm 1): rho acts every G low-level steps, beta turns (state, a_k) into torques.

beta(s, a_k) = alpha * beta_PD(s, a_k) + (1 - alpha) * beta_NN(s, a_k), or the PD (or direct-torque) law alone
when the controller has no network.

Episode length. An episode is `episode_steps` low-level steps (1000 at 500 Hz = 2 s). With G = 16 that is 62.5
high-level steps: the episode has ceil(1000 / 16) = 63 high-level steps and the last one runs only the 8
low-level steps that remain. Steps past the end earn no reward (and in PPO's view the physics state is held), so
an episode's return is the sum of exactly `episode_steps` low-level rewards, and every rollout has one fixed shape.

Termination. An env that terminates (brax's `State.done`: a walker falls, a pendulum tips over) ends the episode
at the low-level step where `done` is first set: that step's reward counts, and every step after it is treated as
a step past the episode's end (no reward; held state), also inside the G-step window it happened in. The step
counter jumps to `episode_steps` there, so one mask serves the 1000-step cap and termination alike. The high-level
step that contains the termination earns the rewards up to it, and PPO sees it as terminated (no bootstrap).

Two views of the same `high_level_step`:
- `episode_return` / `episode_trace`: one whole episode as one `lax.scan` (evaluation and ES fitness); it vmaps
  over environments and over a population of beta_NN parameter vectors.
- `HighLevelEnv`: a gymnax-style env for PPO (one env step = one high-level step), auto-resetting at truncation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from evoctl.control import lowlevel, pd
from evoctl.envs.base import ControlEnv


@struct.dataclass
class BetaParams:
    """The low-level controller's learnable part: beta_NN's flat parameters and the blend weight alpha."""

    flat: jax.Array  # (D,) float32 (what PGPE evolves), empty when there is no network
    alpha: jax.Array  # scalar float32


@struct.dataclass
class BetaLayers:
    """BetaParams with the network's parameters as layer matrices: what a rollout reads at every low-level step
    (unravelled once, outside the low-level loop)."""

    layers: object  # flax parameters (BetaNet.unravel), or an empty array when there is no network
    alpha: jax.Array


@struct.dataclass
class Carry:
    """The state of one episode between high-level steps."""

    env_state: object  # brax State
    memory: pd.PDMemory
    t: jax.Array  # low-level steps taken in this episode (int32); episode_steps once the env has terminated


@dataclass(frozen=True)
class BiLevel:
    env: ControlEnv
    law: str
    gains: pd.Gains
    G: int
    episode_steps: int
    max_velocity: float
    beta: lowlevel.BetaNet | None = None
    unroll: int = 1  # low-level steps per iteration of the compiled loop (lax.scan's unroll)

    @property
    def horizon(self) -> int:
        """High-level steps per episode."""
        return math.ceil(self.episode_steps / self.G)

    @property
    def dt(self) -> float:
        return float(self.env.mj_model.opt.timestep)

    def no_beta(self) -> BetaParams:
        return BetaParams(flat=jnp.zeros((0,), jnp.float32), alpha=jnp.ones((), jnp.float32))

    def init(self, key: jax.Array) -> Carry:
        state = self.env.reset(key)
        return Carry(state, pd.init_memory(self.env.joint_pos(state)), jnp.zeros((), jnp.int32))

    def unravel(self, beta: BetaParams | BetaLayers) -> BetaLayers:
        """beta with its network's parameters as layer matrices (done once, outside the low-level loop)."""
        if isinstance(beta, BetaLayers):
            return beta
        layers = beta.flat if self.beta is None else self.beta.unravel(beta.flat)
        return BetaLayers(layers, beta.alpha)

    def high_level_step(
        self, carry: Carry, action: jax.Array, beta: BetaParams, record: bool = False, hold: bool = True
    ):
        """Run G low-level steps under one high-level action. Returns (carry, summed reward, per-step trace).

        Steps past the episode's end earn nothing; with `hold` they also leave the state as it was at the end (PPO
        bootstraps from that state's observation). A whole-episode return needs only the reward masked: without
        `hold` the rollout skips copying the whole physics state every step."""
        env, joints = self.env, self.env.joints
        beta = self.unravel(beta)
        memory = pd.new_high_level_action(carry.memory, env.joint_pos(carry.env_state))
        target = pd.decode(self.law, action, joints, self.max_velocity, memory)

        def low_level(c: Carry, i):
            state, mem = c.env_state, c.memory
            q, qd = env.joint_pos(state), env.joint_vel(state)
            e, edot = pd.errors(self.law, target, mem, q, qd)
            u = pd.torque(self.law, target, e, edot, self.gains.kp, self.gains.kd, joints)
            if self.beta is not None:
                obs_nn = lowlevel.observation(self.beta.variant, state.obs, target, e, q, qd, i / self.G)
                u_nn = self.beta.command(beta.layers, obs_nn, e, edot)
                u = lowlevel.blend(beta.alpha, u, u_nn, joints)
            new_state = env.step(state, u)
            new_mem = pd.advance(self.law, mem, target, self.dt, joints)
            active = c.t < self.episode_steps
            if hold:
                keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, old)
                new_state, new_mem = keep(new_state, state), keep(new_mem, mem)
            reward = jnp.where(active, new_state.reward, 0.0)
            terminated = active & (new_state.done > 0)
            t = jnp.where(terminated, self.episode_steps, c.t + active.astype(jnp.int32))
            nxt = Carry(new_state, new_mem, t)
            # qpos: every coordinate (the goal's and an obstacle's slide joints too), for a replay of the episode
            trace = {"q": q, "qd": qd, "target": target, "u": u, "reward": reward, "active": active,
                     "qpos": state.pipeline_state.qpos} if record else None
            return nxt, (reward, trace)

        carry = carry.replace(memory=memory)
        carry, (rewards, trace) = jax.lax.scan(low_level, carry, jnp.arange(self.G), unroll=self.unroll)
        return carry, jnp.sum(rewards), trace

    # --- whole episodes ---------------------------------------------------------------------------------------
    def _episode(self, key, policy: Callable, policy_params, beta: BetaParams, record: bool):
        k_reset, k_act = jax.random.split(key)
        carry = self.init(k_reset)
        beta = self.unravel(beta)

        def step(c, k):
            obs = c.env_state.obs
            action = policy(policy_params, obs, k)
            c, r, trace = self.high_level_step(c, action, beta, record, hold=False)
            out = (r, trace, action, obs) if record else (r, None, None, None)
            return c, out

        keys = jax.random.split(k_act, self.horizon)
        _, (rewards, trace, actions, observations) = jax.lax.scan(step, carry, keys)
        return rewards, trace, actions, observations

    def episode_return(self, key, policy: Callable, policy_params, beta: BetaParams) -> jax.Array:
        """Undiscounted return of one episode. `policy(params, obs, key) -> action in [-1, 1]^n`."""
        rewards, *_ = self._episode(key, policy, policy_params, beta, record=False)
        return jnp.sum(rewards)

    def episode_trace(self, key, policy: Callable, policy_params, beta: BetaParams) -> dict:
        """One episode with every low-level step recorded (for plots and tests), flattened to episode_steps."""
        _, trace, actions, observations = self._episode(key, policy, policy_params, beta, record=True)
        flat = {k: v.reshape((-1,) + v.shape[2:])[: self.episode_steps] for k, v in trace.items()}
        flat["high_level_action"] = actions
        flat["high_level_obs"] = observations
        return flat


# --- PPO's view: one env step = one high-level step ----------------------------------------------------------
@struct.dataclass
class HLState:
    carry: Carry
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array  # the env terminated in this step (GAE does not bootstrap through it)
    truncated: jax.Array
    final_obs: jax.Array  # the observation the step reached, before any auto-reset (bootstraps the value)
    episode_return: jax.Array  # running undiscounted return of the current episode
    returned_episode_return: jax.Array  # return of the last finished episode
    key: jax.Array


@dataclass(frozen=True)
class HighLevelEnv:
    bilevel: BiLevel

    @property
    def observation_size(self) -> int:
        return int(self.bilevel.env.observation_size)

    @property
    def action_size(self) -> int:
        return int(self.bilevel.env.action_size)

    def reset(self, key: jax.Array) -> HLState:
        k_ep, k_next = jax.random.split(key)
        carry = self.bilevel.init(k_ep)
        obs = carry.env_state.obs
        zero = jnp.zeros((), jnp.float32)
        false = jnp.zeros((), bool)
        return HLState(carry, obs, zero, false, false, obs, zero, zero, k_next)

    def episode_keys(self, key: jax.Array, steps: int) -> jax.Array:
        """The keys of the fresh episodes that each of the next `steps` steps of an env with this key would begin
        if its episode ended there, (steps, 2): each step splits one off the env's key chain, used or not. PPO
        builds those episodes (`BiLevel.init`) outside its rollout, so the rollout's program holds no reset."""

        def next_key(k, _):
            k, k_ep = jax.random.split(k)
            return k, k_ep

        return jax.lax.scan(next_key, key, None, length=steps)[1]

    def step(self, state: HLState, action: jax.Array, beta: BetaParams, start: Carry) -> HLState:
        """One high-level step; where it ends the episode, the env goes on from `start` (`BiLevel.init` of this
        step's entry of `episode_keys`)."""
        carry, reward, _ = self.bilevel.high_level_step(state.carry, action, beta)
        ended = carry.t >= self.bilevel.episode_steps
        # The held state is the terminal one when the env terminated: its `done` is still set.
        terminated = ended & (carry.env_state.done > 0)
        truncated = ended & ~terminated
        key, _ = jax.random.split(state.key)  # the chain `episode_keys` follows
        next_carry = jax.tree_util.tree_map(lambda a, b: jnp.where(ended, a, b), start, carry)
        ep_return = state.episode_return + reward
        return HLState(
            carry=next_carry,
            obs=next_carry.env_state.obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=carry.env_state.obs,
            episode_return=jnp.where(ended, 0.0, ep_return),
            returned_episode_return=jnp.where(ended, ep_return, state.returned_episode_return),
            key=key,
        )
