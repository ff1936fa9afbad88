"""The trainer application: settings -> run store + scheduler -> routes."""

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from inclet.shared.http import service_app
from inclet.trainer.api.routes import api, health
from inclet.trainer.runs import RunManager, RunStore
from inclet.trainer.settings import TrainerSettings


def encoder_options(settings: TrainerSettings) -> dict[str, object]:
    """How workers talk to the encoder (the token stays out of run folders)."""
    return {
        "encoder_token": settings.encoder_token.get_secret_value() if settings.encoder_token else None,
        "encoder_timeout_s": settings.encoder_timeout_s,
    }


def create_app(settings: TrainerSettings) -> FastAPI:
    """The app; the scheduler starts with it and, on shutdown, checkpoints and stops running runs."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.manager = RunManager(
            RunStore(settings.runs_dir), max_concurrent=settings.max_concurrent_runs, encoder=encoder_options(settings)
        )
        app.state.manager.start()
        yield
        app.state.manager.close()

    return service_app(
        title="InCLET trainer",
        description="Trains PPO instruction-following policies conditioned on encoder task vectors.",
        lifespan=lifespan,
        settings=settings,
        routers=[health, api],
    )
