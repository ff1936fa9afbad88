"""Encoder speed over HTTP: start-up, cold /encode, cache-hit latency p50/p99, and all 144 CLEVR-Robot instructions,
beside plain transformers `generate` of 5 x 64 tokens on the same model in the same run (the reference).

Starts its own `inclet-encoder serve` (in-process cache, so every figure is this machine alone) and prints:
    python bench/encoder_latency.py [--model smollm2] [--method inclet] [--n N] [--hits 2000] [--cold 5]
        [--skip-all] [--share-batches] [--set INCLET_ENCODER_X=value ...] [--out FILE]
"""

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx

from inclet.envs.instructions import instruction_texts
from inclet.shared.process import Service, start_service
from inclet.shared.schemas import DEFAULT_N, DEFAULT_N_OF_METHOD, ENCODER_METHODS


def plain_generate_s(model: str, repeats: int = 3) -> float:
    """Median time of transformers' own `generate`: 5 samples x 64 new tokens at T=1 from one A.3 prompt, on the
    float32 model as the encoder loads it (a fresh process, before the encoder starts)."""
    code = f"""
import statistics, time, torch
from pathlib import Path
from inclet.encoder.backends.hf import TransformersLM
from inclet.encoder.backends.sources import load_model
from inclet.encoder.core import prompts
from inclet.encoder.settings import EncoderSettings
lm = TransformersLM(load_model({model!r}, converted_dir=Path(EncoderSettings().converted_model_dir).expanduser()))
text = lm.render_prompt(prompts.generation_prompt("Push the red ball"), prompts.RESPONSE_PREFIX)
ids = lm.tokenizer(text, return_tensors="pt", add_special_tokens=not lm.tokenizer.chat_template).input_ids.repeat(5, 1)
times = []
with torch.inference_mode():
    for _ in range({repeats + 1}):
        start = time.perf_counter()
        lm.model.generate(ids, do_sample=True, top_k=0, max_new_tokens=64, min_new_tokens=64, pad_token_id=0)
        times.append(time.perf_counter() - start)
print(statistics.median(times[1:]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def code_commit() -> str:
    """The commit of the encoder code this run imports (another checkout on PYTHONPATH gives a before figure)."""
    import inclet.encoder

    package = Path(inclet.encoder.__file__).parent
    out = subprocess.run(["git", "-C", str(package), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(package), "diff", "--quiet", "HEAD", "--", "."], capture_output=True)
    return out.stdout.strip() + ("+changes" if dirty.returncode else "") if out.returncode == 0 else "unknown"


def start_encoder(model: str, extra_env: dict[str, str]) -> tuple[Service, float]:
    """An encoder with `model` and no Redis (every figure is the model's own), and its start-up time to ready."""
    env: dict[str, str | None] = {"INCLET_ENCODER_MODEL": model, "INCLET_ENCODER_LOG_LEVEL": "warning"}
    start = time.perf_counter()
    service = start_service("inclet-encoder", {**env, "INCLET_ENCODER_REDIS_URL": None, **extra_env})
    return service, time.perf_counter() - start


def timed_post(client: httpx.Client, body: dict) -> tuple[float, dict]:
    start = time.perf_counter()
    response = client.post("/encode", json=body)
    elapsed = time.perf_counter() - start
    response.raise_for_status()
    return elapsed, response.json()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="smollm2")
    parser.add_argument("--method", default="inclet", choices=ENCODER_METHODS)
    parser.add_argument("--n", type=int, help="demos per instruction (default: the method's, 5 for `inclet`)")
    parser.add_argument("--hits", type=int, default=2000, help="cache-hit requests to time")
    parser.add_argument("--cold", type=int, default=5, help="cold single-instruction encodes to time")
    parser.add_argument("--skip-all", action="store_true", help="skip the 144-instruction run")
    parser.add_argument("--skip-reference", action="store_true", help="skip plain `generate`")
    parser.add_argument("--share-batches", action="store_true", help="decode instructions together")
    parser.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="encoder setting")
    parser.add_argument("--out", type=Path, help="also append the figures to this file")
    args = parser.parse_args()
    lines: list[str] = []

    def report(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    extra = dict(item.split("=", 1) for item in args.set)
    extra["INCLET_ENCODER_SHARE_BATCHES"] = str(args.share_batches).lower()
    n = args.n or DEFAULT_N_OF_METHOD.get(args.method, DEFAULT_N)
    request = {"method": args.method, "n": n}
    report(f"# {args.model}, {args.method} n={n}, {' '.join(args.set) or 'defaults'}, code at commit {code_commit()}")
    reference = None if args.skip_reference else plain_generate_s(args.model)
    if reference is not None:
        report(f"plain transformers generate, 5 x 64 tokens: {reference:.2f} s")

    encoder, startup = start_encoder(args.model, extra)
    report(f"start-up to ready (load + warm-up): {startup:.1f} s")
    texts = instruction_texts("clevr_robot")
    with encoder, httpx.Client(base_url=encoder.url, timeout=1200) as client:
        colds = []
        for text in texts[: args.cold]:
            elapsed, body = timed_post(client, {"instruction": text, **request})
            result, timings = body["results"][0], body["timings"]
            colds.append(elapsed)
            report(
                f"cold encode: {elapsed:.2f} s (generate {timings['generate_ms'] / 1e3:.2f} s, "
                f"extract {timings['extract_ms'] / 1e3:.2f} s; parsed {result['demos_parsed']}/{n}, "
                f"resampled {result['demos_resampled']}, fallback {result['demos_fallback']})"
            )
        cold = statistics.median(colds)
        ratio = f", {cold / reference:.2f} x plain generate" if reference else ""
        report(f"cold encode, median of {len(colds)}: {cold:.2f} s{ratio}")

        hit_body = {"instruction": texts[0], **request}
        latencies = sorted(timed_post(client, hit_body)[0] for _ in range(args.hits))
        p50 = latencies[len(latencies) // 2] * 1e3
        p99 = latencies[int(len(latencies) * 0.99)] * 1e3
        report(f"cache hit over HTTP ({args.hits} requests): p50 {p50:.2f} ms, p99 {p99:.2f} ms")

        if not args.skip_all:
            start = time.perf_counter()
            parsed = total = 0
            for offset in range(0, len(texts), 64):
                _, body = timed_post(client, {"instructions": texts[offset : offset + 64], **request, "seed": 1})
                parsed += sum(r["demos_parsed"] for r in body["results"])
                total += n * len(body["results"])
            report(
                f"all {len(texts)} CLEVR-Robot instructions in batches of 64: "
                f"{time.perf_counter() - start:.1f} s ({parsed}/{total} demos parsed, {parsed / total:.1%})"
            )
    if args.out:
        with args.out.open("a") as handle:
            handle.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
