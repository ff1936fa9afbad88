"""The encoder's refusals and failures as exceptions: catch `EncoderError` for all of them."""

from collections.abc import Mapping


class EncoderError(RuntimeError):
    """Base class of every error this package raises about the encoder."""


class EncoderUnavailable(EncoderError):
    """The encoder could not be reached, or kept failing, until the client's deadline.

    `status_code` is the last answer's status (None when no answer came: connection refused, reset or timed out).
    """

    def __init__(self, message: str, status_code: int | None = None) -> None:
        super().__init__(message)
        self.status_code = status_code


class EncoderBusy(EncoderUnavailable):
    """The encoder kept answering 429 (too many requests) or 503 (overloaded, or its generator down) until the
    deadline. `retry_after_s` is what its last `Retry-After` asked."""

    def __init__(self, message: str, status_code: int, retry_after_s: float) -> None:
        super().__init__(message, status_code)
        self.retry_after_s = retry_after_s


class RequestRejected(EncoderError):
    """The encoder refused the request (a 4xx other than 429): sending it again would not help.

    `detail` is the service's JSON `detail` as sent; `reason` a one-line reading of it.
    """

    def __init__(self, status_code: int, detail: object) -> None:
        self.status_code = status_code
        self.detail = detail
        self.reason = plain_reason(detail)
        super().__init__(f"encoder rejected the request ({status_code}): {self.reason}")


class InvalidRequest(RequestRejected):
    """422: an instruction or option the service cannot take (too long, unknown method, k above the hidden size,
    a generator that cannot serve the method, ...)."""


class Unauthorized(RequestRejected):
    """401 or 403: the bearer token is missing or wrong (`INCLET_ENCODER_API_TOKEN`)."""


class IncompatibleEncoder(EncoderError):
    """The service's HTTP API version is one this client does not speak, or the vectors of a saved table came
    from another model than the service's."""


QUOTED_INPUT_CHARS = 60  # a refused value is quoted when it is at most this long


def plain_reason(detail: object) -> str:
    """One line from a `detail`: a string as is; a validation list (FastAPI's, pydantic's) as its first
    `field: message` and a count of the rest."""
    if not (isinstance(detail, list) and all(isinstance(entry, Mapping) for entry in detail)):
        return str(detail)
    lines = []
    for error in detail:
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


def rejection(status_code: int, detail: object) -> RequestRejected:
    """The exception of a 4xx answer."""
    if status_code == 422:
        return InvalidRequest(status_code, detail)
    if status_code in (401, 403):
        return Unauthorized(status_code, detail)
    return RequestRejected(status_code, detail)
