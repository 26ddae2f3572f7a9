"""What the bitwise tests share: a state's leaves, and their comparison bit for bit."""

from __future__ import annotations

import jax
import numpy as np


def leaves(state) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


def assert_same_bits(a, b) -> None:
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and np.array_equal(x, y)
