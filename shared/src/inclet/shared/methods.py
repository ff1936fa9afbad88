"""The one list of representation methods, and what each is to the services: which service computes it, whether
it imagines demonstrations (and how many by default), whether it ends with the random projection, and whether its
vector is a hidden-size embedding.

Both services read this module; neither keeps a list of its own. The encoder defines how each of its LLM methods
is computed (`inclet.encoder.core.methods`, keyed by `LLM_METHODS`); the trainer computes `LOCAL_METHODS` itself,
from the env's instruction catalogue, without the encoder.
"""

from dataclasses import dataclass
from typing import Literal

DEFAULT_N = 5  # the paper's n


@dataclass(frozen=True)
class MethodTraits:
    """What a method is to the services (not how it is computed: the encoder's `MethodSpec` says that)."""

    # What computes the vector: the encoder's LLM, the encoder's sentence embedder, or the trainer itself from the
    # env's instruction catalogue (no encoder needed).
    source: Literal["llm", "sentence", "catalogue"]
    demos: bool = False  # imagines demonstrations, so n and seed matter
    projected: bool = False  # ends with the random projection, so k and projection_seed matter
    # A hidden-size embedding (hundreds of dims): by default the policy reads it through a trainable linear layer
    # (paper §5.1); the other vectors enter its first layer as they are.
    embedding: bool = False
    default_n: int = DEFAULT_N  # demonstrations per instruction when a request gives none (demo methods)


# Where the paper leaves n open (the methods that are not its own), ten demos average out a small model's noisy
# imaginings: chosen on train leave-one-out, `bench/representation_levers.md`.
GROUNDED_N = 10

TRAITS: dict[str, MethodTraits] = {
    # The paper's InCLET and its ablations.
    "inclet": MethodTraits("llm", demos=True, projected=True),
    "inclet-last": MethodTraits("llm", demos=True, projected=True),
    "inclet-norp": MethodTraits("llm", demos=True, embedding=True),
    # Not the paper's: demos kept on the instruction's objects (`inclet.encoder.core.methods.GROUNDED`).
    "inclet-grounded": MethodTraits("llm", demos=True, projected=True, default_n=GROUNDED_N),
    "inclet-grounded-norp": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: that, with the instruction's own state from the same forward pass mixed in.
    "inclet-grounded-task": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: the same, the instruction's state from an inner layer (`inclet.encoder.core.methods`).
    "inclet-grounded-inner": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: that, with demos sampled with the instruction's own words made likelier.
    "inclet-grounded-copy": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: that read from the states of the forwards that sampled the demos (one pass).
    "inclet-grounded-onepass": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: the copy demos imagined by the LLM, their terminal states read by the sentence embedder.
    "inclet-sentence": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # Not the paper's: that, averaged over the instruction and the LLM's plain restatements of it.
    "inclet-restate-sentence": MethodTraits("llm", demos=True, embedding=True, default_n=GROUNDED_N),
    # The paper's baselines: the instruction alone, read by the LLM or a sentence encoder.
    "llm": MethodTraits("llm", embedding=True),
    "llm-rp": MethodTraits("llm", projected=True),
    "sentence": MethodTraits("sentence", embedding=True),
    # Not the paper's: the sentence embedding through the same random projection as InCLET, a 16-d control that
    # enters the policy the way `inclet` does.
    "sentence-rp": MethodTraits("sentence", projected=True),
    # The trainer's own, from the env's instruction catalogue.
    "onehot": MethodTraits("catalogue"),
    "oracle": MethodTraits("catalogue"),
}

METHOD_NAMES: tuple[str, ...] = tuple(TRAITS)
# What the encoder service computes (its `method` field), in this order.
ENCODER_METHODS: tuple[str, ...] = tuple(m for m, t in TRAITS.items() if t.source != "catalogue")
# What the encoder's LLM computes: the methods `inclet.encoder.core.methods.METHODS` defines.
LLM_METHODS = frozenset(m for m, t in TRAITS.items() if t.source == "llm")
# What the encoder's sentence embedder computes.
SENTENCE_METHODS = frozenset(m for m, t in TRAITS.items() if t.source == "sentence")
# Local to the trainer: computed from the env's instruction catalogue, no encoder needed.
LOCAL_METHODS = frozenset(m for m, t in TRAITS.items() if t.source == "catalogue")
DEMO_METHODS = frozenset(m for m, t in TRAITS.items() if t.demos)
PROJECTED_METHODS = frozenset(m for m, t in TRAITS.items() if t.projected)
EMBEDDING_METHODS = frozenset(m for m, t in TRAITS.items() if t.embedding)
# The methods whose default n is not the paper's.
DEFAULT_N_OF_METHOD: dict[str, int] = {m: t.default_n for m, t in TRAITS.items() if t.default_n != DEFAULT_N}


def default_n(method: str) -> int:
    """Demonstrations per instruction when a request gives none."""
    return DEFAULT_N_OF_METHOD.get(method, DEFAULT_N)
