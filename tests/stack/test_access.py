"""Access control and request limits on real servers: token on every protected route, 413, CORS off by default."""

import re
from collections.abc import Iterator

import httpx
import pytest

from inclet.trainer.web.auth import COOKIE, session_value
from tests.conftest import TINY_ENCODER_ENV, running_service
from tests.stack.conftest import BODY_LIMIT, TOKEN

HEALTH = {"/healthz", "/readyz"}
# The API's description and its pages: behind the token unless the service's `public_docs` opens them.
DOCS = {"/openapi.json", "/docs", "/redoc"}
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module", params=["encoder", "trainer"])
def service(request: pytest.FixtureRequest) -> str:
    return request.getfixturevalue(f"{request.param}_url")


def operations(url: str) -> list[tuple[str, str]]:
    """(method, path with placeholders filled) for every operation of the service's OpenAPI schema."""
    schema = httpx.get(url + "/openapi.json", headers=AUTH, timeout=10).json()
    out = []
    for path, item in schema["paths"].items():
        for method in item:
            if method in ("get", "post", "put", "patch", "delete"):
                out.append((method.upper(), re.sub(r"\{[^}]+\}", "no-such-id", path)))
    return out


def test_every_protected_route_needs_the_token(service: str) -> None:
    ops = operations(service)
    protected = [(m, p) for m, p in ops if p not in HEALTH]
    assert protected, "no protected routes found"
    assert {p for _, p in ops} & HEALTH == HEALTH, "health routes missing from the schema"
    with httpx.Client(base_url=service, timeout=60) as client:
        for method, path in protected:
            missing = client.request(method, path)
            assert missing.status_code == 401, (method, path, missing.text)
            assert missing.headers.get("www-authenticate") == "Bearer"
            for header in (f"Bearer {TOKEN}x", "Bearer wrong", f"bearer {TOKEN[:-1]}"):
                wrong = client.request(method, path, headers={"Authorization": header})
                assert wrong.status_code == 403, (method, path, header, wrong.text)
            for header in (TOKEN, f"Basic {TOKEN}", "Bearer"):  # not a bearer credential at all
                malformed = client.request(method, path, headers={"Authorization": header})
                assert malformed.status_code == 401, (method, path, header, malformed.text)
            right = client.request(method, path, headers=AUTH)
            assert right.status_code not in (401, 403), (method, path, right.text)


def docs_assets(client: httpx.Client, headers: dict[str, str]) -> list[str]:
    """The scripts and styles the docs pages load, each checked to come from the service and to load."""
    assets = []
    for page in ("/docs", "/redoc"):
        html = client.get(page, headers=headers).text
        assert not re.search(r"https?://", html), f"{page} loads something from another host"
        assets += re.findall(r'(?:src|href)="([^"]+)"', html)
    for asset in assets:
        assert client.get(asset, headers=headers).status_code == 200, asset
    return assets


def test_health_stays_open_and_the_docs_need_the_token(service: str) -> None:
    for path in sorted(HEALTH):
        response = httpx.get(service + path, timeout=30)
        assert response.status_code == 200, (path, response.text)
    # a wrong token does not lock the probes out either
    assert httpx.get(service + "/healthz", headers={"Authorization": "Bearer wrong"}).status_code == 200
    with httpx.Client(base_url=service, timeout=30) as client:
        for path in sorted(DOCS):
            assert client.get(path).status_code == 401, path
            assert client.get(path, headers=AUTH).status_code == 200, path
        assets = docs_assets(client, AUTH)
        assert any(a.endswith("swagger-ui-bundle.js") for a in assets) and any(
            a.endswith(".standalone.js") for a in assets
        )
        assert client.get(assets[0]).status_code == 401  # behind the token like the pages that load them


def test_public_docs_open_the_docs_and_nothing_else(redis_url: str) -> None:
    env = {**TINY_ENCODER_ENV, "INCLET_ENCODER_API_TOKEN": TOKEN, "INCLET_ENCODER_PUBLIC_DOCS": "true"}
    with running_service("inclet-encoder", env, ready_path="/healthz") as url, httpx.Client(base_url=url) as client:
        for path in sorted(DOCS):
            assert client.get(path).status_code == 200, path
        assert docs_assets(client, {})
        assert client.get("/info").status_code == 401 and client.post("/encode", json={}).status_code == 401


CONTROL = ["%00", "a%00b", "%0a", "x%7f", "%1b%5b31m"]


@pytest.mark.parametrize("bad", CONTROL)
def test_a_path_with_a_control_character_is_404_not_500(trainer_url: str, bad: str) -> None:
    paths = [
        f"/runs/{bad}",
        f"/runs/{bad}/logs",
        f"/ui/runs/{bad}",
        f"/ui/runs/{bad}/watch",
        f"/ui/experiments?name={bad}",
        f"/ui/experiments/figure3.png?name={bad}",
    ]
    signed_in = {COOKIE: session_value(TOKEN)}  # the pages' session, so that they answer rather than redirect
    with httpx.Client(base_url=trainer_url, headers={**AUTH, "Origin": trainer_url}, cookies=signed_in) as client:
        for path in paths:
            response = client.get(path)
            assert response.status_code == 404, (path, response.text)
        for path in (f"/runs/{bad}/stop", f"/ui/runs/{bad}/stop", f"/runs/{bad}/resume"):
            assert client.post(path).status_code == 404, path


def test_token_is_checked_before_the_body(service: str) -> None:
    post_routes = [p for m, p in operations(service) if m == "POST"]
    for path in post_routes:
        response = httpx.post(service + path, content=b"{", headers={"content-type": "application/json"})
        assert response.status_code == 401, (path, response.text)


def test_trainer_client_sends_the_token(encoder_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The trainer's setting reaches its workers' encoder client, which sends it; without it the encoder says 401."""
    from inclet.client import RequestRejected
    from inclet.shared.settings import load_settings
    from inclet.trainer.run.config import RunConfig
    from inclet.trainer.settings import TrainerSettings
    from inclet.trainer.vectors.providers import build_provider

    config = RunConfig(env="clevr_robot", method="inclet", total_steps=1, encoder_url=encoder_url)
    text = "Push the red ball behind the blue ball"
    monkeypatch.setenv("INCLET_TRAINER_ENCODER_TOKEN", TOKEN)
    connection = load_settings(TrainerSettings).encoder()
    provider = build_provider(config, connection)
    provider.prefetch([text])
    assert provider.vector(text, 0).shape == (config.encoder.k,)

    anonymous = build_provider(config, connection.model_copy(update={"token": None}))
    with pytest.raises(RequestRejected) as refused:
        anonymous.prefetch([text])
    assert refused.value.status_code == 401


def body_of(size: int) -> bytes:
    return b'{"instruction": "' + b"a" * size + b'"}'


def body_route(service: str) -> str:
    return "/encode" if ("POST", "/encode") in operations(service) else "/runs"


def test_oversize_body_gets_413(service: str) -> None:
    path = body_route(service)
    headers = {**AUTH, "content-type": "application/json"}
    with httpx.Client(base_url=service, timeout=60) as client:
        declared = client.post(path, content=body_of(BODY_LIMIT + 1), headers=headers)
        assert declared.status_code == 413, declared.text
        # without a token too: the limit comes before anything else
        assert client.post(path, content=body_of(BODY_LIMIT + 1)).status_code == 413
        # a body under the limit reaches the route (422: not a valid request for it, but not refused for size)
        small = client.post(path, content=b'{"unknown": 1}', headers=headers)
        assert small.status_code == 422, small.text


def test_oversize_streamed_body_gets_413(service: str) -> None:
    chunks = (b"x" * 8192 for _ in range(BODY_LIMIT // 8192 + 2))  # no Content-Length: sent chunked
    headers = {**AUTH, "content-type": "application/json"}
    streamed = httpx.post(service + body_route(service), content=chunks, headers=headers, timeout=60)
    assert streamed.status_code == 413, streamed.text


def test_cors_off_by_default(service: str) -> None:
    preflight = httpx.options(
        service + "/healthz",
        headers={"Origin": "https://example.com", "Access-Control-Request-Method": "GET"},
    )
    assert "access-control-allow-origin" not in preflight.headers
    plain = httpx.get(service + "/healthz", headers={"Origin": "https://example.com"})
    assert "access-control-allow-origin" not in plain.headers


@pytest.fixture(scope="module")
def open_services(redis_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    """Both services started the way docker-compose starts them without INCLET_API_TOKEN: token variables empty."""
    encoder_env = {**TINY_ENCODER_ENV, "INCLET_ENCODER_API_TOKEN": "", "INCLET_ENCODER_REDIS_URL": redis_url}
    with running_service("inclet-encoder", encoder_env, ready_path="/healthz") as encoder:
        trainer_env = {
            "INCLET_TRAINER_RUNS_DIR": str(tmp_path_factory.mktemp("open-runs")),
            "INCLET_TRAINER_ENCODER_URL": encoder,
            "INCLET_TRAINER_API_TOKEN": "",
            "INCLET_TRAINER_ENCODER_TOKEN": "",
        }
        with running_service("inclet-trainer", trainer_env, ready_path="/healthz") as trainer:
            yield encoder, trainer


def test_empty_token_means_no_authentication(open_services: tuple[str, str]) -> None:
    encoder, trainer = open_services
    assert httpx.get(encoder + "/info", timeout=30).status_code == 200
    assert httpx.get(trainer + "/runs", timeout=30).status_code == 200
