"""Encoder under load: cache-hit throughput and p50/p99 at 1 and 32 clients, with and without Redis, and through
a Redis outage (its Redis killed, then started again, while 32 clients keep asking).

Starts its own redis-server and `inclet-encoder serve` on free ports (tiny model by default: a cache hit never
touches the model) and prints a table. The last rows ask for cached vectors while the model thread decodes a big
cold request (and a flood of them is refused), the case where a hit must not queue behind model work:
    python bench/encoder_load.py [--model tiny-random] [--seconds 5] [--clients 32] [--json out.json]

The load comes from raw keep-alive HTTP/1.1 connections on one asyncio loop (about 20 us of client CPU a
request), so that on a 2-core machine the client takes as little as possible from the server it measures.
"""

import argparse
import asyncio
import json
import shutil
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from inclet.envs.instructions import instruction_texts
from inclet.shared.process import Service, free_port, start_service


class Redis:
    def __init__(self) -> None:
        self.port = free_port()
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        command = [shutil.which("redis-server") or "redis-server", "--port", str(self.port), "--save", ""]
        self.process = subprocess.Popen([*command, "--appendonly", "no"], stdout=subprocess.DEVNULL)
        time.sleep(0.3)

    def kill(self) -> None:
        assert self.process is not None
        self.process.kill()
        self.process.wait()


def start_encoder(model: str, redis_url: str | None, extra: dict[str, str]) -> Service:
    env = {"INCLET_ENCODER_MODEL": model, "INCLET_ENCODER_LOG_LEVEL": "warning", "INCLET_ENCODER_REDIS_URL": redis_url}
    return start_service("inclet-encoder", {**env, **extra})


@dataclass
class Sample:
    at: float  # seconds since the load started
    latency_s: float
    ok: bool  # 200 and the expected vector


@dataclass
class Load:
    samples: list[Sample] = field(default_factory=list)

    def window(self, start: float, stop: float) -> dict[str, float]:
        inside = sorted(s.latency_s for s in self.samples if start <= s.at < stop)
        if not inside:
            return {"requests": 0, "rps": 0.0, "p50_ms": float("nan"), "p99_ms": float("nan"), "bad": 0}
        return {
            "requests": len(inside),
            "rps": len(inside) / (stop - start),
            "p50_ms": inside[len(inside) // 2] * 1e3,
            "p99_ms": inside[min(len(inside) - 1, int(len(inside) * 0.99))] * 1e3,
            "bad": sum(not s.ok for s in self.samples if start <= s.at < stop),
        }


def _close(vector: list[float], expected: list[float]) -> bool:
    """Equal up to float32 rounding: a vector recomputed in another batch shape may differ in its last bits."""
    if len(vector) != len(expected):
        return False
    return all(abs(a - b) <= 1e-4 * (1 + abs(b)) for a, b in zip(vector, expected, strict=True))


def request_bytes(port: int, body: dict) -> bytes:
    payload = json.dumps(body).encode()
    head = (
        f"POST /encode HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(payload)}\r\n\r\n"
    )
    return head.encode() + payload


async def one_client(
    port: int, requests: list[bytes], expected: list[list[float]], load: Load, t0: float, until: float
) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    i = 0
    while time.perf_counter() < until:
        start = time.perf_counter()
        writer.write(requests[i % len(requests)])
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = int(head.lower().split(b"content-length:", 1)[1].split(b"\r\n", 1)[0])
        body = await reader.readexactly(length)
        done = time.perf_counter()
        ok = status == 200 and _close(json.loads(body)["results"][0]["vector"], expected[i % len(requests)])
        load.samples.append(Sample(start - t0, done - start, ok))
        i += 1
    writer.close()


async def run_load(port: int, clients: int, seconds: float, requests: list[bytes], expected, during=None) -> Load:
    load = Load()
    t0 = time.perf_counter()
    tasks = [  # each client starts at its own instruction, so that they do not move in step
        asyncio.create_task(one_client(port, requests[c:] + requests[:c], expected[c:] + expected[:c], load, t0, until))
        for c in range(clients)
        for until in [t0 + seconds]
    ]
    if during is not None:
        await asyncio.to_thread(during)
    await asyncio.gather(*tasks)
    return load


def prepare(port: int, texts: list[str]) -> tuple[list[bytes], list[list[float]]]:
    """Encode `texts` once (so they are cached) and return their requests and expected vectors."""
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=600) as client:
        response = client.post("/encode", json={"instructions": texts, "n": 2})
        response.raise_for_status()
        vectors = [r["vector"] for r in response.json()["results"]]
    return [request_bytes(port, {"instruction": t, "n": 2}) for t in texts], vectors


def cold_flood(port: int, count: int) -> None:
    """`count` concurrent cold requests of 16 instructions x n=16 (all but the first are refused or queued)."""
    body = {"instructions": [f"Imagine ball {i} on the far side" for i in range(16)], "n": 16, "seed": 99}
    with ThreadPoolExecutor(count) as pool:
        list(pool.map(lambda _: httpx.post(f"http://127.0.0.1:{port}/encode", json=body, timeout=3600), range(count)))


def outage(redis: Redis, seconds: float):
    """Kill `redis` after `seconds`, start it again (empty) `seconds` later."""

    def run() -> None:
        time.sleep(seconds)
        redis.kill()
        time.sleep(seconds)
        redis.start()

    return run


def fmt(row: dict[str, float]) -> str:
    return f"{row['requests']} | {row['rps']:.0f} | {row['p50_ms']:.2f} | {row['p99_ms']:.2f} | {row['bad']}"


def per_hit_costs(redis_url: str, texts: list[str]) -> dict[str, float]:
    """Microseconds of the pieces of a hit: a Redis MGET round trip, decoding a stored result, the JSON response."""
    import numpy as np
    import redis as redis_py

    from inclet.encoder.core.pipeline import Encoded
    from inclet.encoder.core.prompts import DemoText
    from inclet.shared.schemas import EncodeResponse, EncodeResult, StageTimings

    encoded = Encoded(np.random.default_rng(0).standard_normal(16).astype(np.float32), [DemoText("a", "b", True)] * 5)
    blob = encoded.to_bytes()
    client = redis_py.Redis.from_url(redis_url)
    client.set("bench:hit", blob)
    result = EncodeResult(instruction=texts[0], vector=encoded.vector.tolist(), cached=True, demos_parsed=5)
    timings = StageTimings(cache_ms=0, generate_ms=0, extract_ms=0, project_ms=0, total_ms=0)
    response = EncodeResponse(model="m", revision="r", method="inclet", dim=16, results=[result], timings=timings)

    def us(fn, repeat: int = 2000) -> float:
        start = time.perf_counter()
        for _ in range(repeat):
            fn()
        return (time.perf_counter() - start) / repeat * 1e6

    return {
        "Redis MGET of one key (round trip)": us(lambda: client.mget(["bench:hit"])),
        "decode a stored result (JSON -> vector)": us(lambda: Encoded.from_bytes(blob)),
        "serialise a one-result response (pydantic -> JSON)": us(response.model_dump_json),
    }


# (name, uses Redis, extra encoder settings). An L1 of one item sends every hit of 64 distinct ones to Redis.
CONFIGURATIONS = [
    ("redis + in-process L1", True, {}),
    ("redis alone (L1 of 1 item)", True, {"INCLET_ENCODER_MEMORY_CACHE_ITEMS": "1"}),
    ("in-process only", False, {}),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="tiny-random")
    parser.add_argument("--seconds", type=float, default=5.0, help="length of each steady-state measurement")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--distinct", type=int, default=64, help="distinct cached instructions asked for")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()
    texts = instruction_texts("clevr_robot")[: args.distinct]
    rows: dict[str, dict[str, float]] = {}

    redis = Redis()
    redis.start()
    costs = per_hit_costs(redis.url, texts)
    for name, uses_redis, extra in CONFIGURATIONS:
        with start_encoder(args.model, redis.url if uses_redis else None, extra) as encoder:
            port = int(encoder.url.rsplit(":", 1)[1])
            requests, expected = prepare(port, texts)
            for clients in (1, args.clients):
                load = asyncio.run(run_load(port, clients, args.seconds, requests, expected))
                rows[f"{name}, {clients} client(s)"] = load.window(0.5, args.seconds)  # skip connection set-up
            if name == "in-process only":
                threading.Thread(target=cold_flood, args=(port, 6), daemon=True).start()
                time.sleep(0.5)
                for clients in (1, args.clients):
                    load = asyncio.run(run_load(port, clients, args.seconds, requests, expected))
                    rows[f"{name}, {clients} client(s), model decoding cold requests"] = load.window(0.5, args.seconds)
            if name == "redis + in-process L1":
                third, during = args.seconds, outage(redis, args.seconds)
                load = asyncio.run(run_load(port, args.clients, 3 * third, requests, expected, during=during))
                rows[f"{name}, {args.clients} clients: before the outage"] = load.window(0.5, third)
                rows[f"{name}, {args.clients} clients: Redis down"] = load.window(third, 2 * third)
                rows[f"{name}, {args.clients} clients: after restart"] = load.window(2 * third, 3 * third)
    redis.kill()

    print(f"cache-hit /encode over HTTP, model {args.model}, {args.distinct} distinct cached instructions")
    print("| case | requests | req/s | p50 ms | p99 ms | bad |\n|---|---|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {fmt(row)} |")
    print("\n| piece of a hit | us |\n|---|---|")
    for name, value in costs.items():
        print(f"| {name} | {value:.0f} |")
    if args.json:
        args.json.write_text(json.dumps({"load": rows, "per_hit_us": costs}, indent=2))


if __name__ == "__main__":
    main()
