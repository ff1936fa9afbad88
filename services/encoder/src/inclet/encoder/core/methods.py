"""What each representation method computes: how its demonstrations are imagined and how its vector is read.

Which methods there are, and what they are to the services (demos, projection, default n), is the registry's
(`inclet.shared.methods`); this module defines how each of its `LLM_METHODS` is computed (`sentence` is the
sentence embedder's, the pipeline's own case), checked against the registry by a test. The paper's methods
(`inclet` and its ablations, `llm`, `llm-rp`, `sentence`) keep the paper's definition; methods that are not the
paper's have names of their own. Every field of a spec is part of the method's cache key.
"""

from dataclasses import dataclass
from typing import Literal

from inclet.encoder.backends.base import Sampling

SAMPLING_PRESETS: dict[str, Sampling] = {
    # The paper's: plain sampling at T=1 over the full vocabulary (chosen for an 8B model).
    "paper": Sampling(),
    # A 135M model at T=1 reaches deep into the tail and its states turn to noise; this keeps to its head.
    "focused": Sampling(temperature=0.7, top_p=0.9),
    # That, with the instruction's own words made likelier (+2 on their first tokens' logits): a small model keeps
    # a word it would otherwise rename (CLEVR-Robot's "cyan", measured in bench/representation_levers.md).
    "focused-copy": Sampling(temperature=0.7, top_p=0.9, copy_bias=2.0),
}


@dataclass(frozen=True)
class Imagination:
    """How a method's n demonstrations are imagined."""

    prompt: str = "a3"  # a key of prompts.GENERATION_PROMPTS; "a3" is the paper's (App. A.3)
    sampling: str = "paper"  # a key of SAMPLING_PRESETS
    on_topic: bool = False  # a demo counts only if it names one of the instruction's content words


@dataclass(frozen=True)
class MethodSpec:
    # None: no demonstrations; the instruction alone is read (`llm`, `llm-rp`).
    imagination: Imagination | None
    # Which tokens' states: the demos' arrows (the paper), the mean over each demo's terminal-state tokens, or that
    # mean as the generator's own forwards computed it while sampling the demo (its prompt as the context; final
    # layer only): no second pass over the extraction prompt. `sentence`: no LLM states at all; the sentence
    # embedder reads each demo's terminal state and the instruction (the LLM only imagines).
    read: Literal["arrow", "terminal", "generation", "sentence"] = "arrow"
    depth: float = 1.0  # layer as a share of the model's depth: 1.0 the final layer (after the final norm)
    fusion: Literal["mean", "last"] = "mean"
    projection: Literal["gaussian", "uniform"] | None = "gaussian"
    # Weight w of the state at the instruction's last token in the task prefix (same pass, same layer), mixed
    # into every demo's read: (read + w * instruction) / (1 + w). 0: the demos alone.
    task_weight: float = 0.0
    # Which layer the instruction's state comes from, as a share of the model's depth (None: the read's layer), and
    # how it is mixed: `raw` into every demo's read as above; `unit` into the demos' fused read, both parts at unit
    # length first, as (fused / |fused| + w * instruction / |instruction|): states of different layers differ in
    # scale (an inner layer's residual stream is not normalised).
    task_depth: float | None = None
    task_mix: Literal["raw", "unit"] = "raw"
    # Whether the fallbacks are read: when fewer than n samples counted within the sample budget, the rest of the
    # n are its samples that did not (off topic, unparsable). False: only the demos that counted are read (in the
    # extraction prompt and the fusion), the fallbacks only when none counted.
    read_fallbacks: bool = True
    # Restatements r: the LLM first says the instruction again in plain words r times (sampled, one line each);
    # each restatement that parses is imagined and read as the instruction is, and the vector is the mean over
    # the instruction and its restatements. 0: none (the instruction alone is imagined).
    restatements: int = 0


PAPER = Imagination()
# Not the paper's (chosen on train leave-one-out in bench/representation_levers.md): demos kept on the
# instruction's objects (a worked example, the instruction restated in the answer, focused sampling, off-topic
# samples drawn again), read as the mean state over each terminal state's tokens rather than at the arrow.
GROUNDED = Imagination(prompt="a3-example-restate", sampling="focused", on_topic=True)
# Not the paper's: the same, sampled with the copy bias (bench/representation_levers.md, "Keeping the
# instruction's words in the demos").
GROUNDED_COPY = Imagination(prompt="a3-example-restate", sampling="focused-copy", on_topic=True)
# Their fallbacks are left out of the read: most copy the worked example, the same two states for every
# instruction the model finds hard, which pulls those vectors together (bench/representation_levers.md).
GROUNDED_READ = {"read": "terminal", "read_fallbacks": False}
METHODS: dict[str, MethodSpec] = {
    "inclet": MethodSpec(PAPER),
    "inclet-last": MethodSpec(PAPER, fusion="last"),
    "inclet-norp": MethodSpec(PAPER, projection=None),
    "inclet-grounded": MethodSpec(GROUNDED, **GROUNDED_READ),
    "inclet-grounded-norp": MethodSpec(GROUNDED, **GROUNDED_READ, projection=None),
    # Not the paper's: the grounded demos' read with what the instruction itself says mixed in, where a small
    # model's demos rename an object or leave out a relation (`bench/vector_confusion.md`); w chosen on the
    # held-out phrasings of both envs (bench/representation_levers.md).
    "inclet-grounded-task": MethodSpec(GROUNDED, **GROUNDED_READ, projection=None, task_weight=0.25),
    # Not the paper's: the same with the instruction's state from a third of the way up the model, where a small
    # model's states still keep an instruction's wording near its surface (on CLEVR-Robot, its colours and
    # relation); chosen on both envs' held-out phrasings (bench/representation_levers.md).
    "inclet-grounded-inner": MethodSpec(
        GROUNDED, **GROUNDED_READ, projection=None, task_weight=0.25, task_depth=1 / 3, task_mix="unit"
    ),
    # Not the paper's: that read of demos sampled with the copy bias.
    "inclet-grounded-copy": MethodSpec(
        GROUNDED_COPY, **GROUNDED_READ, projection=None, task_weight=0.25, task_depth=1 / 3, task_mix="unit"
    ),
    # Not the paper's: that read with each terminal state's states taken from the forwards that sampled it, not from
    # a second pass over the extraction prompt (the instruction's own state as before, from the task prefix).
    "inclet-grounded-onepass": MethodSpec(
        GROUNDED_COPY,
        read="generation",
        read_fallbacks=False,
        projection=None,
        task_weight=0.25,
        task_depth=1 / 3,
        task_mix="unit",
    ),
    # Not the paper's: the LLM imagines, the sentence embedder reads. The mean embedding of the demos' terminal
    # states and the instruction's own embedding, both at unit length, summed (task_weight 1: the two weigh alike):
    # where the instruction's words do not name the end state, the demos' may (issue 52's hard split).
    "inclet-sentence": MethodSpec(
        GROUNDED_COPY, read="sentence", read_fallbacks=False, projection=None, task_weight=1.0, task_mix="unit"
    ),
    # Not the paper's: that, averaged over the instruction and two plain restatements of it by the LLM, each
    # imagined and read alike (issue 52's restatement lever).
    "inclet-restate-sentence": MethodSpec(
        GROUNDED_COPY,
        read="sentence",
        read_fallbacks=False,
        projection=None,
        task_weight=1.0,
        task_mix="unit",
        restatements=2,
    ),
    "llm": MethodSpec(None, projection=None),
    "llm-rp": MethodSpec(None),
}


def layer_index(spec: MethodSpec, num_layers: int) -> int:
    """The layer a spec reads, for a model of `num_layers` blocks (0 the embeddings, num_layers the final)."""
    return _layer_at(spec.depth, num_layers)


def task_layer_index(spec: MethodSpec, num_layers: int) -> int:
    """The layer a spec reads the instruction's own state at (`task_depth`, else the read's layer)."""
    return _layer_at(spec.depth if spec.task_depth is None else spec.task_depth, num_layers)


def _layer_at(depth: float, num_layers: int) -> int:
    return max(1, round(depth * num_layers))
