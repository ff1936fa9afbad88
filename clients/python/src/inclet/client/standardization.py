"""Per-dimension standardisation of task vectors, fitted on the train instructions' vectors and applied to any,
optionally followed by a projection onto their principal components.

One definition for every reader: `TaskVectors` (what a policy reads, in the project's trainer and in anyone's
loop), the renderer and the offline vector quality scores, which score the vectors as a policy is fed them.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

MIN_STD = 1e-6  # a constant dimension (or component) is shifted to zero, not divided by zero


@dataclass(frozen=True)
class Standardization:
    """`(x - mean) / scale` per dimension, then `@ components.T` where components are set.

    `scale` is the fitted std (times sqrt(dim) for `unit_norm` without components). `components`: the first k
    principal axes of the standardised train vectors, one per row (divided, for `unit_norm`, by the square root
    of the variance they keep). The projection keeps the vectors' geometry in the directions where they differ
    most; it does not whiten, so a direction of little spread (phrasing noise) stays small.
    """

    mean: np.ndarray
    scale: np.ndarray
    components: np.ndarray | None = None

    @classmethod
    def fit(cls, vectors: ArrayLike, *, unit_norm: bool = False, components: int | None = None) -> "Standardization":
        """Statistics of `vectors` (one row per instruction). `unit_norm` also scales the output so that its
        expected norm is 1 whatever its size, as the oracle's one-hot. `components`: keep the first k principal
        components (at most one fewer than the rows, the rank of centred vectors)."""
        # In float64: a dimension's mean can be far larger than its spread, and float32 sums then leave an offset.
        stacked = np.asarray(vectors, dtype=np.float64)
        rows, dim = stacked.shape
        mean = stacked.mean(axis=0)
        scale = np.maximum(stacked.std(axis=0), MIN_STD)
        if components is None:
            return cls(mean, scale * (np.sqrt(dim) if unit_norm else 1.0))
        if not 1 <= components <= min(rows - 1, dim):
            raise ValueError(
                f"{components} principal components asked of {rows} train vectors of dim {dim}: "
                f"at most {min(rows - 1, dim)}"
            )
        # SVD of the standardised rows: the right singular vectors are the principal axes, s**2/rows the variance
        # along each. Each axis's sign is fixed (its largest coordinate positive), so that a refit agrees.
        _, singular, axes = np.linalg.svd((stacked - mean) / scale, full_matrices=False)
        axes = axes[:components]
        axes = axes * np.sign(axes[np.arange(components), np.abs(axes).argmax(axis=1)])[:, None]
        kept_variance = float(np.sum(singular[:components] ** 2) / rows)
        projection = axes / (np.sqrt(max(kept_variance, MIN_STD)) if unit_norm else 1.0)
        return cls(mean, scale, projection)

    @property
    def dim(self) -> int:
        """Size of a scaled vector."""
        return len(self.mean) if self.components is None else len(self.components)

    def __call__(self, vectors: np.ndarray) -> np.ndarray:
        """`vectors` (one or many rows) scaled, in float64."""
        standardised = (vectors - self.mean) / self.scale
        return standardised if self.components is None else standardised @ self.components.T

    def to_json(self) -> dict[str, Any]:
        """What the run folder's `vector_scaling.json` holds (`std` is the divisor, sqrt(dim) included;
        `components` only where they are used)."""
        saved: dict[str, Any] = {"mean": self.mean.tolist(), "std": self.scale.tolist()}
        if self.components is not None:
            saved["components"] = self.components.tolist()
        return saved

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> "Standardization":
        components = saved.get("components")
        return cls(
            np.asarray(saved["mean"]), np.asarray(saved["std"]), None if components is None else np.asarray(components)
        )
