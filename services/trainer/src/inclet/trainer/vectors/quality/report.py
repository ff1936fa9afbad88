"""The vector-quality report: the scores as markdown tables, a sample of demos per task, a PCA figure per env."""

from pathlib import Path
from typing import Any

import numpy as np

from inclet.envs.instructions import HARD_PREFIX, Instruction, tasks
from inclet.trainer.outputs.intervals import BASELINE, difference_text, wilson_interval
from inclet.trainer.vectors.quality.scores import HARD_POOLED
from inclet.trainer.vectors.quality.sets import SETS

_MARKERS = {"train": "o", "test": "^", "novel": "s"}
_SCALINGS = ("raw", "standardised", "components")


def demo_sample(env: str, method: str, sets: dict[str, list[Instruction]], demos: dict[str, Any]) -> list[str]:
    """Markdown lines: three demos imagined for one instruction of each task, a train one where the task has one
    (BabyAI holds some tasks out of training: a test one)."""
    lines = [f"## {env}, {method}", ""]
    for task in tasks(env):
        text = next(s.text for name in ("train", "test") for s in sets.get(name, []) if s.task_id == task.id)
        lines.append(f"- **{task.id}** ({text!r}):")
        lines += [f"  - {d['initial']!r} -> {d['terminal']!r}" + ("" if d["parsed"] else " (raw)") for d in
                  demos.get(text, [])[:3]]  # fmt: skip
    return [*lines, ""]


def results_markdown(results: dict[str, Any]) -> str:
    k = results.get("components")
    lines = [f"# Task-representation quality: {results['model']}", "",
             f"Encoder options: {results['options'] or 'the encoder defaults'}. 1-NN and nearest-centroid task "
             "accuracy of the other sets against the train instructions (cosine), and the silhouette of the "
             "catalogue's vectors by task; raw, standardised per dimension with train statistics"
             + (f", and on the standardised train vectors' first {k} principal components (as a "
                f"`vector_components={k}` policy reads them)" if k else "")
             + ".", ""]  # fmt: skip
    for env, entry in results["envs"].items():
        sizes = entry["sizes"]
        plain = [s for s in SETS[1:] if s in sizes]
        hard = [s for s in sizes if s.startswith(HARD_PREFIX)]
        columns = ["1nn_train_loo", "1nn_train_held_out", *(f"1nn_{s}" for s in plain),
                   *(f"centroid_{s}" for s in plain), "silhouette"]  # fmt: skip
        names = ["1-NN train (leave-one-out)", "1-NN train (held-out phrasings)", *(f"1-NN {s}" for s in plain),
                 *(f"centroid {s}" for s in plain), "silhouette"]  # fmt: skip
        counts = ", ".join(f"{s} {n}" for s, n in sizes.items())
        lines += [f"## {env} ({counts}; chance {entry['chance']:.3f})", "",
                  f"| method | dim | scaling | {' | '.join(names)} | demos parsed |",
                  "|---" * (len(names) + 4) + "|"]  # fmt: skip
        for method, row in entry["methods"].items():
            parse = f"{row['parse_rate']:.2f}" if row.get("parse_rate") is not None else "-"
            for scaling in _SCALINGS:
                if scaling in row:
                    scores = " | ".join(f"{row[scaling][key]:.2f}" for key in columns)
                    lines.append(f"| {method} | {row['dim']} | {_scaling_label(scaling, k)} | {scores} | {parse} |")
        if hard:
            lines += hard_table(entry, hard, results.get("hard_part"), k)
        lines += ["", f"![PCA of the vectors](pca_{env}.png)", ""]
    return "\n".join(lines)


def hard_table(entry: dict[str, Any], hard: list[str], part: str | None, k: int | None) -> list[str]:
    """The hard split's table: 1-NN per class, and over all classes with its 95% interval, then centroid, and
    where `sentence` was measured, each method's 1-NN minus its on the same phrasings (paired, 95% interval)."""
    sizes = entry["sizes"]
    total = sum(sizes[s] for s in hard)
    classes = [s.removeprefix(HARD_PREFIX) for s in hard]
    baseline = entry["methods"].get(BASELINE, {}).get("hits")
    lines = ["", f"### The hard split, {part} part: 1-NN by class, all {total} with the 95% interval, centroid", "",
             f"| method | scaling | {' | '.join(classes)} | all (1-NN) | all (centroid) | minus `{BASELINE}` |",
             "|---" * (len(classes) + 5) + "|"]  # fmt: skip
    for method, row in entry["methods"].items():
        for scaling in _SCALINGS:
            if scaling in row:
                accuracy = row[scaling][f"1nn_{HARD_POOLED}"]
                low, high = wilson_interval(round(accuracy * total), total)
                cells = " | ".join(f"{row[scaling][f'1nn_{s}']:.2f}" for s in hard)
                versus = "-"
                if baseline and method != BASELINE and "hits" in row:
                    pooled = [[h for s in hard for h in hits[scaling][s]] for hits in (row["hits"], baseline)]
                    versus = difference_text(*pooled)
                lines.append(f"| {method} | {_scaling_label(scaling, k)} | {cells} | {accuracy:.2f} "
                             f"[{low:.2f}, {high:.2f}] | {row[scaling][f'centroid_{HARD_POOLED}']:.2f} | "
                             f"{versus} |")  # fmt: skip
    return lines


def _scaling_label(scaling: str, k: int | None) -> str:
    return f"{k} principal components" if scaling == "components" else scaling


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
    plain = [s for s in SETS if s in vectors]  # the hard split is not drawn
    stacked = np.concatenate([vectors[s] for s in plain])
    centred = stacked - stacked.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    points = centred @ vt[:2].T
    offset = 0
    used = set()
    for split in plain:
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
