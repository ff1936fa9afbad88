"""Where a run's task vectors come from: the oracle's and the one-hot's, computed here from the env's catalogue,
and the encoder's, fetched over HTTP.

Vector tables are filled in the run's process (one batched encoder call per split), so the rollout loop never
waits on the network. Never a zero or stale vector: a provider returns the encoder's answer or raises.
"""

from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Any, Literal, Protocol

import numpy as np

from inclet.client import EncodeOptions, TaskVectors
from inclet.envs.declaration import EnvDeclaration, resolve
from inclet.envs.instructions import Split
from inclet.trainer.run.config import RunConfig
from inclet.trainer.vectors.connection import EncoderConnection

WaitPhase = Literal["before_training", "rollouts", "evaluations"]


class VectorProvider(Protocol):
    """Maps an episode's instruction to its task vector; `traffic` counts an encoder's requests (None for the
    vectors computed here)."""

    dim: int
    traffic: dict[str, Any] | None

    def prefetch(self, texts: Sequence[str]) -> None:
        """Have the vectors of `texts` in hand, waiting for them."""

    def ready(self, text: str) -> bool:
        """Whether `vector(text, ...)` answers without waiting."""

    def defer(self, texts: Sequence[str]) -> None:
        """The caller redraws the episodes of `texts` (not `ready`): fetch their vectors in the background."""

    def waiting_in(self, phase: WaitPhase) -> AbstractContextManager[None]:
        """Count the waits inside the block as the run's `phase`'s (its traffic's `waited_s`)."""

    def vector(self, text: str, task_index: int) -> np.ndarray: ...


class _ComputedVectors:
    """A provider whose vectors are computed here, from the text or the task: every one is always ready."""

    dim: int
    traffic = None

    def prefetch(self, texts: Sequence[str]) -> None:
        pass

    def ready(self, text: str) -> bool:
        return True

    def defer(self, texts: Sequence[str]) -> None:
        pass

    def waiting_in(self, phase: WaitPhase) -> AbstractContextManager[None]:
        return nullcontext()


class OracleVectors(_ComputedVectors):
    """The ground-truth goal, no language involved: the upper bound. A one-hot of the task; where the tasks name
    their goals' parts (BabyAI's colour and object), a one-hot of each part instead, so that a task held out of
    training is coded by parts training saw. An open env with `mission_parts` (no tasks): each part of the
    mission, parsed, as a one-hot of its words and one slot for "names none"."""

    def __init__(self, env: str | EnvDeclaration) -> None:
        declaration = resolve(env)
        self._declaration = declaration
        self._codes: np.ndarray | None = None
        if declaration.mission_parts:
            self._words = list(declaration.mission_parts.values())
            self.dim = sum(len(words) + 1 for words in self._words)
        else:
            env_tasks = declaration.task_list()
            if not declaration.goal_parts:
                self._codes = np.eye(len(env_tasks), dtype=np.float32)
            else:
                values = [list(dict.fromkeys(t.goal[i] for t in env_tasks)) for i in range(len(env_tasks[0].goal))]
                offsets = np.cumsum([0] + [len(v) for v in values])
                self._codes = np.zeros((len(env_tasks), offsets[-1]), dtype=np.float32)
                for t in env_tasks:
                    for i, part in enumerate(t.goal):
                        self._codes[t.index, offsets[i] + values[i].index(part)] = 1.0
            self.dim = self._codes.shape[1]

    def vector(self, text: str, task_index: int) -> np.ndarray:
        if self._codes is not None:
            return self._codes[task_index].copy()
        vector = np.zeros(self.dim, dtype=np.float32)
        offset = 0
        for words, word in zip(self._words, self._declaration.mission_goal(text), strict=True):
            vector[offset + (words.index(word) if word is not None else len(words))] = 1.0
            offset += len(words) + 1
        return vector


class OneHotVectors(_ComputedVectors):
    """One-hot of the instruction among the env's distinct instruction strings: every train and test string
    (`columns="all"`), or the train strings only, an instruction outside them coded as zeros (`"train"`)."""

    def __init__(self, env: str | EnvDeclaration, columns: Literal["all", "train"] = "all") -> None:
        declaration = resolve(env)
        known = declaration.instruction_texts()
        texts = known if columns == "all" else [s.text for s in declaration.instructions("train")]
        self._index = {text: i for i, text in enumerate(dict.fromkeys(texts))}
        self._known = set(known)  # any other text is an error, never a zero vector
        self.dim = len(self._index)

    def vector(self, text: str, task_index: int) -> np.ndarray:
        if text not in self._known:
            raise KeyError(f"{text!r} is not one of the env's instructions")
        code = np.zeros(self.dim, dtype=np.float32)
        if text in self._index:
            code[self._index[text]] = 1.0
        return code


class EncoderVectors(TaskVectors):
    """Vectors from the encoder service over HTTP: the client package's `TaskVectors` (each distinct instruction
    fetched once per process, waited for or in the background, read as the run's training reads them), with the
    time waited counted per phase of the run (`waiting_in`)."""

    def __init__(self, connection: EncoderConnection, options: EncodeOptions) -> None:
        super().__init__(connection.client(), options)
        self._waited_in = dict.fromkeys(("before_training", "rollouts", "evaluations"), 0.0)
        self._phase: WaitPhase = "before_training"

    def _waited(self, seconds: float) -> None:
        super()._waited(seconds)
        self._waited_in[self._phase] += seconds

    @contextmanager
    def waiting_in(self, phase: WaitPhase) -> Iterator[None]:
        previous, self._phase = self._phase, phase
        try:
            yield
        finally:
            self._phase = previous

    def vector(self, text: str, task_index: int = -1) -> np.ndarray:
        """The vector the policy reads for `text` (the task index is not needed: the text is encoded)."""
        return super().vector(text)

    @property
    def traffic(self) -> dict[str, Any]:
        """`TaskVectors.traffic`, and `waited_s`: the seconds waited before training, in rollouts and in
        evaluations."""
        return {**super().traffic, "waited_s": {phase: round(s, 3) for phase, s in self._waited_in.items()}}


def build_provider(config: RunConfig, connection: EncoderConnection) -> VectorProvider:
    """The provider of `config.method`; encoder methods reach the encoder through `connection` (the run's own URL
    and deadline, where it names them, win)."""
    if config.method == "oracle":
        return OracleVectors(config.declaration)
    if config.method == "onehot":
        return OneHotVectors(config.declaration, config.onehot_columns)
    return EncoderVectors(connection.for_run(config), config.encode_options())


def split_texts(config: RunConfig, split: Split) -> list[str]:
    """Instructions of the run's tasks in `split`, in catalogue order."""
    declaration = config.declaration
    task_ids = {t.id for t in declaration.select_tasks(config.tasks)}
    return [s.text for s in declaration.instructions(split) if s.task_id in task_ids]
