"""Typed dependencies of the routes. `async`, so that FastAPI calls them on the loop, not via a thread pool hop."""

from typing import Annotated

from fastapi import Depends, Request

from inclet.encoder.core.encoder import InstructionEncoder
from inclet.encoder.settings import EncoderSettings


async def _encoder(request: Request) -> InstructionEncoder:
    return request.app.state.encoder


async def _settings(request: Request) -> EncoderSettings:
    return request.app.state.settings


EncoderDep = Annotated[InstructionEncoder, Depends(_encoder)]
SettingsDep = Annotated[EncoderSettings, Depends(_settings)]
