"""Trainer service configuration, read from INCLET_TRAINER_* environment variables."""

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import SettingsConfigDict

from inclet.shared.settings import ServiceSettings
from inclet.trainer.vectors.connection import EncoderConnection


class TrainerSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="INCLET_TRAINER_", extra="ignore")

    runs_dir: Path = Field(
        Path("runs"), description="Folder of one sub-folder per run; on a Ray cluster, a path every node can write."
    )
    experiments_dir: Path | None = Field(
        None,
        description="Folder whose experiment folders (holding experiment.json, up to two levels down) the pages "
        "list, e.g. bench/results; unset: the runs folder.",
    )
    encoder_url: str = Field("http://127.0.0.1:8000", description="Base URL of the encoder service.")
    encoder_token: SecretStr | None = Field(None, description="Bearer token for the encoder; unset: none sent.")
    encoder_deadline_s: float = Field(
        300.0, gt=0, description="How long one encoder request is retried (with backoff) before the run fails."
    )
    encoder_timeout_s: float = Field(600.0, gt=0, description="Timeout of one HTTP attempt to the encoder.")
    ray_address: str | None = Field(
        None,
        description="Ray cluster to run on (`host:6379`, or `auto`); unset: RAY_ADDRESS, else a local Ray started "
        "by the trainer and stopped with it.",
    )
    ray_cpus: int | None = Field(
        None, ge=1, description="CPUs of the local Ray the trainer starts; unset: this machine's cores."
    )
    run_cpus: float | None = Field(
        None,
        gt=0,
        description="CPUs Ray reserves for each run; unset: one per physics thread or env process (n_envs), "
        "at most a node's CPUs.",
    )
    ray_namespace: str = Field("inclet-trainer", description="Ray namespace of the trainer's runs.")
    host: str = Field("127.0.0.1", description="Bind address of `inclet-trainer serve`.")
    port: int = Field(8100, ge=1, le=65535, description="Port of `inclet-trainer serve`.")

    def encoder(self, url: str | None = None) -> EncoderConnection:
        """The encoder connection these settings describe (`url`, when given, instead of `encoder_url`)."""
        return EncoderConnection(
            url=url or self.encoder_url,
            token=self.encoder_token,
            deadline_s=self.encoder_deadline_s,
            timeout_s=self.encoder_timeout_s,
        )
