"""Where an encode's time goes, stage by stage, in process: the generator's prefill and decode steps, the sampling
rounds (and why samples were drawn again), and the extraction pass. One cold request first, then a set of
instructions encoded the way a run encodes them (batches of `--batch`), for any method.

    python bench/encoder_profile.py --method inclet-grounded-copy [--n N] [--texts 144] [--batch 64]
        [--set INCLET_ENCODER_X=value ...] [--out FILE]

With `--ab REF` the same work runs twice, in two processes loaded side by side: the encoder code of commit REF
(a git worktree put on PYTHONPATH) with `--ref-set` settings, and this checkout's with `--set`. The two take
turns request by request (the order swapped each time), so a host that speeds up or slows down does so for both;
each stage is printed with its ratio, this checkout's over REF's, and the cold request's ratio to plain
transformers sampling of 5 x 64 tokens measured in the same invocation.

    python bench/encoder_profile.py --ab b4781c2 --method inclet-grounded-copy --cold 5 --texts 144 --out FILE

Settings come from the environment like the service's (`INCLET_ENCODER_*`, or `--set`); nothing is cached.
"""

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# The source folders of the project's distributions, put on PYTHONPATH for the REF side of `--ab`.
SOURCES = ["services/encoder/src", "services/envs/src", "services/trainer/src", "shared/src", "clients/python/src"]


@dataclass
class Tally:
    """What the generator and the extractor did over one measured span."""

    forwards: list[tuple[int, int, float]] = field(default_factory=list)  # (rows, tokens fed, seconds)
    rounds: list[int] = field(default_factory=list)  # samples asked for in each sampling round
    verdicts: collections.Counter = field(default_factory=collections.Counter)  # what each sample came to
    sampled_tokens: int = 0
    extract: list[tuple[int, float]] = field(default_factory=list)  # (tokens, seconds)

    def figures(self, wall: float, encoded: list, n: int) -> dict:
        """The span's figures, as numbers (what `--ab` adds up and compares)."""
        prefill = [f for f in self.forwards if f[1] > f[0]]  # a forward that feeds more tokens than rows
        steps = [f for f in self.forwards if f[1] <= f[0]]
        kept = sum(n - e.demos_fallback for e in encoded)
        figures = {
            "instructions": len(encoded),
            "wall_s": wall,
            "prefill_forwards": len(prefill),
            "prefill_tokens": sum(t for _, t, _ in prefill),
            "prefill_s": sum(s for *_, s in prefill),
            "decode_forwards": len(steps),
            "decode_row_steps": sum(r for r, *_ in steps),
            "decode_s": sum(s for *_, s in steps),
            "rounds": len(self.rounds),
            "rows": sum(self.rounds),
            "sampled_tokens": self.sampled_tokens,
            "kept_demos": kept,
            "resampled": sum(e.demos_resampled for e in encoded),
            "fallbacks": sum(e.demos_fallback for e in encoded),
            "extract_passes": len(self.extract),
            "extract_tokens": sum(t for t, _ in self.extract),
            "extract_s": sum(s for _, s in self.extract),
        } | {f"samples_{verdict}": count for verdict, count in self.verdicts.items()}
        figures["rest_s"] = wall - figures["prefill_s"] - figures["decode_s"] - figures["extract_s"]
        return figures


def lines_of(f: dict, n: int) -> list[str]:
    """A span's figures as the single run prints them."""
    verdicts = {k.removeprefix("samples_"): v for k, v in f.items() if k.startswith("samples_")}
    steps, rows, decode = f["decode_forwards"], f["decode_row_steps"], f["decode_s"]
    return [
        f"wall {f['wall_s']:.2f} s for {f['instructions']} instruction(s), n={n}: "
        f"{f['wall_s'] / f['instructions']:.2f} s each",
        f"  prefill forwards: {f['prefill_forwards']}, {f['prefill_tokens']} tokens, {f['prefill_s']:.2f} s",
        f"  decode forwards: {steps}, {rows} row-steps (mean {rows / max(steps, 1):.1f} rows), {decode:.2f} s "
        f"({1e3 * decode / max(steps, 1):.1f} ms a forward, {1e3 * decode / max(rows, 1):.2f} ms a row-step)",
        f"  sampling rounds: {f['rounds']}, {f['rows']} samples, {f['sampled_tokens']} tokens; samples {verdicts}; "
        f"resampled {f['resampled']}, fallback {f['fallbacks']} of {n * f['instructions']} demos; "
        f"{f['rows'] / max(f['kept_demos'], 1):.2f} rows per kept demo",
        f"  extraction: {f['extract_passes']} passes, {f['extract_tokens']} tokens, {f['extract_s']:.2f} s",
        f"  rest (sampling, guide, tokenizer, bookkeeping): {f['rest_s']:.2f} s",
    ]


def _fed(request: dict) -> int:
    """Real (unpadded) tokens a forward request feeds."""
    mask = request.get("attention_mask")
    ids = request["input_ids"]
    return ids.numel() if mask is None else int(mask[:, -ids.shape[1] :].sum())


class Profiler:
    """The encoder's models loaded in process as the service loads them, every forward, sampling round and
    extraction pass of an encode counted."""

    def __init__(self, method: str, n: int) -> None:
        import torch
        from encoder_latency import code_commit  # this folder's: the commit of the encoder code imported

        from inclet.encoder.backends.registry import load_models, load_sentence_embedder
        from inclet.encoder.core.pipeline import EncodeOptions, EncodingPipeline
        from inclet.encoder.main import generation_config
        from inclet.encoder.settings import EncoderSettings

        start = time.perf_counter()
        settings = EncoderSettings()
        extractor, generator = load_models(settings)
        self.pipeline = EncodingPipeline(
            extractor, generator, embedder_factory=load_sentence_embedder, generation=generation_config(settings)
        )
        self.pipeline.warm_up()
        self.n, self.method = n, method
        self.options = EncodeOptions(method, n, 16, 0, 0)
        self.header = (
            f"sampler {getattr(self.pipeline.generator, 'sampler_id', '?')}, {torch.get_num_threads()} threads; "
            f"code at commit {code_commit()}; loaded in {time.perf_counter() - start:.1f} s"
        )
        self.tally = Tally()
        self._instrument()

    def run(self, texts: list[str]) -> tuple[dict, list]:
        """Encode `texts` in one call, as one request does: its figures and the encoded results."""
        from inclet.encoder.core.pipeline import Timings

        self.tally = Tally()
        begin = time.perf_counter()
        encoded = self.pipeline.run(texts, self.options, Timings(), {})
        return self.tally.figures(time.perf_counter() - begin, encoded, self.n), encoded

    def _instrument(self) -> None:
        """Route the generator's forwards, the sampling rounds and the extraction passes through `self.tally`."""
        from inclet.encoder.core import prompts

        pipeline = self.pipeline
        sampler = pipeline.generator.sampler
        many = getattr(sampler, "forward_many", None)

        def timed_many(requests: list[dict]) -> list:
            start = time.perf_counter()
            out = many(requests)
            elapsed = time.perf_counter() - start
            rows = sum(len(r["input_ids"]) for r in requests)
            self.tally.forwards.append((rows, sum(_fed(r) for r in requests), elapsed))
            return out

        if many is not None:
            sampler.forward_many = timed_many
        sample, hidden = pipeline._sample, pipeline.extractor.hidden_states_at

        def counted_sample(texts: list[str], seeds: list[int], imagination, **kwargs: object) -> list:
            self.tally.rounds.append(len(texts))
            generations = sample(texts, seeds, imagination, **kwargs)
            for text, g in zip(texts, generations, strict=True):
                self.tally.sampled_tokens += g.n_tokens
                demo = prompts.parse_demo(g.text)
                if not g.complete:
                    verdict = "abandoned"
                elif demo is None:
                    verdict = "unparsable"
                elif imagination.on_topic and not prompts.mentions_task(demo, text):
                    verdict = "off-topic"
                else:
                    verdict = "counted"
                self.tally.verdicts[verdict] += 1
            return generations

        def timed_hidden(text: str, *args: object, **kwargs: object):
            start = time.perf_counter()
            out = hidden(text, *args, **kwargs)
            self.tally.extract.append((len(pipeline.extractor.token_ends(text)), time.perf_counter() - start))
            return out

        pipeline._sample = counted_sample
        pipeline.extractor.hidden_states_at = timed_hidden


def clevr_texts() -> list[str]:
    from inclet.envs.instructions import instruction_texts

    return instruction_texts("clevr_robot")


def default_n(method: str) -> int:
    from inclet.shared.schemas import DEFAULT_N_OF_METHOD

    return DEFAULT_N_OF_METHOD.get(method, 5)


def apply_settings(items: list[str]) -> None:
    for item in items:
        name, value = item.split("=", 1)
        os.environ[name] = value


def single(args: argparse.Namespace, report) -> None:
    """One implementation: the cold requests, then the set in batches."""
    apply_settings(args.set)
    n = args.n or default_n(args.method)
    profiler = Profiler(args.method, n)
    report(f"# {args.method} n={n}, {' '.join(args.set) or 'defaults'}; {profiler.header}")
    texts = clevr_texts()
    colds = []
    for text in texts[-args.cold :] if args.cold else []:
        figures, _ = profiler.run([text])
        colds.append(figures["wall_s"])
        for line in lines_of(figures, n):
            report(line)
    if colds:
        report(f"cold single request, median of {len(colds)}: {statistics.median(colds):.2f} s")
    if args.texts:
        chosen, total, encoded = texts[: args.texts], collections.Counter(), []
        for offset in range(0, len(chosen), args.batch):
            figures, batch = profiler.run(chosen[offset : offset + args.batch])
            total.update(figures)
            encoded += batch
        report(f"## {len(chosen)} CLEVR-Robot instructions in batches of {args.batch}")
        for line in lines_of(dict(total), n):
            report(line)
        tokenizer = profiler.pipeline.extractor.tokenizer
        lengths = collections.Counter(len(tokenizer(d.initial + " " + d.terminal).input_ids) // 8 * 8
                                      for e in encoded for d in e.demos)  # fmt: skip
        report(f"  demo lengths (tokens, by 8): {dict(sorted(lengths.items()))}")


def worker(args: argparse.Namespace) -> None:
    """One side of `--ab`: loads once, then encodes each JSON list of texts read from stdin and answers with its
    figures as one JSON line."""
    apply_settings(args.set)
    profiler = Profiler(args.method, args.n or default_n(args.method))
    print(json.dumps({"header": profiler.header}), flush=True)
    for line in sys.stdin:
        figures, _ = profiler.run(json.loads(line))
        print(json.dumps(figures), flush=True)


class Side:
    """A worker process of `--ab`."""

    def __init__(
        self, name: str, method: str, settings: list[str], pythonpath: str | None, args: argparse.Namespace
    ) -> None:
        env = dict(os.environ)
        if pythonpath is not None:
            env["PYTHONPATH"] = pythonpath
        command = [sys.executable, __file__, "--worker", "--method", method]
        command += ["--n", str(args.n)] if args.n else []
        command += [part for item in settings for part in ("--set", item)]
        self.name = name
        self.process = subprocess.Popen(command, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.header = json.loads(self._read())["header"]
        self.totals: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.colds: list[float] = []

    def _read(self) -> str:
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"the {self.name} worker exited (code {self.process.wait()}); its errors are above")
        return line

    def run(self, texts: list[str], span: str) -> dict:
        self.process.stdin.write(json.dumps(texts) + "\n")
        self.process.stdin.flush()
        figures = json.loads(self._read())
        self.totals[span].update(figures)
        if span == "cold":
            self.colds.append(figures["wall_s"])
        return figures

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


# The stages compared by `--ab`, and how each is read from a span's figures.
STAGES = {
    "wall (s)": lambda f: f["wall_s"],
    "decode forwards (s)": lambda f: f["decode_s"],
    "prefill forwards (s)": lambda f: f["prefill_s"],
    "extraction (s)": lambda f: f["extract_s"],
    "rest (s)": lambda f: f["rest_s"],
    "decode row-steps": lambda f: f["decode_row_steps"],
    "rows drawn": lambda f: f["rows"],
    "rows per kept demo": lambda f: f["rows"] / max(f["kept_demos"], 1),
    "samples abandoned": lambda f: f.get("samples_abandoned", 0),
    "samples off topic": lambda f: f.get("samples_off-topic", 0),
    "samples unparsable": lambda f: f.get("samples_unparsable", 0),
    "sampled tokens": lambda f: f["sampled_tokens"],
    "extraction tokens": lambda f: f["extract_tokens"],
    "fallback demos": lambda f: f["fallbacks"],
}


def ab(args: argparse.Namespace, report) -> None:
    """REF's encoder code against this checkout's, on the same host, taking turns."""
    from encoder_latency import plain_generate_s

    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", args.ab], capture_output=True, text=True)
    if commit.returncode:
        raise SystemExit(f"--ab: {args.ab!r} is not a commit of this repository: {commit.stderr.strip()}")
    n = args.n or default_n(args.method)
    texts = clevr_texts()
    with tempfile.TemporaryDirectory(prefix="encoder-ab-") as folder:
        tree = Path(folder) / "ref"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), args.ab], check=True,
                       capture_output=True)  # fmt: skip
        try:
            reference = plain_generate_s("smollm2")
            ref_method = args.ref_method or args.method
            path = os.pathsep.join(str(tree / s) for s in SOURCES)
            ref = Side(f"REF {commit.stdout.strip()}", ref_method, args.ref_set, path, args)
            new = Side("this checkout", args.method, args.set, None, args)
            report(f"# --ab {args.ab}: n={n}, host {os.cpu_count()} cores")
            report(f"REF {ref_method} ({' '.join(args.ref_set) or 'defaults'}): {ref.header}")
            report(f"NEW {args.method} ({' '.join(args.set) or 'defaults'}): {new.header}")
            report(f"plain transformers sampling, 5 x 64 tokens, same host: {reference:.2f} s")
            work = [("cold", [t]) for t in texts[-args.cold :]] if args.cold else []
            chosen = texts[: args.texts]
            work += [("set", chosen[i : i + args.batch]) for i in range(0, len(chosen), args.batch)]
            for turn, (span, batch) in enumerate(work):
                for side in (ref, new) if turn % 2 == 0 else (new, ref):
                    f = side.run(batch, span)
                    print(f"  {side.name}, {span} of {len(batch)}: {f['wall_s']:.2f} s", flush=True)
            for side in (ref, new):
                side.close()
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)
    for span, title in (("cold", f"one cold request (sum of {args.cold})"), ("set", f"{len(chosen)} instructions")):
        if not ref.totals[span]:
            continue
        report(f"\n## {title}, batches of {args.batch if span == 'set' else 1}\n")
        report("| stage | REF | NEW | NEW / REF |\n|---|---|---|---|")
        for stage, read in STAGES.items():
            before, after = read(ref.totals[span]), read(new.totals[span])
            ratio = f"{after / before:.2f}" if before else "-"
            report(f"| {stage} | {before:,.2f} | {after:,.2f} | {ratio} |")
    if ref.colds:
        before, after = statistics.median(ref.colds), statistics.median(new.colds)
        report(
            f"\ncold request, median: REF {before:.2f} s ({before / reference:.2f} x plain sampling), "
            f"NEW {after:.2f} s ({after / reference:.2f} x plain sampling); NEW / REF {after / before:.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="inclet-grounded-copy")
    parser.add_argument("--n", type=int, help="demos per instruction (default: the method's)")
    parser.add_argument("--texts", type=int, default=144, help="CLEVR-Robot instructions in the set run")
    parser.add_argument("--batch", type=int, default=64, help="instructions per request in the set run")
    parser.add_argument("--cold", type=int, default=3, help="single cold requests (different instructions)")
    parser.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="encoder setting")
    parser.add_argument("--ab", metavar="REF", help="compare with the encoder code of commit REF, taking turns")
    parser.add_argument("--ref-set", action="append", default=[], metavar="VAR=VALUE", help="REF's settings")
    parser.add_argument("--ref-method", help="REF's method (default: --method)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help="also append the figures to this file")
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    lines: list[str] = []

    def report(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    (ab if args.ab else single)(args, report)
    if args.out:
        with args.out.open("a") as handle:
            handle.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
