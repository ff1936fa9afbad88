"""Instruction sets encoded through a running encoder, in batches, with the demos behind them."""

from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from inclet.client import MAX_BATCH, EncodeOptions, EncoderClient
from inclet.envs.instructions import Instruction
from inclet.shared.schemas import DEMO_METHODS


def encode_sets(
    client: EncoderClient,
    sets: dict[str, list[Instruction]],
    method: str,
    options: dict[str, Any],
    on_batch: Callable[[int], None] = lambda encoded: None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Vectors of every set, and for demo methods the parse counts and each text's demos; `on_batch` hears how
    many instructions each request encoded."""
    vectors: dict[str, np.ndarray] = {}
    demos: dict[str, list[dict[str, Any]]] = {}
    parsed = total = 0
    with_demos = method in DEMO_METHODS
    request = EncodeOptions(method=method, return_demos=with_demos, **options)
    for split, sentences in sets.items():
        texts = [s.text for s in sentences]
        rows = []
        for start in range(0, len(texts), MAX_BATCH):
            response = client.encode_batch(texts[start : start + MAX_BATCH], request)
            for text, result in zip(texts[start : start + MAX_BATCH], response.results, strict=True):
                rows.append(result.vector)
                if with_demos:
                    parsed += result.demos_parsed
                    total += result.demos_parsed + result.demos_fallback
                    demos[text] = [asdict(d) for d in result.demos or []]
            on_batch(len(response.results))
        vectors[split] = np.asarray(rows, dtype=np.float64)
    extra = {"parse_rate": parsed / total if total else None, "demos": demos} if with_demos else {}
    return vectors, extra
