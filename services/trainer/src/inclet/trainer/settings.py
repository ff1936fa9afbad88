"""Trainer service configuration, read from INCLET_TRAINER_* environment variables."""

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class TrainerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="INCLET_TRAINER_", extra="ignore")

    runs_dir: Path = Field(Path("runs"), description="Folder holding one sub-folder per run.")
    encoder_url: str = Field("http://127.0.0.1:8000", description="Base URL of the encoder service.")
    encoder_token: SecretStr | None = Field(None, description="Bearer token for the encoder; unset: none sent.")
    encoder_deadline_s: float = Field(
        300.0, gt=0, description="How long one encoder request is retried (with backoff) before the run fails."
    )
    encoder_timeout_s: float = Field(600.0, gt=0, description="Timeout of one HTTP attempt to the encoder.")
    max_concurrent_runs: int = Field(1, ge=1, description="Runs trained at the same time; more are queued.")
    api_token: SecretStr | None = Field(None, description="Shared bearer token of this API; unset: no auth.")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="Largest accepted request body (413 above).")
    cors_origins: list[str] = Field(default_factory=list, description="Allowed CORS origins; empty: CORS off.")
    host: str = Field("127.0.0.1", description="Bind address of `inclet-trainer serve`.")
    port: int = Field(8100, ge=1, le=65535, description="Port of `inclet-trainer serve`.")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")
