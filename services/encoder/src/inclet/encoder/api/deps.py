"""Typed dependencies of the routes."""

from typing import Annotated

from fastapi import Depends, Request

from inclet.encoder.core.encoder import InstructionEncoder
from inclet.encoder.settings import EncoderSettings


def _encoder(request: Request) -> InstructionEncoder:
    return request.app.state.encoder


def _settings(request: Request) -> EncoderSettings:
    return request.app.state.settings


EncoderDep = Annotated[InstructionEncoder, Depends(_encoder)]
SettingsDep = Annotated[EncoderSettings, Depends(_settings)]
