"""Offline task-vector quality: the scores on known vectors, and `inclet-trainer evaluate-vectors` end to end
against a real encoder (tiny model) with the real Redis."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inclet.envs.instructions import hard_classes, hard_phrasings, novel_phrasings, tasks
from inclet.trainer.outputs.intervals import paired_difference
from inclet.trainer.vectors.quality.report import demo_sample, hard_table
from inclet.trainer.vectors.quality.scores import (
    centroid_accuracy,
    held_out_phrasing_accuracy,
    loo_accuracy,
    one_nn_accuracy,
    scores,
    silhouette,
)
from inclet.trainer.vectors.quality.sets import instruction_sets

BIN = Path(sys.executable).parent


def test_scores_on_separated_and_on_swapped_clusters() -> None:
    rng = np.random.default_rng(0)
    centres = np.eye(4) * 10
    y = np.repeat(np.arange(4), 5)
    train = centres[y] + rng.normal(0, 0.5, (20, 4))
    test = centres[y] + rng.normal(0, 0.5, (20, 4))
    assert one_nn_accuracy(train, y, test, y) == 1.0
    assert centroid_accuracy(train, y, test, y) == 1.0
    assert silhouette(train, y) > 0.8
    swapped = (y + 1) % 4  # every test vector sits in another task's cluster
    assert one_nn_accuracy(train, y, test, swapped) == 0.0 and centroid_accuracy(train, y, test, swapped) == 0.0
    noise = rng.normal(0, 1, (20, 4))
    assert -0.3 < silhouette(noise, y) < 0.3
    assert loo_accuracy(train, y) == 1.0  # each vector's nearest other one is of its own task
    twins = np.repeat(rng.normal(0, 1, (10, 4)), 2, axis=0)  # each point twice, the twins labelled apart
    assert loo_accuracy(twins, np.arange(20) % 2) == 0.0


def test_held_out_phrasings_catch_a_vector_that_codes_the_template() -> None:
    # 4 tasks x 6 phrasings from the same 6 templates: each vector a task code beside a larger template code.
    tasks, templates = np.repeat(np.arange(4), 6), np.tile(np.arange(6), 4)
    by_template = np.hstack([np.eye(4)[tasks], 2 * np.eye(6)[templates]])
    # Leave-one-out finds the same template in another task; with the template held out, only the task is left.
    assert loo_accuracy(by_template, tasks) == 0.0
    assert held_out_phrasing_accuracy(by_template, tasks) == 1.0
    by_task = np.hstack([2 * np.eye(4)[tasks], np.eye(6)[templates]])
    assert loo_accuracy(by_task, tasks) == 1.0 and held_out_phrasing_accuracy(by_task, tasks) == 1.0
    # Vectors that code nothing score near chance (1 in 4).
    noise = np.random.default_rng(0).normal(size=(24, 8))
    assert held_out_phrasing_accuracy(noise, tasks) < 0.6


def test_scores_on_principal_components_drop_the_noise_dimensions() -> None:
    def vectors(per_task: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        # 4 tasks coded 10 times over (correlated dims) beside 300 dims of independent noise of the same spread.
        rng = np.random.default_rng(seed)
        y = np.repeat(np.arange(4), per_task)
        code = np.repeat(np.eye(4)[y], 10, axis=1) + rng.normal(0, 0.3, (len(y), 40))
        return np.hstack([code, rng.normal(0, 1, (len(y), 300))]), y

    sets = {"train": vectors(10, 0), "test": vectors(5, 1), "novel": vectors(5, 2)}
    x, y = {s: v for s, (v, _) in sets.items()}, {s: labels for s, (_, labels) in sets.items()}
    result = scores(x, y, components=3)
    assert set(result) == {"raw", "standardised", "components"}
    # Standardised, the noise dims weigh as much as the code; the first 3 axes are the code's alone.
    assert result["standardised"]["silhouette"] < 0.2 < 0.8 < result["components"]["silhouette"]
    assert result["components"]["1nn_test"] == result["components"]["1nn_novel"] == 1.0
    assert "components" not in scores(x, y, components=340)  # as many as the dims: nothing to keep or drop


def test_evaluate_vectors_end_to_end(tmp_path: Path, tiny_encoder_url: str) -> None:
    out = tmp_path / "quality"
    command = [str(BIN / "inclet-trainer"), "evaluate-vectors", "--out", str(out), "--encoder-url", tiny_encoder_url,
               "--envs", "franka_kitchen", "--methods", "llm-rp,inclet,llm", "--set", "n=2"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("results.json", "results.md", "demos.md", "pca_franka_kitchen.png"):
        assert (out / name).exists(), name
    results = json.loads((out / "results.json").read_text())
    kitchen = results["envs"]["franka_kitchen"]
    hard = {f"hard-{kind}": 8 for kind in hard_classes("franka_kitchen")}  # a third of each class's 24
    assert kitchen["sizes"] == {"train": 40, "test": 20, "novel": len(novel_phrasings("franka_kitchen")), **hard}
    assert results["hard_part"] == "selection"
    assert kitchen["chance"] == 0.25 and results["options"] == {"n": 2}
    for method in ("llm-rp", "inclet"):
        row = kitchen["methods"][method]
        assert row["dim"] == 16
        for scaling in ("raw", "standardised"):
            values = row[scaling]
            keys = ("1nn_train_loo", "1nn_train_held_out", "1nn_test", "1nn_novel", "centroid_test", "centroid_novel")
            assert all(0.0 <= values[k] <= 1.0 for k in keys)
            assert -1.0 <= values["silhouette"] <= 1.0
    # The default also scores on 16 principal components (the chosen read) where a vector has more dims.
    assert results["components"] == 16 and "components" not in kitchen["methods"]["inclet"]
    assert kitchen["methods"]["llm"]["dim"] == 64 and "components" in kitchen["methods"]["llm"]
    assert kitchen["pca_colours"] == {"llm-rp": 4, "inclet": 4, "llm": 4}  # one colour per task in each panel
    assert 0.0 <= kitchen["methods"]["inclet"]["parse_rate"] <= 1.0 and "parse_rate" not in kitchen["methods"]["llm-rp"]
    markdown = (out / "results.md").read_text()
    assert "| inclet | 16 | standardised |" in markdown and "| llm-rp | 16 | raw |" in markdown
    assert "| 1-NN train (held-out phrasings) |" in markdown and "| llm | 64 | 16 principal components |" in markdown
    # Each method's vectors are kept, one per instruction of every set, for later reads (vector_confusion.py).
    table = json.loads((out / "vectors" / "franka_kitchen" / "llm.json").read_text())
    assert len(table) == 40 + 20 + len(novel_phrasings("franka_kitchen")) + 32
    sets = instruction_sets("franka_kitchen")
    vectors = {s: np.array([table[i.text] for i in sentences]) for s, sentences in sets.items()}
    labels = {s: np.array([i.task_index for i in sentences]) for s, sentences in sets.items()}
    assert scores(vectors, labels, components=16) == {k: kitchen["methods"]["llm"][k] for k in
                                                      ("raw", "standardised", "components")}  # fmt: skip
    assert "## franka_kitchen, inclet" in (out / "demos.md").read_text()
    # The hard split, class by class and pooled, with each phrasing's 1-NN hit kept for paired comparisons.
    llm = kitchen["methods"]["llm"]
    for scaling in ("raw", "standardised", "components"):
        hits = llm["hits"][scaling]
        assert set(hits) == {"test", "novel", *hard} and all(len(hits[s]) == n for s, n in hard.items())
        assert llm[scaling]["1nn_hard-terse"] == np.mean(hits["hard-terse"])
        assert llm[scaling]["1nn_hard"] == np.mean([h for s in hard for h in hits[s]])
    assert "### The hard split, selection part" in markdown and "| llm | standardised |" in markdown


@pytest.mark.parametrize(("args", "message"), [(["--methods", "gpt"], "method"), (["--envs", "atari"], "atari"),
                                               (["--hard-part", "all"], "--hard-part"),
                                               (["--set", "n=0"], "n"),
                                               (["--components", "72"], "at most 71 principal components"),
                                               (["--components", "-1"], "--components must be 0")])  # fmt: skip
def test_evaluate_vectors_rejects_bad_options(tmp_path: Path, args: list[str], message: str) -> None:
    command = [str(BIN / "inclet-trainer"), "evaluate-vectors", "--out", str(tmp_path / "q"),
               "--encoder-url", "http://127.0.0.1:9", *args]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr


def test_the_sets_hold_each_hard_class_of_the_part_asked_and_babyai_has_no_novel_set() -> None:
    sets = instruction_sets("babyai_gotolocal")
    assert list(sets) == ["train", "test", *(f"hard-{kind}" for kind in hard_classes("babyai_gotolocal"))]
    selection = {p.text for p in hard_phrasings("babyai_gotolocal", "selection")}
    assert {i.text for name, v in sets.items() if name.startswith("hard-") for i in v} == selection
    evaluation = instruction_sets("clevr_robot", "evaluation")
    assert all(len(evaluation[f"hard-{kind}"]) == 16 for kind in hard_classes("clevr_robot"))
    assert list(instruction_sets("clevr_robot", "none")) == ["train", "test", "novel"]


def test_a_paired_difference_and_its_interval() -> None:
    better, worse = [1] * 40, [1] * 20 + [0] * 20
    difference, low, high = paired_difference(better, worse)
    assert difference == 0.5 and 0.3 < low < 0.5 < high < 0.7
    assert paired_difference(better, worse) == (difference, low, high)  # the same pairs, the same interval
    assert paired_difference(worse, worse) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="equal, non-empty"):
        paired_difference(better, worse[:5])


def test_the_hard_table_sets_each_method_against_sentence_on_the_same_phrasings() -> None:
    hard = ["hard-inverse", "hard-terse"]
    hits = {"sentence": {"hard-inverse": [1, 0, 0, 0], "hard-terse": [1, 1, 0, 0]},
            "llm": {"hard-inverse": [1, 1, 1, 1], "hard-terse": [1, 1, 1, 0]}}  # fmt: skip

    def row(method: str) -> dict:
        h = hits[method]
        scored = {f"1nn_{s}": float(np.mean(h[s])) for s in hard}
        pooled = float(np.mean([x for s in hard for x in h[s]]))
        return {"dim": 4, "standardised": {**scored, "1nn_hard": pooled, "centroid_hard": pooled},
                "hits": {"standardised": h}}  # fmt: skip

    entry = {"sizes": {"train": 8, **dict.fromkeys(hard, 4)}, "methods": {m: row(m) for m in hits}}
    lines = hard_table(entry, hard, "selection", None)
    assert lines[3].endswith("| all (1-NN) | all (centroid) | minus `sentence` |")
    difference, low, high = paired_difference([1, 1, 1, 1, 1, 1, 1, 0], [1, 0, 0, 0, 1, 1, 0, 0])
    assert difference == 0.5
    assert "| llm | standardised | 1.00 | 0.75 | 0.88 [" in lines[6] and lines[6].endswith(
        f"| {difference:+.2f} [{low:+.2f}, {high:+.2f}] |"
    )
    assert lines[5].endswith("| - |")  # sentence against itself: no difference


def test_the_demo_sample_names_a_test_instruction_for_a_task_held_out_of_training() -> None:
    sets = instruction_sets("babyai_gotolocal", "none")
    held_out = {i.task_id for i in sets["test"]} - {i.task_id for i in sets["train"]}
    assert held_out  # BabyAI holds colour-object pairs out of training
    lines = demo_sample("babyai_gotolocal", "inclet", sets, {})
    named = [line for line in lines if line.startswith("- **")]
    assert len(named) == len(tasks("babyai_gotolocal"))
    assert all(any(f"**{t}**" in line for line in named) for t in held_out)
