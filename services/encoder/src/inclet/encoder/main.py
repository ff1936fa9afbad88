"""The encoder application: settings -> backend + cache -> core -> routes."""

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from inclet.encoder.api.routes import api, health
from inclet.encoder.backends.base import LanguageModel
from inclet.encoder.backends.registry import load_models, load_sentence_embedder, thread_count_setter
from inclet.encoder.core.admission import Admission
from inclet.encoder.core.cache import MemoryCache, RedisCache, TieredCache
from inclet.encoder.core.cpu import FreeCores
from inclet.encoder.core.encoder import InstructionEncoder, ModelThread
from inclet.encoder.core.pipeline import EncodingPipeline, GenerationConfig
from inclet.encoder.settings import EncoderSettings
from inclet.shared.http import service_app

log = logging.getLogger("inclet.encoder")


def build_cache(settings: EncoderSettings) -> TieredCache:
    remote = None
    if settings.redis_url:
        remote = RedisCache(
            settings.redis_url,
            ttl_s=settings.cache_ttl_s,
            connect_timeout_s=settings.redis_connect_timeout_s,
            timeout_s=settings.redis_timeout_s,
            probe_every_s=settings.redis_probe_s,
        )
    return TieredCache(MemoryCache(settings.memory_cache_items), remote)


def generation_config(settings: EncoderSettings) -> GenerationConfig:
    """The sampling settings that shape the demonstrations."""
    return GenerationConfig(
        max_new_tokens=settings.max_new_tokens,
        max_state_tokens=settings.max_state_tokens,
        sampling_overrides=settings.sampling_overrides(),
        samples_per_demo=settings.samples_per_demo,
        oversample=settings.oversample,
    )


def create_app(settings: EncoderSettings, *, lm: LanguageModel | None = None) -> FastAPI:
    """The app; the models are loaded at start-up (once per process) unless one is given (it then does both)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        free_cores = FreeCores(settings.torch_threads) if settings.adaptive_threads else None
        # loading, warm-up and every request's model work: all on this thread, each item (and each decode step
        # within it) on the cores free then
        fit_threads = thread_count_setter(free_cores.threads) if free_cores else None
        model_thread = ModelThread(fit_threads)
        loop = asyncio.get_running_loop()
        if lm is not None:
            extractor, generator = lm, None
        else:
            extractor, generator = await loop.run_in_executor(model_thread, load_models, settings, fit_threads)
        log.info("model %s (%s) loaded, hidden size %d", extractor.name, extractor.revision, extractor.hidden_size)
        if generator is not None:
            log.info(
                "generator %s (%s) loaded: it imagines, %s reads", generator.name, generator.revision, extractor.name
            )
        pipeline = EncodingPipeline(
            extractor, generator, embedder_factory=load_sentence_embedder, generation=generation_config(settings)
        )
        app.state.encoder = InstructionEncoder(
            pipeline,
            build_cache(settings),
            model_thread=model_thread,
            admission=Admission(settings.max_queued_samples),
            claim_ttl_s=settings.claim_ttl_s,
        )
        await loop.run_in_executor(model_thread, app.state.encoder.warm_up)
        yield
        app.state.encoder.close()
        if free_cores is not None:
            free_cores.close()

    return service_app(
        title="InCLET encoder",
        description="Natural-language instruction -> InCLET task representation (in-context learning embedding).",
        lifespan=lifespan,
        settings=settings,
        routers=[health, api],
    )
