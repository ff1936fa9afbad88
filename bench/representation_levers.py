"""Which levers make InCLET vectors carry the task? Offline scores of every lever on one loaded model.

Generation levers (sampling, prompt, on-topic re-sampling, generator model) each imagine demonstrations through
the encoder's own core (`EncodingPipeline.imagine`); extraction levers (layer, arrow token vs the terminal
state's tokens, the paper's "four examples" wording, fusion, projection) are then read from the same demos, so
they cost one forward pass each. Scores are `inclet.trainer.vectors.quality.scores.scores` (the `evaluate-vectors`
command's), whose two train columns (leave-one-out, held-out phrasings) are the figures to choose a configuration on.

    python bench/representation_levers.py --env franka_kitchen --generation paper focused --seeds 0 1
    python bench/representation_levers.py --report      # the table from what was measured so far

Every result is appended to `bench/results/representation_levers/rows.jsonl` as it comes, and the demos of
each (env, generation, seed) are kept beside it, so a rerun resumes.
"""

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from inclet.encoder.backends.hf import TransformersLM, _token_ending_at
from inclet.encoder.backends.registry import load_sentence_embedder
from inclet.encoder.backends.sources import load_model
from inclet.encoder.core import prompts
from inclet.encoder.core.methods import GROUNDED, GROUNDED_COPY, Imagination
from inclet.encoder.core.pipeline import EncodingPipeline, GenerationConfig
from inclet.encoder.core.projection import project
from inclet.trainer.vectors.quality.scores import scores
from inclet.trainer.vectors.quality.sets import SETS, instruction_sets

OUT = Path(__file__).parent / "results" / "representation_levers"
N = 5
K = 16
ONE_NN_SCORES = ("1nn_train_loo", "1nn_train_held_out", "1nn_test", "1nn_novel")
# (distribution, k) of the projections scored for the final-layer mean reads; the first one for every read.
PROJECTIONS = [("gaussian", K), ("uniform", K), ("gaussian", 64), (None, 0)]
# Weights of the instruction's own state mixed into the demos' mean read (0.1: about one demo's share at n=10).
TASK_WEIGHTS = (0.1, 0.25, 0.5, 1.0)
# Robust fusions of an instruction's demos, mixed with its own state as `inclet-grounded-task` mixes the mean: an
# odd demo (off topic, a garbled state) pulls a mean, less so a median or a trimmed mean.
DEMO_FUSIONS = ("median", "trim1", "trim2", "soft20")
# Weights of an instruction's own state, from any layer, mixed into its demos' mean with both at unit length.
UNIT_MIX_WEIGHTS = (0.25, 0.5, 1.0)


def _config(**sampling: float) -> GenerationConfig:
    # 48 new tokens, as the main job encodes; whole sets decoded together for speed.
    return GenerationConfig(max_new_tokens=48, oversample=0.0, sampling_overrides=tuple(sampling.items()))


# name -> (generator model, its sampling dtype, how demos are imagined, generation settings)
GENERATIONS: dict[str, tuple[str, str, Imagination, GenerationConfig]] = {
    "paper": ("smollm2", "bfloat16", Imagination(), _config()),
    "paper-fp32": ("smollm2", "float32", Imagination(), _config()),
    "focused": ("smollm2", "bfloat16", Imagination(sampling="focused"), _config()),
    "min-p": ("smollm2", "bfloat16", Imagination(), _config(min_p=0.1)),
    "example": ("smollm2", "bfloat16", Imagination("a3-example", "focused"), _config()),
    "example-ontopic": ("smollm2", "bfloat16", Imagination("a3-example", "focused", on_topic=True), _config()),
    "paper-ontopic": ("smollm2", "bfloat16", Imagination(on_topic=True), _config()),
    "objects": ("smollm2", "bfloat16", Imagination("a3-objects", "focused"), _config()),
    "restate": ("smollm2", "bfloat16", Imagination("a3-restate", "focused"), _config()),
    "objects-restate": ("smollm2", "bfloat16", Imagination("a3-objects-restate", "focused"), _config()),
    "objects-restate-T0.3": ("smollm2", "bfloat16", Imagination("a3-objects-restate"), _config(temperature=0.3)),
    "restate-ontopic": ("smollm2", "bfloat16", Imagination("a3-restate", "focused", on_topic=True), _config()),
    "example-restate-ontopic": (
        "smollm2",
        "bfloat16",
        Imagination("a3-example-restate", "focused", on_topic=True),
        _config(),
    ),
    "example-ontopic-T0.3": ("smollm2", "bfloat16", Imagination("a3-example", on_topic=True), _config(temperature=0.3)),
    # The copy bias (+2 on the logits of the instruction's own words' first tokens): `inclet-grounded-copy`'s demos.
    "grounded-copy2": ("smollm2", "bfloat16", GROUNDED_COPY, _config()),
    "gemma-grounded": ("gemma3-270m", "bfloat16", GROUNDED, _config()),
    "grounded-fp32": ("smollm2", "float32", GROUNDED, _config()),
    "grounded-min-p": ("smollm2", "bfloat16", GROUNDED, _config(temperature=1.0, top_p=1.0, min_p=0.1)),
    "grounded-rep": ("smollm2", "bfloat16", GROUNDED, _config(repetition_penalty=1.3)),
    "grounded-min-p-rep": (
        "smollm2",
        "bfloat16",
        GROUNDED,
        _config(temperature=1.0, top_p=1.0, min_p=0.1, repetition_penalty=1.3),
    ),
}


class Models:
    """Each model loaded once; samplers of other dtypes share its weights."""

    def __init__(self) -> None:
        self._loaded: dict[str, object] = {}
        self._lms: dict[tuple[str, str], TransformersLM] = {}

    def lm(self, name: str, dtype: str = "bfloat16") -> TransformersLM:
        if (name, dtype) not in self._lms:
            if name not in self._loaded:
                self._loaded[name] = load_model(name, dtype=torch.float32, device="cpu")
            self._lms[name, dtype] = TransformersLM(
                self._loaded[name], generation_dtype=getattr(torch, dtype), share_batches=True
            )
        return self._lms[name, dtype]


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def imagine(models: Models, env: str, generation: str, seed: int, n: int = N) -> dict[str, dict]:
    """{instruction: {"demos": [...], "stats": [...]}} for every set, kept on disk."""
    suffix = "" if n == N else f"-n{n}"
    path = OUT / "demos" / f"{env}-{generation}-s{seed}{suffix}.json"
    if path.exists():
        return json.loads(path.read_text())
    model, dtype, imagination, config = GENERATIONS[generation]
    pipeline = EncodingPipeline(models.lm(model, dtype), embedder_factory=load_sentence_embedder, generation=config)
    texts = [s.text for sentences in instruction_sets(env, "none").values() for s in sentences]
    start = time.perf_counter()
    out = {}
    for begin in range(0, len(texts), 32):
        chunk = texts[begin : begin + 32]
        for text, (demos, stats) in zip(chunk, pipeline.imagine(chunk, n, seed, imagination), strict=True):
            out[text] = {"demos": [[d.initial, d.terminal, d.parsed] for d in demos], "stats": list(stats)}
    print(f"  imagined {len(texts)} x {n} demos ({generation}, seed {seed}) in {time.perf_counter() - start:.0f} s")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    return out


def demo_states(lm: TransformersLM, text: str, demos: list[prompts.DemoText], layers: list[int], wording: str):
    """Per layer: arrow states (n, d), mean states over each terminal state's tokens (n, d), the state at the
    instruction's last token in the task prefix (d,), and the mean state over the instruction's tokens (d,)."""
    extraction = prompts.extraction_text(text, demos)
    body = extraction.text
    if wording == "four":  # the paper's own wording, with the last demo as an `init->` query
        body = body.replace("Based on the given examples", f"Based on the given {len(demos) - 1} examples", 1)
        cut = len(body) - len(extraction.text)
        arrows = [a + cut for a in extraction.arrow_ends]
        body = body[: arrows[-1]]
    else:
        arrows = extraction.arrow_ends
    offsets = lm.tokenizer(body, return_offsets_mapping=True)["offset_mapping"]
    line_ends = [body.find("\n", a) if body.find("\n", a) >= 0 else len(body) for a in arrows]
    spans = [[e for s, e in offsets if e > s and s >= a and e <= end] for a, end in zip(arrows, line_ends, strict=True)]
    # The token holding the instruction's last character (with "?" it may merge with the prefix's ".").
    task_end = next(e for s, e in offsets if e > s and e >= extraction.instruction_end)
    task_start = extraction.instruction_end - len(text)
    task_span = [e for s, e in offsets if e > s and e > task_start and e <= task_end]
    ends = sorted({*arrows, *(e for span in spans for e in span), *task_span})
    out = {}
    per_layer = all_layer_states(lm, body, ends, layers)
    for layer in layers:
        states = dict(zip(ends, per_layer[layer], strict=True))
        arrow = np.stack([states[a] for a in arrows])
        terminal = np.stack([np.mean([states[e] for e in span], axis=0) if span else states[a]
                             for a, span in zip(arrows, spans, strict=True)])  # fmt: skip
        out[layer] = (arrow, terminal, states[task_end], np.mean([states[e] for e in task_span], axis=0))
    return out


@torch.inference_mode()
def all_layer_states(lm: TransformersLM, text: str, char_ends: list[int], layers: list[int]) -> dict[int, np.ndarray]:
    """`lm.hidden_states_at` for several layers from one forward pass (the study reads many)."""
    enc = lm.tokenizer(text, return_offsets_mapping=True)
    positions = [_token_ending_at(enc["offset_mapping"], end, text) for end in char_ends]
    out = lm.model.base_model(input_ids=torch.tensor([enc["input_ids"]]), output_hidden_states=True)
    stack = {layer: out.hidden_states[layer][0] for layer in layers if layer != lm.num_layers}
    stack[lm.num_layers] = out.last_hidden_state[0]  # after the final norm, as the backend reads it
    return {layer: stack[layer][positions].float().numpy() for layer in layers}


def record(row: dict) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with (OUT / "rows.jsonl").open("a") as f:
        f.write(json.dumps(row) + "\n")
    pairs = "  ".join(f"{name} {_pair(row, key)}" for name, key in zip(("LOO", "held-out", "test", "novel"),
                                                                      ONE_NN_SCORES, strict=True))  # fmt: skip
    print(f"  {row['method']:<44} {pairs}", flush=True)


def _pair(row: dict, key: str) -> str:
    """raw/standardised of one score ("-" in rows measured before the score existed)."""
    if key not in row["raw"]:
        return "-"
    return f"{row['raw'][key]:.2f}/{row['standardised'][key]:.2f}"


def run_baselines(models: Models, env: str, layers: list[int]) -> None:
    sets = instruction_sets(env, "none")
    labels = {s: np.array([i.task_index for i in v]) for s, v in sets.items()}
    lm = models.lm("smollm2")
    for layer in layers:
        theta = {
            s: np.stack([lm.hidden_states_at(i.text, [len(i.text)], layer)[0] for i in v]) for s, v in sets.items()
        }
        tag = "" if layer == lm.num_layers else f" layer {layer}"
        record({"env": env, "method": f"llm{tag}", **scores(theta, labels)})
        proj = {s: project(x, K, 0).astype(np.float64) for s, x in theta.items()}
        record({"env": env, "method": f"llm-rp{tag}", **scores(proj, labels)})
    sentence = load_sentence_embedder()
    vectors = {s: sentence.embed([i.text for i in v]).astype(np.float64) for s, v in sets.items()}
    record({"env": env, "method": "sentence", **scores(vectors, labels)})


def run_generation(
    models: Models, env: str, generation: str, seed: int, layers: list[int], extractor: str, n: int = N
) -> None:
    sets = instruction_sets(env, "none")
    labels = {s: np.array([i.task_index for i in v]) for s, v in sets.items()}
    imagined = imagine(models, env, generation, seed, n)
    lm = models.lm(extractor)
    parsed = sum(imagined[i.text]["stats"][0] for v in sets.values() for i in v)
    parse_rate = parsed / (n * sum(len(v) for v in sets.values()))
    topical = np.mean([prompts.mentions_task(prompts.DemoText(*d), i.text) for v in sets.values() for i in v
                       for d in imagined[i.text]["demos"]])  # fmt: skip
    states = {s: [demo_states(lm, i.text, [prompts.DemoText(*d) for d in imagined[i.text]["demos"]],
                              layers, "ours") for i in v] for s, v in sets.items()}  # fmt: skip
    final = lm.num_layers
    # The grounded methods' read (`read_fallbacks=False`): only the demos that counted, in the prompt and the mean;
    # a text without fallbacks reads as above.
    counted = {s: [_counted_states(lm, i.text, [prompts.DemoText(*d) for d in imagined[i.text]["demos"]], final, x)
                   for i, x in zip(v, states[s], strict=True)] for s, v in sets.items()}  # fmt: skip
    four = {s: [demo_states(lm, i.text, [prompts.DemoText(*d) for d in imagined[i.text]["demos"]], [final],
                            "four")[final] for i in v] for s, v in sets.items()}  # fmt: skip
    variants: dict[str, Callable] = {}
    for layer in layers:
        for read_index, read in enumerate(("arrow", "terminal")):
            for fusion in ("mean", "unit-mean"):
                variants[f"{read} L{layer} {fusion}"] = lambda s, layer=layer, r=read_index, f=fusion: _fuse(
                    [x[layer][r] for x in states[s]], f
                )
    variants[f"arrow L{final} mean four-examples"] = lambda s: _fuse([x[0] for x in four[s]], "mean")
    # The instruction's own state beside the demos' read: alone, concatenated (`inclet-grounded-task` at the
    # final layer), or mixed into the demos' mean at weight w (the same width, so standardising keeps w).
    task_reads: dict[str, Callable] = {}
    for layer in layers:
        task_reads[f"task L{layer}"] = lambda s, layer=layer: np.stack([x[layer][2] for x in states[s]])
    for layer in layers:
        task_reads[f"terminal L{final} + task L{layer} concat"] = lambda s, layer=layer: np.concatenate(
            [_fuse([x[final][1] for x in states[s]], "mean"), np.stack([x[layer][2] for x in states[s]])], axis=1
        )
    for weight in TASK_WEIGHTS:
        task_reads[f"terminal+task L{final} mix w={weight}"] = lambda s, w=weight: _mix(
            [x[final][1] for x in states[s]], [x[final][2] for x in states[s]], w
        )
    for weight in (0.0, 0.25):
        task_reads[f"terminal+task L{final} mix w={weight}, counted demos only"] = lambda s, w=weight: _mix(
            [x[1] for x in counted[s]], [x[2] for x in counted[s]], w
        )
    # The instruction's state from another layer than the demos' read: each part scaled to unit length first, as
    # the layers' states differ in scale (an inner layer's residual stream is not normalised).
    for layer in layers:
        for weight in UNIT_MIX_WEIGHTS:
            task_reads[f"terminal L{final} + task L{layer} unit mix w={weight}, counted demos only"] = (
                lambda s, layer=layer, w=weight: _unit_mix(
                    [x[1] for x in counted[s]], [x[layer][2] for x in states[s]], w
                )
            )
    # The same with the mean over the instruction's tokens, where a word the demos lose (a rare colour) keeps its
    # own token's state rather than what the last token remembers of it.
    for layer in layers:
        for weight in UNIT_MIX_WEIGHTS:
            task_reads[f"terminal L{final} + task-tokens L{layer} unit mix w={weight}, counted demos only"] = (
                lambda s, layer=layer, w=weight: _unit_mix(
                    [x[1] for x in counted[s]], [x[layer][3] for x in states[s]], w
                )
            )
    for fusion in DEMO_FUSIONS:
        task_reads[f"terminal+task L{final} mix w=0.25, {fusion} of the demos"] = lambda s, f=fusion: _mix(
            [x[final][1] for x in states[s]], [x[final][2] for x in states[s]], 0.25, f
        )
    base = {"env": env, "generation": generation, "seed": seed, "extractor": extractor, "parse_rate": parse_rate,
            "on_topic_rate": float(topical)}  # fmt: skip
    tag = f"{generation} s{seed}" + ("" if n == N else f" n={n}")
    for name, fuse in variants.items():
        theta = {s: fuse(s) for s in SETS}
        final_mean = name.startswith((f"arrow L{final} mean", f"terminal L{final} mean"))
        for projection, k in PROJECTIONS if final_mean else PROJECTIONS[:1]:
            if projection is None:
                vectors = theta
            else:
                vectors = {
                    s: project(x.astype(np.float32), k, 0, projection).astype(np.float64) for s, x in theta.items()
                }
            label = f"{projection or 'unprojected'}" + (f" k={k}" if projection and k != K else "")
            record({**base, "n": n, "method": f"{tag}: {name} {label}", "extraction": name, "projection": label,
                    **scores(vectors, labels)})  # fmt: skip
    for name, read in task_reads.items():
        vectors = {s: read(s).astype(np.float64) for s in SETS}
        record({**base, "n": n, "method": f"{tag}: {name} unprojected", "extraction": name,
                "projection": "unprojected", **scores(vectors, labels)})  # fmt: skip


def _mix(terminal: list[np.ndarray], task: list[np.ndarray], weight: float, fusion: str = "mean") -> np.ndarray:
    """Per instruction: (its demos' terminal reads fused + weight x its own state) / (1 + weight)."""
    fused = [_demo_fusion(t, fusion) for t in terminal]
    return np.stack([(f + weight * i) / (1 + weight) for f, i in zip(fused, task, strict=True)])


def _unit_mix(terminal: list[np.ndarray], task: list[np.ndarray], weight: float) -> np.ndarray:
    """Per instruction: the unit vector of its demos' mean read + weight x the unit vector of its own state."""
    return np.stack([_unit(t.mean(axis=0)) + weight * _unit(i) for t, i in zip(terminal, task, strict=True)])


def _counted_states(lm: TransformersLM, text: str, demos: list[prompts.DemoText], layer: int, read: dict):
    """`demo_states` at `layer` of the demos that counted; `read` (the text's states over all its demos) where
    those are all of them."""
    counted = prompts.counted_demos(demos)
    return read[layer] if len(counted) == len(demos) else demo_states(lm, text, counted, [layer], "ours")[layer]


def _demo_fusion(demos: np.ndarray, fusion: str) -> np.ndarray:
    """One instruction's demo reads (n, d) as one: their mean, their coordinate-wise median, the mean of all but
    the k least like the mean (`trimk`, cosine), or a mean weighted by exp(20 x cosine to the mean) (`soft20`)."""
    if fusion == "median":
        return np.median(demos, axis=0)
    likeness = _unit(demos) @ _unit(demos.mean(axis=0))
    if fusion.startswith("trim"):
        return demos[np.argsort(-likeness)[: len(demos) - int(fusion[4:])]].mean(axis=0)
    if fusion == "soft20":
        weights = np.exp(20 * (likeness - likeness.max()))
        return weights @ demos / weights.sum()
    return demos.mean(axis=0)


def _fuse(per_text: list[np.ndarray], fusion: str) -> np.ndarray:
    return np.stack([(_unit(h) if fusion == "unit-mean" else h).mean(axis=0) for h in per_text]).astype(np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=["franka_kitchen", "clevr_robot"], default="franka_kitchen")
    parser.add_argument("--generation", nargs="*", default=[], choices=list(GENERATIONS))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    parser.add_argument("--layers", nargs="*", type=int, default=[10, 15, 20, 30])
    parser.add_argument("--extractor", default="smollm2")
    parser.add_argument("--n", type=int, default=N, help="demonstrations per instruction")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--baselines", action="store_true", help="also score llm, llm-rp and sentence")
    parser.add_argument("--report", action="store_true", help="print the table of rows.jsonl and stop")
    args = parser.parse_args()
    if args.report:
        print(report())
        return
    torch.set_num_threads(args.threads)
    models = Models()
    if args.baselines:
        run_baselines(models, args.env, args.layers)
    for generation in args.generation:
        for seed in args.seeds:
            run_generation(models, args.env, generation, seed, args.layers, args.extractor, args.n)


def report() -> str:
    # A re-measured row replaces the earlier one of the same name in the same env.
    rows = list(
        {(r["env"], r["method"]): r for r in map(json.loads, (OUT / "rows.jsonl").read_text().splitlines())}.values()
    )
    lines = []
    for env in dict.fromkeys(r["env"] for r in rows):
        lines += [f"## {env}", "", "| representation | parsed | on topic | LOO raw/std | held-out phrasings raw/std | "
                  "1-NN test raw/std | 1-NN novel raw/std | centroid test std | centroid novel std | silhouette std |",
                  "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            if r["env"] != env:
                continue
            std = r["standardised"]
            parse = f"{r['parse_rate']:.2f} | {r['on_topic_rate']:.2f}" if "parse_rate" in r else "- | -"
            pairs = " | ".join(_pair(r, key) for key in ONE_NN_SCORES)
            lines.append(
                f"| {r['method']} | {parse} | {pairs} | "
                f"{std['centroid_test']:.2f} | {std['centroid_novel']:.2f} | {std['silhouette']:.2f} |"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
