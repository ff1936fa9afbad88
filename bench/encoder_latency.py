"""Encoder speed over HTTP: cold /encode, cache-hit latency p50/p99, and all 144 CLEVR-Robot instructions.

Starts its own `inclet-encoder serve` (in-process cache, so every figure is this machine alone) and prints:
    python bench/encoder_latency.py [--model smollm2] [--hits 2000] [--skip-all] [--share-batches]
"""

import argparse
import statistics
import time

import httpx

from inclet.envs.instructions import instruction_texts
from inclet.shared.process import Service, start_service


def start_encoder(model: str, extra_env: dict[str, str]) -> Service:
    """An encoder with `model` and no Redis (every figure is the model's own), after printing its start-up time."""
    env: dict[str, str | None] = {"INCLET_ENCODER_MODEL": model, "INCLET_ENCODER_LOG_LEVEL": "warning"}
    start = time.perf_counter()
    service = start_service("inclet-encoder", {**env, "INCLET_ENCODER_REDIS_URL": None, **extra_env})
    print(f"model load + start-up: {time.perf_counter() - start:.1f} s")
    return service


def timed_post(client: httpx.Client, body: dict) -> tuple[float, dict]:
    start = time.perf_counter()
    response = client.post("/encode", json=body)
    elapsed = time.perf_counter() - start
    response.raise_for_status()
    return elapsed, response.json()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="smollm2")
    parser.add_argument("--hits", type=int, default=2000, help="cache-hit requests to time")
    parser.add_argument("--cold", type=int, default=3, help="cold single-instruction encodes to time")
    parser.add_argument("--skip-all", action="store_true", help="skip the 144-instruction run")
    parser.add_argument("--share-batches", action="store_true", help="decode instructions together")
    args = parser.parse_args()

    encoder = start_encoder(args.model, {"INCLET_ENCODER_SHARE_BATCHES": str(args.share_batches).lower()})
    texts = instruction_texts("clevr_robot")
    with encoder, httpx.Client(base_url=encoder.url, timeout=1200) as client:
        colds = []
        for text in texts[: args.cold]:
            elapsed, body = timed_post(client, {"instruction": text, "n": 5})
            result, timings = body["results"][0], body["timings"]
            colds.append(elapsed)
            print(
                f"cold encode n=5: {elapsed:.2f} s (generate {timings['generate_ms'] / 1e3:.2f} s, "
                f"extract {timings['extract_ms'] / 1e3:.2f} s; parsed {result['demos_parsed']}/5, "
                f"resampled {result['demos_resampled']}, fallback {result['demos_fallback']})"
            )
        print(f"cold encode n=5, median of {len(colds)}: {statistics.median(colds):.2f} s")

        hit_body = {"instruction": texts[0], "n": 5}
        latencies = sorted(timed_post(client, hit_body)[0] for _ in range(args.hits))
        p50 = latencies[len(latencies) // 2] * 1e3
        p99 = latencies[int(len(latencies) * 0.99)] * 1e3
        print(f"cache hit over HTTP ({args.hits} requests): p50 {p50:.2f} ms, p99 {p99:.2f} ms")

        if not args.skip_all:
            start = time.perf_counter()
            parsed = total = 0
            for offset in range(0, len(texts), 64):
                _, body = timed_post(client, {"instructions": texts[offset : offset + 64], "n": 5, "seed": 1})
                parsed += sum(r["demos_parsed"] for r in body["results"])
                total += 5 * len(body["results"])
            print(
                f"all {len(texts)} CLEVR-Robot instructions in batches of 64: "
                f"{time.perf_counter() - start:.1f} s ({parsed}/{total} demos parsed)"
            )


if __name__ == "__main__":
    main()
