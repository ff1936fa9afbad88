"""The paper's tasks and natural-language instructions (App. A.1), with their train/test splits.

The sentences live verbatim in ``data/*.json``; this module only indexes them. Orders are stable: a task's
``index`` and the position of a sentence in :func:`instruction_texts` can be used as one-hot positions.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Literal

import numpy as np

CLEVR_ROBOT = "clevr_robot"
FRANKA_KITCHEN = "franka_kitchen"
BABYAI_GOTOLOCAL = "babyai_gotolocal"
ENVS = (CLEVR_ROBOT, FRANKA_KITCHEN, BABYAI_GOTOLOCAL)
SPLITS = ("train", "test", "all")

Split = Literal["train", "test", "all"]


@dataclass(frozen=True)
class Task:
    """One goal of an environment.

    ``goal`` is ``(first colour, relation phrase, second colour)`` for CLEVR-Robot,
    ``(gymnasium-robotics task name,)`` for FrankaKitchen and ``(colour, object type)`` for BabyAI GoToLocal.
    """

    env: str
    index: int
    id: str
    goal: tuple[str, ...]


@dataclass(frozen=True)
class Instruction:
    """One sentence that asks for one task; ``split`` is ``"train"`` or ``"test"`` (``"novel"`` or ``"hard-<class>"``
    for the evaluation sets of :func:`novel_phrasings` and :func:`hard_phrasings`)."""

    text: str
    task_id: str
    task_index: int
    split: str


def _load(env: str) -> dict:
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; expected one of {ENVS}")
    text = resources.files("inclet.envs").joinpath("data", f"{env}.json").read_text(encoding="utf-8")
    return json.loads(text)


@cache
def _catalogue(env: str) -> tuple[tuple[Task, ...], tuple[Instruction, ...]]:
    data = _load(env)
    tasks: list[Task] = []
    sentences: list[Instruction] = []
    if env == CLEVR_ROBOT:
        for i, g in enumerate(data["goals"]):
            tasks.append(Task(env, i, g["id"], (g["first"], g["relation"], g["second"])))
            for t in data["templates"]:
                text = t["template"].format(first=g["first"], relation=g["relation"], second=g["second"])
                sentences.append(Instruction(text, g["id"], i, t["split"]))
    elif env == BABYAI_GOTOLOCAL:
        # A held-out pair is a task of its own with test missions only: its colour and object are trained apart.
        held_out = {tuple(pair) for pair in data["test_pairs"]}
        for colour in data["colours"]:
            for kind in data["objects"]:
                task = Task(env, len(tasks), f"{colour}_{kind}", (colour, kind))
                tasks.append(task)
                split = "test" if (colour, kind) in held_out else "train"
                for mission in data["missions"]:
                    sentences.append(
                        Instruction(mission.format(colour=colour, object=kind), task.id, task.index, split)
                    )
    else:
        for i, t in enumerate(data["tasks"]):
            tasks.append(Task(env, i, t["id"], (t["element"],)))
            for split in ("train", "test"):
                sentences.extend(Instruction(text, t["id"], i, split) for text in t[split])
    return tuple(tasks), tuple(sentences)


def clevr_relations() -> dict[str, tuple[float, float]]:
    """Unit direction of each CLEVR relation phrase (behind = +y, left of = -x, SPEC §3)."""
    return {k: (float(v[0]), float(v[1])) for k, v in _load(CLEVR_ROBOT)["relations"].items()}


def clevr_colours() -> list[str]:
    """Ball colours in ball order (ball i has colour i, and the observation follows this order)."""
    return list(_load(CLEVR_ROBOT)["colours"])


def tasks(env: str) -> list[Task]:
    """The tasks of ``env`` in index order."""
    return list(_catalogue(env)[0])


def task(env: str, task_id: str) -> Task:
    """The task of ``env`` named ``task_id``."""
    for t in _catalogue(env)[0]:
        if t.id == task_id:
            return t
    raise KeyError(f"{env} has no task {task_id!r}")


def instructions(env: str, split: Split = "all", task_id: str | None = None) -> list[Instruction]:
    """Instructions of ``env`` in ``split``, ordered by task index, then as the paper lists them."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    if task_id is not None:
        task(env, task_id)  # raises on an unknown id rather than silently returning nothing
    return [
        s
        for s in _catalogue(env)[1]
        if (split == "all" or s.split == split) and (task_id is None or s.task_id == task_id)
    ]


def has_novel_phrasings(env: str) -> bool:
    """Whether ``env`` has phrasings in :func:`novel_phrasings`."""
    return env in ENVS and env in _novel_file()


@cache
def _novel_file() -> dict:
    return json.loads(resources.files("inclet.envs").joinpath("data", "novel_phrasings.json").read_text("utf-8"))


@cache
def novel_phrasings(env: str) -> tuple[Instruction, ...]:
    """Phrasings of every task of ``env`` written for this project, outside the paper's splits (``split`` is
    ``"novel"``): an evaluation set for task representations, never used for training."""
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; expected one of {ENVS}")
    phrasings = _novel_file()
    if env not in phrasings:
        raise ValueError(f"{env} has no novel phrasings; those of {sorted(phrasings)} do")
    data = phrasings[env]
    out: list[Instruction] = []
    for t in tasks(env):
        if env == CLEVR_ROBOT:
            first, relation, second = t.goal
            texts = [tpl.format(first=first, relation=relation, second=second) for tpl in data["templates"]]
        else:
            texts = data[t.id]
        out.extend(Instruction(text, t.id, t.index, "novel") for text in texts)
    return tuple(out)


HARD_PARTS = ("selection", "evaluation")
HARD_PREFIX = "hard-"


@cache
def _hard_file() -> dict:
    text = resources.files("inclet.envs").joinpath("data", "hard_phrasings.json").read_text(encoding="utf-8")
    return json.loads(text)


def has_hard_phrasings(env: str) -> bool:
    """Whether ``env`` (a name) has a split in :func:`hard_phrasings` (every built-in env has)."""
    return env in ENVS and env in _hard_file()


def _hard(env: str) -> dict:
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; expected one of {ENVS}")
    return _hard_file()[env]


def hard_classes(env: str) -> tuple[str, ...]:
    """The classes of :func:`hard_phrasings` for ``env``, in the file's order (e.g. ``"inverse"``, ``"terse"``)."""
    return tuple(_hard(env)["classes"])


@cache
def hard_phrasings(env: str, part: str | None = None, kind: str | None = None) -> tuple[Instruction, ...]:
    """The frozen "words don't give it away" split of ``env`` (``data/hard_phrasings.json``, issue 52).

    Each phrasing asks for one unchanged task of ``env`` without the words that name it: CLEVR-Robot's and
    FrankaKitchen's classes are ``inverse``, ``indirect``, ``rare_words`` and ``terse``; BabyAI GoToLocal's are
    paraphrases of the level's own mission (``new_verbs``, ``word_order``, ``rare_words``, ``terse``).
    ``split`` is ``"hard-<class>"`` (:data:`HARD_PREFIX` + class), so callers group by ``split``.
    ``part`` picks ``"selection"`` (a third of each class, stratified by task: levers are chosen on it) or
    ``"evaluation"`` (the rest, read once per configuration); None gives both. ``kind`` picks one class of
    :func:`hard_classes`. Order is the file's: by class, then task index. An evaluation set; nothing trains on it.
    """
    data = _hard(env)
    if part is not None and part not in HARD_PARTS:
        raise ValueError(f"unknown part {part!r}; expected one of {HARD_PARTS} or None")
    if kind is not None and kind not in data["classes"]:
        raise ValueError(f"{env} has no hard class {kind!r}; expected one of {tuple(data['classes'])} or None")
    out: list[Instruction] = []
    for p in data["phrasings"]:
        if (part is None or p["part"] == part) and (kind is None or p["class"] == kind):
            t = task(env, p["task"])
            out.append(Instruction(p["text"], t.id, t.index, HARD_PREFIX + p["class"]))
    return tuple(out)


def instruction_texts(env: str) -> list[str]:
    """Every distinct instruction string of ``env``, in the stable order of ``instructions(env, "all")``."""
    return list(dict.fromkeys(s.text for s in _catalogue(env)[1]))


def select_tasks(env: str, task_ids: Sequence[str] | None = None) -> list[Task]:
    """The tasks named ``task_ids`` (all of ``env`` when None), checked to exist."""
    if not task_ids:
        return tasks(env)
    return [task(env, t) for t in task_ids]


def pick(
    env: str, pool: Sequence[Task], split: Split, rng: np.random.Generator, options: dict[str, Any]
) -> tuple[Task, Instruction]:
    """Choose an episode's task (uniform over ``pool``) and instruction (uniform over its ``split``).

    ``options`` may fix ``instruction`` (a sentence of any split), ``task_id`` or ``split``.
    """
    ids = {t.id for t in pool}
    text = options.get("instruction")
    if text is not None:
        match = [s for s in _catalogue(env)[1] if s.text == text and s.task_id in ids]
        if not match:
            raise ValueError(f"instruction {text!r} is not one of this env's tasks")
        return task(env, match[0].task_id), match[0]
    if "task_id" in options:
        if options["task_id"] not in ids:
            raise ValueError(f"task {options['task_id']!r} is not one of this env's tasks")
        chosen = task(env, options["task_id"])
    else:
        chosen = pool[int(rng.integers(len(pool)))]
    sentences = instructions(env, options.get("split", split), chosen.id)
    return chosen, sentences[int(rng.integers(len(sentences)))]


def episode_info(chosen: Task, sentence: Instruction, is_success: bool) -> dict[str, Any]:
    """The `info` every env of this package reports about its episode."""
    return {
        "task_id": chosen.id,
        "task_index": chosen.index,
        "goal": chosen.goal,
        "instruction": sentence.text,
        "split": sentence.split,
        "is_success": is_success,
    }
