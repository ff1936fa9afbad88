"""The pages' routes: the HTTP layer over `try_page`, `runs_view` and the run manager the JSON API uses."""

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Form, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError

from inclet.client import EncoderError
from inclet.envs.instructions import ENVS
from inclet.shared.errors import plain_error
from inclet.shared.methods import ENCODER_METHODS
from inclet.trainer.api.deps import ManagerDep, SettingsDep
from inclet.trainer.api.routes import RunRequest, create_runs
from inclet.trainer.outputs.episodes import RenderUnavailable
from inclet.trainer.run.config import DEFAULT_PRESET, METHODS, PRESETS
from inclet.trainer.runs.folder import RunPaths
from inclet.trainer.runs.ray_runs import RayRuns
from inclet.trainer.runs.store import RunBusy, RunState
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.web import runs_view, try_page, watch
from inclet.trainer.web.auth import (
    COOKIE,
    PREFIX,
    CrossSite,
    guard,
    safe_next,
    same_origin,
    session_value,
    token_matches,
    token_required,
)
from inclet.trainer.web.pages import EXCEPTION_HANDLERS, HERE, is_htmx, render

public = APIRouter(prefix=PREFIX, include_in_schema=False)
pages = APIRouter(prefix=PREFIX, include_in_schema=False, dependencies=[Depends(guard)])

FormText = Annotated[str, Form()]


# --- login ------------------------------------------------------------------------------------------------------


@public.get("/login")
def login_form(request: Request, next: str | None = None) -> Response:
    if not token_required(request):
        return RedirectResponse(safe_next(next), status_code=303)
    return render(request, "login.html", {"next": safe_next(next)})


@public.post("/login")
def login(request: Request, token: FormText, next: Annotated[str, Form()] = "") -> Response:
    if not same_origin(request):
        raise CrossSite
    if not token_matches(request, token):
        return render(request, "login.html", {"next": safe_next(next), "error": "Wrong token."}, 403)
    response = RedirectResponse(safe_next(next), status_code=303)
    value = session_value(token)
    secure = request.url.scheme == "https"
    response.set_cookie(COOKIE, value, httponly=True, samesite="strict", secure=secure, path=PREFIX + "/")
    return response


@pages.post("/logout")
def logout(request: Request) -> Response:
    response = RedirectResponse(f"{PREFIX}/login" if token_required(request) else f"{PREFIX}/", status_code=303)
    response.delete_cookie(COOKIE, path=PREFIX + "/", httponly=True, samesite="strict")
    return response


# --- try an instruction -----------------------------------------------------------------------------------------


def _encode_form(
    instruction: str = "", env: str = "clevr_robot", method: str = PRESETS[DEFAULT_PRESET].method
) -> dict[str, Any]:
    return {
        "form": {"instruction": instruction, "env": env, "method": method},
        "expected_s": try_page.expected_seconds(),
        "envs": ENVS,
        "methods": ENCODER_METHODS,
    }


@pages.get("/")
@pages.get("/encode")
def encode_page(request: Request) -> Response:
    return render(request, "encode.html", _encode_form())


@pages.post("/encode")
def encode(request: Request, settings: SettingsDep, instruction: FormText, env: FormText, method: FormText) -> Response:
    context = _encode_form(instruction, env, method)
    if env not in ENVS or method not in ENCODER_METHODS:
        context["error"] = f"Choose an environment of {list(ENVS)} and a method of {list(ENCODER_METHODS)}."
    else:
        try:
            response, round_trip_ms = try_page.encode_instruction(settings.encoder(), instruction, method)
        except (EncoderError, ValidationError) as exc:
            context["error"] = f"Could not encode it: {plain_error(exc)}"
        else:
            result = response.results[0]
            query = urlencode({"instruction": result.instruction, "env": env, "method": method})
            context.update(response=response, result=result, round_trip_ms=round_trip_ms, map_query=query)
    htmx = is_htmx(request)
    # htmx swaps only 2xx answers: a fragment says what went wrong in its text, a whole page in its status too.
    status = 422 if "error" in context and not htmx else 200
    return render(request, "_encode_result.html" if htmx else "encode.html", context, status)


@pages.get("/encode/map")
def encode_map(request: Request, settings: SettingsDep, instruction: str, env: str, method: str) -> Response:
    if env not in ENVS or method not in ENCODER_METHODS:
        raise HTTPException(404, f"no map for env {env!r} and method {method!r}")
    connection = settings.encoder()
    try:
        train = request.app.state.train_sets.get(connection, env, method)
        response, _ = try_page.encode_instruction(connection, instruction, method)  # a cache hit by now
    except (EncoderError, ValidationError) as exc:
        return render(
            request, "_map.html", {"error": f"The train instructions could not be encoded: {plain_error(exc)}"}
        )
    vector = np.asarray(response.results[0].vector, dtype=np.float64)
    context = {
        "env": env,
        "map": try_page.map_view(train, vector, response.results[0].instruction, env),
        "near": try_page.neighbours(train, vector),
    }
    return render(request, "_map.html", context)


# --- runs -------------------------------------------------------------------------------------------------------


def _experiments_root(settings: TrainerSettings) -> Path:
    return settings.experiments_dir or settings.runs_dir


def _runs_context(manager: RayRuns, settings: TrainerSettings) -> dict[str, Any]:
    return {
        "runs": manager.store.all(),
        "envs": ENVS,
        "methods": METHODS,
        "chosen": PRESETS[DEFAULT_PRESET].method,
        "preset": DEFAULT_PRESET,
        "experiments": runs_view.experiment_folders(_experiments_root(settings)),
    }


@pages.get("/runs")
def runs_page(request: Request, manager: ManagerDep, settings: SettingsDep) -> Response:
    return render(request, "runs.html", _runs_context(manager, settings))


@pages.get("/runs/table")
def runs_table(request: Request, manager: ManagerDep) -> Response:
    return render(request, "_runs_table.html", {"runs": manager.store.all()})


def _messages(detail: Any) -> list[str]:
    if isinstance(detail, str):
        return [detail]
    return [f"{'.'.join(str(p) for p in e['loc'] if p != 'body') or 'request'}: {e['msg']}" for e in detail]


@pages.post("/runs")
def start_runs(
    request: Request,
    manager: ManagerDep,
    settings: SettingsDep,
    env: FormText,
    method: FormText,
    budget: FormText,
    seeds: Annotated[str, Form()] = "0",
    overrides: Annotated[str, Form()] = "",
    declaration: Annotated[str, Form()] = "",
) -> Response:
    """The JSON API's `POST /runs`, validation and all, from the form's fields (a pasted env declaration in place
    of the picked env)."""
    started: list[RunState] = []
    errors: list[str] = []
    try:
        chosen_env = _json(declaration, "declaration") if declaration.strip() else env
        body = {
            "env": chosen_env,
            "method": method,
            "budget": budget,
            "seeds": _seeds(seeds),
            "overrides": _json(overrides, "overrides"),
        }
        started = create_runs(RunRequest.model_validate(body), manager, settings)
    except ValidationError as exc:
        errors = _messages(exc.errors(include_url=False))
    except (ValueError, HTTPException) as exc:
        errors = _messages(exc.detail if isinstance(exc, HTTPException) else str(exc))
    outcome = {"errors": errors, "started": started}
    if is_htmx(request):
        return render(request, "_started.html", outcome)
    return render(request, "runs.html", {**_runs_context(manager, settings), **outcome}, 422 if errors else 201)


def _seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"seeds: give whole numbers separated by commas, not {text!r}") from None


def _json(text: str, field: str) -> Any:
    try:
        return json.loads(text) if text.strip() else {}
    except json.JSONDecodeError as exc:
        raise ValueError(f"{field}: not JSON ({exc})") from None


def _run(manager: RayRuns, run_id: str) -> RunState:
    state = manager.store.get(run_id)
    if state is None:
        raise HTTPException(404, f"There is no run {run_id!r}.")
    return state


def _live(manager: RayRuns, state: RunState, message: str | None = None) -> dict[str, Any]:
    run_dir = manager.store.dir(state.id)
    return {
        "state": state,
        "curve": runs_view.curve(run_dir),
        "active": state.status in runs_view.ACTIVE,
        "message": message,
    }


@pages.get("/runs/{run_id}")
def run_page(request: Request, run_id: str, manager: ManagerDep) -> Response:
    state = _run(manager, run_id)
    paths = RunPaths(manager.store.dir(run_id))
    watchable = paths.model.exists() or paths.latest_checkpoint() is not None
    return render(request, "run.html", {**_live(manager, state), "watchable": watchable})


@pages.get("/runs/{run_id}/live")
def run_live(request: Request, run_id: str, manager: ManagerDep) -> Response:
    return render(request, "_run_live.html", _live(manager, _run(manager, run_id)))


@pages.post("/runs/{run_id}/stop")
def stop(request: Request, run_id: str, manager: ManagerDep) -> Response:
    return _act(request, manager, run_id, manager.stop, "Asked to checkpoint and stop.")


@pages.post("/runs/{run_id}/resume")
def resume(request: Request, run_id: str, manager: ManagerDep) -> Response:
    return _act(request, manager, run_id, manager.resume, "Resumed from its latest checkpoint.")


def _act(request: Request, manager: RayRuns, run_id: str, action: Callable[[str], RunState], done: str) -> Response:
    """Stop or resume through the manager, as the JSON API does; the live panel says what happened."""
    _run(manager, run_id)
    try:
        state, message = action(run_id), done
    except RunBusy as exc:
        state, message = _run(manager, run_id), str(exc)
    return render(request, "_run_live.html", _live(manager, state, message))


# --- watch the policy -------------------------------------------------------------------------------------------


@pages.get("/runs/{run_id}/watch")
def watch_page(request: Request, run_id: str, manager: ManagerDep) -> Response:
    state = _run(manager, run_id)
    return render(request, "watch.html", {"state": state, **watch.choices(manager.store.config(run_id).declaration)})


@pages.post("/runs/{run_id}/watch")
def play(
    request: Request,
    run_id: str,
    manager: ManagerDep,
    settings: SettingsDep,
    instruction: Annotated[str, Form()] = "",
    custom: Annotated[str, Form()] = "",
    task: Annotated[str, Form()] = "",
    seed: Annotated[int, Form(ge=0)] = 0,
) -> Response:
    """One episode, rendered: the typed instruction when there is one, else the picked one (else, in an env without
    tasks, the mission the seed draws)."""
    state = _run(manager, run_id)
    config = manager.store.config(run_id)
    text = custom.strip() or instruction or None  # none: an open env's own mission
    try:
        context = watch.episode_view(manager.store.dir(run_id), text, task or None, seed, settings.encoder())
    except (ValueError, EncoderError, RenderUnavailable) as exc:
        context = {"error": f"Could not play it: {plain_error(exc)}"}
    if is_htmx(request):
        return render(request, "_episode.html", context)
    page = {"state": state, **watch.choices(config.declaration), **context}
    return render(request, "watch.html", page, 422 if "error" in context else 200)


# --- experiments ------------------------------------------------------------------------------------------------


def _experiment(settings: TrainerSettings, name: str) -> Path:
    folder = runs_view.experiment_folder(_experiments_root(settings), name)
    if folder is None:
        raise HTTPException(404, f"There is no experiment folder {name!r}.")
    return folder


@pages.get("/experiments")
def experiment_page(request: Request, settings: SettingsDep, name: str) -> Response:
    results = runs_view.experiment_results(_experiment(settings, name))
    return render(request, "experiment.html", {"name": name, **results})


@pages.get("/experiments/figure3.png")
def experiment_figure(settings: SettingsDep, name: str) -> Response:
    figure = _experiment(settings, name) / "figure3.png"
    if not figure.exists():
        raise HTTPException(404, f"{name} has no figure3.png yet.")
    return FileResponse(figure, media_type="image/png")


def mount(app: FastAPI) -> None:
    """The pages, their static files and their error handling, on `app`."""
    app.state.train_sets = try_page.TrainSets()
    app.include_router(public)
    app.include_router(pages)
    app.mount(PREFIX + "/static", StaticFiles(directory=HERE / "static"), name="ui-static")
    for exception, handler in EXCEPTION_HANDLERS.items():
        app.add_exception_handler(exception, handler)
