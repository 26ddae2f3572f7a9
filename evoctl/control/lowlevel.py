"""The learned low-level controller beta_NN (appendix G), its Table 2 observations, and the alpha blend.

beta_NN is a deterministic 3 x 256 tanh MLP. Its parameters travel as one flat float32 vector (what PGPE
evolves); `BetaNet.unravel` turns the vector back into flax parameters, once per episode or high-level step
(slicing a population's vectors at every low-level step is a measurable share of an ES generation:
docs/performance.md).

Observation pieces, per Table 2 (n joints, all at the current low-level step):
  s    the environment observation         a    the decoded high-level target (pd.decode)
  e    the PD law's tracking error          q, qdot  joint positions and velocities
  t/T  i / G, the step within the current high-level action
Outputs: torque, squashed by tanh into the actuator range; or, for learned_gains, positive gains
(Kp, Kd) = softplus(.) + 1e-4 that the base PD law then uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from evoctl.control import pd
from evoctl.envs.base import JointSpec

# variant -> (observation pieces, output kind, base PD law)
VARIANTS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "full_state": (("s", "a", "e", "q", "qd", "phase"), "torque", "position"),
    "residual_state": (("e", "phase"), "torque", "position"),
    "target_proprio": (("a", "q", "qd", "e", "phase"), "torque", "position"),
    "target": (("a", "q", "qd", "phase"), "torque", "position"),
    "learned_gains": (("s", "a", "q", "qd", "phase"), "gains", "position"),
    "delta_position": (("s", "a", "e", "q", "qd", "phase"), "torque", "delta"),
}
GAIN_FLOOR = 1e-4  # keeps learned gains strictly positive even where softplus underflows
# EvoJAX's ObsNormalizer: a variance floor (a constant input is centred, not blown up) and standardised inputs
# clipped to +-5.
NORM_VAR_MIN, NORM_CLIP = 1e-6, 5.0


@struct.dataclass
class InputNorm:
    """Statistics that standardise beta_NN's observation (`es.obs_norm`); `count` 0 until they are taken."""

    mean: jax.Array  # (input_size,)
    var: jax.Array  # (input_size,)
    count: jax.Array  # float32: observations they were taken from

    @classmethod
    def empty(cls, size: int) -> "InputNorm":
        zeros = jnp.zeros((size,), jnp.float32)
        return cls(zeros, zeros, jnp.zeros((), jnp.float32))

    @classmethod
    def of(cls, obs: jax.Array, mask: jax.Array) -> "InputNorm":
        """Mean and variance of the rows of `obs` (n, input_size) where `mask` (n,) is set."""
        w = mask.astype(jnp.float32)
        count = jnp.sum(w)
        mean = jnp.sum(obs * w[:, None], axis=0) / count
        var = jnp.sum(jnp.square(obs - mean) * w[:, None], axis=0) / count
        return cls(mean, var, count)

    def apply(self, obs: jax.Array) -> jax.Array:
        return jnp.clip((obs - self.mean) / jnp.sqrt(jnp.maximum(self.var, NORM_VAR_MIN)), -NORM_CLIP, NORM_CLIP)


def observation(variant: str, s, a, e, q, qd, phase) -> jax.Array:
    pieces = {"s": s, "a": a, "e": e, "q": q, "qd": qd, "phase": jnp.atleast_1d(phase)}
    return jnp.concatenate([pieces[name] for name in VARIANTS[variant][0]])


def observation_size(variant: str, obs_size: int, n_joints: int) -> int:
    sizes = {"s": obs_size, "a": n_joints, "e": n_joints, "q": n_joints, "qd": n_joints, "phase": 1}
    return sum(sizes[name] for name in VARIANTS[variant][0])


class MLP(nn.Module):
    hidden: int
    layers: int
    out: int

    @nn.compact
    def __call__(self, x):
        for _ in range(self.layers):
            x = nn.tanh(nn.Dense(self.hidden)(x))
        return nn.Dense(self.out)(x)


@dataclass(frozen=True)
class BetaNet:
    """beta_NN for one variant and one environment's joints."""

    variant: str
    obs_size: int
    joints: JointSpec
    hidden: int = 256
    layers: int = 3

    @property
    def output_kind(self) -> str:
        return VARIANTS[self.variant][1]

    @property
    def base_law(self) -> str:
        return VARIANTS[self.variant][2]

    @property
    def module(self) -> MLP:
        n = self.joints.n
        return MLP(self.hidden, self.layers, 2 * n if self.output_kind == "gains" else n)

    @property
    def input_size(self) -> int:
        return observation_size(self.variant, self.obs_size, self.joints.n)

    def init_flat(self, key: jax.Array) -> jax.Array:
        params = self.module.init(key, jnp.zeros(self.input_size))
        flat, _ = ravel_pytree(params)
        return flat

    def unravel(self, flat: jax.Array):
        template = jax.eval_shape(lambda: self.module.init(jax.random.PRNGKey(0), jnp.zeros(self.input_size)))
        zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), template)
        return ravel_pytree(zeros)[1](flat)

    @property
    def num_params(self) -> int:
        template = jax.eval_shape(lambda: self.module.init(jax.random.PRNGKey(0), jnp.zeros(self.input_size)))
        return sum(x.size for x in jax.tree_util.tree_leaves(template))

    def raw(self, params, obs: jax.Array) -> jax.Array:
        """The network's output for unravelled `params` (see `unravel`)."""
        return self.module.apply(params, obs)

    def gains(self, out: jax.Array) -> tuple[jax.Array, jax.Array]:
        n = self.joints.n
        g = jax.nn.softplus(out) + GAIN_FLOOR
        return g[:n], g[n:]

    @property
    def output_size(self) -> int:
        """Size of the network's raw output: a torque per joint, or (Kp, Kd) per joint."""
        return self.module.out

    def command(self, params, obs: jax.Array, e: jax.Array, edot: jax.Array) -> jax.Array:
        """beta_NN's actuator command (ctrl units, inside the ctrl range), for unravelled `params`."""
        return self.output(self.raw(params, obs), e, edot)

    def output(self, out: jax.Array, e: jax.Array, edot: jax.Array) -> jax.Array:
        """The actuator command of a raw network output `out` (for PPO's low level: a Gaussian sample around it)."""
        lo, hi = self.joints.ctrl_low, self.joints.ctrl_high
        if self.output_kind == "gains":
            kp, kd = self.gains(out)
            return jnp.clip(kp * e + kd * edot, lo, hi)
        return lo + (jnp.tanh(out) + 1.0) / 2.0 * (hi - lo)


def blend(alpha: jax.Array, u_pd: jax.Array, u_nn: jax.Array, joints: JointSpec) -> jax.Array:
    """beta = alpha * beta_PD + (1 - alpha) * beta_NN (section 3.2)."""
    return jnp.clip(alpha * u_pd + (1.0 - alpha) * u_nn, joints.ctrl_low, joints.ctrl_high)


__all__ = ["VARIANTS", "BetaNet", "InputNorm", "blend", "observation", "observation_size", "pd"]
