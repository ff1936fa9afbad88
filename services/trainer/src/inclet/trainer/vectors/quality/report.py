"""The vector-quality report: the scores as markdown tables, a sample of demos per task, a PCA figure per env."""

from pathlib import Path
from typing import Any

import numpy as np

from inclet.envs.instructions import Instruction, tasks
from inclet.trainer.vectors.quality.sets import SETS

_MARKERS = {"train": "o", "test": "^", "novel": "s"}
_COLUMNS = ("1nn_train_loo", "1nn_train_held_out", "1nn_test", "1nn_novel", "centroid_test", "centroid_novel",
            "silhouette")  # fmt: skip


def demo_sample(env: str, method: str, sets: dict[str, list[Instruction]], demos: dict[str, Any]) -> list[str]:
    """Markdown lines: three demos imagined for one train instruction of each task."""
    lines = [f"## {env}, {method}", ""]
    for task in tasks(env):
        text = next(s.text for s in sets["train"] if s.task_id == task.id)
        lines.append(f"- **{task.id}** ({text!r}):")
        lines += [f"  - {d['initial']!r} -> {d['terminal']!r}" + ("" if d["parsed"] else " (raw)") for d in
                  demos.get(text, [])[:3]]  # fmt: skip
    return [*lines, ""]


def results_markdown(results: dict[str, Any]) -> str:
    k = results.get("components")
    lines = [f"# Task-representation quality: {results['model']}", "",
             f"Encoder options: {results['options'] or 'the encoder defaults'}. 1-NN and nearest-centroid task "
             "accuracy of test / novel instructions against the train ones (cosine), and the silhouette of all "
             "vectors by task; raw, standardised per dimension with train statistics"
             + (f", and on the standardised train vectors' first {k} principal components (as a "
                f"`vector_components={k}` policy reads them)" if k else "")
             + ".", ""]  # fmt: skip
    for env, entry in results["envs"].items():
        sizes = entry["sizes"]
        lines += [f"## {env} (train {sizes['train']}, test {sizes['test']}, novel {sizes['novel']}; "
                  f"chance {entry['chance']:.3f})", "",
                  "| method | dim | scaling | 1-NN train (leave-one-out) | 1-NN train (held-out phrasings) | "
                  "1-NN test | 1-NN novel | centroid test | centroid novel | silhouette | demos parsed |",
                  "|---" * 11 + "|"]  # fmt: skip
        for method, row in entry["methods"].items():
            parse = f"{row['parse_rate']:.2f}" if row.get("parse_rate") is not None else "-"
            for scaling in ("raw", "standardised", "components"):
                if scaling in row:
                    scores = " | ".join(f"{row[scaling][key]:.2f}" for key in _COLUMNS)
                    label = f"{k} principal components" if scaling == "components" else scaling
                    lines.append(f"| {method} | {row['dim']} | {label} | {scores} | {parse} |")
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
        colours[method] = _pca_panel(ax, env, vectors, labels)
        ax.set_title(method)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{env}: PCA of task vectors (o train, ^ test, s novel)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return colours


def _pca_panel(ax: Any, env: str, vectors: dict[str, np.ndarray], labels: dict[str, np.ndarray]) -> int:
    """Every set's vectors on their first two principal components; returns the number of tasks drawn."""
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
        for task in tasks(env):
            mask = y == task.index
            if mask.any():
                used.add(task.index)
                ax.scatter(chunk[mask, 0], chunk[mask, 1], s=18, marker=_MARKERS[split], color=f"C{task.index}",
                           label=task.id if split == "train" else None)  # fmt: skip
    return len(used)
