"""95% intervals of success shares: one method's (Wilson), and the paired difference of two methods scored on the
same items (the same phrasings, or the same seeded episodes)."""

import math
from collections.abc import Sequence

import numpy as np

BOOTSTRAP_DRAWS = 10_000
# The method the result tables set every other one against: the cheap baseline InCLET has to beat.
BASELINE = "sentence"


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (sane at 0 and n, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(a: Sequence[int], b: Sequence[int], seed: int = 0) -> tuple[float, float, float]:
    """Mean of `a` minus mean of `b` over the same items (1 success, 0 not), and its 95% percentile bootstrap
    interval over items (fixed seed: the same pairs give the same interval)."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape or not len(x):
        raise ValueError(f"a paired difference needs two equal, non-empty lists (got {len(x)} and {len(y)} items)")
    draws = np.random.default_rng(seed).integers(len(x), size=(BOOTSTRAP_DRAWS, len(x)))
    differences = (x[draws] - y[draws]).mean(axis=1)
    low, high = np.percentile(differences, [2.5, 97.5])
    return float(x.mean() - y.mean()), float(low), float(high)


def difference_text(a: Sequence[int], b: Sequence[int]) -> str:
    """`paired_difference(a, b)` as a table cell: `+0.12 [+0.03, +0.21]`."""
    return "{:+.2f} [{:+.2f}, {:+.2f}]".format(*paired_difference(a, b))
