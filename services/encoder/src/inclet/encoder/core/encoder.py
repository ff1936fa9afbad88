"""InCLET encoding: imagine demonstrations, extract arrow states, fuse, project; cached and de-duplicated.

Model work runs on one dedicated thread (the model is not re-entrant and the cores are few); the event loop only
waits on it, so health checks and cache hits stay fast while a cold encode runs.
"""

import asyncio
import hashlib
import json
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np

from inclet.encoder.backends.base import Generation, LanguageModel, TextEmbedder
from inclet.encoder.core import prompts
from inclet.encoder.core.cache import Cache, cache_key
from inclet.encoder.core.metrics import EncoderMetrics
from inclet.encoder.core.projection import project
from inclet.shared.schemas import DEMO_METHODS, PROJECTED_METHODS


@dataclass(frozen=True)
class EncodeOptions:
    method: str
    n: int
    k: int
    seed: int
    projection_seed: int


@dataclass(frozen=True)
class GenerationConfig:
    """Everything about sampling that changes the demonstrations (so it is part of the cache key)."""

    max_new_tokens: int = 64
    temperature: float = 1.0
    samples_per_demo: int = 3  # bound: at most samples_per_demo * n samples are drawn per instruction
    # Extra samples drawn up front per missing demo, since many fail to parse. Speed only: demos are the first
    # n that parse in sample order, whatever the batch shape, so this never changes a vector.
    oversample: float = 0.2
    # Decode the samples of different instructions in one batch. Faster for big requests, but CPU kernels round
    # differently with the batch shape, so a vector could then depend on its batch-mates; off by default.
    share_batches: bool = False


@dataclass
class Encoded:
    vector: np.ndarray
    demos: list[prompts.DemoText] = field(default_factory=list)
    demos_parsed: int = 0
    demos_resampled: int = 0
    demos_fallback: int = 0

    def to_bytes(self) -> bytes:
        return json.dumps(
            {
                "vector": self.vector.tolist(),
                "demos": [[d.initial, d.terminal, d.parsed] for d in self.demos],
                "stats": [self.demos_parsed, self.demos_resampled, self.demos_fallback],
            }
        ).encode()

    @classmethod
    def from_bytes(cls, blob: bytes) -> "Encoded":
        data = json.loads(blob)
        return cls(
            np.asarray(data["vector"], dtype=np.float32),
            [prompts.DemoText(*d) for d in data["demos"]],
            *data["stats"],
        )


@dataclass
class Timings:
    cache_s: float = 0.0
    generate_s: float = 0.0
    extract_s: float = 0.0
    project_s: float = 0.0


class ModelThread(Executor):
    """The one thread that runs torch in a service. One thread, because each thread that calls torch gets its own
    OpenMP pool, and two pools spinning on 2 cores halve the speed of both. A daemon, unlike ThreadPoolExecutor's
    workers, so a service told to stop in the middle of a long batch stops."""

    def __init__(self) -> None:
        self._work: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._run, name="model", daemon=True).start()

    def submit(self, fn: Callable, /, *args: object, **kwargs: object) -> Future:
        future: Future = Future()
        self._work.put((future, fn, args, kwargs))
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._work.put(None)

    def _run(self) -> None:
        while (item := self._work.get()) is not None:
            future, fn, args, kwargs = item
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(*args, **kwargs))
                except BaseException as exc:
                    future.set_exception(exc)


class UnparsableDemos(ValueError):
    """`require_parsed` was asked and some demonstration never parsed within the sampling bound."""


class InstructionEncoder:
    def __init__(
        self,
        lm: LanguageModel,
        cache: Cache,
        *,
        embedder_factory: Callable[[], TextEmbedder],
        generation: GenerationConfig | None = None,
        metrics: EncoderMetrics | None = None,
        model_thread: "ModelThread | None" = None,
    ) -> None:
        self.lm = lm
        self.cache = cache
        self.generation = generation or GenerationConfig()
        self.metrics = metrics or EncoderMetrics()
        self._embedder_factory = embedder_factory
        self._embedder: TextEmbedder | None = None
        self._model_thread = model_thread or ModelThread()
        self._inflight: dict[str, asyncio.Future] = {}

    def warm_up(self) -> None:
        """Run both stages once (nothing cached): the prompt head's KV cache and the kernels' first-call set-up
        are then paid at start-up rather than by the first request."""
        text = "Turn on the lights"
        self._sample([text], [0], max_new_tokens=2)
        extraction = prompts.extraction_text(text, [prompts.DemoText("dark", "bright", True)])
        self.lm.hidden_states_at(extraction.text, extraction.arrow_ends)

    def close(self) -> None:
        self._model_thread.shutdown()

    def key(self, text: str, options: EncodeOptions) -> str:
        demo = options.method in DEMO_METHODS
        projected = options.method in PROJECTED_METHODS
        sentence = options.method == "sentence"
        g = self.generation
        return cache_key(
            text=text,
            method=options.method,
            model=None if sentence else [self.lm.name, self.lm.revision],
            embedder="all-MiniLM-L6-v2" if sentence else None,
            prompt=prompts.PROMPT_VERSION if demo else None,
            n=options.n if demo else None,
            seed=options.seed if demo else None,
            generation=[g.max_new_tokens, g.temperature, g.samples_per_demo, g.share_batches, self.lm.sampler_id]
            if demo
            else None,
            k=options.k if projected else None,
            projection_seed=options.projection_seed if projected else None,
        )

    async def encode(
        self, texts: Sequence[str], options: EncodeOptions, *, require_parsed: bool = False
    ) -> tuple[list[tuple[Encoded, bool]], Timings]:
        """(result, came_from_cache) per text, in order, and the time spent per stage."""
        timings = Timings()
        keys = [self.key(t, options) for t in texts]
        unique = list(dict.fromkeys(keys))

        start = time.perf_counter()
        blobs = await asyncio.to_thread(self.cache.get_many, unique)
        timings.cache_s += time.perf_counter() - start
        found = {k: Encoded.from_bytes(b) for k, b in zip(unique, blobs, strict=True) if b is not None}
        misses = [k for k in unique if k not in found]
        self.metrics.cache_hits.inc(len(found))
        self.metrics.cache_misses.inc(len(misses))

        # Identical misses already being computed by a concurrent request are awaited, not recomputed.
        loop = asyncio.get_running_loop()
        waiting = {k: self._inflight[k] for k in misses if k in self._inflight}
        mine = [k for k in misses if k not in waiting]
        for k in mine:
            self._inflight[k] = loop.create_future()
        computed: dict[str, Encoded] = {}
        try:
            if mine:
                text_of = dict(zip(keys, texts, strict=True))
                results = await loop.run_in_executor(
                    self._model_thread, self._compute, [text_of[k] for k in mine], options, timings
                )
                computed = dict(zip(mine, results, strict=True))
                start = time.perf_counter()
                await asyncio.to_thread(self.cache.set_many, {k: e.to_bytes() for k, e in computed.items()})
                timings.cache_s += time.perf_counter() - start
                for k, e in computed.items():
                    self._inflight.pop(k).set_result(e)
        except BaseException as exc:
            for k in mine:
                future = self._inflight.pop(k, None)
                if future is not None and not future.done():
                    future.set_exception(exc)
                    future.exception()  # mark retrieved: the waiters (if any) re-raise it
            raise
        for k, future in waiting.items():
            computed[k] = await asyncio.shield(future)

        out = [(found[k], True) if k in found else (computed[k], False) for k in keys]
        if require_parsed:
            bad = [t for t, (e, _) in zip(texts, out, strict=True) if e.demos_fallback]
            if bad:
                raise UnparsableDemos(
                    f"{len(bad)} instruction(s) got demonstrations that never parsed within "
                    f"{self.generation.samples_per_demo * options.n} samples, e.g. {bad[0]!r}"
                )
        self.metrics.instructions.labels(options.method).inc(len(texts))
        return out, timings

    # --- model work (runs on the model thread) ----------------------------------------------------------------

    def _compute(self, texts: list[str], options: EncodeOptions, timings: Timings) -> list[Encoded]:
        method = options.method
        if method == "sentence":
            start = time.perf_counter()
            vectors = self._sentence_embedder().embed(texts)
            timings.extract_s += time.perf_counter() - start
            return [Encoded(v) for v in vectors]

        if method in DEMO_METHODS:
            start = time.perf_counter()
            imagined = self._imagine(texts, options.n, options.seed)
            timings.generate_s += time.perf_counter() - start
            start = time.perf_counter()
            states = []
            for text, (demos, _) in zip(texts, imagined, strict=True):
                extraction = prompts.extraction_text(text, demos)
                states.append(self.lm.hidden_states_at(extraction.text, extraction.arrow_ends))
            timings.extract_s += time.perf_counter() - start
            start = time.perf_counter()
            theta = np.stack([h[-1] if method == "inclet-last" else h.mean(axis=0) for h in states])
        else:  # llm, llm-rp: the instruction alone, its last token's final-layer state
            start = time.perf_counter()
            theta = np.stack([self.lm.hidden_states_at(t, [len(t)])[0] for t in texts])
            timings.extract_s += time.perf_counter() - start
            imagined = [([], (0, 0, 0))] * len(texts)
            start = time.perf_counter()
        vectors = project(theta, options.k, options.projection_seed) if method in PROJECTED_METHODS else theta
        timings.project_s += time.perf_counter() - start
        return [
            Encoded(v.astype(np.float32), demos, *stats) for v, (demos, stats) in zip(vectors, imagined, strict=True)
        ]

    def _imagine(self, texts: list[str], n: int, seed: int) -> list[tuple[list[prompts.DemoText], tuple]]:
        """Per text: its n demos (the first n samples that parse, in sample order) and (parsed, resampled,
        fallback) counts. Sample j of a text is seeded from (seed, text, j) alone."""
        config = self.generation
        limit = config.samples_per_demo * n
        samples: list[list[str]] = [[] for _ in texts]
        parsed: list[list[tuple[int, prompts.DemoText]]] = [[] for _ in texts]
        while True:
            rows: list[tuple[int, int]] = []  # (text index, sample index)
            for i in range(len(texts)):
                missing = n - len(parsed[i])
                drawn = len(samples[i])
                if missing > 0 and drawn < limit:
                    count = min(missing + math.ceil(missing * config.oversample), limit - drawn)
                    rows += [(i, j) for j in range(drawn, drawn + count)]
            if not rows:
                break
            instructions = dict.fromkeys(i for i, _ in rows)
            groups = [rows] if config.share_batches else [[r for r in rows if r[0] == i] for i in instructions]
            generations = []
            for group in groups:
                generations += self._sample(
                    [texts[i] for i, _ in group],
                    [_sample_seed(seed, texts[i], j) for i, j in group],
                    max_new_tokens=config.max_new_tokens,
                    abandon=lambda finished, group=group: _settled_rows(group, finished, parsed, n),
                )
            rows = [r for group in groups for r in group]
            self.metrics.demo_samples.inc(len(rows))
            self.metrics.generated_tokens.inc(sum(g.n_tokens for g in generations))
            for (i, j), generation in zip(rows, generations, strict=True):
                if not generation.complete:  # settled: after this text's n-th parsed sample
                    continue
                samples[i].append(generation.text)
                demo = prompts.parse_demo(generation.text)
                if demo is not None and len(parsed[i]) < n:
                    parsed[i].append((j, demo))

        results = []
        for i in range(len(texts)):
            chosen = parsed[i]
            if len(chosen) == n:
                considered = chosen[-1][0] + 1  # samples up to the n-th that parsed
            else:
                considered = limit
                used = {j for j, _ in chosen}
                spare = [(j, prompts.fallback_demo(s)) for j, s in enumerate(samples[i]) if j not in used]
                chosen = sorted(chosen + spare[: n - len(chosen)])
            n_parsed = sum(d.parsed for _, d in chosen)
            self.metrics.parse_failures.inc(considered - n_parsed)
            self.metrics.demo_fallbacks.inc(n - n_parsed)
            results.append(([d for _, d in chosen], (n_parsed, considered - n, n - n_parsed)))
        return results

    def _sample(
        self, texts: list[str], seeds: list[int], *, max_new_tokens: int, abandon: Callable | None = None
    ) -> list[Generation]:
        """One demonstration sample per (instruction, seed), kept to the format by the guide."""
        return self.lm.generate(
            [prompts.generation_prompt(t) for t in texts],
            seeds,
            max_new_tokens=max_new_tokens,
            temperature=self.generation.temperature,
            guide=prompts.guide_demo,
            response_prefix=prompts.RESPONSE_PREFIX,
            prompt_head=prompts.GENERATION_HEAD,
            abandon=abandon,
        )

    def _sentence_embedder(self) -> TextEmbedder:
        if self._embedder is None:
            self._embedder = self._embedder_factory()
        return self._embedder


def _settled_rows(rows: list[tuple[int, int]], finished: list[str | None], parsed: list[list], n: int) -> set[int]:
    """Running rows no longer needed: a text's demos are its first n parsed samples, so once every sample up to
    its n-th parsed one has finished, its later samples cannot change the result."""
    settled = set()
    for i in dict.fromkeys(i for i, _ in rows):
        positions = [k for k, (text, _) in enumerate(rows) if text == i]  # in sample order
        have = len(parsed[i])
        for place, k in enumerate(positions):
            if finished[k] is None:
                break
            have += prompts.parse_demo(finished[k]) is not None
            if have >= n:
                settled.update(p for p in positions[place + 1 :] if finished[p] is None)
                break
    return settled


def _sample_seed(seed: int, text: str, index: int) -> int:
    digest = hashlib.sha256(f"{seed}\x00{text}\x00{index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 1
