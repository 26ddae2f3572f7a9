"""MJX's body-tree sums in a fixed order, so a GPU run of any suite env is the same bits every time.

MJX's `scan.body_tree` adds each body's children into it with `jax.ops.segment_sum`, a scatter-add. On a GPU XLA
runs a scatter-add as atomic adds in whatever order its threads arrive; where a body has three children or more
(Ant's torso has four legs, Humanoid's and Pusher's trees branch too) the rounding of that sum can differ from one
run to the next, and a resumed GPU run would drift from the uninterrupted one (tests/test_gpu_determinism.py).

The children of each body are known from the model when the program is traced, so the sum can be written as a few
gathers and adds in index order instead: ((0 + x_a) + x_b) + x_c, one order on every device and every run. It is a
different rounding from XLA's CPU scatter, not a different model: over 100 Ant steps on a CPU the two differ by
1e-5 at most (2e-4 on Humanoid, whose dynamics amplify it). Only `segment_sum` calls with indices fixed at trace
time (numpy arrays, as body_tree's are) take this path; any other call is jax's own.

`install()` points `mujoco.mjx._src.scan`'s `jax` at a view of jax whose `ops.segment_sum` is this one; nothing
else in MJX or JAX changes. It is written for mujoco-mjx 3.17 (the pinned version) and checks what it replaces.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np


def ordered_segment_sum(data, segment_ids, num_segments=None, **kwargs):
    """`jax.ops.segment_sum`, in index order within each segment where `segment_ids` is a numpy array."""
    if kwargs or not isinstance(segment_ids, np.ndarray) or num_segments is None:
        return jax.ops.segment_sum(data, segment_ids, num_segments, **kwargs)
    ids = np.asarray(segment_ids)
    members = [np.flatnonzero(ids == s) for s in range(num_segments)]
    depth = max((len(m) for m in members), default=0)
    out = jnp.zeros((num_segments,) + data.shape[1:], data.dtype)
    for j in range(depth):
        rows = np.asarray([m[j] if j < len(m) else 0 for m in members])
        present = np.asarray([j < len(m) for m in members]).reshape((-1,) + (1,) * (data.ndim - 1))
        out = out + jnp.where(present, data[rows], jnp.zeros((), data.dtype))
    return out


def _jax_with_ordered_segment_sum() -> types.ModuleType:
    view = types.ModuleType("jax_with_ordered_segment_sum")
    view.__dict__.update({k: v for k, v in vars(jax).items() if not k.startswith("__")})
    ops = types.ModuleType("jax.ops_with_ordered_segment_sum")
    ops.__dict__.update({k: v for k, v in vars(jax.ops).items() if not k.startswith("__")})
    ops.segment_sum = ordered_segment_sum
    view.ops = ops
    return view


def install() -> None:
    """Give MJX's body-tree scan the ordered sums (idempotent)."""
    from mujoco.mjx._src import scan

    if getattr(scan.jax, "ops", None) is not None and scan.jax.ops.segment_sum is ordered_segment_sum:
        return
    if scan.jax is not jax:
        raise RuntimeError("mujoco.mjx._src.scan no longer uses jax as evoctl expects: ordered sums not installed")
    scan.jax = _jax_with_ordered_segment_sum()
