"""Task vectors as a policy reads them: a table of the encoder's vectors, filled in batched requests, read through
the standardisation (and principal components) fitted on the train instructions, saved with that reading so that
a trained policy is fed exactly what its training fed it.

An instruction outside the table is fetched when met: waited for (`prefetch`, `vector`), or in the background
(`defer`) on one worker thread that batches whatever has been deferred since its last request, while the caller
redraws the episode. Never a zero or stale vector: a lookup returns the encoder's answer or raises.
"""

import json
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from inclet.client.errors import IncompatibleEncoder
from inclet.client.http import EncoderClient
from inclet.client.standardization import Standardization
from inclet.client.types import EncodeOptions

log = logging.getLogger("inclet.client")

FILE_FORMAT = "inclet-task-vectors/1"


class TaskVectors:
    """The vectors of instructions, by text, as a policy reads them.

    >>> vectors = TaskVectors.fit(EncoderClient(), train_instructions, EncodeOptions(method="sentence"), components=16)
    >>> vectors.vector("go to the red ball")          # standardised, projected: what the policy reads
    >>> vectors.save("task_vectors.json")               # beside the policy; TaskVectors.load(...) to play it
    """

    def __init__(self, client: EncoderClient | None, options: EncodeOptions | None = None) -> None:
        """`client`: where to fetch what is not in the table (None: a loaded table only, an unknown instruction is
        an error). `options`: how the encoder encodes (method, k, seed, ...); part of what the table means."""
        self.client = client
        self.options = options or EncodeOptions()
        self.reading: Standardization | None = None
        self.encoder: dict[str, str] | None = None  # the model and revision that made the table's vectors
        self._raw_dim = 0  # known after the first vector
        self._table: dict[str, np.ndarray] = {}
        self._traffic: dict[str, Any] = dict.fromkeys(
            ("requests", "instructions", "computed", "encoder_cache_hits", "lookups", "deferred"), 0
        ) | {"seconds": 0.0, "slowest_s": 0.0, "background_s": 0.0}
        self._start_background()

    @classmethod
    def fit(
        cls,
        client: EncoderClient,
        train_instructions: Sequence[str],
        options: EncodeOptions | None = None,
        *,
        standardize: bool = True,
        unit_norm: bool = False,
        components: int | None = None,
    ) -> "TaskVectors":
        """The vectors of `train_instructions`, fetched in batched requests, and (`standardize`) the reading
        fitted on them: per-dimension standardisation, `unit_norm` scaling, the first `components` principal
        components."""
        vectors = cls(client, options)
        vectors.prefetch(train_instructions)
        if standardize:
            vectors.standardize(train_instructions, unit_norm=unit_norm, components=components)
        return vectors

    # The table.

    @property
    def dim(self) -> int:
        """Length of the vectors served: the encoder's, or the reading's where it projects (0 before any)."""
        return self.reading.dim if self.reading is not None else self._raw_dim

    @property
    def table(self) -> Mapping[str, np.ndarray]:
        """Every vector fetched or loaded so far, as the encoder gave it (before the reading)."""
        return MappingProxyType(self._table)

    def load_table(self, table: Mapping[str, ArrayLike], source: str) -> None:
        """Take vectors fetched earlier (`{instruction: vector}`); `source` names them in errors and logs."""
        for text, vector in table.items():
            array = np.asarray(vector, dtype=np.float32)
            if array.ndim != 1 or not np.all(np.isfinite(array)):
                raise ValueError(f"{source}: the vector of {text!r} is not a finite 1-d vector")
            if self._raw_dim and len(array) != self._raw_dim:
                raise ValueError(f"{source}: the vector of {text!r} has {len(array)} dims, the table {self._raw_dim}")
            self._table[text] = array
            self._raw_dim = len(array)
        log.info("loaded %d vectors (dim %d) from %s", len(table), self.dim, source)

    def standardize(
        self, texts: Sequence[str], *, unit_norm: bool = False, components: int | None = None
    ) -> dict[str, Any]:
        """From now on, serve vectors standardised with the mean and std over `texts` (and projected on their first
        `components` principal axes); returns the statistics as saved.

        LLM hidden states share a large common component and their projections run large per dimension, which
        saturates tanh nets; the task information is in the differences. Fit on the train instructions only, so
        the vectors of held-out instructions are read with statistics they did not shape. `unit_norm` also scales
        to norm about 1, so that a vector of any size does not drown the state early in training, when its
        coordinates are noise to the policy. `components` hands the policy the few directions along which the
        train instructions differ most, rather than hundreds of coordinates to learn to read.
        """
        self.prefetch(texts)
        stacked = np.stack([self._table[t] for t in dict.fromkeys(texts)])
        self.reading = Standardization.fit(stacked, unit_norm=unit_norm, components=components)
        return self.reading.to_json()

    def read_with(self, reading: Standardization) -> None:
        """Serve vectors read with `reading` (statistics fitted elsewhere, e.g. by the policy's training)."""
        self.reading = reading

    def vector(self, text: str) -> np.ndarray:
        """The vector a policy reads for `text` (float32), fetched first (waiting) if not in the table."""
        self._traffic["lookups"] += 1
        if text not in self._table:
            self.prefetch([text])
        vector = self._table[text]
        return vector if self.reading is None else self.reading(vector).astype(np.float32)

    def vectors(self, texts: Sequence[str]) -> np.ndarray:
        """The vectors of `texts`, one row each, fetched in one batch where missing."""
        self.prefetch(texts)
        return np.stack([self.vector(t) for t in texts]) if texts else np.zeros((0, self.dim), np.float32)

    # Fetching.

    def prefetch(self, texts: Sequence[str]) -> None:
        """Fetch every instruction not yet in the table, batched, and wait for those being fetched in the
        background (raises `EncoderError` after the client's deadline, or what a background fetch raised)."""
        wanted = [t for t in dict.fromkeys(texts) if t not in self._table]
        if not wanted:
            return
        start = time.perf_counter()
        with self._changed:
            self._changed.wait_for(lambda: self._failure is not None or not self._in_flight.intersection(wanted))
        self._raise_background_failure()
        missing = [t for t in wanted if t not in self._table]
        if missing:
            self._fetch(missing, self._client())
        self._waited(time.perf_counter() - start)

    def ready(self, text: str) -> bool:
        """Whether `vector(text)` answers without waiting (raises what a background fetch raised)."""
        self._raise_background_failure()
        return text in self._table

    def defer(self, texts: Sequence[str]) -> None:
        """Fetch the vectors of `texts` in the background (the caller redraws their episodes meanwhile)."""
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

    def close(self) -> None:
        """Stop the background worker (a request in flight ends within the client's deadline)."""
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
            self._worker = None

    @property
    def traffic(self) -> dict[str, Any]:
        """What was asked of the encoder: `requests` (each one batch of instructions missing), `instructions` sent,
        `computed` by the encoder and `encoder_cache_hits`, `seconds` waited for vectors, the `slowest_s` request;
        `deferred` lookups sent to the background, `background_s` those fetches took; `lookups` of a vector,
        `distinct` instructions in hand."""
        with self._changed:
            counts = dict(self._traffic)
            distinct = len(self._table)
        rounded = {key: round(counts[key], 3) for key in ("seconds", "slowest_s", "background_s")}
        return {**counts, **rounded, "distinct": distinct}

    # Saving with the reading.

    def save(self, path: str | Path) -> None:
        """Write the table, the options and the reading to `path` (JSON), for `TaskVectors.load`."""
        saved = {
            "format": FILE_FORMAT,
            "options": self.options.to_json(),
            "encoder": self.encoder,
            "reading": None if self.reading is None else self.reading.to_json(),
            "vectors": {text: vector.tolist() for text, vector in self._table.items()},
        }
        Path(path).write_text(json.dumps(saved), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path, client: EncoderClient | None = None) -> "TaskVectors":
        """The vectors saved at `path`, read as they were saved. With `client`, an instruction outside the table is
        fetched with the saved options, and only from the model that made the table (else `IncompatibleEncoder`)."""
        try:
            saved = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read task vectors from {path}: {exc}") from None
        if not isinstance(saved, dict) or saved.get("format") != FILE_FORMAT:
            raise ValueError(f"{path} is not a task-vector file ({FILE_FORMAT})")
        vectors = cls(client, EncodeOptions.from_json(saved["options"]))
        vectors.encoder = saved.get("encoder")
        vectors.load_table(saved["vectors"], str(path))
        if saved.get("reading") is not None:
            vectors.read_with(Standardization.from_json(saved["reading"]))
        return vectors

    # Internals.

    def __getstate__(self) -> dict[str, Any]:
        # The worker and its lock stay behind; a copy (another process) starts its own.
        state = dict(self.__dict__)
        for key in ("_changed", "_queued", "_in_flight", "_draining", "_failure", "_worker", "_worker_client"):
            state.pop(key)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._start_background()

    def _waited(self, seconds: float) -> None:
        """The caller waited `seconds` for vectors (`prefetch`)."""
        self._traffic["seconds"] += seconds

    def _start_background(self) -> None:
        self._changed = threading.Condition()  # guards the four below and the table's writes
        self._queued: dict[str, None] = {}  # deferred, not yet sent
        self._in_flight: set[str] = set()  # deferred, not yet in the table
        self._draining = False
        self._failure: BaseException | None = None
        self._worker: ThreadPoolExecutor | None = None
        self._worker_client: EncoderClient | None = None

    def _client(self) -> EncoderClient:
        if self.client is None:
            raise KeyError("an instruction is not in the loaded table and no encoder client was given to fetch it")
        return self.client

    def _drain(self) -> None:
        """On the worker thread: send what is queued, one request at a time, until nothing is."""
        if self._worker_client is None:
            self._worker_client = self._client().copy()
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
            except BaseException as failure:  # the caller re-raises it at its next look (`ready`, `prefetch`)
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
        responses = client.encode_batches(texts, self.options)
        results = [result for response in responses for result in response.results]
        last = responses[-1]
        encoder = {"model": last.model, "revision": last.revision, "method": last.method}
        if self.encoder is not None and encoder != self.encoder:
            raise IncompatibleEncoder(f"the table's vectors came from {self.encoder}; the encoder now gives {encoder}")
        for text, result in zip(texts, results, strict=True):
            if not np.all(np.isfinite(result.vector)):
                raise ValueError(f"encoder returned a non-finite vector for {text!r}")
            if self._raw_dim and len(result.vector) != self._raw_dim:
                dims = len(result.vector)
                raise IncompatibleEncoder(f"the encoder's vectors have {dims} dims, the table's {self._raw_dim}")
        seconds = time.perf_counter() - start
        hits = sum(r.cached for r in results)
        with self._changed:
            self._table.update((text, result.vector) for text, result in zip(texts, results, strict=True))
            self._raw_dim = len(results[0].vector)
            self.encoder = encoder
            self._traffic["requests"] += 1
            self._traffic["instructions"] += len(texts)
            self._traffic["encoder_cache_hits"] += hits
            self._traffic["computed"] += len(texts) - hits
            self._traffic["slowest_s"] = max(self._traffic["slowest_s"], seconds)
        log.info(
            "fetched %d vectors (dim %d, %d from the encoder's cache) in %.1fs%s",
            *(len(texts), self.dim, hits, seconds, " in the background" if background else ""),
        )
