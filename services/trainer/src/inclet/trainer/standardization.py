"""Per-dimension standardisation of task vectors, fitted on the train instructions' vectors and applied to any.

One definition for the trainer (`EncoderVectors.standardize`, what the policy reads) and the offline vector
quality scores (`vector_quality.scores`, which score the vectors as the trainer feeds them).
"""

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

MIN_STD = 1e-6  # a constant dimension is shifted to zero, not divided by zero


@dataclass(frozen=True)
class Standardization:
    """`(x - mean) / scale` per dimension; `scale` is the fitted std, times sqrt(dim) for `unit_norm`."""

    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, vectors: ArrayLike, *, unit_norm: bool = False) -> "Standardization":
        """Statistics of `vectors` (one row per instruction). `unit_norm` also divides by sqrt(dim), so that a
        standardised vector's expected norm is 1 whatever its size, as the oracle's one-hot."""
        # In float64: a dimension's mean can be far larger than its spread, and float32 sums then leave an offset.
        stacked = np.asarray(vectors, dtype=np.float64)
        mean = stacked.mean(axis=0)
        scale = np.maximum(stacked.std(axis=0), MIN_STD) * (np.sqrt(stacked.shape[1]) if unit_norm else 1.0)
        return cls(mean, scale)

    def __call__(self, vectors: np.ndarray) -> np.ndarray:
        """`vectors` (one or many rows) standardised, in float64."""
        return (vectors - self.mean) / self.scale

    def to_json(self) -> dict[str, list[float]]:
        """What the run folder's `vector_scaling.json` holds (`std` is the divisor, sqrt(dim) included)."""
        return {"mean": self.mean.tolist(), "std": self.scale.tolist()}
