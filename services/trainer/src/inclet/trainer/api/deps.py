"""Typed dependencies of the routes."""

from typing import Annotated

from fastapi import Depends, Request

from inclet.trainer.runs import RunManager
from inclet.trainer.settings import TrainerSettings


def _manager(request: Request) -> RunManager:
    return request.app.state.manager


def _settings(request: Request) -> TrainerSettings:
    return request.app.state.settings


ManagerDep = Annotated[RunManager, Depends(_manager)]
SettingsDep = Annotated[TrainerSettings, Depends(_settings)]
