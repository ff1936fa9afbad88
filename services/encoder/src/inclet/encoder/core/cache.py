"""Result caches: Redis when configured, in-process otherwise.

A cache never fails a request: when Redis is unreachable, look-ups miss and stores are dropped, the cache reports
itself degraded (with the reason), and it tries Redis again after a short back-off, so caching resumes by itself.
"""

import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from typing import Protocol

import redis

log = logging.getLogger(__name__)


def cache_key(**parts: object) -> str:
    """Stable key over everything that changes a vector; `None` parts are those the method ignores."""
    blob = json.dumps(parts, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return "inclet:enc:v1:" + hashlib.sha256(blob.encode()).hexdigest()


class Cache(Protocol):
    kind: str

    def get_many(self, keys: list[str]) -> list[bytes | None]: ...

    def set_many(self, items: dict[str, bytes]) -> None: ...

    def status(self) -> tuple[bool, str | None]:
        """(healthy, reason when not)."""
        ...


class MemoryCache:
    """Bounded LRU in this process."""

    kind = "memory"

    def __init__(self, max_items: int = 100_000) -> None:
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()
        self.max_items = max_items

    def get_many(self, keys: list[str]) -> list[bytes | None]:
        with self._lock:
            found = [self._items.get(k) for k in keys]
            for key, value in zip(keys, found, strict=True):
                if value is not None:
                    self._items.move_to_end(key)
            return found

    def set_many(self, items: dict[str, bytes]) -> None:
        with self._lock:
            self._items.update(items)
            for key in items:
                self._items.move_to_end(key)
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)

    def status(self) -> tuple[bool, str | None]:
        return True, None


class RedisCache:
    """Redis-backed cache that degrades to no caching while Redis is down."""

    kind = "redis"

    def __init__(self, url: str, *, ttl_s: int | None = None, retry_after_s: float = 2.0, timeout_s: float = 0.5):
        self._redis = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self.ttl_s = ttl_s
        self.retry_after_s = retry_after_s
        self._down_until = 0.0
        self._reason: str | None = None
        self.errors = 0

    def _available(self) -> bool:
        return time.monotonic() >= self._down_until

    def _failed(self, exc: Exception) -> None:
        self.errors += 1
        if self._reason is None:
            log.warning("Redis unavailable, serving uncached: %s", exc)
        self._reason = f"redis unreachable: {exc}"
        self._down_until = time.monotonic() + self.retry_after_s

    def _recovered(self) -> None:
        if self._reason is not None:
            log.info("Redis reachable again; caching resumed")
        self._reason = None

    def get_many(self, keys: list[str]) -> list[bytes | None]:
        if not self._available():
            return [None] * len(keys)
        try:
            values = self._redis.mget(keys)
        except redis.RedisError as exc:
            self._failed(exc)
            return [None] * len(keys)
        self._recovered()
        return values

    def set_many(self, items: dict[str, bytes]) -> None:
        if not items or not self._available():
            return
        try:
            with self._redis.pipeline(transaction=False) as pipe:
                for key, value in items.items():
                    pipe.set(key, value, ex=self.ttl_s)
                pipe.execute()
        except redis.RedisError as exc:
            self._failed(exc)
        else:
            self._recovered()

    def status(self) -> tuple[bool, str | None]:
        try:
            self._redis.ping()
        except redis.RedisError as exc:
            self._failed(exc)
            return False, self._reason
        self._recovered()
        self._down_until = 0.0
        return True, None
