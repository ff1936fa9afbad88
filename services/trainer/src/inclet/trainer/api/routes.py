"""Routes of the trainer service: create, list, inspect, stop and resume runs, read their logs."""

from typing import Any

import httpx
from fastapi import APIRouter, HTTPException, Query, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from inclet.envs.adapter import DeclarationError
from inclet.shared.http import json_safe
from inclet.shared.schemas import ErrorResponse
from inclet.trainer.api.deps import ManagerDep, SettingsDep
from inclet.trainer.run.config import (
    DEFAULT_PRESET,
    ENV_DESCRIPTION,
    EnvChoice,
    MethodName,
    PresetName,
    RunConfig,
    merge_overrides,
    refuse_owned_fields,
)
from inclet.trainer.run.envs import check_env
from inclet.trainer.runs.folder import RunPaths
from inclet.trainer.runs.store import RunBusy, RunState
from inclet.trainer.settings import TrainerSettings

health = APIRouter(tags=["health"])
api = APIRouter(tags=["runs"])


class RunRequest(BaseModel):
    """A training request: one run per seed."""

    model_config = ConfigDict(extra="forbid")

    env: EnvChoice = Field(description=ENV_DESCRIPTION)
    method: MethodName | None = Field(
        None, description="Task representation (an encoder method, `onehot`, `oracle`); unset: the preset's."
    )
    preset: PresetName = Field(
        DEFAULT_PRESET,
        description="Named defaults under the request's fields: `recommended` (its method read through 16 principal "
        "components) or `paper` (the paper's method and PPO settings).",
    )
    budget: int = Field(gt=0, description="Environment steps per run.")
    seeds: list[int] = Field([0], min_length=1, max_length=32, description="One run per seed.")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="Any `RunConfig` field but those the request's own fields set (env, method, total_steps, seed), "
        "e.g. {'n_envs': 8, 'ppo': {'ent_coef': 0.05}}.",
    )
    check_encoder: bool = Field(True, description="Refuse (422) when the encoder does not answer now.")

    @field_validator("overrides")
    @classmethod
    def _no_second_say(cls, value: dict[str, Any]) -> dict[str, Any]:
        owners = {"env": "env", "method": "method", "total_steps": "budget", "seed": "seeds", "preset": "preset"}
        return refuse_owned_fields(value, owners)


class LogsResponse(BaseModel):
    id: str
    lines: list[str]


def _config(request: RunRequest, seed: int, settings: TrainerSettings) -> RunConfig:
    base = {"env": request.env, "total_steps": request.budget, "seed": seed, "preset": request.preset}
    if request.method is not None:
        base["method"] = request.method
    try:
        config = RunConfig.model_validate(merge_overrides(base, request.overrides))
    except ValidationError as exc:
        errors = [{**e, "loc": ["body", "overrides", *e["loc"]]} for e in exc.errors(include_url=False)]
        raise HTTPException(422, json_safe([{k: v for k, v in e.items() if k != "ctx"} for e in errors])) from None
    return settings.encoder().resolve(config)


def _check_declared_env(config: RunConfig) -> None:
    """A 422 saying what does not fit, when the request's own env declaration does not fit its env."""
    try:
        check_env(config)
    except DeclarationError as exc:
        error = {"type": "env_declaration", "loc": ["body", "env"], "msg": str(exc), "input": config.env_name}
        raise HTTPException(422, [error]) from None


def _check_encoder(url: str) -> None:
    try:
        httpx.get(url.rstrip("/") + "/healthz", timeout=5).raise_for_status()
    except httpx.HTTPError as exc:
        raise HTTPException(
            422,
            [
                {
                    "type": "encoder_unreachable",
                    "loc": ["body", "overrides", "encoder_url"],
                    "msg": f"encoder at {url} is unreachable: {type(exc).__name__}: {exc}",
                    "input": url,
                }
            ],
        ) from None


_FULL = {507: {"model": ErrorResponse, "description": "The runs folder cannot take a new run (full, unwritable)."}}
_BUSY = {409: {"model": ErrorResponse, "description": "Another process still writes the run, or its state forbids it."}}


@api.post("/runs", status_code=201, response_model=list[RunState], responses=_FULL)
def create_runs(request: RunRequest, manager: ManagerDep, settings: SettingsDep) -> list[RunState]:
    """One run per seed, each handed to Ray: it trains once a node has the CPUs it reserves (PENDING until then)."""
    configs = [_config(request, seed, settings) for seed in request.seeds]
    _check_declared_env(configs[0])  # the seeds share the env
    if request.check_encoder:
        for url in {c.encoder_url for c in configs if c.encoder_url}:
            _check_encoder(url)
    try:
        return [manager.submit(c) for c in configs]
    except OSError as exc:  # a full disk or an unwritable runs folder: say so, do not 500
        raise HTTPException(507, f"cannot create the run folder: {type(exc).__name__}: {exc}") from None


@api.get("/runs", response_model=list[RunState])
def list_runs(manager: ManagerDep) -> list[RunState]:
    """Every run in the runs folder, oldest first."""
    return manager.store.all()


def _get(manager: ManagerDep, run_id: str) -> RunState:
    state = manager.store.get(run_id)
    if state is None:
        raise HTTPException(404, f"no run {run_id!r}")
    return state


@api.get("/runs/{run_id}", response_model=RunState)
def get_run(run_id: str, manager: ManagerDep) -> RunState:
    """Status, steps, steps/s, ETA and the latest evaluation of one run."""
    return _get(manager, run_id)


@api.post("/runs/{run_id}/stop", response_model=RunState, status_code=202, responses=_BUSY)
def stop_run(run_id: str, manager: ManagerDep) -> RunState:
    """Stop a run waiting for CPUs now, or ask a running one to checkpoint and stop (its CPUs are freed once it has);
    stopping a finished run changes nothing."""
    _get(manager, run_id)
    try:
        return manager.stop(run_id)
    except RunBusy as exc:
        raise HTTPException(409, str(exc)) from None


@api.post("/runs/{run_id}/resume", response_model=RunState, status_code=202, responses=_BUSY)
def resume_run(run_id: str, manager: ManagerDep) -> RunState:
    """Submit a STOPPED or FAILED run again; it continues from its latest checkpoint."""
    _get(manager, run_id)
    try:
        return manager.resume(run_id)
    except RunBusy as exc:
        raise HTTPException(409, str(exc)) from None


@api.get("/runs/{run_id}/logs", response_model=LogsResponse)
def run_logs(run_id: str, manager: ManagerDep, tail: int = Query(200, ge=1, le=100_000)) -> LogsResponse:
    """The last `tail` lines of the run's training log."""
    _get(manager, run_id)
    path = RunPaths(manager.store.dir(run_id)).log
    lines = path.read_text(errors="replace").splitlines() if path.exists() else []
    return LogsResponse(id=run_id, lines=lines[-tail:])


@health.get("/healthz")
def healthz() -> dict[str, str]:
    """Liveness: the process answers."""
    return {"status": "ok"}


@health.get("/readyz")
def readyz(manager: ManagerDep, response: Response) -> dict[str, Any]:
    """Readiness: the runs folder exists and Ray answers; says which Ray (local or a cluster's address) and its CPUs
    (in all, and not reserved by a run now)."""
    ok = manager.store.root.is_dir()
    cpus: dict[str, float] | str
    try:
        cpus = manager.cluster_cpus()
    except Exception as exc:  # whatever Ray raises, the answer is "not ready, because ..."
        ok, cpus = False, f"{type(exc).__name__}: {exc}"
    response.status_code = 200 if ok else 503
    return {"ready": ok, "runs_dir": str(manager.store.root.resolve()), "ray": manager.cluster or "local", "cpus": cpus}
