"""The fixed Gaussian random projection Z = A theta, A in R^{k x d} with entries N(0, 1/k)."""

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=32)
def projection_matrix(d: int, k: int, seed: int) -> np.ndarray:
    """The same matrix for every instruction and caller of a (d, k, seed); read-only."""
    rng = np.random.Generator(np.random.PCG64(seed))
    matrix = rng.standard_normal((k, d)) / np.sqrt(k)
    matrix = matrix.astype(np.float32)
    matrix.setflags(write=False)
    return matrix


def project(theta: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Project rows of `theta` (shape (..., d)) to k dimensions."""
    return theta @ projection_matrix(theta.shape[-1], k, seed).T
