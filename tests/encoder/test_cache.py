import asyncio
import time

import pytest

from inclet.encoder.core.cache import MemoryCache, RedisCache, cache_key
from tests.conftest import wait_until

BASE = dict(
    text="Push the red ball",
    method="inclet",
    model=["m", "r1"],
    prompt="v1",
    n=5,
    seed=0,
    generation=[96, 1.0, 3],
    k=16,
    projection_seed=0,
)


@pytest.mark.parametrize(
    "field, other",
    [
        ("text", "Push the blue ball"),
        ("method", "inclet-last"),
        ("model", ["m", "r2"]),
        ("model", ["x", "r1"]),
        ("prompt", "v2"),
        ("n", 6),
        ("seed", 1),
        ("generation", [64, 1.0, 3]),
        ("k", 8),
        ("projection_seed", 7),
    ],
)
def test_cache_key_changes_with_every_input_that_matters(field, other):
    assert cache_key(**BASE) != cache_key(**{**BASE, field: other})


def test_cache_key_is_stable():
    assert cache_key(**BASE) == cache_key(**dict(reversed(list(BASE.items()))))


def test_memory_cache_is_a_bounded_lru():
    cache = MemoryCache(max_items=2)
    cache.set_many({"a": b"1", "b": b"2"})
    assert cache.get_many(["a"]) == [b"1"]  # touch a: b is now the oldest
    cache.set_many({"c": b"3"})
    assert cache.get_many(["a", "b", "c"]) == [b"1", None, b"3"]


def test_redis_cache_round_trip(redis_url):
    cache = RedisCache(redis_url)
    cache.set_many({"inclet:test:a": b"xyz"})
    assert asyncio.run(cache.get_many(["inclet:test:a", "inclet:test:missing"])) == [b"xyz", None]
    assert cache.status() == (True, None)
    cache.close()


def test_redis_down_opens_the_breaker_buffers_stores_and_writes_them_back(own_redis):
    async def scenario() -> None:  # one event loop for the cache's async client throughout
        cache = RedisCache(own_redis.url, probe_every_s=0.05)
        cache.set_many({"k": b"v"})
        assert await cache.get_many(["k"]) == [b"v"]
        own_redis.stop()
        assert await cache.get_many(["k"]) == [None]  # a miss, not an exception; the breaker opens
        await asyncio.to_thread(wait_until, lambda: not cache.available, 5.0)
        healthy, reason = cache.status()
        assert not healthy and "redis unreachable" in reason
        assert await cache.get_many(["k"]) == [None]  # at once: the breaker is open
        assert cache.claim(["k"], "me", 1.0) == [True], "without Redis a replica computes for itself"
        cache.set_many({"k2": b"v2"})  # kept for write-back, not raised
        own_redis.start()  # same port, empty (nothing on disk)
        await asyncio.to_thread(wait_until, lambda: cache.available, 5.0)
        assert cache.status() == (True, None)
        assert await cache.get_many(["k", "k2"]) == [None, b"v2"], "the store made while down was written back"
        cache.close()

    asyncio.run(scenario())


def test_a_claim_is_held_by_one_owner_until_released_or_lapsed(redis_url):
    first, second = RedisCache(redis_url), RedisCache(redis_url)
    keys = [cache_key(text="claim me", at=time.time()), cache_key(text="and me", at=time.time())]
    assert first.claim(keys, "first", 5.0) == [True, True]
    assert second.claim(keys, "second", 5.0) == [False, False]
    assert second.claimed(keys) == [True, True]
    second.release_claims(keys, "second")  # not its claims: nothing happens
    assert first.claimed(keys) == [True, True]
    first.release_claims(keys[:1], "first")
    assert second.claimed(keys) == [False, True]
    assert second.claim(keys[:1], "second", 0.2) == [True]
    first.refresh_claims(keys[:1], "first", 5.0)  # not its claim any more: no effect
    wait_until(lambda: first.claimed(keys[:1]) == [False], 5.0)  # second's short claim lapsed
    first.close()
    second.close()
