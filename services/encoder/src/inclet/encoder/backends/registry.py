"""Backend selection by configuration: the only place that maps a setting to a backend class."""

import torch

from inclet.encoder.backends.base import LanguageModel, TextEmbedder
from inclet.encoder.settings import EncoderSettings


def load_language_model(settings: EncoderSettings) -> LanguageModel:
    torch.set_num_threads(settings.torch_threads)
    if settings.backend == "transformers":
        from inclet.encoder.backends.hf import TransformersLM
        from inclet.encoder.backends.sources import load_model

        loaded = load_model(settings.model, dtype=getattr(torch, settings.dtype), device=settings.device)
        return TransformersLM(
            loaded, max_batch_rows=settings.batch_rows, generation_dtype=getattr(torch, settings.generation_dtype)
        )
    raise ValueError(f"unknown backend {settings.backend!r}")


def load_sentence_embedder() -> TextEmbedder:
    from inclet.encoder.backends.sentence import MiniLMEmbedder

    return MiniLMEmbedder()
