"""The backend interface: what the core needs from a language model, and nothing about HTTP or prompts."""

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Generation:
    text: str
    n_tokens: int
    complete: bool = True  # False: cut short by `abandon`, not a finished sample


class LanguageModel(Protocol):
    """A frozen causal LM that can sample text and expose final-layer hidden states.

    Adding a backend (llama.cpp, vLLM, a remote OpenAI-compatible generator paired with a local model for
    hidden states, ...) means implementing this and registering it in `backends.registry`.
    """

    name: str
    revision: str
    hidden_size: int
    backend: str
    sampler_id: str  # what else shapes the samples (e.g. the sampling dtype); part of cache keys

    def generate(
        self,
        prompts: Sequence[str],
        seeds: Sequence[int],
        *,
        max_new_tokens: int,
        temperature: float,
        guide: Callable[[str], bool | str],
        response_prefix: str = "",
        prompt_head: str = "",
        abandon: Callable[[list[str | None]], Iterable[int]] | None = None,
    ) -> list[Generation]:
        """Sample one completion per prompt (a user message; the backend applies any chat template).

        `prompt_head` is text every prompt starts with (a template before its variable part): a backend may
        compute it once and reuse it.
        `response_prefix` is written as the start of the model's answer; returned texts include it. After each
        token, `guide(text_so_far)` says what comes next: False, keep sampling; True, stop; a string, write it
        (then ask again). A row also stops at end of sequence or after max_new_tokens tokens.

        Whenever rows finish, `abandon(finished)` (finished[i]: row i's text, or None while it runs) may name
        running rows whose result is no longer needed: they stop at once and come back with `complete=False`.

        Row i's random draws come from seeds[i] alone. (Its logits may still vary in the last bits with the
        batch's shape, so callers that need exact reproducibility keep batch shapes fixed.)
        """
        ...

    def hidden_states_at(self, text: str, char_ends: Sequence[int]) -> np.ndarray:
        """Final-layer hidden states, shape (len(char_ends), hidden_size), float32.

        Row j is the state at the token that ends exactly at character offset char_ends[j]; a token that
        straddles that offset is an error (`TokenBoundaryError`), never silently another position.
        """
        ...


class TextEmbedder(Protocol):
    """A sentence encoder (the `sentence` method)."""

    name: str
    revision: str
    dim: int

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Shape (len(texts), dim), float32."""
        ...


class TokenBoundaryError(ValueError):
    """A requested character offset falls inside a token."""
