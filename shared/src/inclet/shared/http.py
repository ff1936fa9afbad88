"""ASGI middleware both services use: bearer-token access control, a request body size limit, and no control
characters in paths.

Both run before routing, so a request is refused before its body is read or parsed.
"""

import hmac
import json
import math
from collections.abc import Callable, Iterable

from fastapi import APIRouter, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from inclet.shared.settings import ServiceSettings

# Always open: the health probes.
OPEN_PATHS = frozenset({"/healthz", "/readyz"})
# The API's description and its pages, with the scripts they load from the service itself (no outside host):
# open only where the service's `public_docs` says so.
DOCS_ASSETS = "/docs-assets"
DOCS_PATHS = frozenset({"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})


async def _send_json(send: Send, status: int, detail: str, headers: list[tuple[bytes, bytes]] = ()) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": body})


class TokenAuth:
    """With a token configured, every path but OPEN_PATHS (and, with `public_docs`, the API docs) needs
    `Authorization: Bearer <token>`: 401 without a bearer credential, 403 with a wrong one. Paths under
    `own_auth_prefixes` check access themselves (the trainer's pages: a login form and a session cookie)."""

    def __init__(
        self, app: ASGIApp, token: str, own_auth_prefixes: tuple[str, ...] = (), public_docs: bool = False
    ) -> None:
        self.app = app
        self.token = token.encode()
        self.open_paths = OPEN_PATHS | DOCS_PATHS if public_docs else OPEN_PATHS
        self.open_prefixes = (*own_auth_prefixes, DOCS_ASSETS + "/") if public_docs else own_auth_prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or path in self.open_paths or path.startswith(self.open_prefixes):
            await self.app(scope, receive, send)
            return
        header = dict(scope["headers"]).get(b"authorization", b"")
        scheme, _, given = header.partition(b" ")
        if scheme.lower() != b"bearer" or not given:
            await _send_json(send, 401, "missing bearer token", [(b"www-authenticate", b"Bearer")])
        elif not hmac.compare_digest(given, self.token):
            await _send_json(send, 403, "invalid token")
        else:
            await self.app(scope, receive, send)


class ControlCharacters:
    """404 for a path that holds a control character (a NUL, a newline, DEL...): no route names one, and a run id
    or a file name that did would reach the file system (`ValueError: embedded null byte`)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and _has_control_character(scope.get("path", "")):
            await _send_json(send, 404, "no such path: it holds a control character")
            return
        await self.app(scope, receive, send)


def _has_control_character(text: str) -> bool:
    return any(ord(c) < 0x20 or 0x7F <= ord(c) < 0xA0 for c in text)


class BodySizeLimit:
    """413 for bodies over `max_bytes`: by Content-Length up front, else while reading a chunked body."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None:
            if length.isdigit() and int(length) > self.max_bytes:
                await self._reject(send)
            else:
                await self.app(scope, receive, send)
            return
        # No length given: read the whole (bounded) body here, then hand it to the app in one message.
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.max_bytes:
                await self._reject(send)
                return
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send: Send) -> None:
        await _send_json(send, 413, f"request body larger than {self.max_bytes} bytes")


def add_guards(app: FastAPI, settings: ServiceSettings, own_auth_prefixes: tuple[str, ...] = ()) -> None:
    """The services' common middleware. Added last = runs first: control characters in the path, size limit, CORS
    (preflights need no token), then the token (not under `own_auth_prefixes`, whose routes check it
    themselves)."""
    if settings.api_token:
        token = settings.api_token.get_secret_value()
        app.add_middleware(
            TokenAuth, token=token, own_auth_prefixes=own_auth_prefixes, public_docs=settings.public_docs
        )
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"])
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(ControlCharacters)


def json_safe(value: object) -> object:
    """`value` with what a JSON answer cannot hold written as text: an infinite float (a body that spelled
    `1e400`), and a lone surrogate (`"\\udafd"` in a body's JSON), which UTF-8 cannot encode."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(key): json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(item) for item in value]
    return value


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422, `{"detail": [errors]}`, for any input: the refused value is echoed JSON-safe (FastAPI's own
    answer fails with a 500 on a number that overflows to infinity or a lone surrogate)."""
    return JSONResponse(status_code=422, content={"detail": json_safe(jsonable_encoder(exc.errors()))})


def service_app(
    *,
    title: str,
    description: str,
    lifespan: Callable,
    settings: ServiceSettings,
    routers: Iterable[APIRouter],
    own_auth_prefixes: tuple[str, ...] = (),
) -> FastAPI:
    """A service's FastAPI app: its routers behind the common guards, its settings on `app.state`, and its API
    docs served with their scripts from the service itself (`fastapi-offline`), so they work with no outside host."""
    app = FastAPIOffline(
        title=title, version="0.1.0", description=description, lifespan=lifespan, static_url=DOCS_ASSETS
    )
    app.state.settings = settings
    app.add_exception_handler(RequestValidationError, validation_error)
    for router in routers:
        app.include_router(router)
    add_guards(app, settings, own_auth_prefixes)
    return app


def serve(app: FastAPI, settings: ServiceSettings, *, host: str, port: int) -> None:
    """Run `app` under uvicorn until stopped."""
    import uvicorn

    # A long request in flight (a cold batch) must not hold up a stop.
    uvicorn.run(app, host=host, port=port, log_level=settings.log_level, timeout_graceful_shutdown=5)
