"""InCLET encoding: imagine demonstrations, extract arrow states, fuse, project; cached and de-duplicated.

Model work runs on one dedicated thread (the model is not re-entrant and the cores are few); the event loop only
waits on it, so health checks and cache hits stay fast while a cold encode runs.
"""

import asyncio
import dataclasses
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

from inclet.encoder.backends.base import Generation, LanguageModel, Sampling, TextEmbedder
from inclet.encoder.core import prompts
from inclet.encoder.core.cache import Cache, cache_key
from inclet.encoder.core.methods import METHODS, PAPER, SAMPLING_PRESETS, Imagination, MethodSpec, layer_index
from inclet.encoder.core.metrics import EncoderMetrics
from inclet.encoder.core.projection import project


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
    # Sampling fields set for every method (e.g. ("temperature", 0.5)); unset fields keep each method's own.
    sampling_overrides: tuple[tuple[str, float], ...] = ()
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
        self._sample([text], [0], PAPER, max_new_tokens=2)
        extraction = prompts.extraction_text(text, [prompts.DemoText("dark", "bright", True)])
        self.lm.hidden_states_at(extraction.text, extraction.arrow_ends)

    def close(self) -> None:
        self._model_thread.shutdown()

    def sampling(self, imagination: Imagination) -> Sampling:
        """A method's sampling with the service's overrides applied."""
        return dataclasses.replace(SAMPLING_PRESETS[imagination.sampling], **dict(self.generation.sampling_overrides))

    def key(self, text: str, options: EncodeOptions) -> str:
        if options.method == "sentence":
            return cache_key(text=text, method="sentence", embedder="all-MiniLM-L6-v2")
        spec = METHODS[options.method]
        return cache_key(
            text=text,
            method=options.method,
            spec=dataclasses.asdict(spec),
            model=[self.lm.name, self.lm.revision],
            demos=self.demos_key(text, options.n, options.seed, spec.imagination) if spec.imagination else None,
            k=options.k if spec.projection else None,
            projection_seed=options.projection_seed if spec.projection else None,
        )

    def demos_key(self, text: str, n: int, seed: int, imagination: Imagination) -> str:
        """Key of a text's imagined demos: methods that imagine alike share them."""
        g = self.generation
        return cache_key(
            kind="demos",
            text=text,
            model=[self.lm.name, self.lm.revision, self.lm.sampler_id],
            prompt=[prompts.PROMPT_VERSION, imagination.prompt, imagination.on_topic],
            sampling=self.sampling(imagination).id,
            n=n,
            seed=seed,
            generation=[g.max_new_tokens, g.samples_per_demo, g.share_batches],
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
                todo = [text_of[k] for k in mine]
                demos_keys = self._demos_keys(todo, options)
                known = {}
                if demos_keys:  # methods with demos: those already imagined (by another method) are reused
                    start = time.perf_counter()
                    blobs = await asyncio.to_thread(self.cache.get_many, list(demos_keys.values()))
                    timings.cache_s += time.perf_counter() - start
                    known = {t: _demos_from_bytes(b) for t, b in zip(demos_keys, blobs, strict=True) if b is not None}
                results = await loop.run_in_executor(self._model_thread, self._compute, todo, options, timings, known)
                computed = dict(zip(mine, results, strict=True))
                stored = {k: e.to_bytes() for k, e in computed.items()}
                for text, e in zip(todo, results, strict=True):
                    if text in demos_keys and text not in known:
                        stored[demos_keys[text]] = _demos_to_bytes(e)
                start = time.perf_counter()
                await asyncio.to_thread(self.cache.set_many, stored)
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

    def _demos_keys(self, texts: list[str], options: EncodeOptions) -> dict[str, str]:
        spec = METHODS.get(options.method)
        if spec is None or spec.imagination is None:
            return {}
        return {t: self.demos_key(t, options.n, options.seed, spec.imagination) for t in texts}

    def _compute(
        self, texts: list[str], options: EncodeOptions, timings: Timings, known: dict[str, "Imagined"]
    ) -> list[Encoded]:
        """Vectors of `texts`; `known` holds demos already imagined (cached) for some of them."""
        if options.method == "sentence":
            start = time.perf_counter()
            vectors = self._sentence_embedder().embed(texts)
            timings.extract_s += time.perf_counter() - start
            return [Encoded(v) for v in vectors]

        spec = METHODS[options.method]
        layer = layer_index(spec, self.lm.num_layers)
        if spec.imagination is None:  # llm, llm-rp: the instruction alone, its last token's state
            start = time.perf_counter()
            theta = np.stack([self.lm.hidden_states_at(t, [len(t)], layer)[0] for t in texts])
            timings.extract_s += time.perf_counter() - start
            imagined = [([], (0, 0, 0))] * len(texts)
        else:
            start = time.perf_counter()
            new = [t for t in texts if t not in known]
            imagined_now = self.imagine(new, options.n, options.seed, spec.imagination)
            known = {**known, **dict(zip(new, imagined_now, strict=True))}
            imagined = [known[t] for t in texts]
            timings.generate_s += time.perf_counter() - start
            start = time.perf_counter()
            theta = np.stack([self._read(t, demos, spec, layer) for t, (demos, _) in zip(texts, imagined, strict=True)])
            timings.extract_s += time.perf_counter() - start
        start = time.perf_counter()
        if spec.projection is not None:
            theta = project(theta, options.k, options.projection_seed, spec.projection)
        timings.project_s += time.perf_counter() - start
        return [Encoded(v.astype(np.float32), demos, *stats) for v, (demos, stats) in zip(theta, imagined, strict=True)]

    def _read(self, text: str, demos: list[prompts.DemoText], spec: MethodSpec, layer: int) -> np.ndarray:
        """theta of one instruction: its demos' states (one per demo) fused."""
        extraction = prompts.extraction_text(text, demos)
        if spec.read == "arrow":
            per_demo = self.lm.hidden_states_at(extraction.text, extraction.arrow_ends, layer)
        else:  # the mean state over each terminal state's tokens
            ends = self.lm.token_ends(extraction.text)
            spans = [[e for e in ends if start < e <= stop] for start, stop in extraction.terminal_spans]
            spans = [span or [start] for span, (start, _) in zip(spans, extraction.terminal_spans, strict=True)]
            flat = sorted({e for span in spans for e in span})
            states = dict(zip(flat, self.lm.hidden_states_at(extraction.text, flat, layer), strict=True))
            per_demo = np.stack([np.mean([states[e] for e in span], axis=0) for span in spans])
        return per_demo[-1] if spec.fusion == "last" else per_demo.mean(axis=0)

    def imagine(self, texts: list[str], n: int, seed: int, imagination: Imagination = PAPER) -> list["Imagined"]:
        """Per text: its n demos (the first n samples that count, in sample order) and (parsed, resampled,
        fallback) counts. Sample j of a text is seeded from (seed, text, j) alone. Runs on the model thread."""
        config = self.generation
        limit = config.samples_per_demo * n
        samples: list[list[str]] = [[] for _ in texts]

        def counts(i: int, completion: str) -> bool:
            return _accept(completion, texts[i], imagination) is not None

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
                    imagination,
                    max_new_tokens=config.max_new_tokens,
                    abandon=lambda finished, group=group: _settled_rows(group, finished, parsed, n, counts),
                )
            rows = [r for group in groups for r in group]
            self.metrics.demo_samples.inc(len(rows))
            self.metrics.generated_tokens.inc(sum(g.n_tokens for g in generations))
            for (i, j), generation in zip(rows, generations, strict=True):
                if not generation.complete:  # settled: after this text's n-th parsed sample
                    continue
                samples[i].append(generation.text)
                demo = _accept(generation.text, texts[i], imagination)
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
        self,
        texts: list[str],
        seeds: list[int],
        imagination: Imagination,
        *,
        max_new_tokens: int,
        abandon: Callable | None = None,
    ) -> list[Generation]:
        """One demonstration sample per (instruction, seed), kept to the format by the guide."""
        style = imagination.prompt
        return self.lm.generate(
            [prompts.generation_prompt(t, style) for t in texts],
            seeds,
            max_new_tokens=max_new_tokens,
            sampling=self.sampling(imagination),
            guide=prompts.guide_demo,
            response_prefix=[prompts.response_prefix(t, style) for t in texts],
            prompt_head=prompts.generation_head(style),
            abandon=abandon,
        )

    def _sentence_embedder(self) -> TextEmbedder:
        if self._embedder is None:
            self._embedder = self._embedder_factory()
        return self._embedder


Imagined = tuple[list[prompts.DemoText], tuple[int, int, int]]  # demos, (parsed, resampled, fallback)


def _demos_to_bytes(encoded: Encoded) -> bytes:
    """A result's demos and counts, stored as a result without its vector."""
    return dataclasses.replace(encoded, vector=np.zeros(0, dtype=np.float32)).to_bytes()


def _demos_from_bytes(blob: bytes) -> Imagined:
    e = Encoded.from_bytes(blob)
    return e.demos, (e.demos_parsed, e.demos_resampled, e.demos_fallback)


def _accept(completion: str, instruction: str, imagination: Imagination) -> prompts.DemoText | None:
    """The demo a sample gives, or None when it does not count (unparsable, or off-topic when asked)."""
    demo = prompts.parse_demo(completion)
    if demo is not None and imagination.on_topic and not prompts.mentions_task(demo, instruction):
        return None
    return demo


def _settled_rows(
    rows: list[tuple[int, int]],
    finished: list[str | None],
    parsed: list[list],
    n: int,
    counts: Callable[[int, str], bool] = lambda i, completion: prompts.parse_demo(completion) is not None,
) -> set[int]:
    """Running rows no longer needed: a text's demos are its first n samples that count (`counts(text index,
    completion)`), so once every sample up to its n-th counted one has finished, later ones cannot change it."""
    settled = set()
    for i in dict.fromkeys(i for i, _ in rows):
        positions = [k for k, (text, _) in enumerate(rows) if text == i]  # in sample order
        have = len(parsed[i])
        for place, k in enumerate(positions):
            if finished[k] is None:
                break
            have += counts(i, finished[k])
            if have >= n:
                settled.update(p for p in positions[place + 1 :] if finished[p] is None)
                break
    return settled


def _sample_seed(seed: int, text: str, index: int) -> int:
    digest = hashlib.sha256(f"{seed}\x00{text}\x00{index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 1
