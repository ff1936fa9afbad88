"""Access to the pages. With the service's `api_token` set, a login form exchanges the token for an HttpOnly,
SameSite=Strict session cookie. Every POST must also come from the pages' own origin (its Origin header, else its
Referer), token or not: a forged cross-site form does nothing, even in a browser that would send the cookie."""

import hashlib
import hmac
from urllib.parse import urlsplit

from fastapi import Request

COOKIE = "inclet_session"
PREFIX = "/ui"


class LoginRequired(Exception):
    """The request has no valid session cookie."""


class CrossSite(Exception):
    """A POST that does not come from the pages' own origin."""


def _token(request: Request) -> str | None:
    token = request.app.state.settings.api_token
    return token.get_secret_value() if token else None


def token_required(request: Request) -> bool:
    return _token(request) is not None


def session_value(token: str) -> str:
    """What the cookie holds: an HMAC of the token, not the token, so that it opens the pages and never the API."""
    return hmac.new(token.encode(), b"inclet-trainer-pages", hashlib.sha256).hexdigest()


def token_matches(request: Request, given: str) -> bool:
    token = _token(request)
    return token is not None and hmac.compare_digest(given.encode(), token.encode())


def signed_in(request: Request) -> bool:
    token = _token(request)
    if token is None:
        return True
    return hmac.compare_digest(request.cookies.get(COOKIE, "").encode(), session_value(token).encode())


def same_origin(request: Request) -> bool:
    """The request names this site as its origin (host and port; the scheme may differ behind a TLS proxy)."""
    source = request.headers.get("origin") or request.headers.get("referer")
    return bool(source) and urlsplit(source).netloc == request.url.netloc


def safe_next(path: str | None) -> str:
    """Where to go after logging in: a page of ours only (never another site: `//host` or a full URL)."""
    if path and path.startswith(PREFIX + "/") and not path.startswith("//") and "\\" not in path:
        return path
    return PREFIX + "/"


async def guard(request: Request) -> None:
    """Every page but the login form: signed in, and a POST from our own origin."""
    if request.method == "POST" and not same_origin(request):
        raise CrossSite
    if not signed_in(request):
        raise LoginRequired
