"""Fixed low-level PD controllers (Table 1, appendix F.2) and the direct-torque law, for n joints.

Units. A high-level action a is clipped to [-1, 1]^n and decoded into the law's target:
  position      q_d  = mid + a * half            (mid, half: centre and half-width of the joint range)
  delta         q_d  = q_k + a * half            (q_k: joint position when the high-level action arrived)
  velocity      v_d  = a * max_velocity
  int_velocity  v_d  = a * max_velocity, integrated into a position target (below)
  torque        u    = a, rescaled to the actuator's ctrl range
The paper leaves these scales open; the joint range makes every reachable angle a possible target.

Control laws (output in actuator ctrl units, clipped to the ctrl range):
  position      u = Kp (q_d - q) + Kd (0 - qdot)
  delta         u = Kp (q_k + dq_d - q) + Kd (0 - qdot)
  velocity      u = Kp (v_d - qdot) + Kd (0 - qdot)
  int_velocity  u = Kp (q_int - q) + Kd (0 - qdot),  q_int <- q_int + dt (v_prev + v_d) / 2  (trapezoidal rule),
                q_int starts at the episode's initial q and is kept inside the joint range (no wind-up).

Gains. Kp defaults to 1 (the paper's normalised-torque gain). Kd comes from a damping ratio zeta the way MuJoCo's
`dampratio` does: with the actuator gear g and the joint's effective inertia I (mass-matrix diagonal, armature
included), the closed loop I qddot = g (Kp e - Kd qdot) has stiffness g Kp and damping g Kd, so
    Kd = 2 zeta sqrt(g Kp I) / g.
Like MuJoCo's rule it ignores the joint's passive damping (a little extra damping on top of zeta).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from evoctl.config import ConfigError
from evoctl.envs.base import JointSpec

LAWS = ("position", "delta", "velocity", "int_velocity", "torque")


class Gains(NamedTuple):
    kp: np.ndarray
    kd: np.ndarray


def derive_kd(joints: JointSpec, kp: np.ndarray, damping_ratio: float) -> np.ndarray:
    """Kd = 2 zeta sqrt(g Kp I) / g: a critically damped closed loop at zeta = 1 (see the module docstring)."""
    g = joints.gear
    return 2.0 * damping_ratio * np.sqrt(g * kp * joints.inertia) / g


def _per_joint(name: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim > 1 or arr.size not in (1, n):
        raise ConfigError(f"control.{name}: {arr.size} values for {n} actuated joints (give one, or {n})")
    return np.broadcast_to(arr.reshape(-1), (n,)).copy()


def make_gains(joints: JointSpec, kp, kd=None, damping_ratio: float = 1.0, kd_at_kp=None) -> Gains:
    """Gains per joint. Without `kd`, Kd is derived from the damping ratio at Kp (or at `kd_at_kp`: a Kd tuned for
    one Kp and kept while Kp varies)."""
    n = joints.n
    kp_arr = _per_joint("kp", kp, n)
    if not np.all(np.isfinite(kp_arr) & (kp_arr >= 0)):
        raise ValueError("kp must be finite and non-negative")
    if kd is None:
        kd_kp = kp_arr if kd_at_kp is None else _per_joint("kd_at_kp", kd_at_kp, n)
        kd_arr = derive_kd(joints, kd_kp, damping_ratio)
    else:
        kd_arr = _per_joint("kd", kd, n)
    if not np.all(np.isfinite(kd_arr) & (kd_arr >= 0)):
        raise ValueError("kd must be finite and non-negative")
    return Gains(kp_arr.astype(np.float32), kd_arr.astype(np.float32))


@struct.dataclass
class PDMemory:
    """What a PD law remembers between low-level steps (per environment)."""

    q_k: jax.Array  # joint position when the current high-level action arrived
    q_int: jax.Array  # integrated position target (int_velocity)
    v_prev: jax.Array  # previous velocity command (trapezoidal rule)


def init_memory(q: jax.Array) -> PDMemory:
    return PDMemory(q_k=q, q_int=q, v_prev=jnp.zeros_like(q))


def new_high_level_action(memory: PDMemory, q: jax.Array) -> PDMemory:
    return memory.replace(q_k=q)


def decode(law: str, action: jax.Array, joints: JointSpec, max_velocity: float, memory: PDMemory) -> jax.Array:
    """Turn a high-level action in [-1, 1]^n into the law's target (position, velocity or ctrl)."""
    a = jnp.clip(action, -1.0, 1.0)
    mid = (joints.pos_high + joints.pos_low) / 2
    half = (joints.pos_high - joints.pos_low) / 2
    if law == "position":
        return mid + a * half
    if law == "delta":
        return memory.q_k + a * half
    if law in ("velocity", "int_velocity"):
        return a * max_velocity
    if law == "torque":
        lo, hi = joints.ctrl_low, joints.ctrl_high
        return lo + (a + 1.0) / 2.0 * (hi - lo)
    raise ValueError(f"unknown PD law {law!r}")


def errors(law: str, target: jax.Array, memory: PDMemory, q: jax.Array, qd: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The (position-like, velocity-like) tracking errors e and edot of the law; torque has none (zeros)."""
    if law in ("position", "delta"):
        return target - q, -qd
    if law == "velocity":
        return target - qd, -qd
    if law == "int_velocity":
        return memory.q_int - q, -qd
    if law == "torque":
        return jnp.zeros_like(q), jnp.zeros_like(qd)
    raise ValueError(f"unknown PD law {law!r}")


def torque(law: str, target: jax.Array, e: jax.Array, edot: jax.Array, kp, kd, joints: JointSpec) -> jax.Array:
    """The law's actuator command, clipped to the ctrl range."""
    u = target if law == "torque" else kp * e + kd * edot
    return jnp.clip(u, joints.ctrl_low, joints.ctrl_high)


def advance(law: str, memory: PDMemory, target: jax.Array, dt: float, joints: JointSpec) -> PDMemory:
    """After a low-level step: integrate the velocity target (trapezoidal rule) for int_velocity."""
    if law != "int_velocity":
        return memory
    q_int = memory.q_int + dt * (memory.v_prev + target) / 2.0
    q_int = jnp.clip(q_int, joints.pos_low, joints.pos_high)
    return memory.replace(q_int=q_int, v_prev=target)
