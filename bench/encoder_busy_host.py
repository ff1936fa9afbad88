"""Cold /encode on an idle host and beside busy neighbour processes, per thread policy.

In the compose stack the encoder shares its cores with PPO workers. For each configuration this starts a fresh
`inclet-encoder serve` (in-process cache), times cold single-instruction encodes (n=5) idle, then again while
`--neighbours` CPU-bound processes run, and prints the medians and their ratio:
    python bench/encoder_busy_host.py [--model smollm2] [--cold 3] [--neighbours 2] [--batch 24]
        [--configs adaptive fixed ...] [--json out.json]
"""

import argparse
import json
import statistics
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
from encoder_latency import start_encoder, timed_post

from inclet.envs.instructions import instruction_texts

# name -> the encoder's environment
CONFIGS = {
    "adaptive": {"INCLET_ENCODER_ADAPTIVE_THREADS": "true"},  # the default: the cores free at each batch
    "fixed": {"INCLET_ENCODER_ADAPTIVE_THREADS": "false"},  # all cores, always
    "fixed-passive": {"INCLET_ENCODER_ADAPTIVE_THREADS": "false", "OMP_WAIT_POLICY": "PASSIVE"},  # threads sleep
    "one-thread": {"INCLET_ENCODER_ADAPTIVE_THREADS": "false", "INCLET_ENCODER_TORCH_THREADS": "1"},
}


@contextmanager
def busy_neighbours(count: int) -> Iterator[None]:
    """`count` processes that keep one core each busy, like PPO workers stepping envs."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()


def cold_encodes(url: str, texts: list[str]) -> list[dict[str, float]]:
    out = []
    with httpx.Client(base_url=url, timeout=1200) as client:
        for text in texts:
            elapsed, body = timed_post(client, {"instruction": text, "n": 5})
            timings = body["timings"]
            out.append(
                {
                    "total_s": elapsed,
                    "generate_s": timings["generate_ms"] / 1e3,
                    "extract_s": timings["extract_ms"] / 1e3,
                }
            )
    return out


def median(rows: list[dict[str, float]], key: str) -> float:
    return round(statistics.median(r[key] for r in rows), 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="smollm2")
    parser.add_argument("--cold", type=int, default=3, help="cold encodes per condition")
    parser.add_argument("--neighbours", type=int, default=2, help="busy processes beside the encoder")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--configs", nargs="*", choices=CONFIGS, default=list(CONFIGS))
    parser.add_argument("--batch", type=int, default=0, help="also time one idle request of this many instructions")
    args = parser.parse_args()

    texts = instruction_texts("clevr_robot")
    idle_texts, busy_texts = texts[: args.cold], texts[args.cold : 2 * args.cold]
    results = []
    for name in args.configs:
        with start_encoder(args.model, CONFIGS[name]) as encoder:
            idle = cold_encodes(encoder.url, idle_texts)
            if args.batch:
                with httpx.Client(base_url=encoder.url, timeout=3600) as client:
                    batch_s, _ = timed_post(client, {"instructions": texts[-args.batch :], "n": 5})
            with busy_neighbours(args.neighbours):
                busy = cold_encodes(encoder.url, busy_texts)
        row: dict[str, object] = {"config": name}
        for condition, rows in (("idle", idle), ("busy", busy)):
            for key in ("total_s", "generate_s", "extract_s"):
                row[f"{condition}_{key}"] = median(rows, key)
        row["busy_over_idle"] = round(row["busy_total_s"] / row["idle_total_s"], 2)
        if args.batch:
            row[f"idle_batch_of_{args.batch}_s"] = round(batch_s, 2)
            print(f"{name:13s}: {args.batch} instructions in one request {batch_s:.1f} s")
        results.append(row)
        print(
            f"{name:13s}: idle {row['idle_total_s']:.2f} s "
            f"(extract {row['idle_extract_s']:.2f}), {args.neighbours} busy neighbours {row['busy_total_s']:.2f} s "
            f"(extract {row['busy_extract_s']:.2f}): {row['busy_over_idle']:.2f}x",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as out:
            json.dump(
                {"model": args.model, "cold": args.cold, "neighbours": args.neighbours, "results": results},
                out,
                indent=2,
            )


if __name__ == "__main__":
    main()
