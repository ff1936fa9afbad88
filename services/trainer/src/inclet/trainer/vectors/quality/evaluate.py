"""`inclet-trainer evaluate-vectors`: encode every instruction set, score it and write the report and the vectors."""

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from inclet.client import EncoderClient
from inclet.envs.instructions import Instruction, tasks
from inclet.trainer.outputs.terminal import progress
from inclet.trainer.run.config import DEFAULT_PRESET, PRESETS
from inclet.trainer.runs.folder import write_json
from inclet.trainer.vectors.quality.encode_sets import encode_sets
from inclet.trainer.vectors.quality.report import demo_sample, plot_pca, results_markdown
from inclet.trainer.vectors.quality.scores import one_nn_hits, scores
from inclet.trainer.vectors.quality.sets import HardPart, instruction_sets

# The paper's baselines and InCLET, and the recommended preset's method.
DEFAULT_METHODS = ["sentence", "llm", "llm-rp", "inclet", PRESETS[DEFAULT_PRESET].method]


def evaluate(
    client: EncoderClient,
    envs: Sequence[str],
    methods: Sequence[str],
    options: dict[str, Any],
    out: Path,
    components: int | None = None,
    hard_part: HardPart = "selection",
) -> dict[str, Any]:
    """Encode, score and draw; writes `results.json`, `results.md`, `pca_<env>.png`, `demos.md` and each method's
    vector table (`vectors/<env>/<method>.json`, {instruction: vector}, as an experiment's) in `out`.
    `components`: also score the vectors on the train vectors' first k principal components. `hard_part`: the part
    of the hard split scored, class by class (`instruction_sets`)."""
    out.mkdir(parents=True, exist_ok=True)
    info = client.info()
    results: dict[str, Any] = {"model": info.model, "revision": info.revision, "options": options,
                               "components": components, "hard_part": hard_part, "envs": {}}  # fmt: skip
    demo_lines = [f"# Imagined demonstrations ({info.model})", ""]
    total = len(methods) * sum(len(texts) for env in envs for texts in instruction_sets(env, hard_part).values())
    bar = progress(total=total, unit="instr", desc="encoding instruction sets")
    for env in envs:
        sets = instruction_sets(env, hard_part)
        labels = {s: np.array([i.task_index for i in sentences]) for s, sentences in sets.items()}
        per_method: dict[str, Any] = {}
        embeddings: dict[str, dict[str, np.ndarray]] = {}
        tables = out / "vectors" / env
        tables.mkdir(parents=True, exist_ok=True)
        for method in methods:
            bar.set_description(f"encoding {env} ({method})")
            vectors, extra = encode_sets(client, sets, method, options, bar.update)
            embeddings[method] = vectors
            per_method[method] = {"dim": int(vectors["train"].shape[1]), **scores(vectors, labels, components),
                                  "hits": one_nn_hits(vectors, labels, components)}  # fmt: skip
            write_json(tables / f"{method}.json", _vector_table(sets, vectors))
            if extra:
                per_method[method]["parse_rate"] = extra["parse_rate"]
                demo_lines += demo_sample(env, method, sets, extra["demos"])
        results["envs"][env] = {
            "sizes": {s: len(v) for s, v in sets.items()},
            "chance": 1.0 / len(tasks(env)),
            "methods": per_method,
        }
        results["envs"][env]["pca_colours"] = plot_pca(env, embeddings, labels, out / f"pca_{env}.png")
    bar.close()
    write_json(out / "results.json", results)
    (out / "results.md").write_text(results_markdown(results))
    (out / "demos.md").write_text("\n".join(demo_lines) + "\n")
    return results


def _vector_table(sets: dict[str, list[Instruction]], vectors: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """{instruction: vector} over every set, the format of an experiment's `vectors/<method>.json`."""
    return {i.text: row.tolist() for split, rows in vectors.items() for i, row in zip(sets[split], rows, strict=True)}
