"""The client against the real encoder (tiny model, real Redis), and against a scripted HTTP server for the
answers a healthy encoder rarely gives (429/503 with Retry-After, another API version)."""

import asyncio
import dataclasses
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from inclet.client import (
    API_MAJOR,
    AsyncEncoderClient,
    EncodeOptions,
    EncoderBusy,
    EncoderClient,
    EncoderUnavailable,
    IncompatibleEncoder,
    InvalidRequest,
    Unauthorized,
)
from inclet.shared import schemas
from tests.conftest import TINY_ENCODER_ENV, free_port, running_service

TEXTS = ["Push the red ball behind the blue ball", "Turn the lights on, please", "go to the red ball"]


def test_the_options_are_the_services_request_fields() -> None:
    # The client's dataclass and the service's schema name the same fields: neither can drift from the other.
    client_fields = {f.name for f in dataclasses.fields(EncodeOptions)}
    assert client_fields == set(schemas.EncodeOptions.model_fields)
    assert int(schemas.API_VERSION.split(".")[0]) == API_MAJOR


def test_vectors_results_and_info_from_the_real_encoder(tiny_encoder_url: str) -> None:
    with EncoderClient(tiny_encoder_url, deadline_s=30) as client:
        info = client.info()
        assert info.api_version == schemas.API_VERSION and info.hidden_size == 64 and "sentence" in info.methods
        vectors = client.encode(TEXTS, EncodeOptions(method="llm-rp", k=8))
        assert vectors.shape == (3, 8) and vectors.dtype == np.float32 and np.all(vectors != 0)
        response = client.encode_batch(TEXTS[:1], EncodeOptions(n=2, return_demos=True))
        result = response.results[0]
        assert response.method == "inclet" and response.dim == 16 and len(result.demos) == 2
        assert result.demos_parsed + result.demos_fallback == 2 and response.timings["total_ms"] > 0
        again = client.encode(TEXTS, EncodeOptions(method="llm-rp", k=8))
        np.testing.assert_array_equal(again, vectors)  # the cache's answer is the computed one
        many = client.encode_results([f"go to the box number {i}" for i in range(70)], EncodeOptions(method="llm"))
        assert len(many) == 70 and many[69].instruction == "go to the box number 69"  # two requests, in order


def test_a_refused_request_says_why(tiny_encoder_url: str) -> None:
    with EncoderClient(tiny_encoder_url, deadline_s=30) as client:
        with pytest.raises(InvalidRequest) as error:
            client.encode(["go"], EncodeOptions(k=1000))
        assert error.value.status_code == 422 and "1000" in error.value.reason
        with pytest.raises(InvalidRequest, match="method"):
            client.encode(["go"], EncodeOptions(method="no-such-method"))
        with pytest.raises(InvalidRequest, match="limit"):
            client.encode(["x" * 5000])


def test_the_token_comes_from_the_environment(redis_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    env = {**TINY_ENCODER_ENV, "INCLET_ENCODER_REDIS_URL": redis_url, "INCLET_ENCODER_API_TOKEN": "s3cret"}
    with running_service("inclet-encoder", env, ready_path="/healthz") as url:
        monkeypatch.delenv("INCLET_ENCODER_API_TOKEN", raising=False)
        with pytest.raises(Unauthorized) as error:
            EncoderClient(url, deadline_s=5).encode(["go"])
        assert error.value.status_code == 401
        monkeypatch.setenv("INCLET_ENCODER_API_TOKEN", "s3cret")
        monkeypatch.setenv("INCLET_ENCODER_URL", url)
        assert EncoderClient(deadline_s=30).encode(["go"], EncodeOptions(method="llm")).shape == (1, 64)


def test_the_async_client_gives_the_sync_clients_vectors(tiny_encoder_url: str) -> None:
    options = EncodeOptions(method="llm-rp")
    texts = [f"stack the cube {i} on the plate" for i in range(70)]
    expected = EncoderClient(tiny_encoder_url).encode(texts, options)

    async def fetch() -> np.ndarray:
        async with AsyncEncoderClient(tiny_encoder_url, deadline_s=60) as client:
            assert (await client.info()).api_major == API_MAJOR
            return await client.encode(texts, options)

    np.testing.assert_array_equal(asyncio.run(fetch()), expected)


class Scripted(BaseHTTPRequestHandler):
    """Answers `/info` with `info`, and `POST /encode` with the next of `answers` (status, headers), then 200."""

    info: dict = {}
    answers: list[tuple[int, dict[str, str]]] = []
    encodes = 0

    def do_GET(self) -> None:
        self._send(200, self.info)

    def do_POST(self) -> None:
        self.rfile.read(int(self.headers["Content-Length"]))
        type(self).encodes += 1
        if self.answers:
            status, headers = self.answers.pop(0)
            self._send(status, {"detail": "busy"}, headers)
            return
        result = {"instruction": "go", "vector": [1.0, 2.0], "cached": False}
        timings = {"cache_ms": 0, "generate_ms": 0, "extract_ms": 0, "project_ms": 0, "total_ms": 1}
        self._send(
            200, {"model": "m", "revision": "r", "method": "llm", "dim": 2, "results": [result], "timings": timings}
        )

    def _send(self, status: int, body: dict, headers: dict[str, str] | None = None) -> None:
        payload = json.dumps(body).encode()
        self.send_response(status)
        for name, value in {"Content-Type": "application/json", **(headers or {})}.items():
            self.send_header(name, value)
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def scripted() -> Iterator[str]:
    info = {"api_version": "1.3", "model": "m", "revision": "r", "generator": "m", "generator_revision": "r"}
    info |= {"backend": "x", "hidden_size": 2, "k": 2, "n": 5, "seed": 0, "projection_seed": 0}
    info |= {"prompt_version": "p", "methods": ["llm"], "max_batch": 64, "a_field_of_a_later_minor": 1}
    Scripted.info, Scripted.answers, Scripted.encodes = info, [], 0
    server = ThreadingHTTPServer(("127.0.0.1", free_port()), Scripted)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_port}"
    server.shutdown()


def test_busy_answers_are_retried_after_what_retry_after_asks(scripted: str) -> None:
    Scripted.answers = [(429, {"Retry-After": "0.2"}), (503, {"Retry-After": "0.2"})]
    client = EncoderClient(scripted, deadline_s=10, backoff_s=0.01)
    assert client.encode(["go"]).tolist() == [[1.0, 2.0]] and Scripted.encodes == 3
    Scripted.answers = [(503, {"Retry-After": "30"})]  # more than the deadline allows: no wait, a typed error
    with pytest.raises(EncoderBusy) as error:
        EncoderClient(scripted, deadline_s=2).encode(["go"])
    assert error.value.status_code == 503 and error.value.retry_after_s == 30


def test_no_encoder_is_unavailable_after_the_deadline() -> None:
    with pytest.raises(EncoderUnavailable, match="ConnectError") as error:
        EncoderClient(f"http://127.0.0.1:{free_port()}", deadline_s=0.5, backoff_s=0.1).encode(["go"])
    assert error.value.status_code is None and not isinstance(error.value, EncoderBusy)


def test_another_major_api_version_is_refused_before_any_encode(scripted: str) -> None:
    assert EncoderClient(scripted).info().api_version == "1.3"  # a later minor: spoken
    Scripted.info = {**Scripted.info, "api_version": "2.0"}
    with pytest.raises(IncompatibleEncoder, match="speaks API 2.0"):
        EncoderClient(scripted).encode(["go"])
    Scripted.info = {k: v for k, v in Scripted.info.items() if k != "api_version"}
    with pytest.raises(IncompatibleEncoder, match="predates"):
        EncoderClient(scripted).encode(["go"])
    assert Scripted.encodes == 0
