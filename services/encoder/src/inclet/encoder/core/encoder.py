"""The encoding pipeline (core/pipeline.py) behind a cache, with request coalescing and one model thread.

Model work runs on one dedicated thread (the model is not re-entrant and the cores are few); the event loop only
waits on it, so health checks and cache hits stay fast while a cold encode runs. A request's misses become a *job*
on that thread: admitted against a bound on queued samples, joined by identical concurrent requests, claimed in
Redis so that replicas compute each instruction once, and dropped when nobody waits for it any more.
"""

import asyncio
import functools
import queue
import threading
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

from inclet.encoder.core.admission import Admission, DeadlineExceeded
from inclet.encoder.core.cache import MemoryCache, TieredCache
from inclet.encoder.core.methods import METHODS
from inclet.encoder.core.pipeline import Encoded, EncodeOptions, EncodingPipeline, ModelInfo, Timings


class ModelThread(Executor):
    """The one thread that runs torch in a service. One thread, because each thread that calls torch gets its own
    OpenMP pool, and two pools spinning on the same cores slow each other down. A daemon, unlike ThreadPoolExecutor's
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
    """`EncodingPipeline` results, cached (in process, then Redis) and computed once per key across concurrent
    requests and replicas."""

    def __init__(
        self,
        pipeline: EncodingPipeline,
        cache: TieredCache | None = None,
        *,
        model_thread: "ModelThread | None" = None,
        admission: Admission | None = None,
        claim_ttl_s: float = 30.0,
    ) -> None:
        self.pipeline = pipeline
        self.cache = cache or TieredCache(MemoryCache())
        self.metrics = pipeline.metrics
        self.admission = admission or Admission(max_queued=1_000_000)
        self.claim_ttl_s = claim_ttl_s
        self.replica = uuid.uuid4().hex  # the owner named in this process's claims
        self._model_thread = model_thread or ModelThread()
        self._inflight: dict[str, _Job] = {}
        # A key is a pure function of (text, options) and costs two JSON dumps and hashes: memoised for hits.
        self.key = functools.lru_cache(maxsize=65_536)(pipeline.key)

    @property
    def info(self) -> ModelInfo:
        return self.pipeline.info

    def generator_status(self) -> str | None:
        """None when new demonstrations can be imagined now, else why not."""
        return self.pipeline.generator.status()

    def warm_up(self) -> None:
        self.pipeline.warm_up()

    def close(self) -> None:
        self._model_thread.shutdown()
        self.cache.close()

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
                    f"{self.pipeline.generation.samples_per_demo * options.n} samples, e.g. {bad[0]!r}"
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
        return options.n * self.pipeline.generation.samples_per_demo if spec is not None and spec.imagination else 1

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
        return {t: self.pipeline.demos_key(t, options.n, options.seed, spec.imagination) for t in texts}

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
            job.model_work = self._model_thread.submit(self.pipeline.run, texts, options, timings, known)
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
