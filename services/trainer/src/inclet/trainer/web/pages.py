"""How the pages render and fail: the templates, their security headers, the login redirect and HTML error pages
for `/ui/` paths (the JSON API keeps FastAPI's JSON errors)."""

from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from starlette.exceptions import HTTPException as StarletteHTTPException

from inclet.client.errors import plain_reason
from inclet.shared.http import validation_error
from inclet.trainer.web.auth import PREFIX, CrossSite, LoginRequired, signed_in, token_required

HERE = Path(__file__).parent
templates = Jinja2Templates(directory=HERE / "templates")  # autoescapes: instructions and demos stay text
templates.env.globals["prefix"] = PREFIX
templates.env.filters["thousands"] = lambda n: f"{n:,}"
templates.env.filters["duration"] = lambda s: "-" if s is None else f"{int(s) // 60}m {int(s) % 60:02d}s"

# Scripts and styles from our own files only: a text that slipped past escaping still could not run.
HEADERS = {
    "content-security-policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "same-origin",
}


def is_htmx(request: Request) -> bool:
    return request.headers.get("hx-request") == "true"


def render(request: Request, name: str, context: dict[str, Any] | None = None, status_code: int = 200) -> Response:
    context = {"can_log_out": token_required(request) and signed_in(request), **(context or {})}
    response = templates.TemplateResponse(request, name, context, status_code=status_code)
    response.headers.update(HEADERS)
    return response


def error_page(request: Request, status_code: int, message: str) -> Response:
    """The error as a page, or, for an htmx request, as a message in place of the fragment it asked for (app.js
    swaps 4xx answers in, so the old result does not stay)."""
    name = "_error.html" if is_htmx(request) else "error.html"
    return render(request, name, {"status": status_code, "message": message}, status_code)


def _ours(request: Request) -> bool:
    return request.url.path == PREFIX or request.url.path.startswith(PREFIX + "/")


async def _login_required(request: Request, exc: LoginRequired) -> Response:
    login = f"{PREFIX}/login?next={request.url.path}"
    if is_htmx(request):  # a poll whose session went away: htmx loads the login page in place of the fragment's
        return Response(headers={"HX-Redirect": login})
    return RedirectResponse(login, status_code=303)


async def _cross_site(request: Request, exc: CrossSite) -> Response:
    return error_page(request, 403, "This form was not sent from this site's pages, so it was ignored.")


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    if not _ours(request):
        return await http_exception_handler(request, exc)
    return error_page(request, exc.status_code, exc.detail if isinstance(exc.detail, str) else "Not found")


async def _invalid(request: Request, exc: RequestValidationError) -> Response:
    if not _ours(request):
        return await validation_error(request, exc)
    return error_page(request, 422, f"The form is not right: {plain_reason(exc.errors())}")


EXCEPTION_HANDLERS = {
    LoginRequired: _login_required,
    CrossSite: _cross_site,
    StarletteHTTPException: _http_error,
    RequestValidationError: _invalid,
}
