"""The J.1 ablation's low level: beta_NN trained by PPO at 500 Hz instead of PGPE (`low_level: ppo`).

PPO is evoctl.learn.ppo's, unchanged in its rollout, loss and update; what differs is the env and the network:
- the env is `control.bilevel.LowLevelEnv`: one step is one low-level step, rho (frozen, acting with its mode)
  picks a target every G steps, and the command is blended with the PD law by the section's alpha, as in every
  rollout;
- the actor is beta_NN itself (`BetaActorCritic.beta`: the variant's observations, its width and depth), made a
  Gaussian policy: beta_NN's raw output is the mean, with a learned state-independent log std (as rho's). A sample
  goes through beta_NN's own output map (`BetaNet.output`: tanh into the actuator range, or softplus gains), so the
  mean's command is exactly beta_NN's, and beta_flat is the actor's parameters raveled the way PGPE's vector is
  (`beta_flat`); the rollouts of rho's PPO phase and the evaluation use that deterministic beta_NN;
- the critic is a separate 2 x `low_ppo.hidden` tanh trunk with a value head (F.1's critic) on the same
  observation;
- no observation normaliser (beta_NN reads raw observations in every rollout) and no action clipping (the output
  map bounds the command).
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from evoctl.control.bilevel import BiLevel, LowLevelEnv
from evoctl.control.lowlevel import MLP, BetaNet
from evoctl.learn import ppo


class BetaActorCritic(nn.Module):
    """beta_NN's MLP as the Gaussian's mean, a log std per output, and a critic of its own."""

    hidden: int  # beta_NN's width
    layers: int  # beta_NN's depth
    out: int  # beta_NN's raw outputs
    critic_hidden: int

    @nn.compact
    def __call__(self, x):
        mean = MLP(self.hidden, self.layers, self.out, name="beta")(x)
        log_std = self.param("log_std", nn.initializers.zeros, (self.out,))
        ortho, zeros = nn.initializers.orthogonal, nn.initializers.zeros
        h = x
        for _ in range(2):
            h = nn.tanh(nn.Dense(self.critic_hidden, kernel_init=ortho(np.sqrt(2)), bias_init=zeros)(h))
        value = nn.Dense(1, kernel_init=ortho(1.0), bias_init=zeros)(h)
        return mean, log_std, jnp.squeeze(value, -1)


@dataclass(frozen=True, eq=False)
class LowLevelPPO:
    ppo: ppo.PPO
    beta: BetaNet

    @classmethod
    def build(cls, cfg, bilevel: BiLevel, rho_policy) -> "LowLevelPPO":
        """`rho_policy`: rho's deterministic `(params, obs, key) -> action` (PPO.policy(deterministic=True))."""
        beta = bilevel.beta
        net = BetaActorCritic(beta.hidden, beta.layers, beta.output_size, cfg.low_ppo.hidden)
        env = LowLevelEnv(bilevel, rho_policy)
        return cls(ppo.PPO(cfg.low_ppo, env, net, normalize_obs=False, clip_actions=False), beta)

    def init(self, key: jax.Array, beta_flat: jax.Array, frozen) -> ppo.PPOState:
        """PPO's state with beta_NN's parameters `beta_flat` as the actor; `frozen` = (rho_params, alpha)."""
        state = self.ppo.init(key, frozen)
        params = state.params
        params = {**params, "params": {**params["params"], "beta": self.beta.unravel(beta_flat)["params"]}}
        return state.replace(params=params, opt_state=self.ppo.optimizer().init(params))

    def beta_flat(self, state: ppo.PPOState) -> jax.Array:
        """The actor's beta_NN as the flat vector the rollouts use (BetaNet.unravel's inverse)."""
        return ravel_pytree({"params": state.params["params"]["beta"]})[0]

    def update(self, state: ppo.PPOState, frozen):
        """One PPO update of beta_NN (rho frozen; `frozen` = (rho_params, alpha)): (state, metrics)."""
        return self.ppo.update(state, frozen)
