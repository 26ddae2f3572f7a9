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
    norm: lowlevel.InputNorm | None = None  # standardises beta_NN's observation (es.obs_norm); None: raw inputs


@struct.dataclass
class BetaLayers:
    """BetaParams with the network's parameters as layer matrices: what a rollout reads at every low-level step
    (unravelled once, outside the low-level loop)."""

    layers: object  # flax parameters (BetaNet.unravel), or an empty array when there is no network
    alpha: jax.Array
    norm: lowlevel.InputNorm | None = None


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
        return BetaLayers(layers, beta.alpha, beta.norm)

    def begin_action(self, carry: Carry, action: jax.Array) -> tuple[Carry, jax.Array]:
        """A high-level action arrives: (carry with the PD law's memory of it, the decoded target)."""
        memory = pd.new_high_level_action(carry.memory, self.env.joint_pos(carry.env_state))
        target = pd.decode(self.law, action, self.env.joints, self.max_velocity, memory)
        return carry.replace(memory=memory), target

    def pd_terms(self, c: Carry, target: jax.Array):
        """(q, qdot, e, edot, u_PD) at the current low-level step."""
        env, state = self.env, c.env_state
        q, qd = env.joint_pos(state), env.joint_vel(state)
        e, edot = pd.errors(self.law, target, c.memory, q, qd)
        u = pd.torque(self.law, target, e, edot, self.gains.kp, self.gains.kd, env.joints)
        return q, qd, e, edot, u

    def nn_observation(self, c: Carry, target, e, q, qd, i) -> jax.Array:
        """beta_NN's Table 2 observation at low-level step i of the current high-level action."""
        return lowlevel.observation(self.beta.variant, c.env_state.obs, target, e, q, qd, i / self.G)

    def physics_step(self, c: Carry, target: jax.Array, u: jax.Array, hold: bool) -> tuple[Carry, jax.Array]:
        """One low-level step under torque `u`: (carry, reward). A step past the episode's end earns nothing and,
        with `hold`, leaves the state as it was; a terminating step moves the step counter to the end."""
        state, mem = c.env_state, c.memory
        new_state = self.env.step(state, u)
        new_mem = pd.advance(self.law, mem, target, self.dt, self.env.joints)
        active = c.t < self.episode_steps
        if hold:
            keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, old)
            new_state, new_mem = keep(new_state, state), keep(new_mem, mem)
        reward = jnp.where(active, new_state.reward, 0.0)
        terminated = active & (new_state.done > 0)
        t = jnp.where(terminated, self.episode_steps, c.t + active.astype(jnp.int32))
        return Carry(new_state, new_mem, t), reward

    def high_level_step(
        self, carry: Carry, action: jax.Array, beta: BetaParams, record: bool = False, hold: bool = True
    ):
        """Run G low-level steps under one high-level action. Returns (carry, summed reward, per-step trace).

        Steps past the episode's end earn nothing; with `hold` they also leave the state as it was at the end (PPO
        bootstraps from that state's observation). A whole-episode return needs only the reward masked: without
        `hold` the rollout skips copying the whole physics state every step."""
        joints = self.env.joints
        beta = self.unravel(beta)
        carry, target = self.begin_action(carry, action)

        def low_level(c: Carry, i):
            q, qd, e, edot, u = self.pd_terms(c, target)
            obs_nn = None
            if self.beta is not None:
                obs_nn = self.nn_observation(c, target, e, q, qd, i)
                net_in = obs_nn if beta.norm is None else beta.norm.apply(obs_nn)
                u_nn = self.beta.command(beta.layers, net_in, e, edot)
                u = lowlevel.blend(beta.alpha, u, u_nn, joints)
            nxt, reward = self.physics_step(c, target, u, hold)
            active = c.t < self.episode_steps
            # qpos: every coordinate (the goal's and an obstacle's slide joints too), for a replay of the episode
            trace = {"q": q, "qd": qd, "target": target, "u": u, "reward": reward, "active": active,
                     "qpos": c.env_state.pipeline_state.qpos} if record else None
            if record and obs_nn is not None:
                trace["nn_obs"] = obs_nn  # beta_NN's observation as the env gives it (before any standardising)
            return nxt, (reward, trace)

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


# --- PPO's views: one env step = one high-level step (rho's PPO) or one low-level step (J.1's beta PPO) ----------
def episode_keys(key: jax.Array, steps: int) -> jax.Array:
    """The keys of the fresh episodes that each of the next `steps` steps of an env with this key would begin
    if its episode ended there, (steps, 2): each step splits one off the env's key chain, used or not. PPO
    builds those episodes (`BiLevel.init`) outside its rollout, so the rollout's program holds no reset."""

    def next_key(k, _):
        k, k_ep = jax.random.split(k)
        return k, k_ep

    return jax.lax.scan(next_key, key, None, length=steps)[1]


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

    episode_keys = staticmethod(episode_keys)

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


@struct.dataclass
class LLState:
    carry: Carry
    target: jax.Array  # the current high-level action's decoded target
    i: jax.Array  # int32: low-level steps taken under the current high-level action (0 .. G - 1)
    obs: jax.Array  # beta_NN's observation for the next step (Table 2)
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array  # the observation the step reached, before any auto-reset
    episode_return: jax.Array
    returned_episode_return: jax.Array
    key: jax.Array


@dataclass(frozen=True)
class LowLevelEnv:
    """beta_NN's view for PPO (the J.1 ablation): one env step is one low-level step, the action a raw output of
    beta_NN (`BetaNet.output` turns it into a command, blended with the PD law by alpha). rho is frozen: every G
    steps it acts with `rho` (its mode) on the environment's observation. The frozen data `env.step` and `reset`
    take is `(rho_params, alpha)`. Episodes are the bi-level rollout's (`episode_steps` low-level steps, the last
    high-level action cut short), auto-resetting at their end like HighLevelEnv."""

    bilevel: BiLevel
    rho: Callable  # (rho_params, obs, key) -> action in [-1, 1]^n, deterministic

    episode_keys = staticmethod(episode_keys)

    @property
    def observation_size(self) -> int:
        return self.bilevel.beta.input_size

    @property
    def action_size(self) -> int:
        return self.bilevel.beta.output_size

    def _going_on(self, carry: Carry, target: jax.Array, i: jax.Array, rho_params):
        """(carry, target, observation) at low-level step i of an episode: at i = 0 rho's next action arrives."""
        acted, new_target = self.bilevel.begin_action(carry, self.rho(rho_params, carry.env_state.obs, None))
        new = i == 0
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(new, a, b), acted, carry)
        target = jnp.where(new, new_target, target)
        q, qd, e, _, _ = self.bilevel.pd_terms(carry, target)
        return carry, target, self.bilevel.nn_observation(carry, target, e, q, qd, i)

    def reset(self, key: jax.Array, frozen) -> LLState:
        rho_params, _ = frozen
        k_ep, k_next = jax.random.split(key)
        carry = self.bilevel.init(k_ep)
        i = jnp.zeros((), jnp.int32)
        carry, target, obs = self._going_on(carry, jnp.zeros(self.bilevel.env.joints.n, jnp.float32), i, rho_params)
        zero, false = jnp.zeros((), jnp.float32), jnp.zeros((), bool)
        return LLState(carry, target, i, obs, zero, false, false, obs, zero, zero, k_next)

    def step(self, state: LLState, action: jax.Array, frozen, start: Carry) -> LLState:
        """One low-level step; where it ends the episode, the env goes on from `start` (as HighLevelEnv.step)."""
        rho_params, alpha = frozen
        bl = self.bilevel
        _, _, e, edot, u_pd = bl.pd_terms(state.carry, state.target)
        u = lowlevel.blend(alpha, u_pd, bl.beta.output(action, e, edot), bl.env.joints)
        # Every step starts inside its episode (an ended one was reset): no held state needed.
        carry, reward = bl.physics_step(state.carry, state.target, u, hold=False)
        ended = carry.t >= bl.episode_steps
        terminated = ended & (carry.env_state.done > 0)
        truncated = ended & ~terminated
        key, _ = jax.random.split(state.key)  # the chain `episode_keys` follows
        i = (state.i + 1) % bl.G
        q, qd, e, _, _ = bl.pd_terms(carry, state.target)
        final_obs = bl.nn_observation(carry, state.target, e, q, qd, i)  # bootstraps a truncation's value
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(ended, a, b), start, carry)
        i = jnp.where(ended, 0, i)
        carry, target, obs = self._going_on(carry, state.target, i, rho_params)
        ep_return = state.episode_return + reward
        return LLState(
            carry=carry,
            target=target,
            i=i,
            obs=obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            episode_return=jnp.where(ended, 0.0, ep_return),
            returned_episode_return=jnp.where(ended, ep_return, state.returned_episode_return),
            key=key,
        )
