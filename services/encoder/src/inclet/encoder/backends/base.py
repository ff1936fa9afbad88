"""The backend interface: what the core needs from a language model, and nothing about HTTP or prompts."""

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Sampling:
    """How the next token is drawn from the logits, applied in this order (as transformers does, the copy bias
    first, as a logit bias): copy bias on the row's copy words, repetition penalty on the row's own generated
    tokens, temperature, then the top-k, top-p (nucleus) and min-p cuts. The defaults are plain sampling over the
    full vocabulary at T=1 (the paper's setting)."""

    temperature: float = 1.0
    top_k: int = 0  # 0: no cut
    top_p: float = 1.0
    min_p: float = 0.0
    repetition_penalty: float = 1.0
    # Added to the logits of the tokens that start each of the row's copy words (`Generator.generate`), so that
    # a small model keeps a word of its prompt it would otherwise rename. 0: none.
    copy_bias: float = 0.0

    @property
    def id(self) -> str:
        """A short stable name of these settings, for cache keys."""
        plain = f"T{self.temperature:g}-k{self.top_k}-p{self.top_p:g}-m{self.min_p:g}-r{self.repetition_penalty:g}"
        return plain + (f"-c{self.copy_bias:g}" if self.copy_bias else "")  # unbiased keys as before the field


@dataclass(frozen=True)
class Generation:
    text: str
    n_tokens: int  # tokens decoded: sampled or written, and a final end of sequence (the order rows finish in)
    complete: bool = True  # False: cut short by `abandon`, not a finished sample
    # With `GenerationRequest.keep_states`: the final layer's state (after the final norm) of each token of the
    # completion as the forward that fed it computed it, [tokens, hidden size] float32 (NaN for a token never fed:
    # the last one, or one fed together with others), the completion's tokens, and where each ends in `text`
    # (character offsets).
    states: np.ndarray | None = None
    tokens: tuple[int, ...] = ()
    token_ends: tuple[int, ...] = ()


class Guide(Protocol):
    """Keeps samples to a line-based format. Called after each sampled token with the text so far and the number
    of tokens sampled since the guide last wrote text (or since the start): False, keep sampling; True, stop; a
    string, write it for the model, then ask again.

    It decides only at the end of a line, or once `max_line_tokens` tokens were sampled since its last write: a
    backend that samples in chunks (a remote server with `stop` and `max_tokens`) may ask it only then."""

    max_line_tokens: int

    def __call__(self, text: str, sampled: int) -> bool | str: ...


@dataclass(frozen=True)
class GenerationRequest:
    """What a generator is asked: one completion per prompt (a user message; the backend applies any chat
    template).

    `prompt_head` is text every prompt starts with (a template before its variable part): a backend may compute it
    once and reuse it. `response_prefix` (one for all rows, or one per row) is written as the start of the model's
    answer; returned texts include it. `guide` says, as a row grows, whether it goes on, stops, or gets text
    written for it. A row also stops at end of sequence or after `max_new_tokens` tokens (sampled or written).

    Whenever rows finish, `abandon(finished)` (finished[i]: row i's text, or None while it runs) may name running
    rows whose result is no longer needed: they stop at once and come back with `complete=False`.

    `copy_words` (one list per row, or none) are the words whose first tokens `sampling.copy_bias` raises in that
    row; a backend that cannot bias its logits raises `SamplingUnsupported` for a copy bias.

    `keep_states`: return each row's final-layer states from the forwards that sampled it (`Generation.states`),
    so that a read of the completion needs no second pass; a backend that cannot raises `SamplingUnsupported`.

    Row i's random draws come from seeds[i] alone. (Its logits may still vary in the last bits with the batch's
    shape, so callers that need exact reproducibility keep batch shapes fixed.)
    """

    prompts: Sequence[str]
    seeds: Sequence[int]
    max_new_tokens: int
    sampling: Sampling
    guide: Guide
    response_prefix: str | Sequence[str] = ""
    prompt_head: str = ""
    abandon: Callable[[list[str | None]], Iterable[int]] | None = None
    copy_words: Sequence[Sequence[str]] = ()
    keep_states: bool = False

    @property
    def prefixes(self) -> list[str]:
        """Each row's response prefix."""
        if isinstance(self.response_prefix, str):
            return [self.response_prefix] * len(self.prompts)
        return list(self.response_prefix)


class Generator(Protocol):
    """What imagines the demonstrations: a causal LM in process, or a server (see `backends.registry`)."""

    name: str
    revision: str
    backend: str
    sampler_id: str  # what else shapes the samples (e.g. the sampling dtype, the server); part of cache keys

    def status(self) -> str | None:
        """None when it can generate now, else why not (a server that does not answer)."""
        ...

    def generate(self, request: "GenerationRequest") -> list[Generation]:
        """Sample one completion per prompt of `request`, as it says (`GenerationRequest`)."""
        ...


class LanguageModel(Generator, Protocol):
    """A frozen causal LM in process: it can imagine, and it exposes its hidden states (the extractor).

    Adding a backend means implementing this (or `Generator` alone, for generation) and registering it in
    `backends.registry`.
    """

    hidden_size: int
    num_layers: int  # transformer blocks; hidden_states_at(layer=...) takes 0..num_layers

    def render_prompt(self, prompt: str, response_prefix: str = "") -> str:
        """The prompt as the model reads it (its chat template applied), for generators that take raw text."""
        ...

    def hidden_states_at(self, text: str, char_ends: Sequence[int], layer: int = -1) -> np.ndarray:
        """Hidden states of one layer, shape (len(char_ends), hidden_size), float32.

        `layer` indexes the stack of states as transformers numbers it: 0 the embeddings, `num_layers` (or -1,
        the default) the final layer after the final norm. Row j is the state at the token that ends exactly at
        character offset char_ends[j]; a token that straddles that offset is an error (`TokenBoundaryError`),
        never silently another position.
        """
        ...

    def token_ends(self, text: str) -> list[int]:
        """The character offset at which each token of `text` ends (offsets `hidden_states_at` accepts)."""
        ...


class TextEmbedder(Protocol):
    """A sentence encoder (the `sentence` method)."""

    name: str
    revision: str
    dim: int

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Shape (len(texts), dim), float32."""
        ...


class GeneratorUnavailable(RuntimeError):
    """The generator (a server) cannot be reached or refused the work; the message says why."""


class Vocabulary(Protocol):
    """A model's token ids, for a copy bias sent to another process (a generator server's `logit_bias`)."""

    def word_start_ids(self, words: Sequence[str]) -> list[int]:
        """The tokens that start `words` as the model may write them."""

    def token_text(self, token_id: int) -> str:
        """The text of one token."""


class SamplingUnsupported(ValueError):
    """The generator has no way to apply a sampling setting a method asks for; the message says which."""


class TokenBoundaryError(ValueError):
    """A requested character offset falls inside a token."""
