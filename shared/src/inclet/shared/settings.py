"""Settings loading shared by the services: an invalid value stops the service with the variable's name."""

import re
import sys
from typing import Literal, TypeVar

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsError

S = TypeVar("S", bound=BaseSettings)


class ServiceSettings(BaseSettings):
    """The HTTP settings every service has; each service adds its own and its host/port defaults."""

    api_token: SecretStr | None = Field(None, description="Shared bearer token; unset: no authentication.")
    max_body_bytes: int = Field(1_000_000, ge=1024, description="Largest accepted request body (413 above).")
    cors_origins: list[str] = Field(default_factory=list, description="Allowed CORS origins; empty: CORS off.")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")
    public_docs: bool = Field(
        False,
        description="Serve the API docs (/docs, /redoc, /openapi.json) without the token; with a token set they "
        "need it otherwise. Their scripts are served by the service itself, so they work offline.",
    )

    @field_validator("*", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object, info) -> object:
        # Compose files pass `VAR=` for "not configured": an empty optional value means unset (never a token "").
        field = cls.model_fields[info.field_name]
        return None if value == "" and field.default is None else value


def load_settings(settings_cls: type[S]) -> S:
    """Read `settings_cls` from the environment, or exit(2) naming each bad variable."""
    prefix = settings_cls.model_config.get("env_prefix", "")
    try:
        return settings_cls()
    except ValidationError as exc:
        lines = []
        for error in exc.errors():
            field = str(error["loc"][0]) if error["loc"] else "?"
            lines.append(f"  {prefix}{field.upper()}: {error['msg']} (got {error.get('input')!r})")
        message = "\n".join(lines)
    except SettingsError as exc:  # raised before validation, e.g. a list setting that is not JSON
        message = "  " + re.sub(r'field "(\w+)"', lambda m: prefix + m.group(1).upper(), str(exc))
    print(f"invalid configuration for {settings_cls.__name__}:\n{message}", file=sys.stderr)
    raise SystemExit(2)
