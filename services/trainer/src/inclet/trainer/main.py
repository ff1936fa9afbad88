"""The trainer application: settings -> run store + Ray scheduler -> routes, and the pages under /ui/."""

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from inclet.shared.http import service_app
from inclet.trainer.api.routes import api, health
from inclet.trainer.runs.ray_runs import RayRuns
from inclet.trainer.runs.store import RunStore
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.web import routes as web


def create_app(settings: TrainerSettings) -> FastAPI:
    """The app; Ray starts (or is joined) with it and, on shutdown, a local Ray's runs are checkpointed and stopped."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.manager = RayRuns(RunStore(settings.runs_dir), settings.encoder(), settings)
        app.state.manager.start()
        yield
        app.state.manager.close()

    app = service_app(
        title="InCLET trainer",
        description="Trains PPO instruction-following policies conditioned on encoder task vectors; every run is "
        "a Ray actor, on a local Ray or a cluster.",
        lifespan=lifespan,
        settings=settings,
        routers=[health, api],
        own_auth_prefixes=(web.PREFIX + "/",),  # the pages check the token themselves, via a session cookie
    )
    web.mount(app)
    return app
