"""Settings loading shared by the services: an invalid value stops the service with the variable's name."""

import sys
from typing import TypeVar

from pydantic import ValidationError
from pydantic_settings import BaseSettings

S = TypeVar("S", bound=BaseSettings)


def load_settings(settings_cls: type[S]) -> S:
    """Read `settings_cls` from the environment, or exit(2) naming each bad variable."""
    try:
        return settings_cls()
    except ValidationError as exc:
        prefix = settings_cls.model_config.get("env_prefix", "")
        lines = []
        for error in exc.errors():
            field = str(error["loc"][0]) if error["loc"] else "?"
            lines.append(f"  {prefix}{field.upper()}: {error['msg']} (got {error.get('input')!r})")
        print(f"invalid configuration for {settings_cls.__name__}:\n" + "\n".join(lines), file=sys.stderr)
        raise SystemExit(2) from None
