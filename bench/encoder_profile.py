"""Where an encode's time goes, stage by stage, in process: the generator's prefill and decode steps, the sampling
rounds (and why samples were drawn again), and the extraction pass. One cold request first, then a set of
instructions encoded the way a run encodes them (batches of `--batch`), for any method.

    python bench/encoder_profile.py --method inclet-grounded-norp [--n N] [--texts 144] [--batch 64]
        [--set INCLET_ENCODER_X=value ...] [--out FILE]

Settings come from the environment like the service's (`INCLET_ENCODER_*`, or `--set`); nothing is cached.
"""

import argparse
import collections
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from encoder_latency import code_commit  # this folder's: the commit of the encoder code imported

from inclet.encoder.backends.registry import load_models, load_sentence_embedder
from inclet.encoder.core import prompts
from inclet.encoder.core.methods import METHODS
from inclet.encoder.core.pipeline import EncodeOptions, EncodingPipeline, Timings
from inclet.encoder.main import generation_config
from inclet.encoder.settings import EncoderSettings
from inclet.envs.instructions import instruction_texts
from inclet.shared.schemas import DEFAULT_N_OF_METHOD


@dataclass
class Tally:
    """What the generator and the extractor did over one measured span."""

    forwards: list[tuple[int, int, float]] = field(default_factory=list)  # (rows, tokens fed, seconds)
    rounds: list[int] = field(default_factory=list)  # samples asked for in each sampling round
    verdicts: collections.Counter = field(default_factory=collections.Counter)  # what each sample came to
    sampled_tokens: int = 0
    extract: list[tuple[int, float]] = field(default_factory=list)  # (tokens, seconds)

    def lines(self, wall: float, encoded: list, n: int) -> list[str]:
        prefill = [f for f in self.forwards if f[1] > f[0]]  # a forward that feeds more tokens than rows
        steps = [f for f in self.forwards if f[1] <= f[0]]
        step_s = sum(s for *_, s in steps)
        step_rows = sum(r for r, *_ in steps)
        extract_s = sum(s for _, s in self.extract)
        resampled = sum(e.demos_resampled for e in encoded)
        fallback = sum(e.demos_fallback for e in encoded)
        return [
            f"wall {wall:.2f} s for {len(encoded)} instruction(s), n={n}: {wall / len(encoded):.2f} s each",
            f"  prefill forwards: {len(prefill)}, {sum(t for _, t, _ in prefill)} tokens, "
            f"{sum(s for *_, s in prefill):.2f} s",
            f"  decode forwards: {len(steps)}, {step_rows} row-steps (mean {step_rows / max(len(steps), 1):.1f} rows), "
            f"{step_s:.2f} s ({1e3 * step_s / max(len(steps), 1):.1f} ms a forward, "
            f"{1e3 * step_s / max(step_rows, 1):.2f} ms a row-step)",
            f"  sampling rounds: {len(self.rounds)}, samples asked {self.rounds}, {self.sampled_tokens} tokens; "
            f"samples {dict(self.verdicts)}; resampled {resampled}, fallback {fallback} of {n * len(encoded)} demos",
            f"  extraction: {len(self.extract)} passes, {sum(t for t, _ in self.extract)} tokens, {extract_s:.2f} s",
            f"  rest (sampling, guide, tokenizer, bookkeeping): "
            f"{wall - step_s - sum(s for *_, s in prefill) - extract_s:.2f} s",
        ]


def _fed(request: dict) -> int:
    """Real (unpadded) tokens a forward request feeds."""
    mask = request.get("attention_mask")
    ids = request["input_ids"]
    return ids.numel() if mask is None else int(mask[:, -ids.shape[1] :].sum())


def instrument(pipeline: EncodingPipeline, tally: list[Tally]) -> None:
    """Route the generator's forwards, the sampling rounds and the extraction passes through `tally[0]`."""
    sampler = pipeline.generator.sampler
    many = getattr(sampler, "forward_many", None)

    def timed_many(requests: list[dict]) -> list:
        start = time.perf_counter()
        out = many(requests)
        elapsed = time.perf_counter() - start
        rows = sum(len(r["input_ids"]) for r in requests)
        fed = sum(_fed(r) for r in requests)
        tally[0].forwards.append((rows, fed, elapsed))
        return out

    if many is not None:
        sampler.forward_many = timed_many
    sample, hidden = pipeline._sample, pipeline.extractor.hidden_states_at

    def counted_sample(texts: list[str], seeds: list[int], imagination, **kwargs: object) -> list:
        tally[0].rounds.append(len(texts))
        generations = sample(texts, seeds, imagination, **kwargs)
        for text, g in zip(texts, generations, strict=True):
            tally[0].sampled_tokens += g.n_tokens
            demo = prompts.parse_demo(g.text)
            if not g.complete:
                verdict = "abandoned"
            elif demo is None:
                verdict = "unparsable"
            elif imagination.on_topic and not prompts.mentions_task(demo, text):
                verdict = "off-topic"
            else:
                verdict = "counted"
            tally[0].verdicts[verdict] += 1
        return generations

    def timed_hidden(text: str, *args: object, **kwargs: object):
        start = time.perf_counter()
        out = hidden(text, *args, **kwargs)
        tally[0].extract.append((len(pipeline.extractor.token_ends(text)), time.perf_counter() - start))
        return out

    pipeline._sample = counted_sample
    pipeline.extractor.hidden_states_at = timed_hidden


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="inclet-grounded-norp", choices=sorted(METHODS))
    parser.add_argument("--n", type=int, help="demos per instruction (default: the method's)")
    parser.add_argument("--texts", type=int, default=144, help="CLEVR-Robot instructions in the set run")
    parser.add_argument("--batch", type=int, default=64, help="instructions per request in the set run")
    parser.add_argument("--cold", type=int, default=3, help="single cold requests (different instructions)")
    parser.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="encoder setting")
    parser.add_argument("--out", type=Path, help="also append the figures to this file")
    args = parser.parse_args()
    for item in args.set:
        name, value = item.split("=", 1)
        os.environ[name] = value
    settings = EncoderSettings()
    n = args.n or DEFAULT_N_OF_METHOD.get(args.method, 5)
    lines: list[str] = []

    def report(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    start = time.perf_counter()
    extractor, generator = load_models(settings)
    generation = generation_config(settings)
    pipeline = EncodingPipeline(extractor, generator, embedder_factory=load_sentence_embedder, generation=generation)
    pipeline.warm_up()
    sampler_id = getattr(pipeline.generator, "sampler_id", "?")
    report(
        f"# {args.method} n={n}, {' '.join(args.set) or 'defaults'}; sampler {sampler_id}, "
        f"{torch.get_num_threads()} threads; code at commit {code_commit()}; "
        f"loaded in {time.perf_counter() - start:.1f} s"
    )
    tally = [Tally()]
    instrument(pipeline, tally)
    options = EncodeOptions(args.method, n, 16, 0, 0)
    texts = instruction_texts("clevr_robot")
    prompt = prompts.generation_prompt(texts[0], METHODS[args.method].imagination.prompt)
    report(f"prompt: {len(extractor.tokenizer(extractor.render_prompt(prompt)).input_ids)} tokens")

    colds = []
    for text in texts[-args.cold :] if args.cold else []:
        tally[0] = Tally()
        begin = time.perf_counter()
        encoded = pipeline.run([text], options, Timings(), {})
        colds.append(time.perf_counter() - begin)
        for line in tally[0].lines(colds[-1], encoded, n):
            report(line)
    if colds:
        report(f"cold single request, median of {len(colds)}: {statistics.median(colds):.2f} s")

    if args.texts:
        tally[0] = Tally()
        begin = time.perf_counter()
        encoded = []
        chosen = texts[: args.texts]
        for offset in range(0, len(chosen), args.batch):
            encoded += pipeline.run(chosen[offset : offset + args.batch], options, Timings(), {})
        wall = time.perf_counter() - begin
        report(f"## {len(chosen)} CLEVR-Robot instructions in batches of {args.batch}")
        for line in tally[0].lines(wall, encoded, n):
            report(line)
        lengths = collections.Counter(len(extractor.tokenizer(d.initial + " " + d.terminal).input_ids) // 8 * 8
                                      for e in encoded for d in e.demos)  # fmt: skip
        report(f"  demo lengths (tokens, by 8): {dict(sorted(lengths.items()))}")
    if args.out:
        with args.out.open("a") as handle:
            handle.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
