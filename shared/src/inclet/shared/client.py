"""Typed HTTP client of the encoder service.

Retries transient failures (connection errors, 5xx, 429) with exponential backoff until a deadline, waiting at
least what the service's `Retry-After` asks, then raises `EncoderUnavailable` with the last reason. It never
returns a placeholder vector: a caller gets real vectors or an exception.
"""

import time
from collections.abc import Sequence

import httpx
import numpy as np

from inclet.shared.errors import plain_errors
from inclet.shared.schemas import (
    MAX_BATCH,
    EncodeOptions,
    EncodeRequest,
    EncodeResponse,
    EncodeResult,
    InfoResponse,
    ReadyResponse,
)


class EncoderError(RuntimeError):
    """Base class of encoder client errors."""


class EncoderUnavailable(EncoderError):
    """The encoder could not be reached (or kept failing) until the deadline."""


class EncoderRequestError(EncoderError):
    """The encoder rejected the request (4xx): retrying would not help."""

    def __init__(self, status_code: int, detail: object) -> None:
        said = plain_errors(detail) if isinstance(detail, list) and all(isinstance(d, dict) for d in detail) else detail
        super().__init__(f"encoder rejected the request ({status_code}): {said}")
        self.status_code = status_code
        self.detail = detail


_RETRYABLE_STATUS = frozenset({429, 500, 502, 503, 504})


class EncoderClient:
    """Synchronous client; safe to share within a thread, cheap to create per process.

    `timeout_s` bounds one HTTP call: a cold batch of 64 instructions on a CPU takes minutes. A retried call
    does not start the work again: the service joins it to the identical computation already running.
    """

    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        timeout_s: float = 900.0,
        deadline_s: float = 1800.0,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.base_url = base_url
        self.deadline_s = deadline_s
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "EncoderClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def info(self) -> InfoResponse:
        return InfoResponse.model_validate(self._request("GET", "/info"))

    def ready(self) -> ReadyResponse:
        return ReadyResponse.model_validate(self._request("GET", "/readyz"))

    def encode_batch(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> EncodeResponse:
        """One `POST /encode` for at most MAX_BATCH instructions, encoded as `options` say (default: the
        service's defaults)."""
        fields = (options or EncodeOptions()).model_dump(exclude_none=True)
        request = EncodeRequest(instructions=list(instructions), **fields)
        body = request.model_dump(exclude_none=True)
        return EncodeResponse.model_validate(self._request("POST", "/encode", json=body))

    def encode_results(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> list[EncodeResult]:
        """Results (vector, whether the cache served it, ...) for any number of instructions, in order, in as few
        calls as the batch limit allows."""
        results: list[EncodeResult] = []
        for start in range(0, len(instructions), MAX_BATCH):
            results.extend(self.encode_batch(instructions[start : start + MAX_BATCH], options).results)
        return results

    def encode(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> list[np.ndarray]:
        """Vectors for any number of instructions, in order, in as few calls as the batch limit allows."""
        return [np.asarray(r.vector, dtype=np.float32) for r in self.encode_results(instructions, options)]

    def _request(self, method: str, path: str, **kwargs: object) -> dict:
        give_up_at = time.monotonic() + self.deadline_s
        backoff = self.backoff_s
        attempt = 0
        while True:
            attempt += 1
            delay = backoff
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:  # connection refused, reset, timeout
                reason = f"{type(exc).__name__}: {exc}"
            else:
                if response.status_code < 400:
                    return response.json()
                if response.status_code not in _RETRYABLE_STATUS:
                    raise EncoderRequestError(response.status_code, _detail(response))
                reason = f"HTTP {response.status_code}: {_detail(response)}"
                delay = max(delay, _retry_after_s(response))
            if time.monotonic() + delay > give_up_at:
                raise EncoderUnavailable(
                    f"encoder at {self.base_url} unavailable after {attempt} attempts "
                    f"over {self.deadline_s:.0f}s; last error: {reason}"
                )
            time.sleep(delay)
            backoff = min(backoff * 2, self.max_backoff_s)


def _retry_after_s(response: httpx.Response) -> float:
    """The response's `Retry-After` in seconds (0 when absent; the HTTP-date form is not used by the service)."""
    try:
        return max(0.0, float(response.headers.get("retry-after", 0)))
    except ValueError:
        return 0.0


def _detail(response: httpx.Response) -> object:
    try:
        return response.json().get("detail", response.text)
    except ValueError:
        return response.text
