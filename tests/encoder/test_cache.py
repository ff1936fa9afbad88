import time

import pytest

from inclet.encoder.core.cache import MemoryCache, RedisCache, cache_key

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
    assert cache.get_many(["inclet:test:a", "inclet:test:missing"]) == [b"xyz", None]
    assert cache.status() == (True, None)


def test_redis_down_degrades_then_recovers(own_redis):
    cache = RedisCache(own_redis.url, retry_after_s=0.2, timeout_s=0.2)
    cache.set_many({"k": b"v"})
    own_redis.stop()
    assert cache.get_many(["k"]) == [None]  # a miss, not an exception
    cache.set_many({"k2": b"v2"})  # dropped, not raised
    healthy, reason = cache.status()
    assert not healthy and "redis unreachable" in reason
    own_redis.start()  # same port, empty (nothing on disk)
    time.sleep(0.25)
    assert cache.status() == (True, None)
    cache.set_many({"k3": b"v3"})
    assert cache.get_many(["k3"]) == [b"v3"]
