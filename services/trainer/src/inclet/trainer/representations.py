"""Offline quality of task vectors: do an encoder's vectors separate the tasks before any policy is trained?

For each env and method, the train, test and novel instructions (`inclet.envs.instructions.novel_phrasings`)
are encoded through a running encoder. Scores, each on the raw vectors and on vectors standardised per
dimension with train statistics (as the trainer feeds them): leave-one-out 1-NN within the train set (the score
to choose a configuration on), 1-NN task accuracy (cosine) of test and novel
instructions against the train ones, nearest-centroid accuracy (cosine to each task's mean train vector) and the
cosine silhouette of all vectors by task. A PCA figure per env (colour = task, marker = split), the demo parse
rate and a sample of demos per task complete the picture. `inclet-trainer evaluate-vectors` writes it all.
"""

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from inclet.envs import instructions as ins
from inclet.shared.client import EncoderClient
from inclet.shared.schemas import DEMO_METHODS, MAX_BATCH
from inclet.trainer.config import CHOSEN_METHOD
from inclet.trainer.training import write_json

SETS = ("train", "test", "novel")
EVAL_SETS = ("test", "novel")
DEFAULT_METHODS = ["sentence", "llm", "llm-rp", "inclet", CHOSEN_METHOD]
_MARKERS = {"train": "o", "test": "^", "novel": "s"}


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def one_nn_accuracy(train: np.ndarray, train_y: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    """Share of `x` whose most cosine-similar train vector has the same task."""
    nearest = np.argmax(_unit(x) @ _unit(train).T, axis=1)
    return float(np.mean(train_y[nearest] == y))


def loo_accuracy(x: np.ndarray, y: np.ndarray) -> float:
    """Leave-one-out 1-NN (cosine) within one set: the score to choose a configuration on (never the test)."""
    similarity = _unit(x) @ _unit(x).T
    np.fill_diagonal(similarity, -np.inf)
    return float(np.mean(y[np.argmax(similarity, axis=1)] == y))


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


def scores(vectors: dict[str, np.ndarray], labels: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Every score on raw and on train-standardised vectors."""
    mean = vectors["train"].mean(axis=0)
    std = np.maximum(vectors["train"].std(axis=0), 1e-6)
    out: dict[str, dict[str, float]] = {}
    for scaling in ("raw", "standardised"):
        v = vectors if scaling == "raw" else {s: (x - mean) / std for s, x in vectors.items()}
        row: dict[str, float] = {"1nn_train_loo": loo_accuracy(v["train"], labels["train"])}
        for split in EVAL_SETS:
            row[f"1nn_{split}"] = one_nn_accuracy(v["train"], labels["train"], v[split], labels[split])
            row[f"centroid_{split}"] = centroid_accuracy(v["train"], labels["train"], v[split], labels[split])
        row["silhouette"] = silhouette(np.concatenate([v[s] for s in SETS]), np.concatenate([labels[s] for s in SETS]))
        out[scaling] = row
    return out


def instruction_sets(env: str) -> dict[str, list[ins.Instruction]]:
    return {"train": ins.instructions(env, "train"), "test": ins.instructions(env, "test"),
            "novel": list(ins.novel_phrasings(env))}  # fmt: skip


def encode_sets(
    client: EncoderClient, env: str, method: str, options: dict[str, Any]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Vectors of every set, and for demo methods the parse counts and each text's demos."""
    vectors: dict[str, np.ndarray] = {}
    demos: dict[str, list[dict[str, Any]]] = {}
    parsed = total = 0
    with_demos = method in DEMO_METHODS
    for split, sentences in instruction_sets(env).items():
        texts = [s.text for s in sentences]
        rows = []
        for start in range(0, len(texts), MAX_BATCH):
            response = client.encode_batch(texts[start : start + MAX_BATCH], method=method, return_demos=with_demos,
                                           **options)  # fmt: skip
            for text, result in zip(texts[start : start + MAX_BATCH], response.results, strict=True):
                rows.append(result.vector)
                if with_demos:
                    parsed += result.demos_parsed
                    total += result.demos_parsed + result.demos_fallback
                    demos[text] = [d.model_dump() for d in result.demos or []]
        vectors[split] = np.asarray(rows, dtype=np.float64)
    extra = {"parse_rate": parsed / total if total else None, "demos": demos} if with_demos else {}
    return vectors, extra


def evaluate(
    client: EncoderClient, envs: Sequence[str], methods: Sequence[str], options: dict[str, Any], out: Path
) -> dict[str, Any]:
    """Encode, score and draw; writes `results.json`, `results.md`, `pca_<env>.png` and `demos.md` in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    info = client.info()
    results: dict[str, Any] = {"model": info.model, "revision": info.revision, "options": options, "envs": {}}
    demo_lines = [f"# Imagined demonstrations ({info.model})", ""]
    for env in envs:
        sets = instruction_sets(env)
        labels = {s: np.array([i.task_index for i in sentences]) for s, sentences in sets.items()}
        per_method: dict[str, Any] = {}
        embeddings: dict[str, dict[str, np.ndarray]] = {}
        for method in methods:
            vectors, extra = encode_sets(client, env, method, options)
            embeddings[method] = vectors
            per_method[method] = {"dim": int(vectors["train"].shape[1]), **scores(vectors, labels)}
            if extra:
                per_method[method]["parse_rate"] = extra["parse_rate"]
                demo_lines += _demo_sample(env, method, sets, extra["demos"])
        results["envs"][env] = {
            "sizes": {s: len(v) for s, v in sets.items()},
            "chance": 1.0 / len(ins.tasks(env)),
            "methods": per_method,
        }
        results["envs"][env]["pca_colours"] = plot_pca(env, embeddings, labels, out / f"pca_{env}.png")
    write_json(out / "results.json", results)
    (out / "results.md").write_text(results_markdown(results))
    (out / "demos.md").write_text("\n".join(demo_lines) + "\n")
    return results


def _demo_sample(env: str, method: str, sets: dict[str, list[ins.Instruction]], demos: dict[str, Any]) -> list[str]:
    lines = [f"## {env}, {method}", ""]
    for task in ins.tasks(env):
        text = next(s.text for s in sets["train"] if s.task_id == task.id)
        lines.append(f"- **{task.id}** ({text!r}):")
        lines += [f"  - {d['initial']!r} -> {d['terminal']!r}" + ("" if d["parsed"] else " (raw)") for d in
                  demos.get(text, [])[:3]]  # fmt: skip
    return [*lines, ""]


def results_markdown(results: dict[str, Any]) -> str:
    lines = [f"# Task-representation quality: {results['model']}", "",
             f"Encoder options: {results['options'] or 'the encoder defaults'}. 1-NN and nearest-centroid task "
             "accuracy of test / novel instructions against the train ones (cosine), and the silhouette of all "
             "vectors by task; raw and standardised per dimension with train statistics.", ""]  # fmt: skip
    for env, entry in results["envs"].items():
        sizes = entry["sizes"]
        lines += [f"## {env} (train {sizes['train']}, test {sizes['test']}, novel {sizes['novel']}; "
                  f"chance {entry['chance']:.3f})", "",
                  "| method | dim | scaling | 1-NN train (leave-one-out) | 1-NN test | 1-NN novel | centroid test | "
                  "centroid novel | silhouette | demos parsed |", "|---" * 10 + "|"]  # fmt: skip
        for method, row in entry["methods"].items():
            parse = f"{row['parse_rate']:.2f}" if row.get("parse_rate") is not None else "-"
            for scaling in ("raw", "standardised"):
                s = row[scaling]
                lines.append(
                    f"| {method} | {row['dim']} | {scaling} | {s['1nn_train_loo']:.2f} | {s['1nn_test']:.2f} | "
                    f"{s['1nn_novel']:.2f} | "
                    f"{s['centroid_test']:.2f} | {s['centroid_novel']:.2f} | {s['silhouette']:.2f} | {parse} |"
                )
        lines += ["", f"![PCA of the vectors](pca_{env}.png)", ""]
    return "\n".join(lines)


def plot_pca(
    env: str, embeddings: dict[str, dict[str, np.ndarray]], labels: dict[str, np.ndarray], path: Path
) -> dict[str, int]:
    """One PCA panel per method, colour = task, marker = split; returns each panel's number of colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(embeddings), figsize=(4.2 * len(embeddings), 4), dpi=110, squeeze=False)
    colours: dict[str, int] = {}
    for ax, (method, vectors) in zip(axes[0], embeddings.items(), strict=True):
        stacked = np.concatenate([vectors[s] for s in SETS])
        centred = stacked - stacked.mean(axis=0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        points = centred @ vt[:2].T
        offset = 0
        used = set()
        for split in SETS:
            n = len(vectors[split])
            chunk, y = points[offset : offset + n], labels[split]
            offset += n
            for task in ins.tasks(env):
                mask = y == task.index
                if mask.any():
                    used.add(task.index)
                    ax.scatter(chunk[mask, 0], chunk[mask, 1], s=18, marker=_MARKERS[split], color=f"C{task.index}",
                               label=task.id if split == "train" else None)  # fmt: skip
        colours[method] = len(used)
        ax.set_title(method)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{env}: PCA of task vectors (o train, ^ test, s novel)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return colours
