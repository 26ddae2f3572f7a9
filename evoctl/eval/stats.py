"""Statistics of evaluation returns: the paper's 95 % CI of a mean, a bootstrap CI across training seeds, and the
normalised score of section 5.

The paper pools the returns of all training seeds x evaluation episodes (3 x 128 = 384) and quotes the normal
95 % CI of their mean (appendix H); that CI treats the 384 episodes as independent draws and so leaves out how much
the result varies from one training seed to the next. `seed_bootstrap_ci` puts that variation back: it resamples
the seeds, and the episodes within each resampled seed, and quotes the percentile interval of the pooled mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def ci95(values) -> float:
    """Half-width of the normal-approximation 95 % CI of the mean (appendix H quotes 95 % CIs)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        return 0.0
    return float(Z95 * v.std(ddof=1) / math.sqrt(v.size))


def normalized_score(mean_return: float, random_return: float, best_baseline_return: float) -> float:
    """Section 5: 0 = the random policy, 100 = the best non-EvoControl baseline of the environment."""
    span = best_baseline_return - random_return
    if span == 0:
        return 0.0
    return 100.0 * (mean_return - random_return) / span


def seed_bootstrap_ci(returns_by_seed: Sequence, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile CI of the pooled mean return by a two-stage bootstrap: each resample draws as many seeds as there
    are, with replacement, then each drawn seed's episodes with replacement, and takes the mean over all drawn
    episodes. `returns_by_seed` holds one array of episode returns per training seed (their lengths may differ).
    The same inputs and `seed` give the same interval. Needs two seeds or more: with one, nothing varies across
    seeds."""
    groups = [np.asarray(r, dtype=np.float64).ravel() for r in returns_by_seed]
    if len(groups) < 2:
        raise ValueError("a CI across seeds needs at least two seeds")
    if any(g.size == 0 for g in groups):
        raise ValueError("a seed without returns")
    rng = np.random.default_rng(seed)
    n = len(groups)
    picks = rng.integers(0, n, size=(resamples, n))  # which seed fills each slot of each resample
    sums = np.zeros((resamples, n))
    counts = np.zeros((resamples, n))
    for k, g in enumerate(groups):
        slots = picks == k
        draws = rng.integers(0, g.size, size=(int(slots.sum()), g.size))
        sums[slots] = g[draws].sum(axis=1)
        counts[slots] = g.size
    means = sums.sum(axis=1) / counts.sum(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


def distinct_evaluations(returns: Sequence) -> list[np.ndarray]:
    """The evaluations, each set of returns once. A method that trains nothing (random) returns the same numbers
    for every seed, since every run is evaluated on the episodes of `eval.seed`: pooling the copies would count
    128 episodes as 384 and narrow the CI by sqrt(3)."""
    out: list[np.ndarray] = []
    for x in map(np.asarray, returns):
        if not any(x.shape == y.shape and np.array_equal(x, y) for y in out):
            out.append(x)
    return out
