"""PPO for the high-level policy rho, with PureJaxRL's ppo_continuous_action semantics.

One env step is one high-level step of `HighLevelEnv` (31.25 Hz at G = 16). Differences from PureJaxRL, all on
purpose:
- Truncation is not termination: an episode cut after `episode_steps` bootstraps from V(final_obs) (see `gae`).
- Actor and critic share one 2 x hidden tanh trunk (the paper's F.1), with two heads.
- The observation / reward normalisers' statistics live in `PPOState` instead of in env wrappers, so a trained
  state carries everything `policy` needs, and the run is one pure function of (key, beta).
- The low-level controller's parameters `beta` are data passed through to `env.step`; EvoControl changes them
  between phases without recompiling.

The same PPO trains the low level in the J.1 ablation (evoctl.learn.low_ppo): another env (one step = one
low-level step), another network, no observation normaliser and no action clipping (`net`, `normalize_obs`,
`clip_actions`); `beta` is then whatever that env's `step` takes as frozen data.

Everything is pure and jit-able: `jax.jit(ppo.update)`, and `train` (init, then a `lax.scan` of `update`) vmaps
over keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from evoctl.config import PPOConfig
from evoctl.control.bilevel import BetaParams, HighLevelEnv, HLState

_LOG_2PI = math.log(2.0 * math.pi)


# --- network -------------------------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """Shared 2-layer tanh trunk; actor head -> Gaussian mean, state-independent log_std; critic head -> V."""

    action_dim: int
    hidden: int = 256

    @nn.compact
    def __call__(self, x):
        ortho = nn.initializers.orthogonal
        zeros = nn.initializers.zeros
        h = x
        for _ in range(2):
            h = nn.tanh(nn.Dense(self.hidden, kernel_init=ortho(np.sqrt(2)), bias_init=zeros)(h))
        # A 0.01-scaled actor head starts the mean near 0: the first policy is ~N(0, 1) whatever the obs.
        mean = nn.Dense(self.action_dim, kernel_init=ortho(0.01), bias_init=zeros)(h)
        log_std = self.param("log_std", zeros, (self.action_dim,))
        value = nn.Dense(1, kernel_init=ortho(1.0), bias_init=zeros)(h)
        return mean, log_std, jnp.squeeze(value, -1)


def gaussian_log_prob(x, mean, log_std):
    """Log density of a diagonal Gaussian, summed over the action dimensions."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


# --- running normalisers (PureJaxRL's NormalizeVecObservation / NormalizeVecReward) ---------------------------
@struct.dataclass
class RunningStats:
    """Running mean / variance, merged batch by batch (Chan et al.), as PureJaxRL's wrappers do."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array  # float32; starts at 1e-4 so the first merge is (almost) the batch's own statistics

    @classmethod
    def create(cls, shape=()) -> "RunningStats":
        return cls(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32), jnp.asarray(1e-4, jnp.float32))

    def update(self, batch: jax.Array) -> "RunningStats":
        """Merge a batch whose leading axis is the environments."""
        b_mean, b_var, b_count = jnp.mean(batch, axis=0), jnp.var(batch, axis=0), batch.shape[0]
        delta = b_mean - self.mean
        tot = self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot
        return RunningStats(self.mean + delta * b_count / tot, m2 / tot, tot)

    def normalize(self, x: jax.Array) -> jax.Array:
        return (x - self.mean) / jnp.sqrt(self.var + 1e-8)


@struct.dataclass
class RewardNorm:
    """Scales rewards by the std of a running discounted return (not centred: the sign of a reward matters)."""

    stats: RunningStats  # scalar statistics of `ret`
    ret: jax.Array  # (num_envs,) discounted return of each env's current episode

    def update(self, reward, done, gamma):
        ret = self.ret * gamma + reward
        stats = self.stats.update(ret)
        scaled = reward / jnp.sqrt(stats.var + 1e-8)
        # The next episode's return starts from 0. (PureJaxRL multiplies by 1 - done of the same step, which drops
        # the ending episode's return one step early and carries its last reward into the next episode.)
        return scaled, RewardNorm(stats, jnp.where(done, 0.0, ret))


# --- GAE -----------------------------------------------------------------------------------------------------
def gae(rewards, values, next_values, terminated, done, gamma, lam):
    """Generalised advantage estimation over time-major (T, ...) arrays, truncation-aware.

    next_values[t] = V(final_obs[t]), the value of the state step t reached (before any auto-reset), so
        delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
    bootstraps through a truncation but not through a termination, and
        A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1},   done = terminated | truncated,
    stops the recursion at every episode end (A_T = 0 past the rollout). Returns (advantages, targets = A + V).
    """
    terminated = terminated.astype(values.dtype)
    done = done.astype(values.dtype)
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values

    def back(a_next, x):
        delta, d = x
        a = delta + gamma * lam * (1.0 - d) * a_next
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (deltas, done), reverse=True)
    return adv, adv + values


# --- state ---------------------------------------------------------------------------------------------------
@struct.dataclass
class PPOState:
    params: dict
    opt_state: optax.OptState
    obs_norm: RunningStats
    rew_norm: RewardNorm
    env_state: HLState  # batched over num_envs
    key: jax.Array  # raw uint32 PRNGKey
    update_step: jax.Array  # int32: updates done


@struct.dataclass
class Transition:
    obs: jax.Array  # normalised with the statistics of the time it was collected (as PureJaxRL)
    action: jax.Array  # the unclipped Gaussian sample: its log-prob is what the ratio uses
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array  # scaled, if normalize_reward
    final_obs: jax.Array  # normalised; bootstraps the value of the step's end
    terminated: jax.Array
    done: jax.Array
    returned_episode_return: jax.Array  # raw return of the episode that ended at this step (if done)


def all_finite(tree) -> jax.Array:
    """Whether every float in `tree` is finite (a bool scalar)."""
    floats = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    leaves = [jnp.all(jnp.isfinite(x)) for x in floats]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def random_params(action_size: int) -> jax.Array:
    """`random_policy`'s params: only their shape (action_size,) is used."""
    return jnp.zeros((action_size,), jnp.float32)


def random_policy(params, obs, key):
    """The `random` baseline: a ~ U[-1, 1]^action_size, action_size = params.shape[0] (see `random_params`)."""
    return jax.random.uniform(key, jnp.shape(params), minval=-1.0, maxval=1.0)


# --- PPO -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PPO:
    cfg: PPOConfig
    env: HighLevelEnv  # or any env with its reset / step / episode_keys / bilevel (control.bilevel.LowLevelEnv)
    net: nn.Module | None = None  # `(mean, log_std, value) = net(obs)`; default: ActorCritic (F.1)
    normalize_obs: bool = True  # running observation statistics (PureJaxRL's NormalizeVecObservation)
    clip_actions: bool = True  # the env gets the sample clipped to [-1, 1] (PureJaxRL's ClipAction)

    @property
    def network(self) -> nn.Module:
        return self.net if self.net is not None else ActorCritic(self.env.action_size, self.cfg.hidden)

    def _normalized(self, stats: RunningStats, obs: jax.Array) -> jax.Array:
        return stats.normalize(obs) if self.normalize_obs else obs

    def _tracked(self, stats: RunningStats, obs: jax.Array) -> RunningStats:
        return stats.update(obs) if self.normalize_obs else stats

    @property
    def batch_size(self) -> int:
        return self.cfg.num_envs * self.cfg.num_steps

    def num_updates(self, total_steps: int | None = None) -> int:
        total = self.cfg.total_steps if total_steps is None else total_steps
        return int(total) // self.batch_size

    def optimizer(self) -> optax.GradientTransformation:
        c = self.cfg
        return optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(c.lr, eps=1e-5))

    # --- init ------------------------------------------------------------------------------------------------
    def init(self, key: jax.Array, *reset_args) -> PPOState:
        """Fresh parameters and num_envs freshly reset envs (`reset_args`: what the env's reset takes besides a key,
        the same for every env)."""
        k_params, k_env, k_run = jax.random.split(key, 3)
        params = self.network.init(k_params, jnp.zeros((self.env.observation_size,), jnp.float32))
        env_state = jax.vmap(lambda k: self.env.reset(k, *reset_args))(jax.random.split(k_env, self.cfg.num_envs))
        # As NormalizeVecObservation does at reset: the first observations already count.
        obs_norm = self._tracked(RunningStats.create((self.env.observation_size,)), env_state.obs)
        rew_norm = RewardNorm(RunningStats.create(), jnp.zeros((self.cfg.num_envs,), jnp.float32))
        return PPOState(
            params=params,
            opt_state=self.optimizer().init(params),
            obs_norm=obs_norm,
            rew_norm=rew_norm,
            env_state=env_state,
            key=k_run,
            update_step=jnp.zeros((), jnp.int32),
        )

    # --- rollout ---------------------------------------------------------------------------------------------
    def episode_starts(self, state: PPOState):
        """Where each env goes on if its episode ends at a step of the next rollout: (num_steps, num_envs, ...).
        One flat vmap of the reset over all of them (a nested one compiles more slowly)."""
        steps, envs = self.cfg.num_steps, self.cfg.num_envs
        keys = jax.vmap(self.env.episode_keys, in_axes=(0, None))(state.env_state.key, steps)  # (envs, steps, 2)
        starts = jax.vmap(self.env.bilevel.init)(jnp.swapaxes(keys, 0, 1).reshape(steps * envs, -1))
        return jax.tree_util.tree_map(lambda x: x.reshape(steps, envs, *x.shape[1:]), starts)

    def _rollout(self, state: PPOState, key: jax.Array, beta: BetaParams, starts):
        c, net = self.cfg, self.network
        step_env = jax.vmap(self.env.step, in_axes=(0, 0, None, 0))

        def step(carry, xs):
            k, start = xs
            obs_norm, rew_norm, env_state = carry
            obs = self._normalized(obs_norm, env_state.obs)
            mean, log_std, value = net.apply(state.params, obs)
            action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
            log_prob = gaussian_log_prob(action, mean, log_std)
            # PureJaxRL's ClipAction: the env gets the clipped action, the buffer keeps the sample.
            env_state = step_env(env_state, jnp.clip(action, -1.0, 1.0) if self.clip_actions else action, beta, start)
            done = env_state.terminated | env_state.truncated
            obs_norm = self._tracked(obs_norm, env_state.obs)
            reward = env_state.reward
            if c.normalize_reward:
                reward, rew_norm = rew_norm.update(reward, done, c.gamma)
            t = Transition(
                obs=obs,
                action=action,
                log_prob=log_prob,
                value=value,
                reward=reward,
                final_obs=self._normalized(obs_norm, env_state.final_obs),
                terminated=env_state.terminated,
                done=done,
                returned_episode_return=env_state.returned_episode_return,
            )
            return (obs_norm, rew_norm, env_state), t

        keys = jax.random.split(key, c.num_steps)
        (obs_norm, rew_norm, env_state), traj = jax.lax.scan(
            step, (state.obs_norm, state.rew_norm, state.env_state), (keys, starts)
        )
        return state.replace(obs_norm=obs_norm, rew_norm=rew_norm, env_state=env_state), traj

    # --- loss ------------------------------------------------------------------------------------------------
    def _loss(self, params, traj: Transition, adv, targets):
        c = self.cfg
        mean, log_std, value = self.network.apply(params, traj.obs)
        log_prob = gaussian_log_prob(traj.action, mean, log_std)

        # Clipped value loss.
        value_clipped = traj.value + jnp.clip(value - traj.value, -c.clip_eps, c.clip_eps)
        value_loss = 0.5 * jnp.mean(jnp.maximum((value - targets) ** 2, (value_clipped - targets) ** 2))

        # Clipped surrogate, advantages normalised per minibatch.
        log_ratio = log_prob - traj.log_prob
        ratio = jnp.exp(log_ratio)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        actor_loss = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - c.clip_eps, 1 + c.clip_eps) * adv))
        entropy = jnp.mean(gaussian_entropy(log_std))

        total = actor_loss + c.vf_coef * value_loss - c.ent_coef * entropy
        aux = {
            "value_loss": value_loss,
            "actor_loss": actor_loss,
            "entropy": entropy,
            "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),  # the k3 estimator: >= 0, low variance
            "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > c.clip_eps).astype(jnp.float32)),
        }
        return total, aux

    # --- update ----------------------------------------------------------------------------------------------
    def update(self, state: PPOState, beta: BetaParams, starts=None):
        """One rollout (num_steps x num_envs env steps), then update_epochs x num_minibatches PPO steps.
        `starts`: `episode_starts(state)`, when it was computed apart. It is computed here otherwise, which learns the
        same bits; only a just-reset physics state's derived fields may differ in the last bits."""
        c = self.cfg
        key, k_roll, k_epochs = jax.random.split(state.key, 3)
        starts = self.episode_starts(state) if starts is None else starts
        state, traj = self._rollout(state, k_roll, beta, starts)

        # Bootstrap values: V(final_obs_t) with the parameters that collected the rollout.
        _, _, next_values = self.network.apply(state.params, traj.final_obs)
        adv, targets = gae(traj.reward, traj.value, next_values, traj.terminated, traj.done, c.gamma, c.gae_lambda)

        tx = self.optimizer()
        grad_fn = jax.value_and_grad(self._loss, has_aux=True)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((self.batch_size,) + x.shape[2:]), (traj, adv, targets))

        def minibatch(carry, mb):
            params, opt_state = carry
            (loss, aux), grads = grad_fn(params, *mb)
            updates, opt_state = tx.update(grads, opt_state, params)
            finite = jnp.isfinite(loss) & all_finite(grads)
            return (optax.apply_updates(params, updates), opt_state), {"loss": loss, **aux, "finite": finite}

        def epoch(carry, k):
            perm = jax.random.permutation(k, self.batch_size)
            mbs = jax.tree_util.tree_map(
                lambda x: jnp.take(x, perm, axis=0).reshape((c.num_minibatches, -1) + x.shape[1:]), flat
            )
            return jax.lax.scan(minibatch, carry, mbs)

        (params, opt_state), losses = jax.lax.scan(
            epoch, (state.params, state.opt_state), jax.random.split(k_epochs, c.update_epochs)
        )

        # Mean return of the episodes that ended in this rollout; a count keeps it NaN-free when none did.
        ended = traj.done.astype(jnp.float32)
        episodes = jnp.sum(ended)
        mean_return = jnp.sum(traj.returned_episode_return * ended) / jnp.maximum(episodes, 1.0)
        update_step = state.update_step + 1
        # Divergence: every minibatch's loss and gradient, and the parameters and normalisers the update leaves,
        # finite. Read with the other metrics (no device read of its own); the loop stops on False.
        finite = jnp.all(losses.pop("finite")) & all_finite((params, state.obs_norm, state.rew_norm.stats))
        metrics = {k: jnp.mean(v) for k, v in losses.items()}
        metrics["finite"] = finite
        metrics.update(
            returned_episode_return=mean_return,
            episodes=episodes,
            env_steps=update_step * self.batch_size,  # env steps so far (high-level ones for rho)
            action_std=jnp.mean(jnp.exp(params["params"]["log_std"])),
        )
        state = state.replace(params=params, opt_state=opt_state, key=key, update_step=update_step)
        return state, metrics

    # --- acting ----------------------------------------------------------------------------------------------
    @staticmethod
    def policy_params(state: PPOState):
        """What `policy` needs: (params, obs_norm)."""
        return state.params, state.obs_norm

    def policy(self, deterministic: bool) -> Callable:
        """`fn((params, obs_norm), obs, key) -> action in [-1, 1]^n` for one raw observation, the signature
        `BiLevel.episode_return` takes. Deterministic acts with the Gaussian's mean (its mode)."""
        net = self.network

        def act(policy_params, obs, key):
            params, obs_norm = policy_params
            mean, log_std, _ = net.apply(params, obs_norm.normalize(obs))
            if deterministic:
                return jnp.clip(mean, -1.0, 1.0)
            return jnp.clip(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), -1.0, 1.0)

        return act

