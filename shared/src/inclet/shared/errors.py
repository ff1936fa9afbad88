"""Errors said plainly: a validation failure as `field: message` lines a person reads, not pydantic's dump."""

from pydantic import ValidationError

from inclet.client.errors import plain_reason


def plain_error(exc: BaseException) -> str:
    """`exc` in a line: a pydantic error as its first `field: message` and a count of the rest; else `str(exc)`."""
    if isinstance(exc, ValidationError):
        return plain_reason(exc.errors(include_url=False))
    return str(exc)
