"""Errors said plainly: a validation failure as `field: message` lines a person reads, not pydantic's dump."""

from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

QUOTED_INPUT_CHARS = 60  # a refused value is quoted when it is at most this long


def plain_error(exc: BaseException) -> str:
    """`exc` in a line: a pydantic error as its first `field: message` and a count of the rest; else `str(exc)`."""
    if isinstance(exc, ValidationError):
        return plain_errors(exc.errors(include_url=False))
    return str(exc)


def plain_errors(errors: Iterable[Mapping[str, Any]]) -> str:
    """Validation errors (pydantic's, or FastAPI's JSON `detail` list) as the first `field: message` and a count of
    the rest."""
    lines = []
    for error in errors:
        message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        given = error.get("input")
        short = isinstance(given, str | int | float) and len(str(given)) <= QUOTED_INPUT_CHARS
        if short and error.get("type") not in ("extra_forbidden", "missing"):
            message = f"{given!r}: {message}"  # the value refused, where it is short enough to quote
        where = ".".join(str(part) for part in error.get("loc", ()) if part != "body")
        lines.append(f"{where}: {message}" if where else message)
    if not lines:
        return "invalid input"
    return lines[0] + (f" (and {len(lines) - 1} more)" if len(lines) > 1 else "")
