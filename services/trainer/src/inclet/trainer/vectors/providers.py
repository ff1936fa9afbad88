"""Where a run's task vectors come from: the oracle's and the one-hot's, computed here from the env's catalogue,
and the encoder's, fetched over HTTP.

Vector tables are filled in the run's process (one batched encoder call per split), so the rollout loop never
waits on the network. Never a zero or stale vector: a provider returns the encoder's answer or raises.
"""

import logging
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, contextmanager, nullcontext
from types import MappingProxyType
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from inclet.envs.declaration import EnvDeclaration, resolve
from inclet.envs.instructions import Split
from inclet.shared.client import EncoderClient
from inclet.shared.schemas import EncodeOptions
from inclet.trainer.run.config import RunConfig
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.standardization import Standardization

log = logging.getLogger("inclet.trainer")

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


class EncoderVectors:
    """Vectors from the encoder service over HTTP, each distinct instruction fetched once per process: waited for
    (`prefetch`, `vector`) or fetched in the background (`defer`), on one worker thread that batches whatever has
    been deferred since its last request."""

    def __init__(self, connection: EncoderConnection, options: EncodeOptions) -> None:
        self.connection = connection
        self.options = options
        self._raw_dim = 0  # known after the first fetch
        self._table: dict[str, np.ndarray] = {}
        self._standardization: Standardization | None = None
        self._client: EncoderClient | None = None
        self._client_pid = 0
        self._traffic: dict[str, Any] = dict.fromkeys(
            ("requests", "instructions", "computed", "encoder_cache_hits", "lookups", "deferred"), 0
        ) | {"seconds": 0.0, "slowest_s": 0.0, "background_s": 0.0}
        self._waited = dict.fromkeys(("before_training", "rollouts", "evaluations"), 0.0)
        self._phase: WaitPhase = "before_training"
        self._start_background()

    def _start_background(self) -> None:
        self._changed = threading.Condition()  # guards the four below
        self._queued: dict[str, None] = {}  # deferred, not yet sent
        self._in_flight: set[str] = set()  # deferred, not yet in the table
        self._draining = False
        self._failure: BaseException | None = None
        self._worker: ThreadPoolExecutor | None = None
        self._worker_client: EncoderClient | None = None

    def __getstate__(self) -> dict[str, Any]:
        # The HTTP clients (sockets), the worker and its lock stay behind; a copy starts its own.
        state = {**self.__dict__, "_client": None, "_client_pid": 0}
        for key in ("_changed", "_queued", "_in_flight", "_draining", "_failure", "_worker", "_worker_client"):
            state.pop(key)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._start_background()

    def _http(self) -> EncoderClient:
        if self._client is None or self._client_pid != os.getpid():  # a forked worker must not share sockets
            self._client = self.connection.client()
            self._client_pid = os.getpid()
        return self._client

    def prefetch(self, texts: Sequence[str]) -> None:
        """Fetch every instruction not yet in the table, batched, and wait for those being fetched in the
        background (raises `EncoderError` after the deadline, or what a background fetch raised)."""
        wanted = [t for t in dict.fromkeys(texts) if t not in self._table]
        if not wanted:
            return
        start = time.perf_counter()
        with self._changed:
            self._changed.wait_for(lambda: self._failure is not None or not self._in_flight.intersection(wanted))
        self._raise_background_failure()
        missing = [t for t in wanted if t not in self._table]
        if missing:
            self._fetch(missing, self._http())
        waited = time.perf_counter() - start
        self._traffic["seconds"] += waited
        self._waited[self._phase] += waited

    @contextmanager
    def waiting_in(self, phase: WaitPhase) -> Iterator[None]:
        previous, self._phase = self._phase, phase
        try:
            yield
        finally:
            self._phase = previous

    def ready(self, text: str) -> bool:
        self._raise_background_failure()
        return text in self._table

    def defer(self, texts: Sequence[str]) -> None:
        self._raise_background_failure()
        self._traffic["deferred"] += len(texts)
        with self._changed:
            new = [t for t in dict.fromkeys(texts) if t not in self._table and t not in self._in_flight]
            self._queued.update(dict.fromkeys(new))
            self._in_flight.update(new)
            if new and not self._draining:
                self._draining = True
                if self._worker is None:
                    self._worker = ThreadPoolExecutor(1, "inclet-encoder")
                self._worker.submit(self._drain)

    def _drain(self) -> None:
        """On the worker thread: send what is queued, one request at a time, until nothing is."""
        if self._worker_client is None:
            self._worker_client = self.connection.client()
        while True:
            with self._changed:
                batch = list(self._queued)
                self._queued.clear()
                if not batch:
                    self._draining = False
                    return
            start = time.perf_counter()
            try:
                self._fetch(batch, self._worker_client, background=True)
            except BaseException as failure:  # the rollout re-raises it at its next look (`ready`, `prefetch`)
                with self._changed:
                    self._failure = failure
                    self._draining = False
                    self._changed.notify_all()
                return
            with self._changed:
                self._in_flight.difference_update(batch)
                self._traffic["background_s"] += time.perf_counter() - start
                self._changed.notify_all()

    def _raise_background_failure(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _fetch(self, texts: list[str], client: EncoderClient, *, background: bool = False) -> None:
        start = time.perf_counter()
        results = client.encode_results(texts, self.options)
        vectors = [np.asarray(result.vector, dtype=np.float32) for result in results]
        for text, vector in zip(texts, vectors, strict=True):
            if not np.all(np.isfinite(vector)):
                raise ValueError(f"encoder returned a non-finite vector for {text!r}")
        seconds = time.perf_counter() - start
        hits = sum(r.cached for r in results)
        with self._changed:
            self._table.update(zip(texts, vectors, strict=True))
            self._raw_dim = len(vectors[0])
            self._traffic["requests"] += 1
            self._traffic["instructions"] += len(texts)
            self._traffic["encoder_cache_hits"] += hits
            self._traffic["computed"] += len(texts) - hits
            self._traffic["slowest_s"] = max(self._traffic["slowest_s"], seconds)
        log.info(
            "fetched %d vectors (dim %d, %d from the encoder's cache) in %.1fs%s",
            *(len(texts), self.dim, hits, seconds, " in the background" if background else ""),
        )

    def close(self) -> None:
        """Stop the background worker (a request in flight ends within the connection's deadline)."""
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
            self._worker = None

    @property
    def traffic(self) -> dict[str, Any]:
        """What this process asked of the encoder: `requests` (each one batch of instructions it lacked),
        `instructions` sent, `computed` by the encoder and `encoder_cache_hits`, `seconds` the run waited for
        vectors (`waited_s`: before training, in rollouts, in evaluations), the `slowest_s` request; `deferred`
        episodes redrawn while their instruction was fetched in the background, `background_s` those fetches
        took; `lookups` of a vector, `distinct` instructions in hand (loaded from a table or fetched)."""
        with self._changed:
            counts = dict(self._traffic)
            distinct = len(self._table)
        rounded = {key: round(counts[key], 3) for key in ("seconds", "slowest_s", "background_s")}
        waited = {phase: round(seconds, 3) for phase, seconds in self._waited.items()}
        return {**counts, **rounded, "waited_s": waited, "distinct": distinct}

    def load_table(self, table: Mapping[str, ArrayLike], source: str) -> None:
        """Take vectors fetched earlier (`{instruction: vector}`, e.g. an experiment's, shared by its runs)."""
        for text, vector in table.items():
            array = np.asarray(vector, dtype=np.float32)
            if array.ndim != 1 or not np.all(np.isfinite(array)):
                raise ValueError(f"{source}: the vector of {text!r} is not a finite 1-d vector")
            self._table[text] = array
        if self._table:
            self._raw_dim = len(next(iter(self._table.values())))
        log.info("loaded %d vectors (dim %d) from %s", len(table), self.dim, source)

    @property
    def dim(self) -> int:
        """Size of the vectors served: the encoder's, or the scaling's where it projects (0 before the first fetch)."""
        return self._standardization.dim if self._standardization is not None else self._raw_dim

    @property
    def table(self) -> Mapping[str, np.ndarray]:
        """Every vector fetched or loaded so far, as the encoder gave it (before standardisation)."""
        return MappingProxyType(self._table)

    def standardize(
        self, texts: Sequence[str], *, unit_norm: bool = False, components: int | None = None
    ) -> dict[str, Any]:
        """From now on, serve vectors standardised per dimension with the mean and std over `texts` (and projected
        on their first `components` principal axes); returns the statistics (`vector_scaling.json`).

        LLM hidden states share a large common component and their projections run large per dimension, which
        saturates the tanh nets; the task information is in the differences. Fit on the train instructions only,
        so test instructions are scaled by what training saw. `unit_norm` also scales to norm about 1: a vector of
        any size then does not drown the state at the start of training, when its coordinates are noise to the
        policy (`bench/ppo_study.md`). `components` hands the policy the few directions along which the train
        instructions differ most, rather than hundreds of hidden-state coordinates to learn to read.
        """
        train = np.stack([self._table[t] for t in texts])
        self._standardization = Standardization.fit(train, unit_norm=unit_norm, components=components)
        return self._standardization.to_json()

    def read_with(self, standardization: Standardization) -> None:
        """From now on, serve vectors scaled by `standardization` (a trained run's, read back from its folder)."""
        self._standardization = standardization

    def vector(self, text: str, task_index: int) -> np.ndarray:
        self._traffic["lookups"] += 1
        if text not in self._table:
            self.prefetch([text])
        vector = self._table[text]
        if self._standardization is not None:
            return self._standardization(vector).astype(np.float32)
        return vector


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
