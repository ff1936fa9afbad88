"""Typed dependencies of the routes. `async`, so that FastAPI calls them on the loop, not via a thread pool hop."""

from typing import Annotated

from fastapi import Depends, Request

from inclet.trainer.runs.ray_runs import RayRuns
from inclet.trainer.settings import TrainerSettings


async def _manager(request: Request) -> RayRuns:
    return request.app.state.manager


async def _settings(request: Request) -> TrainerSettings:
    return request.app.state.settings


ManagerDep = Annotated[RayRuns, Depends(_manager)]
SettingsDep = Annotated[TrainerSettings, Depends(_settings)]
