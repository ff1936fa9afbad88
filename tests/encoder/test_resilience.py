"""The encoder as a shared service, with real parts: its own Redis killed and restarted under concurrent load, two
encoder processes on one Redis, a flood of expensive requests, deadlines and callers that leave."""

import contextlib
import re
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import redis

from inclet.client import EncodeOptions, EncoderClient
from inclet.encoder.core.cache import CLAIM_PREFIX
from inclet.shared.process import start_service
from tests.conftest import TINY_ENCODER_ENV, running_service, wait_until

# Long demos: a few seconds of tiny-model decoding per request, enough to overlap requests on purpose.
SLOW = {**TINY_ENCODER_ENV, "INCLET_ENCODER_MAX_NEW_TOKENS": "128"}


def post(url: str, body: dict, timeout: float = 120) -> httpx.Response:
    return httpx.post(url + "/encode", json=body, timeout=timeout)


def metric(url: str, name: str) -> float:
    match = re.search(rf"^{name} (\S+)$", httpx.get(url + "/metrics").text, re.M)
    assert match, name
    return float(match.group(1))


def in_background(url: str, body: dict, timeout: float = 120) -> None:
    """POST without waiting for the answer (which may never come: the test may kill the server)."""

    def call() -> None:
        with contextlib.suppress(httpx.HTTPError):
            post(url, body, timeout)

    threading.Thread(target=call, daemon=True).start()


def expensive(tag: str, count: int = 4) -> dict:
    return {"instructions": [f"Put ball {i} left of ball {i + 1} ({tag})" for i in range(count)], "n": 16}


def test_redis_outage_under_load_serves_every_hit_and_writes_back(own_redis):
    env = {**TINY_ENCODER_ENV, "INCLET_ENCODER_REDIS_URL": own_redis.url, "INCLET_ENCODER_REDIS_PROBE_S": "0.2"}
    with running_service("inclet-encoder", env) as url:
        texts = [f"Push the red ball toward the {c} ball" for c in ("blue", "green", "cyan", "purple")]
        expected = {r["instruction"]: r["vector"] for r in post(url, {"instructions": texts, "n": 1}).json()["results"]}
        stop = threading.Event()

        def client(i: int) -> list[tuple[int, bool, bool]]:
            seen = []
            with httpx.Client(base_url=url, timeout=30) as http:
                while not stop.is_set():
                    text = texts[i % len(texts)]
                    response = http.post("/encode", json={"instruction": text, "n": 1})
                    result = response.json()["results"][0] if response.status_code == 200 else {}
                    same = np.allclose(result.get("vector", [0]), expected[text], rtol=1e-4, atol=1e-6)
                    seen.append((response.status_code, same, result.get("cached", False)))
                    i += 1
            return seen

        with ThreadPoolExecutor(8) as pool:
            clients = [pool.submit(client, i) for i in range(8)]
            time.sleep(0.5)
            own_redis.process.send_signal(signal.SIGKILL)  # the hard way: no goodbye to the connections
            wait_until(lambda: httpx.get(url + "/readyz").json()["cache_status"] == "degraded", what="degraded")
            during = post(url, {"instruction": "Keep the green ball in front of the purple ball", "n": 1, "seed": 5})
            time.sleep(0.5)
            stop.set()
            seen = [s for c in clients for s in c.result()]
        assert len(seen) > 50
        assert all(status == 200 and same and cached for status, same, cached in seen), "every hit served, from L1"
        assert during.status_code == 200 and not during.json()["results"][0]["cached"]
        again = post(url, {"instruction": "Keep the green ball in front of the purple ball", "n": 1, "seed": 5})
        assert again.json()["results"][0]["cached"], "computed during the outage, kept in process"

        own_redis.start()  # same port, empty (nothing on disk)
        wait_until(lambda: httpx.get(url + "/readyz").json()["cache_status"] == "ok", what="ok again")
        stored = redis.Redis.from_url(own_redis.url).keys("inclet:enc:*")
        assert len(stored) >= 1, "the result computed during the outage was written back to Redis"


def test_two_replicas_compute_each_miss_once(own_redis):
    env = {**SLOW, "INCLET_ENCODER_REDIS_URL": own_redis.url}
    with running_service("inclet-encoder", env) as first, running_service("inclet-encoder", env) as second:
        body = {"instruction": "Move the cyan ball to the right of the red ball", "n": 16}
        with ThreadPoolExecutor(8) as pool:
            responses = list(pool.map(lambda url: post(url, body), [first, second] * 4))
        vectors = [r.json()["results"][0]["vector"] for r in responses]
        assert all(r.status_code == 200 for r in responses)
        assert all(np.allclose(v, vectors[0]) for v in vectors)
        name = "inclet_encoder_computed_instructions_total"
        assert metric(first, name) + metric(second, name) == 1, "one computation across both replicas"
        waits = "inclet_encoder_claim_waits_total"
        assert metric(first, waits) + metric(second, waits) >= 1, "the other replica waited for the claim"


def test_a_dead_replicas_claim_lapses_and_another_computes(own_redis):
    env = {**SLOW, "INCLET_ENCODER_REDIS_URL": own_redis.url, "INCLET_ENCODER_CLAIM_TTL_S": "1"}
    store = redis.Redis.from_url(own_redis.url)
    body = expensive("claimed by the dead", count=2)
    with running_service("inclet-encoder", env) as survivor:
        with start_service("inclet-encoder", env) as doomed:
            in_background(doomed.url, body, 30)
            wait_until(lambda: store.keys(CLAIM_PREFIX + "*"), what="a claim")
            doomed.process.send_signal(signal.SIGKILL)  # dies holding its claims
        response = post(survivor, body)
        assert response.status_code == 200 and len(response.json()["results"]) == 2
        assert metric(survivor, "inclet_encoder_computed_instructions_total") == 2
        assert not store.keys(CLAIM_PREFIX + "*"), "claims released after the store"


def test_a_flood_of_expensive_requests_is_refused_while_hits_are_served():
    env = {**SLOW, "INCLET_ENCODER_MAX_QUEUED_SAMPLES": "64"}
    with running_service("inclet-encoder", env) as url:
        hit = {"instruction": "Push the blue ball to the left of the red ball", "n": 1}
        post(url, hit)
        with ThreadPoolExecutor(6) as pool:
            flood = [pool.submit(post, url, expensive(f"flood {i}")) for i in range(6)]
            wait_until(lambda: metric(url, "inclet_encoder_queued_samples") > 0, what="work queued")
            during = post(url, hit, timeout=5)
            statuses = [f.result().status_code for f in flood]
        assert during.status_code == 200 and during.json()["results"][0]["cached"], "cache hits are never refused"
        refused = [f.result() for f in flood if f.result().status_code == 429]
        assert statuses.count(200) == 1 and len(refused) == 5, statuses
        assert int(refused[0].headers["retry-after"]) >= 1
        assert "busy" in refused[0].json()["detail"]

        # The typed client backs off for Retry-After and gets its vectors once the queue has room.
        before = metric(url, 'inclet_encoder_requests_total{method="inclet",status="429"}')
        in_background(url, expensive("busy again"))
        wait_until(lambda: metric(url, "inclet_encoder_queued_samples") > 0, what="work queued")
        with EncoderClient(url, deadline_s=120, backoff_s=0.05) as client:
            vectors = client.encode(expensive("patient")["instructions"], EncodeOptions(n=16))
        assert len(vectors) == 4
        assert metric(url, 'inclet_encoder_requests_total{method="inclet",status="429"}') > before


def test_past_the_deadline_a_request_gets_503_with_retry_after():
    with running_service("inclet-encoder", {**SLOW, "INCLET_ENCODER_REQUEST_DEADLINE_S": "1"}) as url:
        late = post(url, expensive("late", count=6))
        assert late.status_code == 503 and "deadline" in late.json()["detail"]
        assert int(late.headers["retry-after"]) >= 1


def test_a_caller_that_leaves_cancels_its_queued_work():
    with running_service("inclet-encoder", SLOW) as url:
        computed = "inclet_encoder_computed_instructions_total"
        base = metric(url, computed)
        in_background(url, expensive("running", count=3))
        wait_until(lambda: metric(url, "inclet_encoder_queued_samples") > 0, what="work running")
        with pytest.raises(httpx.TimeoutException):
            post(url, expensive("abandoned", count=3), timeout=0.3)  # queued behind the first, then the caller leaves
        wait_until(lambda: metric(url, "inclet_encoder_queued_samples") == 0, timeout_s=60, what="the queue drained")
        assert metric(url, computed) - base == 3, "only the running job was computed; the abandoned one was dropped"
