"""Trainer service configuration, read from INCLET_TRAINER_* environment variables."""

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import SettingsConfigDict

from inclet.shared.settings import ServiceSettings


class TrainerSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="INCLET_TRAINER_", extra="ignore")

    runs_dir: Path = Field(Path("runs"), description="Folder holding one sub-folder per run.")
    encoder_url: str = Field("http://127.0.0.1:8000", description="Base URL of the encoder service.")
    encoder_token: SecretStr | None = Field(None, description="Bearer token for the encoder; unset: none sent.")
    encoder_deadline_s: float = Field(
        300.0, gt=0, description="How long one encoder request is retried (with backoff) before the run fails."
    )
    encoder_timeout_s: float = Field(600.0, gt=0, description="Timeout of one HTTP attempt to the encoder.")
    max_concurrent_runs: int = Field(1, ge=1, description="Runs trained at the same time; more are queued.")
    host: str = Field("127.0.0.1", description="Bind address of `inclet-trainer serve`.")
    port: int = Field(8100, ge=1, le=65535, description="Port of `inclet-trainer serve`.")
