"""The contract between the trainer and a language-conditioned Gymnasium env: what a user declares so that any
such env trains.

A declaration says which env to make (a Gymnasium id from any installed package, or ``module:Class``), where an
episode's instruction is (an ``info`` key, or an observation field such as BabyAI's ``mission``), how success
shows (an ``info`` key, or a step reward above a threshold), which observation parts form the state, and,
where the user has them, the tasks with their train and test phrasings: splits, the oracle, the one-hot and
the per-task reports need those; an open set may instead name held-out patterns and the parts of its missions
(for the oracle). :class:`inclet.envs.adapter.DeclaredEnv` makes the env it describes; CLEVR-Robot,
FrankaKitchen and BabyAI GoToLocal are declarations too (:func:`builtin`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from functools import cache, cached_property
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from inclet.envs import instructions as ins
from inclet.envs.instructions import Instruction, Split, Task

NAME_PATTERN = r"^[a-z][a-z0-9_]{0,39}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _exactly_one(model: _Strict, first: str, second: str) -> Any:
    if (getattr(model, first) is None) == (getattr(model, second) is None):
        raise ValueError(f'give exactly one of "{first}" or "{second}"')
    return model


class InstructionSource(_Strict):
    """Where an episode's instruction is: ``{"info": key}`` (the reset info) or ``{"observation": key}`` (a field
    of a dict observation)."""

    info: str | None = None
    observation: str | None = None

    @model_validator(mode="after")
    def _one(self) -> InstructionSource:
        return _exactly_one(self, "info", "observation")


class SuccessRule(_Strict):
    """How success shows: ``{"info": key}`` (a truthy value at the episode's last step) or ``{"reward_above": x}``
    (any step's reward above x)."""

    info: str | None = None
    reward_above: float | None = None

    @model_validator(mode="after")
    def _one(self) -> SuccessRule:
        return _exactly_one(self, "info", "reward_above")


class TaskDeclaration(_Strict):
    """One goal, with the phrasings that ask for it. A task with test phrasings only is held out of training."""

    id: str = Field(min_length=1)
    train: list[str] = Field(default_factory=list, description="Phrasings trained on.")
    test: list[str] = Field(default_factory=list, description="Phrasings held out, evaluated only.")
    goal: list[str] | None = Field(
        None,
        description="The goal's parts (e.g. colour, object); with them the oracle codes each part, so a held-out "
        "task is coded by parts training saw. Every task gives the same number of parts, or none does.",
    )


class EnvDeclaration(_Strict):
    """What the trainer needs from an env, as a file or a request body (JSON)."""

    name: str = Field(pattern=NAME_PATTERN, description="Short name, used in run ids and reports.")
    gym_id: str = Field(min_length=1, description="A registered Gymnasium id, or `module:Class`.")
    imports: list[str] = Field(default_factory=list, description="Modules to import first (that register the id).")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="Keyword arguments of the env's constructor.")
    max_episode_steps: int | None = Field(None, gt=0, description="A time limit, where the env has none of its own.")
    instruction: InstructionSource = Field(default_factory=lambda: InstructionSource(info="instruction"))
    success: SuccessRule = Field(default_factory=lambda: SuccessRule(info="is_success"))
    state: list[str] | None = Field(
        None,
        description="A dict observation's fields that form the state, flattened in this order (a discrete field "
        "as a one-hot); unset: every field but the instruction's. Other observations are flattened whole.",
    )
    state_scale: dict[str, list[float]] = Field(
        default_factory=dict,
        description="Divide a state field by these (one number, or one per entry of its last axis), e.g. BabyAI's "
        "image channels by their largest values.",
    )
    state_onehot: dict[str, list[int]] = Field(
        default_factory=dict,
        description="Code a state field's entries as one-hots instead: the number of values of each entry of its "
        "last axis, e.g. BabyAI's image cells `[11, 6, 3]` (object, colour, door state).",
    )
    tasks: list[TaskDeclaration] = Field(
        default_factory=list,
        description="The tasks and their phrasings; none: the instruction set is open, every episode trains.",
    )
    held_out: list[str] = Field(
        default_factory=list,
        description="For an env declared without tasks: regular expressions; a mission that matches one is a test "
        'mission, held out of training (e.g. `["purple"]`: every mission that names purple), the others train.',
    )
    mission_parts: dict[str, list[str]] = Field(
        default_factory=dict,
        description="For an env declared without tasks: the words of each part of a mission (e.g. colour, object, "
        "place); the oracle codes which word of each part a mission names, or that it names none. Matched as whole "
        "words, the one that comes first in the mission.",
    )
    samples_split: bool = Field(
        False,
        description="The env's constructor takes `split` and `tasks`, and its reset the options `task_id` and "
        "`instruction`, and its info holds `task_id`, `task_index` and `split` (this package's own envs). "
        "Otherwise the trainer redraws an episode until its instruction is one of the split's.",
    )
    max_resets: int = Field(2_000, ge=1, description="Redraws allowed for an episode of the wanted split.")
    run_defaults: dict[str, Any] = Field(
        default_factory=dict,
        description='Run settings this env trains best with (any run-config field, e.g. `{"ppo": {"pi_layers": '
        "[256, 256]}}`): they fill what a run leaves unset, under its preset's.",
    )

    @model_validator(mode="after")
    def _check(self) -> EnvDeclaration:
        ids = [t.id for t in self.tasks]
        if len(set(ids)) != len(ids):
            raise ValueError(f"task ids repeat: {sorted({i for i in ids if ids.count(i) > 1})}")
        owner: dict[str, str] = {}
        for t in self.tasks:
            for text in (*t.train, *t.test):
                if owner.setdefault(text, t.id) != t.id:
                    raise ValueError(f"the phrasing {text!r} belongs to both {owner[text]!r} and {t.id!r}")
        if self.tasks and not any(t.train for t in self.tasks):
            raise ValueError("no task has a train phrasing")
        if len({None if t.goal is None else len(t.goal) for t in self.tasks}) > 1:
            raise ValueError("every task gives a goal of the same number of parts, or none does")
        if self.held_out and self.tasks:
            raise ValueError("held_out splits an open instruction set; declared tasks are split by their phrasings")
        if self.mission_parts and self.tasks:
            raise ValueError("mission_parts codes an open instruction set; declared tasks give their goals' parts")
        empty = [part for part, words in self.mission_parts.items() if not words or not all(w.strip() for w in words)]
        if empty:
            raise ValueError(f"mission_parts: each part lists non-empty words; {empty} do not")
        for pattern in self.held_out:
            try:
                re.compile(pattern)
            except re.error as exc:
                raise ValueError(f"held_out: {pattern!r} is not a regular expression: {exc}") from None
        for option in ("state_scale", "state_onehot"):
            unknown = set(getattr(self, option)) - set(self.state or getattr(self, option))
            if unknown:
                raise ValueError(f"{option} names fields outside state: {sorted(unknown)}")
        both = set(self.state_scale) & set(self.state_onehot)
        if both or any(n < 1 for sizes in self.state_onehot.values() for n in sizes):
            raise ValueError(f"state_onehot sizes are positive; a field is scaled or one-hot, not both: {sorted(both)}")
        return self

    # --- the catalogue, in the shape inclet.envs.instructions gives the built-ins' ------------------------------

    @cached_property
    def _catalogue(self) -> tuple[tuple[Task, ...], tuple[Instruction, ...]]:
        tasks = tuple(Task(self.name, i, t.id, tuple(t.goal or (t.id,))) for i, t in enumerate(self.tasks))
        sentences = tuple(
            Instruction(text, t.id, i, split)
            for i, t in enumerate(self.tasks)
            for split in ("train", "test")
            for text in getattr(t, split)
        )
        return tasks, sentences

    @property
    def open(self) -> bool:
        """No tasks are declared: the env's instructions are met as they come."""
        return not self.tasks

    @property
    def has_test_split(self) -> bool:
        return any(t.test for t in self.tasks) or bool(self.held_out)

    def split_of_mission(self, text: str) -> str:
        """An open env's mission's split: `test` when a `held_out` pattern matches it, else `train`."""
        return "test" if any(re.search(pattern, text) for pattern in self.held_out) else "train"

    def mission_goal(self, text: str) -> tuple[str | None, ...]:
        """The word of each of `mission_parts` that `text` names first (None: it names none)."""
        return tuple(_first_word(words, text) for words in self.mission_parts.values())

    @property
    def goal_parts(self) -> bool:
        """The tasks name their goals' parts."""
        return bool(self.tasks) and self.tasks[0].goal is not None

    def task_list(self) -> list[Task]:
        return list(self._catalogue[0])

    def task(self, task_id: str) -> Task:
        for t in self._catalogue[0]:
            if t.id == task_id:
                return t
        raise KeyError(f"{self.name} has no task {task_id!r}")

    def select_tasks(self, task_ids: Sequence[str] | None = None) -> list[Task]:
        """The tasks named `task_ids` (all when None), checked to exist."""
        return [self.task(t) for t in task_ids] if task_ids else self.task_list()

    def instructions(self, split: Split = "all", task_id: str | None = None) -> list[Instruction]:
        """Phrasings in `split` (of `task_id` only, when given), ordered by task, then as declared."""
        if split not in ins.SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {ins.SPLITS}")
        return [
            s
            for s in self._catalogue[1]
            if (split == "all" or s.split == split) and (task_id is None or s.task_id == task_id)
        ]

    def instruction_texts(self) -> list[str]:
        """Every declared phrasing, each once: per task, train then test; a built-in env's in its catalogue's own
        order, which interleaves the splits (the one-hot's columns, so that its committed runs repeat)."""
        if self.name in ins.ENVS and self == builtin(self.name):
            return ins.instruction_texts(self.name)
        return list(dict.fromkeys(s.text for s in self._catalogue[1]))


def _first_word(words: Sequence[str], text: str) -> str | None:
    found = [(m.start(), -len(w), w) for w in words if (m := re.search(rf"\b{re.escape(w)}\b", text))]
    return min(found)[2] if found else None


# A grid world's one-hot view needs wide nets at SB3's default step size; CLEVR-Robot's small nets and larger step
# learn it slowly (bench/babyai.md).
BABYAI_RUN_DEFAULTS = {"ppo": {"pi_layers": [256, 256], "vf_layers": [256, 256], "learning_rate": 3e-4}}


def load(path: str | Path) -> EnvDeclaration:
    """The declaration in a JSON file (raises `ValueError` with the reason)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read the env declaration {path}: {exc}") from None
    return EnvDeclaration.model_validate(data)


def resolve(env: str | EnvDeclaration) -> EnvDeclaration:
    """`env` itself when it is a declaration, else the built-in one it names."""
    return env if isinstance(env, EnvDeclaration) else builtin(env)


@cache
def builtin(env: str) -> EnvDeclaration:
    """The declaration of one of this package's envs (`inclet.envs.instructions.ENVS`)."""
    if env not in ins.ENVS:
        raise ValueError(f"unknown env {env!r}; expected one of {ins.ENVS} or an env declaration")
    from inclet.envs import BABYAI_GOTOLOCAL_LEVEL, GYM_ID_OF_ENV

    tasks = [
        TaskDeclaration(
            id=t.id,
            train=[s.text for s in ins.instructions(env, "train", t.id)],
            test=[s.text for s in ins.instructions(env, "test", t.id)],
            goal=list(t.goal) if env == ins.BABYAI_GOTOLOCAL else None,
        )
        for t in ins.tasks(env)
    ]
    if env == ins.BABYAI_GOTOLOCAL:
        # The level itself, declared: the mission is an observation field, success a positive reward.
        return EnvDeclaration(
            name=env,
            gym_id=BABYAI_GOTOLOCAL_LEVEL,
            imports=["minigrid"],
            instruction=InstructionSource(observation="mission"),
            success=SuccessRule(reward_above=0.0),
            state=["image", "direction"],
            state_onehot={"image": [11, 6, 3]},  # each cell's object, colour and door state (bench/babyai.md)
            tasks=tasks,
            run_defaults=BABYAI_RUN_DEFAULTS,
        )
    return EnvDeclaration(name=env, gym_id=GYM_ID_OF_ENV[env], tasks=tasks, samples_split=True)
