"""ASGI middleware both services use: bearer-token access control and a request body size limit.

Both run before routing, so a request is refused before its body is read or parsed.
"""

import hmac
import json
from collections.abc import Callable, Iterable

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from inclet.shared.settings import ServiceSettings

# Always open: health probes and the API's own description.
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})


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
    """With a token configured, every path but OPEN_PATHS needs `Authorization: Bearer <token>`:
    401 without a bearer credential, 403 with a wrong one. Paths under `own_auth_prefixes` check access themselves
    (the trainer's pages: a login form and a session cookie)."""

    def __init__(self, app: ASGIApp, token: str, own_auth_prefixes: tuple[str, ...] = ()) -> None:
        self.app = app
        self.token = token.encode()
        self.own_auth_prefixes = own_auth_prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or path in OPEN_PATHS or path.startswith(self.own_auth_prefixes):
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
    """The services' common middleware. Added last = runs first: size limit, CORS (preflights need no token),
    then the token (not under `own_auth_prefixes`, whose routes check it themselves)."""
    if settings.api_token:
        token = settings.api_token.get_secret_value()
        app.add_middleware(TokenAuth, token=token, own_auth_prefixes=own_auth_prefixes)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"])
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)


def service_app(
    *,
    title: str,
    description: str,
    lifespan: Callable,
    settings: ServiceSettings,
    routers: Iterable[APIRouter],
    own_auth_prefixes: tuple[str, ...] = (),
) -> FastAPI:
    """A service's FastAPI app: its routers behind the common guards, its settings on `app.state`."""
    app = FastAPI(title=title, version="0.1.0", description=description, lifespan=lifespan)
    app.state.settings = settings
    for router in routers:
        app.include_router(router)
    add_guards(app, settings, own_auth_prefixes)
    return app


def serve(app: FastAPI, settings: ServiceSettings, *, host: str, port: int) -> None:
    """Run `app` under uvicorn until stopped."""
    import uvicorn

    # A long request in flight (a cold batch) must not hold up a stop.
    uvicorn.run(app, host=host, port=port, log_level=settings.log_level, timeout_graceful_shutdown=5)
