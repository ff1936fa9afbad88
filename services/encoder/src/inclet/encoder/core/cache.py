"""Result caches: a bounded in-process LRU (L1) in front of an optional Redis (L2) shared by replicas.

Values are pure functions of their keys, so the L1 is never stale and a replica may keep whatever it has seen.
Redis sits behind a circuit breaker: a failed call opens it, and while it is open no request touches Redis (look-ups
go to the L1 alone, stores wait in a bounded write-back buffer). A background probe pings Redis every
`probe_every_s` in normal operation too, so readiness reflects Redis without a request waiting on it; the first
ping that answers closes the breaker and writes the buffer back. A cache never fails a request.

Redis also holds the replicas' *claims* on misses (`SET NX PX`): the replica whose claim succeeds computes, the
others wait for the stored value, and a claim whose owner died expires at its TTL.
"""

import hashlib
import json
import logging
import threading
from collections import OrderedDict

import redis
import redis.asyncio
from redis.asyncio.retry import Retry as AsyncRetry
from redis.backoff import NoBackoff
from redis.retry import Retry

log = logging.getLogger(__name__)

KEY_PREFIX = "inclet:enc:v1:"
CLAIM_PREFIX = "inclet:claim:v1:"

# Refresh or release a claim only while this replica still holds it (its TTL may have passed and another taken it).
_REFRESH = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('pexpire', KEYS[1], ARGV[2]) end return 0"
_RELEASE = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end return 0"


def cache_key(**parts: object) -> str:
    """Stable key over everything that changes a vector; `None` parts are those the method ignores."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return KEY_PREFIX + hashlib.sha256(blob.encode()).hexdigest()


def claim_key(key: str) -> str:
    return CLAIM_PREFIX + key.removeprefix(KEY_PREFIX)


class MemoryCache:
    """Bounded LRU in this process; values of any type."""

    def __init__(self, max_items: int = 100_000) -> None:
        self._items: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        self.max_items = max_items

    def __len__(self) -> int:
        return len(self._items)

    def get_many(self, keys: list[str]) -> list:
        with self._lock:
            found = [self._items.get(k) for k in keys]
            for key, value in zip(keys, found, strict=True):
                if value is not None:
                    self._items.move_to_end(key)
            return found

    def set_many(self, items: dict[str, object]) -> None:
        with self._lock:
            self._items.update(items)
            for key in items:
                self._items.move_to_end(key)
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)

    def pop_all(self) -> dict[str, object]:
        with self._lock:
            items, self._items = dict(self._items), OrderedDict()
            return items


class RedisCache:
    """Redis behind a circuit breaker, with claims for cross-replica single-flight.

    `connect_timeout_s` bounds how long a call can wait on a Redis that does not answer; no call is retried
    (the breaker and the probe do that), so no request waits longer.
    """

    def __init__(
        self,
        url: str,
        *,
        ttl_s: int | None = None,
        connect_timeout_s: float = 0.1,
        timeout_s: float = 0.5,
        probe_every_s: float = 1.0,
        write_back_items: int = 10_000,
    ) -> None:
        timeouts = {"socket_timeout": timeout_s, "socket_connect_timeout": connect_timeout_s}
        self._redis = redis.Redis.from_url(url, retry=Retry(NoBackoff(), 0), **timeouts)
        # Look-ups on the hot path run on the event loop (no thread hop); stores, claims and the probe use threads.
        self._aredis = redis.asyncio.Redis.from_url(url, retry=AsyncRetry(NoBackoff(), 0), **timeouts)
        self._refresh = self._redis.register_script(_REFRESH)
        self._release = self._redis.register_script(_RELEASE)
        self.ttl_s = ttl_s
        self.probe_every_s = probe_every_s
        self._open = False  # the breaker: True while Redis is considered down
        self._reason: str | None = None
        self._write_back = MemoryCache(write_back_items)
        self._stop = threading.Event()
        self._prober = threading.Thread(target=self._probe_loop, name="redis-probe", daemon=True)
        self._prober.start()

    @property
    def available(self) -> bool:
        return not self._open

    def status(self) -> tuple[bool, str | None]:
        """(healthy, reason when not): the breaker's state, no I/O."""
        return (False, self._reason) if self._open else (True, None)

    def close(self) -> None:
        self._stop.set()

    def _failed(self, exc: Exception) -> None:
        if not self._open:
            log.warning("Redis unavailable, serving from the in-process cache: %s", exc)
        self._reason = f"redis unreachable: {exc}"
        self._open = True

    def _probe_loop(self) -> None:
        while not self._stop.wait(self.probe_every_s):
            try:
                self._redis.ping()
                if self._open:
                    written = self._flush_write_back()
                    log.info("Redis reachable again; caching resumed (%d buffered results written back)", written)
                self._open, self._reason = False, None
            except redis.RedisError as exc:
                self._failed(exc)

    def _flush_write_back(self) -> int:
        pending = self._write_back.pop_all()
        try:
            self._store(pending)  # type: ignore[arg-type]
        except redis.RedisError:
            self._write_back.set_many(pending)
            raise
        return len(pending)

    # --- values ---------------------------------------------------------------------------------------------

    async def get_many(self, keys: list[str]) -> list[bytes | None]:
        """Values, or None per key; all None at once while the breaker is open. On the event loop: the async
        client binds to the first loop that uses it (the service's)."""
        if self._open or not keys:
            return [None] * len(keys)
        try:
            return await self._aredis.mget(keys)
        except redis.RedisError as exc:
            self._failed(exc)
            return [None] * len(keys)

    def set_many(self, items: dict[str, bytes]) -> None:
        """Store; while the breaker is open (or the store fails) the items wait for write-back."""
        if not items:
            return
        if not self._open:
            try:
                self._store(items)
                return
            except redis.RedisError as exc:
                self._failed(exc)
        self._write_back.set_many(items)

    def _store(self, items: dict[str, bytes]) -> None:
        with self._redis.pipeline(transaction=False) as pipe:
            for key, value in items.items():
                pipe.set(key, value, ex=self.ttl_s)
            pipe.execute()

    # --- claims ---------------------------------------------------------------------------------------------

    def claim(self, keys: list[str], owner: str, ttl_s: float) -> list[bool]:
        """Per key: True when this replica now holds its claim (and should compute it). With the breaker
        open every claim is granted: the replica computes locally rather than wait on a Redis it cannot reach."""
        if self._open:
            return [True] * len(keys)
        try:
            with self._redis.pipeline(transaction=False) as pipe:
                for key in keys:
                    pipe.set(claim_key(key), owner, nx=True, px=int(ttl_s * 1e3))
                return [bool(ok) for ok in pipe.execute()]
        except redis.RedisError as exc:
            self._failed(exc)
            return [True] * len(keys)

    def claimed(self, keys: list[str]) -> list[bool]:
        """Per key: whether some replica holds its claim (True while Redis cannot say)."""
        if self._open:
            return [True] * len(keys)
        try:
            with self._redis.pipeline(transaction=False) as pipe:
                for key in keys:
                    pipe.exists(claim_key(key))
                return [bool(n) for n in pipe.execute()]
        except redis.RedisError as exc:
            self._failed(exc)
            return [True] * len(keys)

    def refresh_claims(self, keys: list[str], owner: str, ttl_s: float) -> None:
        self._claims_script(self._refresh, keys, [owner, int(ttl_s * 1e3)])

    def release_claims(self, keys: list[str], owner: str) -> None:
        self._claims_script(self._release, keys, [owner])

    def _claims_script(self, script: redis.commands.core.Script, keys: list[str], args: list) -> None:
        if self._open or not keys:
            return
        try:
            with self._redis.pipeline(transaction=False) as pipe:
                for key in keys:
                    script(keys=[claim_key(key)], args=args, client=pipe)
                pipe.execute()
        except redis.RedisError as exc:
            self._failed(exc)


class TieredCache:
    """The L1 (decoded values, this process) in front of the optional L2 (bytes, Redis).

    `local` is the hot path: no I/O, safe to call on the event loop. `remote` awaits Redis on the loop; `set_many`
    may do network I/O (bounded by the breaker's timeouts) and belongs on a worker thread.
    """

    def __init__(self, local: MemoryCache, remote: RedisCache | None = None) -> None:
        self.l1 = local
        self.l2 = remote
        self.kind = "redis" if remote is not None else "memory"

    def local(self, keys: list[str]) -> list:
        return self.l1.get_many(keys)

    async def remote(self, keys: list[str]) -> list[bytes | None]:
        return await self.l2.get_many(keys) if self.l2 is not None else [None] * len(keys)

    def keep(self, values: dict[str, object]) -> None:
        """Into the L1 only (values just read from the L2)."""
        self.l1.set_many(values)

    def set_many(self, values: dict[str, object], blobs: dict[str, bytes]) -> None:
        """`values` into the L1, their serialised `blobs` into the L2."""
        self.l1.set_many(values)
        if self.l2 is not None:
            self.l2.set_many(blobs)

    def status(self) -> tuple[bool, str | None]:
        return self.l2.status() if self.l2 is not None else (True, None)

    def close(self) -> None:
        if self.l2 is not None:
            self.l2.close()
