"""InCLET encoding: imagine demonstrations, extract arrow states, fuse, project; cached and de-duplicated.

Model work runs on one dedicated thread (the model is not re-entrant and the cores are few); the event loop only
waits on it, so health checks and cache hits stay fast while a cold encode runs. A request's misses become a *job*
on that thread: admitted against a bound on queued samples, joined by identical concurrent requests, claimed in
Redis so that replicas compute each instruction once, and dropped when nobody waits for it any more.
"""

import asyncio
import dataclasses
import functools
import hashlib
import json
import math
import queue
import threading
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np

from inclet.encoder.backends.base import Generation, Generator, LanguageModel, Sampling, TextEmbedder
from inclet.encoder.core import prompts
from inclet.encoder.core.admission import Admission, DeadlineExceeded
from inclet.encoder.core.cache import MemoryCache, TieredCache, cache_key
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
    max_state_tokens: int = prompts.MAX_STATE_TOKENS  # each state is one line of at most this many tokens
    # Sampling fields set for every method (e.g. ("temperature", 0.5)); unset fields keep each method's own.
    sampling_overrides: tuple[tuple[str, float], ...] = ()
    samples_per_demo: int = 3  # bound: at most samples_per_demo * n samples are drawn per instruction
    # Extra samples drawn up front per missing demo. A text's demos are the first n samples that count in the
    # order they finish (fewest decoded tokens, then sample index), so extra samples let the n shortest win
    # instead of waiting for the longest of n: part of the demos' definition (and of their cache key).
    oversample: float = 0.6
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

    def without_vector(self) -> "Encoded":
        """Its demos and counts alone: what methods that imagine alike share."""
        return dataclasses.replace(self, vector=np.zeros(0, dtype=np.float32))

    def imagined(self) -> "Imagined":
        return self.demos, (self.demos_parsed, self.demos_resampled, self.demos_fallback)


@dataclass(frozen=True)
class ModelInfo:
    name: str  # the extractor: the model whose hidden states the vectors are
    revision: str
    backend: str
    hidden_size: int
    generator: str  # the model that imagines the demonstrations
    generator_revision: str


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

    def __init__(self, before_each: Callable[[], None] | None = None) -> None:
        self._before_each = before_each  # e.g. fit the thread count to the cores free now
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
                    if self._before_each is not None:
                        self._before_each()
                    future.set_result(fn(*args, **kwargs))
                except BaseException as exc:
                    future.set_exception(exc)


class UnparsableDemos(ValueError):
    """`require_parsed` was asked and some demonstration never parsed within the sampling bound."""


class ClientGone(Exception):
    """The caller disconnected before its vectors were ready."""


@dataclass(eq=False)
class _Job:
    """Model work for the misses of one request, which later identical requests join."""

    keys: list[str]
    cost: int
    task: asyncio.Task = field(init=False)
    model_work: Future | None = None  # set once submitted to the model thread
    waiters: int = 0


class InstructionEncoder:
    def __init__(
        self,
        extractor: LanguageModel,
        cache: TieredCache | None = None,
        *,
        generator: Generator | None = None,
        embedder_factory: Callable[[], TextEmbedder],
        generation: GenerationConfig | None = None,
        metrics: EncoderMetrics | None = None,
        model_thread: "ModelThread | None" = None,
        admission: Admission | None = None,
        claim_ttl_s: float = 30.0,
    ) -> None:
        self.extractor = extractor  # one forward pass: the hidden states that become the vector
        self.generator = generator or extractor  # samples the imagined demonstrations (by default the same model)
        self.cache = cache or TieredCache(MemoryCache())
        self.generation = generation or GenerationConfig()
        self.metrics = metrics or EncoderMetrics()
        self.admission = admission or Admission(max_queued=1_000_000)
        self.claim_ttl_s = claim_ttl_s
        self.replica = uuid.uuid4().hex  # the owner named in this process's claims
        self._embedder_factory = embedder_factory
        self._embedder: TextEmbedder | None = None
        self._model_thread = model_thread or ModelThread()
        self._inflight: dict[str, _Job] = {}
        # A key is a pure function of (text, options) and costs two JSON dumps and hashes: memoised for hits.
        self.key = functools.lru_cache(maxsize=65_536)(self._key)

    def warm_up(self) -> None:
        """Run both stages once (nothing cached): the prompt head's KV cache and the kernels' first-call set-up
        are then paid at start-up rather than by the first request."""
        text = "Turn on the lights"
        self._sample([text], [0], PAPER, max_new_tokens=2)
        extraction = prompts.extraction_text(text, [prompts.DemoText("dark", "bright", True)])
        self.extractor.hidden_states_at(extraction.text, extraction.arrow_ends)

    @functools.cached_property
    def info(self) -> ModelInfo:
        """What the routes may tell about the models (fixed for the encoder's life)."""
        e, g = self.extractor, self.generator
        return ModelInfo(e.name, e.revision, e.backend, e.hidden_size, g.name, g.revision)

    def close(self) -> None:
        self._model_thread.shutdown()
        self.cache.close()

    def sampling(self, imagination: Imagination) -> Sampling:
        """A method's sampling with the service's overrides applied."""
        return dataclasses.replace(SAMPLING_PRESETS[imagination.sampling], **dict(self.generation.sampling_overrides))

    def _key(self, text: str, options: EncodeOptions) -> str:
        """The cache key of one instruction's result (`key` is its memoised form)."""
        if options.method == "sentence":
            return cache_key(text=text, method="sentence", embedder="all-MiniLM-L6-v2")
        spec = METHODS[options.method]
        return cache_key(
            text=text,
            method=options.method,
            spec=dataclasses.asdict(spec),
            model=[self.extractor.name, self.extractor.revision],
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
            model=[self.generator.name, self.generator.revision, self.generator.sampler_id],
            prompt=[prompts.PROMPT_VERSION, imagination.prompt, imagination.on_topic],
            sampling=self.sampling(imagination).id,
            n=n,
            seed=seed,
            generation=[g.max_new_tokens, g.max_state_tokens, g.samples_per_demo, g.oversample, g.share_batches],
        )

    async def encode(
        self,
        texts: Sequence[str],
        options: EncodeOptions,
        *,
        require_parsed: bool = False,
        deadline_s: float | None = None,
        disconnected: Callable[[], Awaitable[bool]] | None = None,
    ) -> tuple[list[tuple[Encoded, bool]], Timings]:
        """(result, came_from_cache) per text, in order, and the time spent per stage.

        Misses cost admission (`Overloaded` past the bound), wait at most `deadline_s` (`DeadlineExceeded`) and
        stop waiting when `disconnected()` says the caller left (`ClientGone`); work nobody waits for any more is
        dropped if it has not started.
        """
        timings = Timings()
        keys = [self.key(t, options) for t in texts]
        unique = list(dict.fromkeys(keys))

        start = time.perf_counter()
        found = await self._lookup(unique)
        timings.cache_s += time.perf_counter() - start
        misses = [k for k in unique if k not in found]
        self.metrics.cache_hits.inc(len(found))
        self.metrics.cache_misses.inc(len(misses))
        computed: dict[str, Encoded] = {}
        if misses:
            text_of = dict(zip(keys, texts, strict=True))
            computed = await self._computed(misses, text_of, options, timings, deadline_s, disconnected)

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

    # --- the cache, the queue and the other replicas (event loop) -------------------------------------------

    async def _lookup(self, keys: list[str]) -> dict[str, Encoded]:
        """Cached values of `keys`: the L1, then the L2 (if any) for the rest, both on the loop."""
        found = {k: v for k, v in zip(keys, self.cache.local(keys), strict=True) if v is not None}
        self.metrics.l1_hits.inc(len(found))
        rest = [k for k in keys if k not in found]
        if rest:
            blobs = await self.cache.remote(rest)  # all None at once without Redis or while its breaker is open
            fetched = {k: Encoded.from_bytes(b) for k, b in zip(rest, blobs, strict=True) if b is not None}
            self.cache.keep(fetched)
            found.update(fetched)
        return found

    async def _store(self, values: dict[str, Encoded]) -> None:
        blobs = {k: e.to_bytes() for k, e in values.items()} if self.cache.l2 is not None else {}
        if blobs:
            await asyncio.to_thread(self.cache.set_many, values, blobs)
        else:
            self.cache.set_many(values, {})

    def cost(self, options: EncodeOptions) -> int:
        """Admission cost of one missing instruction: the most samples it may draw (1 without demos)."""
        spec = METHODS.get(options.method)
        return options.n * self.generation.samples_per_demo if spec is not None and spec.imagination else 1

    async def _computed(
        self,
        misses: list[str],
        text_of: dict[str, str],
        options: EncodeOptions,
        timings: Timings,
        deadline_s: float | None,
        disconnected: Callable[[], Awaitable[bool]] | None,
    ) -> dict[str, Encoded]:
        """Misses computed: identical ones already queued or running (another request's) are joined, the rest
        become one new job, admitted first."""
        jobs = list(dict.fromkeys(self._inflight[k] for k in misses if k in self._inflight))
        new = [k for k in misses if k not in self._inflight]
        # A job may have finished while this request looked in Redis: its results are in the L1 by now.
        done = {k: v for k, v in zip(new, self.cache.local(new), strict=True) if v is not None}
        new = [k for k in new if k not in done]
        if new:
            cost = len(new) * self.cost(options)
            self.admission.admit(cost)
            job = _Job(new, cost)
            job.task = asyncio.create_task(self._run(job, {k: text_of[k] for k in new}, options, timings))
            job.task.add_done_callback(lambda task, job=job: self._finished(job))
            self._inflight.update(dict.fromkeys(new, job))
            jobs.append(job)
        for job in jobs:
            job.waiters += 1
        try:
            results = await _wait_all([job.task for job in jobs], deadline_s, disconnected)
        finally:
            for job in jobs:
                job.waiters -= 1
                if not job.waiters:
                    self._abandon(job)
        merged = {**done, **{k: e for result in results for k, e in result.items()}}
        return {k: merged[k] for k in misses}

    def _abandon(self, job: "_Job") -> None:
        """Nobody waits for `job` any more: drop it unless its model work is already running (then it finishes
        and its results are cached, which is worth more than the cores it would free)."""
        if job.task.done() or (job.model_work is not None and not job.model_work.cancel()):
            return
        self._forget(job)  # now, so that no request joins a job being cancelled
        job.task.cancel()

    def _forget(self, job: "_Job") -> None:
        """Identical misses no longer join `job`."""
        for k in job.keys:
            if self._inflight.get(k) is job:
                del self._inflight[k]

    async def _run(
        self, job: "_Job", todo: dict[str, str], options: EncodeOptions, timings: Timings
    ) -> dict[str, Encoded]:
        """A job's results: claimed in Redis and computed here, or computed by the replica holding the claim."""
        results: dict[str, Encoded] = {}
        remote = self.cache.l2
        while todo:
            if remote is None:
                mine = list(todo)
            else:
                granted = await asyncio.to_thread(remote.claim, list(todo), self.replica, self.claim_ttl_s)
                mine = [k for k, ok in zip(todo, granted, strict=True) if ok]
            if mine:
                results.update(await self._compute_here(job, {k: todo.pop(k) for k in mine}, options, timings))
            if todo:
                results.update(await self._wait_for_others(todo))
        return results

    def _finished(self, job: "_Job") -> None:
        """A job's end, however it ended (a task cancelled before it started runs no `finally`)."""
        self._forget(job)
        self.admission.done(job.cost)
        if not job.task.cancelled():
            job.task.exception()  # seen: its waiters may all have left before it failed

    def _demos_keys(self, texts: list[str], options: EncodeOptions) -> dict[str, str]:
        spec = METHODS.get(options.method)
        if spec is None or spec.imagination is None:
            return {}
        return {t: self.demos_key(t, options.n, options.seed, spec.imagination) for t in texts}

    async def _compute_here(
        self, job: "_Job", todo: dict[str, str], options: EncodeOptions, timings: Timings
    ) -> dict[str, Encoded]:
        """Compute `todo` (key -> text) on the model thread, store it, release the claims."""
        keys, texts = list(todo), list(todo.values())
        remote = self.cache.l2
        heartbeat = asyncio.create_task(self._keep_claims(keys)) if remote is not None else None
        try:
            demos_keys = self._demos_keys(texts, options)
            known = {}
            if demos_keys:  # methods with demos: those already imagined (by another method) are reused
                start = time.perf_counter()
                cached = await self._lookup(list(demos_keys.values()))
                timings.cache_s += time.perf_counter() - start
                known = {t: cached[d].imagined() for t, d in demos_keys.items() if d in cached}
            start = time.perf_counter()
            job.model_work = self._model_thread.submit(self._compute, texts, options, timings, known)
            results = await asyncio.wrap_future(job.model_work)
            self.admission.observe(len(texts) * self.cost(options), time.perf_counter() - start)
            computed = dict(zip(keys, results, strict=True))
            stored: dict[str, Encoded] = dict(computed)
            for text, e in zip(texts, results, strict=True):
                if text in demos_keys and text not in known:
                    stored[demos_keys[text]] = e.without_vector()
            start = time.perf_counter()
            await self._store(stored)
            timings.cache_s += time.perf_counter() - start
            self.metrics.computed.inc(len(keys))
            return computed
        finally:
            if heartbeat is not None:
                heartbeat.cancel()
                await asyncio.to_thread(remote.release_claims, keys, self.replica)

    async def _keep_claims(self, keys: list[str]) -> None:
        """Refresh this replica's claims while it computes, so that only a dead replica's claims expire."""
        assert self.cache.l2 is not None
        while True:
            await asyncio.sleep(self.claim_ttl_s / 3)
            await asyncio.to_thread(self.cache.l2.refresh_claims, keys, self.replica, self.claim_ttl_s)

    async def _wait_for_others(self, todo: dict[str, str]) -> dict[str, Encoded]:
        """Results other replicas compute for `todo`, popped from it as they arrive. Returns early, leaving the
        rest in `todo`, when a claim vanished without a result (its replica died) or Redis went away: the caller
        then claims (or computes) them itself."""
        remote = self.cache.l2
        assert remote is not None
        got: dict[str, Encoded] = {}

        async def collect() -> None:  # what has been stored, moved from `todo` to `got`
            for key, value in (await self._lookup(list(todo))).items():
                got[key] = value
                del todo[key]

        delay = 0.01
        while todo and remote.available:
            await asyncio.sleep(delay)
            delay = min(2 * delay, 0.25)
            await collect()
            if not todo:
                break
            held = await asyncio.to_thread(remote.claimed, list(todo))
            if not all(held):
                await collect()  # the owner stores before it releases: a claim gone means stored, or the owner died
                break
        self.metrics.claim_waits.inc(len(got))
        return got

    # --- model work (runs on the model thread) ----------------------------------------------------------------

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
        layer = layer_index(spec, self.extractor.num_layers)
        if spec.imagination is None:  # llm, llm-rp: the instruction alone, its last token's state
            start = time.perf_counter()
            theta = np.stack([self.extractor.hidden_states_at(t, [len(t)], layer)[0] for t in texts])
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
            per_demo = self.extractor.hidden_states_at(extraction.text, extraction.arrow_ends, layer)
        else:  # the mean state over each terminal state's tokens
            ends = self.extractor.token_ends(extraction.text)
            spans = [[e for e in ends if start < e <= stop] for start, stop in extraction.terminal_spans]
            spans = [span or [start] for span, (start, _) in zip(spans, extraction.terminal_spans, strict=True)]
            flat = sorted({e for span in spans for e in span})
            states = dict(zip(flat, self.extractor.hidden_states_at(extraction.text, flat, layer), strict=True))
            per_demo = np.stack([np.mean([states[e] for e in span], axis=0) for span in spans])
        return per_demo[-1] if spec.fusion == "last" else per_demo.mean(axis=0)

    def imagine(self, texts: list[str], n: int, seed: int, imagination: Imagination = PAPER) -> list["Imagined"]:
        """Per text: its n demos (the first n samples that count, in the order they finish) and (parsed, resampled,
        fallback) counts. Sample j of a text is seeded from (seed, text, j) alone. Runs on the model thread."""
        config = self.generation
        limit = config.samples_per_demo * n
        samples: list[list[tuple[int, str]]] = [[] for _ in texts]  # (sample index, completion), finished ones

        def counts(i: int, completion: str) -> bool:
            return _accept(completion, texts[i], imagination) is not None

        parsed: list[list[tuple[int, prompts.DemoText]]] = [[] for _ in texts]
        drawn = [0] * len(texts)
        while True:
            rows: list[tuple[int, int]] = []  # (text index, sample index)
            for i in range(len(texts)):
                missing = n - len(parsed[i])
                if missing > 0 and drawn[i] < limit:
                    count = min(missing + math.ceil(missing * config.oversample), limit - drawn[i])
                    rows += [(i, j) for j in range(drawn[i], drawn[i] + count)]
                    drawn[i] += count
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
            # In the order samples finish: a text's demos are the first n that count.
            finishing = sorted(zip(rows, generations, strict=True), key=lambda r: (r[0][0], r[1].n_tokens, r[0][1]))
            for (i, j), generation in finishing:
                if not generation.complete:  # settled: after this text's n-th counted sample finished
                    continue
                if len(parsed[i]) == n:  # finished after the n-th counted one (a backend that does not abandon)
                    continue
                samples[i].append((j, generation.text))
                demo = _accept(generation.text, texts[i], imagination)
                if demo is not None:
                    parsed[i].append((j, demo))

        results = []
        for i in range(len(texts)):
            chosen = parsed[i]
            if len(chosen) == n:
                considered = len(samples[i])  # the samples that finished, up to the n-th that counted
            else:
                considered = limit
                used = {j for j, _ in chosen}
                spare = [(j, prompts.fallback_demo(s)) for j, s in sorted(samples[i]) if j not in used]
                chosen = chosen + spare[: n - len(chosen)]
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
        return self.generator.generate(
            [prompts.generation_prompt(t, style) for t in texts],
            seeds,
            max_new_tokens=max_new_tokens,
            sampling=self.sampling(imagination),
            guide=prompts.DemoGuide(self.generation.max_state_tokens),
            response_prefix=[prompts.response_prefix(t, style) for t in texts],
            prompt_head=prompts.generation_head(style),
            abandon=abandon,
        )

    def _sentence_embedder(self) -> TextEmbedder:
        if self._embedder is None:
            self._embedder = self._embedder_factory()
        return self._embedder


Imagined = tuple[list[prompts.DemoText], tuple[int, int, int]]  # demos, (parsed, resampled, fallback)


async def _wait_all(
    tasks: list[asyncio.Task], deadline_s: float | None, disconnected: Callable[[], Awaitable[bool]] | None
) -> list:
    """The tasks' results, without cancelling them when this wait ends early (others may share them)."""
    together = asyncio.gather(*(asyncio.shield(t) for t in tasks))
    watch = asyncio.create_task(_until_disconnected(disconnected)) if disconnected else None
    try:
        waits = [f for f in (together, watch) if f is not None]
        done, _ = await asyncio.wait(waits, timeout=deadline_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if watch is not None:
            watch.cancel()
    if together in done:
        return together.result()
    together.cancel()
    together.add_done_callback(lambda f: f.cancelled() or f.exception())
    if watch is not None and watch in done:
        raise ClientGone
    raise DeadlineExceeded(f"the vectors were not ready within the request deadline of {deadline_s:g} s")


async def _until_disconnected(disconnected: Callable[[], Awaitable[bool]]) -> None:
    while not await disconnected():
        await asyncio.sleep(0.2)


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
    """Running rows no longer needed: a text's demos are the first n samples that count (`counts(text index,
    completion)`) in the order they finish, so once n have, the text's running rows cannot change them."""
    settled = set()
    for i in dict.fromkeys(i for i, _ in rows):
        positions = [k for k, (text, _) in enumerate(rows) if text == i]
        have = len(parsed[i]) + sum(counts(i, finished[k]) for k in positions if finished[k] is not None)
        if have >= n:
            settled.update(k for k in positions if finished[k] is None)
    return settled


def _sample_seed(seed: int, text: str, index: int) -> int:
    digest = hashlib.sha256(f"{seed}\x00{text}\x00{index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 1
