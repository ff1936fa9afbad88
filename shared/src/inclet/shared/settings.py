"""Settings loading shared by the services: an invalid value stops the service with the variable's name."""

import re
import sys
from typing import TypeVar

from pydantic import ValidationError
from pydantic_settings import BaseSettings, SettingsError

S = TypeVar("S", bound=BaseSettings)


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
