"""The fixed random projection Z = A theta, A in R^{k x d}, drawn once from a seed.

Entries are i.i.d. N(0, 1/k) by default; `uniform` draws U(-sqrt(3/k), sqrt(3/k)) instead, the same variance, as
Sun et al. (whom the paper follows) do. Both are Johnson-Lindenstrauss projections.
"""

from functools import lru_cache
from typing import Literal

import numpy as np

Distribution = Literal["gaussian", "uniform"]


@lru_cache(maxsize=32)
def projection_matrix(d: int, k: int, seed: int, distribution: Distribution = "gaussian") -> np.ndarray:
    """The same matrix for every instruction and caller of a (d, k, seed, distribution); read-only."""
    rng = np.random.Generator(np.random.PCG64(seed))
    if distribution == "gaussian":
        matrix = rng.standard_normal((k, d)) / np.sqrt(k)
    else:
        bound = np.sqrt(3.0 / k)
        matrix = rng.uniform(-bound, bound, (k, d))
    matrix = matrix.astype(np.float32)
    matrix.setflags(write=False)
    return matrix


def project(theta: np.ndarray, k: int, seed: int, distribution: Distribution = "gaussian") -> np.ndarray:
    """Project rows of `theta` (shape (..., d)) to k dimensions."""
    return theta @ projection_matrix(theta.shape[-1], k, seed, distribution).T
