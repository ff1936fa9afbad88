"""Backend selection by configuration: the only place that maps a setting to a backend class."""

from collections.abc import Callable
from pathlib import Path

import torch

from inclet.encoder.backends.base import Generator, LanguageModel, TextEmbedder
from inclet.encoder.settings import EncoderSettings


def load_language_model(
    settings: EncoderSettings, model: str | None = None, before_step: Callable[[], None] | None = None
) -> LanguageModel:
    """`model` (default: the settings' own) on the configured backend; `before_step` runs before each decode
    step (on the decoding thread)."""
    torch.set_num_threads(settings.torch_threads)
    if settings.backend == "transformers":
        from inclet.encoder.backends.hf import TransformersLM
        from inclet.encoder.backends.sources import load_model

        loaded = load_model(
            model or settings.model,
            dtype=getattr(torch, settings.dtype),
            device=settings.device,
            converted_dir=Path(settings.converted_model_dir).expanduser(),
        )
        return TransformersLM(
            loaded,
            max_batch_rows=settings.batch_rows,
            generation_dtype=generation_dtype(settings.generation_dtype, settings.device),
            decoder=settings.decoder,
            share_batches=settings.share_batches,
            before_step=before_step,
            max_new_tokens=settings.max_new_tokens,  # sizes llama.cpp's KV streams
        )
    raise ValueError(f"unknown backend {settings.backend!r}")


def generation_dtype(setting: str, device: str) -> torch.dtype:
    """The sampling dtype a setting names; `auto`: bfloat16 where the device multiplies in it natively."""
    if setting != "auto":
        return getattr(torch, setting)
    return torch.bfloat16 if device != "cpu" or _cpu_has_bfloat16() else torch.float32


def cpu_flags() -> frozenset[str]:
    """This CPU's instruction-set flags (Linux's /proc/cpuinfo; elsewhere none known)."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return frozenset(next((line.split(":", 1)[1].split() for line in cpuinfo if line.startswith("flags")), []))
    except OSError:
        return frozenset()


def _cpu_has_bfloat16() -> bool:
    """Whether this CPU has bfloat16 matrix instructions."""
    return not cpu_flags().isdisjoint({"avx512_bf16", "amx_bf16"})


def thread_count_setter(threads: Callable[[], int]) -> Callable[[], None]:
    """Sets torch's intra-op threads to `threads()` on the calling thread (OpenMP's count is per calling thread)."""

    def apply() -> None:
        wanted = threads()
        if torch.get_num_threads() != wanted:
            torch.set_num_threads(wanted)

    return apply


def load_models(
    settings: EncoderSettings, before_step: Callable[[], None] | None = None
) -> tuple[LanguageModel, Generator | None]:
    """(extractor, generator): the generator is None when the extractor also imagines (the paper's set-up)."""
    extractor = load_language_model(settings, before_step=before_step)
    if settings.generator_backend == "openai":
        from inclet.encoder.backends.openai_api import OpenAIGenerator

        assert settings.generator_url and settings.generator_model  # checked by the settings
        return extractor, OpenAIGenerator(
            settings.generator_url,
            settings.generator_model,
            extractor.render_prompt,  # the server's model is expected to share the extractor's chat template
            api_key=settings.generator_api_key,
            timeout_s=settings.generator_timeout_s,
            retries=settings.generator_retries,
            concurrency=settings.generator_concurrency,
            extra_body=settings.generator_extra_body,
            vocabulary=extractor,  # a copy bias names the extractor's token ids: the server must share them
        )
    if settings.generator_model in (None, settings.model):
        return extractor, None
    return extractor, load_language_model(settings, settings.generator_model, before_step)


def load_sentence_embedder() -> TextEmbedder:
    from inclet.encoder.backends.sentence import MiniLMEmbedder

    return MiniLMEmbedder()
