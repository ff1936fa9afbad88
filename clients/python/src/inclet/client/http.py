"""HTTP clients of the encoder service, synchronous and asynchronous.

Transient failures (no connection, 5xx, 429) are retried with exponential backoff until a deadline, waiting at
least what the service's `Retry-After` asks; then `EncoderUnavailable` (or `EncoderBusy`) says the last reason.
A 4xx is raised at once as `RequestRejected` (`InvalidRequest` for 422). A client never returns a placeholder
vector: a caller gets the service's vectors or an exception. On its first request a client checks the service's
API version (`GET /info`) and refuses one it does not speak (`IncompatibleEncoder`).
"""

import asyncio
import os
import time
from collections.abc import Sequence
from typing import Any

import httpx
import numpy as np

from inclet.client.errors import EncoderBusy, EncoderUnavailable, IncompatibleEncoder, rejection
from inclet.client.types import API_MAJOR, EncodeOptions, EncodeResponse, EncodeResult, EncoderInfo

URL_VARIABLE = "INCLET_ENCODER_URL"
TOKEN_VARIABLE = "INCLET_ENCODER_API_TOKEN"  # the service's own setting of its shared token
DEFAULT_URL = "http://127.0.0.1:8000"
MAX_BATCH = 64  # the service's limit of instructions per request

_RETRYABLE_STATUS = frozenset({429, 500, 502, 503, 504})
_BUSY_STATUS = frozenset({429, 503})


class _ClientBase:
    """What both clients share: where the service is, how long to try, and when to give up."""

    def __init__(
        self,
        base_url: str | None = None,
        *,
        token: str | None = None,
        timeout_s: float = 900.0,
        deadline_s: float = 1800.0,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
        check_version: bool = True,
    ) -> None:
        """`base_url` (else `$INCLET_ENCODER_URL`, else `http://127.0.0.1:8000`); `token` (else
        `$INCLET_ENCODER_API_TOKEN`; none sent when neither is set). `timeout_s` bounds one HTTP attempt (a cold
        batch of 64 instructions on a CPU takes minutes); `deadline_s` bounds all attempts of one call. A retried
        call does not start the work again: the service joins it to the identical computation already running."""
        self.base_url = (base_url or os.environ.get(URL_VARIABLE) or DEFAULT_URL).rstrip("/")
        self.token = token if token is not None else os.environ.get(TOKEN_VARIABLE)
        self.timeout_s = timeout_s
        self.deadline_s = deadline_s
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.check_version = check_version
        self._info: EncoderInfo | None = None

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def _encode_body(self, instructions: Sequence[str], options: EncodeOptions | None) -> dict[str, Any]:
        if len(instructions) > MAX_BATCH:
            raise ValueError(f"{len(instructions)} instructions in one request; the service takes at most {MAX_BATCH}")
        return {"instructions": list(instructions), **(options or EncodeOptions()).to_json()}

    def _parse_info(self, data: dict[str, Any]) -> EncoderInfo:
        if "api_version" not in data:
            raise IncompatibleEncoder(f"the encoder at {self.base_url} predates API versions (no api_version in /info)")
        info = EncoderInfo.from_json(data)
        if self.check_version and info.api_major != API_MAJOR:
            raise IncompatibleEncoder(
                f"the encoder at {self.base_url} speaks API {info.api_version}; this client speaks {API_MAJOR}.x"
            )
        self._info = info
        return info


class _Attempts:
    """One call's retries: after each failed attempt, how long to wait, or the exception that ends the call."""

    def __init__(self, client: _ClientBase) -> None:
        self.client = client
        self.give_up_at = time.monotonic() + client.deadline_s
        self.backoff = client.backoff_s
        self.count = 0

    def wait_after(self, response: httpx.Response | None, error: httpx.HTTPError | None) -> float:
        """Seconds to wait before the next attempt; raises when a retry would not help or the deadline is near."""
        self.count += 1
        delay = self.backoff
        self.backoff = min(self.backoff * 2, self.client.max_backoff_s)
        if response is None:
            reason, status, retry_after = f"{type(error).__name__}: {error}", None, 0.0
        else:
            detail = _detail(response)
            if response.status_code not in _RETRYABLE_STATUS:
                raise rejection(response.status_code, detail)
            status, retry_after = response.status_code, _retry_after_s(response)
            reason = f"HTTP {status}: {detail}"
            delay = max(delay, retry_after)
        if time.monotonic() + delay > self.give_up_at:
            message = (
                f"encoder at {self.client.base_url} unavailable after {self.count} attempts over "
                f"{self.client.deadline_s:.0f}s; last error: {reason}"
            )
            if status in _BUSY_STATUS:
                raise EncoderBusy(message, status, retry_after)
            raise EncoderUnavailable(message, status)
        return delay


class EncoderClient(_ClientBase):
    """Synchronous client. One per thread; it may be pickled or inherited by a forked process, which opens its
    own connections."""

    _http: httpx.Client | None = None
    _pid = 0

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_http": None, "_pid": 0}  # sockets stay with their process

    def close(self) -> None:
        if self._http is not None and self._pid == os.getpid():
            self._http.close()
        self._http = None

    def __enter__(self) -> "EncoderClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def copy(self) -> "EncoderClient":
        """A new client with the same settings and its own connections (e.g. for another thread)."""
        twin = EncoderClient.__new__(EncoderClient)
        twin.__dict__.update(self.__getstate__())
        return twin

    def info(self) -> EncoderInfo:
        """`GET /info`, checked against the API version this client speaks."""
        return self._parse_info(self._request("GET", "/info"))

    def ready(self) -> dict[str, Any]:
        """`GET /readyz`: whether the model is loaded, and the cache's and the generator's state."""
        return self._request("GET", "/readyz")

    def encode_batch(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> EncodeResponse:
        """One `POST /encode` of at most 64 instructions, encoded as `options` say (unset: the service's
        defaults)."""
        if self.check_version and self._info is None:
            self.info()
        return EncodeResponse.from_json(self._request("POST", "/encode", json=self._encode_body(instructions, options)))

    def encode_batches(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> list[EncodeResponse]:
        """The responses for any number of instructions, in order, in as few requests as the batch limit allows."""
        chunks = range(0, len(instructions), MAX_BATCH)
        return [self.encode_batch(instructions[start : start + MAX_BATCH], options) for start in chunks]

    def encode_results(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> list[EncodeResult]:
        """Results for any number of instructions, in order, in as few requests as the batch limit allows."""
        return [result for response in self.encode_batches(instructions, options) for result in response.results]

    def encode(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> np.ndarray:
        """The vectors of `instructions`, one row each, in order (float32)."""
        return np.stack([r.vector for r in self.encode_results(instructions, options)])

    def _request(self, method: str, path: str, **kwargs: Any) -> Any:
        if self._http is None or self._pid != os.getpid():
            self._http = httpx.Client(base_url=self.base_url, headers=self._headers(), timeout=self.timeout_s)
            self._pid = os.getpid()
        attempts = _Attempts(self)
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:  # connection refused, reset, timed out
                time.sleep(attempts.wait_after(None, exc))
                continue
            if response.status_code < 400:
                return response.json()
            time.sleep(attempts.wait_after(response, None))


class AsyncEncoderClient(_ClientBase):
    """Asynchronous client, for one event loop (`async with AsyncEncoderClient(...) as client:`); the settings
    of `EncoderClient`."""

    _http: httpx.AsyncClient | None = None

    async def aclose(self) -> None:
        if self._http is not None:
            await self._http.aclose()
            self._http = None

    async def __aenter__(self) -> "AsyncEncoderClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def info(self) -> EncoderInfo:
        """`GET /info`, checked against the API version this client speaks."""
        return self._parse_info(await self._request("GET", "/info"))

    async def ready(self) -> dict[str, Any]:
        """`GET /readyz`."""
        return await self._request("GET", "/readyz")

    async def encode_batch(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> EncodeResponse:
        """One `POST /encode` of at most 64 instructions."""
        if self.check_version and self._info is None:
            await self.info()
        body = self._encode_body(instructions, options)
        return EncodeResponse.from_json(await self._request("POST", "/encode", json=body))

    async def encode_results(
        self, instructions: Sequence[str], options: EncodeOptions | None = None
    ) -> list[EncodeResult]:
        """Results for any number of instructions, in order; the batches are sent concurrently."""
        batches = [instructions[start : start + MAX_BATCH] for start in range(0, len(instructions), MAX_BATCH)]
        if self.check_version and self._info is None:
            await self.info()  # once, not once per concurrent batch
        responses = await asyncio.gather(*(self.encode_batch(batch, options) for batch in batches))
        return [result for response in responses for result in response.results]

    async def encode(self, instructions: Sequence[str], options: EncodeOptions | None = None) -> np.ndarray:
        """The vectors of `instructions`, one row each, in order (float32)."""
        return np.stack([r.vector for r in await self.encode_results(instructions, options)])

    async def _request(self, method: str, path: str, **kwargs: Any) -> Any:
        if self._http is None:
            self._http = httpx.AsyncClient(base_url=self.base_url, headers=self._headers(), timeout=self.timeout_s)
        attempts = _Attempts(self)
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                await asyncio.sleep(attempts.wait_after(None, exc))
                continue
            if response.status_code < 400:
                return response.json()
            await asyncio.sleep(attempts.wait_after(response, None))


def _retry_after_s(response: httpx.Response) -> float:
    """The response's `Retry-After` in seconds (0 when absent; the service does not send the HTTP-date form)."""
    try:
        return max(0.0, float(response.headers.get("retry-after", 0)))
    except ValueError:
        return 0.0


def _detail(response: httpx.Response) -> object:
    try:
        body = response.json()
    except ValueError:
        return response.text
    return body.get("detail", body) if isinstance(body, dict) else body
