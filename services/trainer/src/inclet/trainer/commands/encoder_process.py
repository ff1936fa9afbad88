"""An encoder for a command that needs one and was given none: `inclet-encoder serve` started beside it."""

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from inclet.shared.process import start_service
from inclet.trainer.outputs.terminal import progress


@contextmanager
def encoder_process(log_path: Path, defaults: dict[str, str] | None = None, timeout_s: float = 600.0) -> Iterator[str]:
    """Start `inclet-encoder serve` and wait until ready; `defaults` are INCLET_ENCODER_* values the caller's
    environment does not set (the model is SmolLM2 unless INCLET_ENCODER_MODEL says otherwise)."""
    env = {**(defaults or {}), **os.environ}
    with progress(desc="starting the encoder (loading the LLM)", bar_format="{desc}: {elapsed}") as spinner:
        service = start_service(
            "inclet-encoder", env, log_path=log_path, timeout_s=timeout_s, on_wait=lambda: spinner.update(0)
        )
    with service:
        yield service.url


@contextmanager
def encoder_unless_given(
    url: str | None, log_path: Path, needed: bool, defaults: dict[str, str]
) -> Iterator[str | None]:
    """`url` when given or when no encoder is `needed`; otherwise an embedded encoder's URL while it runs."""
    if url or not needed:
        yield url
        return
    with encoder_process(log_path, defaults) as started:
        yield started
