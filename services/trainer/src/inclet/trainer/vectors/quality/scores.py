"""Scores of task vectors by task: 1-NN (leave-one-out, held-out phrasings, against the train set), nearest centroid,
silhouette; and which instruction of each set 1-NN places, for paired comparisons of two methods."""

import numpy as np

from inclet.client.standardization import Standardization
from inclet.envs.instructions import HARD_PREFIX
from inclet.trainer.vectors.quality.sets import eval_sets

HARD_POOLED = "hard"  # every class of the hard split together

# CLEVR-Robot phrases each goal 9 ways: three folds hold out three templates each.
SELECTION_FOLDS = 3


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def one_nn_labels(train: np.ndarray, train_y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The task of each `x`'s most cosine-similar train vector."""
    return train_y[np.argmax(_unit(x) @ _unit(train).T, axis=1)]


def one_nn_accuracy(train: np.ndarray, train_y: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    """Share of `x` whose most cosine-similar train vector has the same task."""
    return float(np.mean(one_nn_labels(train, train_y, x) == y))


def loo_accuracy(x: np.ndarray, y: np.ndarray) -> float:
    """Leave-one-out 1-NN (cosine) within one set: the score to choose a configuration on (never the test)."""
    similarity = _unit(x) @ _unit(x).T
    np.fill_diagonal(similarity, -np.inf)
    return float(np.mean(y[np.argmax(similarity, axis=1)] == y))


def held_out_phrasing_accuracy(x: np.ndarray, y: np.ndarray, folds: int = SELECTION_FOLDS) -> float:
    """1-NN of each train phrasing against the train phrasings of other positions in their task's list.

    Fold f holds out the phrasings at positions f, f + folds, ... of every task's list and scores them against
    the rest. Where an env phrases every task from the same templates in the same order (CLEVR-Robot), a
    held-out template is absent from the references of every task, as a test phrasing is; leave-one-out keeps
    it in the other tasks, so a vector that codes the template more than the task is not caught by it. The
    score to choose a configuration on besides leave-one-out (never the test or novel sets).
    """
    position = np.zeros(len(y), dtype=int)
    for label in np.unique(y):
        members = np.flatnonzero(y == label)
        position[members] = np.arange(len(members))
    correct = 0
    for fold in range(folds):
        held = position % folds == fold
        if held.any() and (~held).any():
            correct += int(np.sum(one_nn_labels(x[~held], y[~held], x[held]) == y[held]))
    return correct / len(y)


def centroid_accuracy(train: np.ndarray, train_y: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    """Share of `x` whose most cosine-similar task centroid (mean train vector) is its own task."""
    labels = np.unique(train_y)
    centroids = np.stack([train[train_y == label].mean(axis=0) for label in labels])
    return float(np.mean(labels[np.argmax(_unit(x) @ _unit(centroids).T, axis=1)] == y))


def silhouette(x: np.ndarray, y: np.ndarray) -> float:
    """Mean cosine-distance silhouette of `x` labelled `y` (in [-1, 1]; higher: tasks better separated)."""
    distance = 1.0 - _unit(x) @ _unit(x).T
    scores = []
    for i in range(len(x)):
        same = (y == y[i]) & (np.arange(len(x)) != i)
        if not same.any():
            continue
        a = distance[i, same].mean()
        b = min(distance[i, y == other].mean() for other in np.unique(y) if other != y[i])
        scores.append((b - a) / max(a, b, 1e-12))
    return float(np.mean(scores)) if scores else 0.0


def scaled(vectors: dict[str, np.ndarray], components: int | None = None) -> dict[str, dict[str, np.ndarray]]:
    """Every set's vectors raw, standardised per dimension with the train set's statistics, and, with `components`
    = k below the vectors' size, on the train vectors' first k principal components (as a `vector_components=k`
    policy reads them), by scaling name."""
    scalings = {"raw": None, "standardised": Standardization.fit(vectors["train"])}
    if components is not None and components < vectors["train"].shape[1]:
        scalings["components"] = Standardization.fit(vectors["train"], components=components)
    return {name: vectors if scale is None else {s: scale(x) for s, x in vectors.items()} for name, scale in
            scalings.items()}  # fmt: skip


def with_hard_pooled(sets: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The sets, and where there are hard classes (`hard-<class>`), all of them together as `hard`."""
    hard = [x for name, x in sets.items() if name.startswith(HARD_PREFIX)]
    return {**sets, HARD_POOLED: np.concatenate(hard)} if hard else sets


def scores(
    vectors: dict[str, np.ndarray], labels: dict[str, np.ndarray], components: int | None = None
) -> dict[str, dict[str, float]]:
    """Every score of each scaling of `scaled` (each set's vectors and task labels, by set name; `train` first):
    1-NN and nearest centroid of every other set against the train set, the hard classes also pooled."""
    y = with_hard_pooled(labels)
    out: dict[str, dict[str, float]] = {}
    for scaling, v in scaled(vectors, components).items():
        row: dict[str, float] = {
            "1nn_train_loo": loo_accuracy(v["train"], labels["train"]),
            "1nn_train_held_out": held_out_phrasing_accuracy(v["train"], labels["train"]),
        }
        v = with_hard_pooled(v)
        for split in eval_sets(v):
            row[f"1nn_{split}"] = one_nn_accuracy(v["train"], labels["train"], v[split], y[split])
            row[f"centroid_{split}"] = centroid_accuracy(v["train"], labels["train"], v[split], y[split])
        plain = [s for s in v if s != HARD_POOLED and not s.startswith(HARD_PREFIX)]  # as before the hard split
        row["silhouette"] = silhouette(np.concatenate([v[s] for s in plain]), np.concatenate([y[s] for s in plain]))
        out[scaling] = row
    return out


def one_nn_hits(
    vectors: dict[str, np.ndarray], labels: dict[str, np.ndarray], components: int | None = None
) -> dict[str, dict[str, list[int]]]:
    """Per scaling and set scored against the train set: 1 where 1-NN places the instruction with its task, in
    the set's order (the pairs a paired interval of two methods' difference needs)."""
    return {
        scaling: {
            s: (one_nn_labels(v["train"], labels["train"], v[s]) == labels[s]).astype(int).tolist()
            for s in eval_sets(v)
        }  # fmt: skip
        for scaling, v in scaled(vectors, components).items()
    }
