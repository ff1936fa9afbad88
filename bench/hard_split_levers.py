"""Levers on the hard-phrasings split's selection part (issue 52): which reads of the LLM's imagined demos, by the
sentence embedder, place phrasings whose words do not name the task? And beside them, the LLM's own state at the
instruction's last token (`llm`) with and without the trailing punctuation the hard phrasings have.

The demos are the chosen demos (`inclet-grounded-copy`'s, which `inclet-sentence` and the one-pass method share),
fetched through a running encoder (`return_demos`; cached there once `evaluate-vectors` has encoded them). Every
variant is then computed here from the same demos with the encoder's own sentence embedder (MiniLM), and scored by
`evaluate-vectors`' scores, on the standardised vectors and on their first 16 principal components (as the policy
reads them). Configurations are chosen on the train instructions' held-out phrasings and the selection part only;
the evaluation part is never read here.

    python bench/hard_split_levers.py --encoder-url http://127.0.0.1:8765 --seed 0
    python bench/hard_split_levers.py --only-punctuation   # only `llm` as written and without its final stop
    python bench/hard_split_levers.py --methods inclet-restate-sentence   # registry methods, as the encoder reads
    python bench/hard_split_levers.py --report      # the table of every row measured so far

`--methods` scores registry methods as the encoder computes them, each row named with the encoder's generator:
against an encoder started with another model (`INCLET_ENCODER_MODEL=gemma3-270m`), the pairings of generator and
reader (`inclet-sentence`: MiniLM reads; `inclet-grounded-copy`: the LLM's own states).

Rows go to `bench/results/hard_split/levers.jsonl` as they come; `levers.md` is the table.
"""

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from inclet.client import MAX_BATCH, EncodeOptions, EncoderClient
from inclet.encoder.backends.registry import load_sentence_embedder
from inclet.encoder.core import prompts
from inclet.envs.instructions import hard_classes
from inclet.trainer.vectors.quality.scores import scores
from inclet.trainer.vectors.quality.sets import instruction_sets

OUT = Path(__file__).parent / "results" / "hard_split"
ENVS = ("clevr_robot", "franka_kitchen", "babyai_gotolocal")
DEMOS_OF = "inclet-grounded-copy"
COMPONENTS = 16
# Weight of the instruction's own embedding beside the demos' (both at unit length); inf: the instruction alone
# (`sentence`), 0: the demos alone. `inclet-sentence` is w=1 on the terminal read.
WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, float("inf"))
READS = ("terminal", "both states")


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def fetch_demos(client: EncoderClient, texts: list[str], seed: int) -> dict[str, list[prompts.DemoText]]:
    """Each text's demos as the chosen method imagines them (the encoder's cache, or imagined now)."""
    options = EncodeOptions(method=DEMOS_OF, seed=seed, return_demos=True)
    out = {}
    for start in range(0, len(texts), MAX_BATCH):
        chunk = texts[start : start + MAX_BATCH]
        for text, result in zip(chunk, client.encode_batch(chunk, options).results, strict=True):
            out[text] = [prompts.DemoText(d.initial, d.terminal, d.parsed) for d in result.demos or []]
    return out


def variants(embed: Callable[[list[str]], np.ndarray], demos: dict[str, list[prompts.DemoText]]):
    """{name: {text: vector}} of every read and weight."""
    texts = list(demos)
    own = dict(zip(texts, _unit(embed(texts)), strict=True))
    lines = {
        "terminal": {t: [d.terminal for d in prompts.counted_demos(ds)] for t, ds in demos.items()},
        "both states": {
            t: [f"{d.initial} Then: {d.terminal}" for d in prompts.counted_demos(ds)] for t, ds in demos.items()
        },  # fmt: skip
    }
    out = {}
    for read, per_text in lines.items():
        flat = [s for t in texts for s in per_text[t]]
        embedded = iter(embed(flat))
        means = {t: _unit(np.mean([next(embedded) for _ in per_text[t]], axis=0)) for t in texts}
        for w in WEIGHTS:
            if w == float("inf"):
                if read == READS[0]:
                    out["the instruction alone (sentence)"] = own
                continue
            out[f"{read} read, w={w:g}"] = {t: means[t] + w * own[t] for t in texts}
    return out


def unpunctuated(client: EncoderClient, texts: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """`llm` (the LLM's state at the instruction's last token) on each text as written and with its trailing
    punctuation stripped: the hard phrasings end with a stop or a question mark, the catalogue's never do."""
    out = {}
    for name, form in (("llm, as written", str), ("llm, trailing punctuation stripped", _stripped)):
        vectors = _encoded(client, [form(t) for t in texts], EncodeOptions(method="llm"))
        out[name] = dict(zip(texts, vectors, strict=True))
    return out


def _encoded(client: EncoderClient, texts: list[str], options: EncodeOptions) -> list[np.ndarray]:
    chunks = (texts[start : start + MAX_BATCH] for start in range(0, len(texts), MAX_BATCH))
    results = (r for chunk in chunks for r in client.encode_batch(chunk, options).results)
    return [np.asarray(r.vector, dtype=np.float64) for r in results]


def _stripped(text: str) -> str:
    return text.rstrip(" .?!")


def registry_methods(client: EncoderClient, texts: list[str], methods: list[str], seed: int):
    """{"method (generator)": {text: vector}}: each method's vectors as the encoder computes them."""
    generator = client.info().generator.split("/")[-1]
    out = {}
    for method in methods:
        vectors = _encoded(client, texts, EncodeOptions(method=method, seed=seed))
        out[f"{method} ({generator})"] = dict(zip(texts, vectors, strict=True))
    return out


def run(
    encoder_url: str,
    envs: list[str],
    seed: int,
    only_punctuation: bool = False,
    methods: list[str] = (),
    without: tuple[str, ...] = (),
) -> None:
    minilm = load_sentence_embedder()
    with EncoderClient(encoder_url) as client:
        for env in envs:
            sets = {name: v for name, v in instruction_sets(env, "selection").items() if name not in without}
            labels = {s: np.array([i.task_index for i in v]) for s, v in sets.items()}
            texts = list(dict.fromkeys(i.text for v in sets.values() for i in v))
            if methods:
                tables = registry_methods(client, texts, methods, seed)
            elif only_punctuation:
                tables = unpunctuated(client, texts)
            else:
                embed = lambda x: minilm.embed(x).astype(np.float64)  # noqa: E731
                tables = {**variants(embed, fetch_demos(client, texts, seed)), **unpunctuated(client, texts)}
            for name, table in tables.items():
                vectors = {s: np.stack([table[i.text] for i in v]) for s, v in sets.items()}
                row = {"env": env, "seed": seed, "lever": name, **scores(vectors, labels, COMPONENTS)}
                OUT.mkdir(parents=True, exist_ok=True)
                with (OUT / "levers.jsonl").open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(_line(row), flush=True)
    report()


def _line(row: dict) -> str:
    c = row["components"]
    return (f"{row['env']:<17} s{row['seed']} {row['lever']:<34} held-out {c['1nn_train_held_out']:.2f}  "
            f"hard {c['1nn_hard']:.2f}  test {c.get('1nn_test', float('nan')):.2f}")  # fmt: skip


def report() -> None:
    rows = [json.loads(line) for line in (OUT / "levers.jsonl").read_text().splitlines()]
    lines = ["# Levers on the hard split's selection part: the chosen demos read by the sentence embedder", "",
             "1-NN against the train instructions on the first 16 principal components (as the policy reads them) "
             "/ standardised. Chosen on held-out phrasings and the selection part; the evaluation part is not "
             "read. `python bench/hard_split_levers.py --report`.", ""]  # fmt: skip
    for env in dict.fromkeys(r["env"] for r in rows):
        kinds = [k for k in hard_classes(env)]
        lines += [f"## {env}", "", f"| lever | seed | held-out phrasings | test | {' | '.join(kinds)} | hard, all |",
                  "|---" * (len(kinds) + 5) + "|"]  # fmt: skip
        for r in (r for r in rows if r["env"] == env):
            cells = [_pair(r, "1nn_train_held_out"), _pair(r, "1nn_test"),
                     *(_pair(r, f"1nn_hard-{k}") for k in kinds), _pair(r, "1nn_hard")]  # fmt: skip
            lines.append(f"| {r['lever']} | {r['seed']} | {' | '.join(cells)} |")
        lines.append("")
    (OUT / "levers.md").write_text("\n".join(lines))
    print(f"wrote {OUT / 'levers.md'}")


def _pair(row: dict, key: str) -> str:
    if key not in row["components"]:
        return "-"
    return f"{row['components'][key]:.2f} / {row['standardised'][key]:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder-url", default="http://127.0.0.1:8765")
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--seed", type=int, default=0, help="Generation seed of the demos.")
    parser.add_argument("--report", action="store_true", help="Only write the table of the rows so far.")
    parser.add_argument("--only-punctuation", action="store_true", help="Only the `llm` rows, as written and "
                        "with the trailing punctuation stripped.")  # fmt: skip
    parser.add_argument("--methods", default="", help="Only these registry methods, comma-separated, as the "
                        "encoder computes them.")  # fmt: skip
    parser.add_argument("--without", default="", help="Sets not to score, comma-separated (`test,novel`: only what "
                        "the choice reads, for a slow generator).")  # fmt: skip
    args = parser.parse_args()
    if args.report:
        report()
    else:
        methods = [m for m in args.methods.split(",") if m]
        without = tuple(s for s in args.without.split(",") if s)
        run(args.encoder_url, args.envs.split(","), args.seed, args.only_punctuation, methods, without)


if __name__ == "__main__":
    main()
