"""How the trainer reaches the encoder: one model, resolved once from the service's settings, used by the service,
the CLI and experiments alike."""

from pydantic import BaseModel, ConfigDict, Field, SecretStr

from inclet.client import EncoderClient
from inclet.trainer.run.config import LOCAL_METHODS, RunConfig


class EncoderConnection(BaseModel):
    """The encoder's URL, bearer token, retry deadline and per-request timeout.

    A run may name its own URL and deadline (`RunConfig.encoder_url`, `encoder_deadline_s`); `resolve` writes the
    effective ones into its config, so `config.json` says what was used. The token never enters a run folder.
    """

    model_config = ConfigDict(frozen=True)

    url: str = Field(description="Base URL of the encoder service.")
    token: SecretStr | None = Field(None, description="Bearer token for the encoder; unset: none sent.")
    deadline_s: float = Field(gt=0, description="How long one encoder request is retried (with backoff).")
    timeout_s: float = Field(gt=0, description="Timeout of one HTTP attempt to the encoder.")

    def resolve(self, config: RunConfig) -> RunConfig:
        """`config` with the URL (encoder methods only) and the deadline it will use filled in where unset."""
        update: dict[str, object] = {}
        if config.method not in LOCAL_METHODS and config.encoder_url is None:
            update["encoder_url"] = self.url
        if config.encoder_deadline_s is None:
            update["encoder_deadline_s"] = self.deadline_s
        return config.model_copy(update=update)

    def for_run(self, config: RunConfig) -> "EncoderConnection":
        """This connection with the run's own URL and deadline, where it names them."""
        return self.model_copy(
            update={"url": config.encoder_url or self.url, "deadline_s": config.encoder_deadline_s or self.deadline_s}
        )

    def client(self) -> EncoderClient:
        token = self.token.get_secret_value() if self.token else None
        return EncoderClient(self.url, token=token, deadline_s=self.deadline_s, timeout_s=self.timeout_s)
