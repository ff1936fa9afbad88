"""The run store: one folder per run, `status.json` its state, `run.lock` its one writer.

A run folder has one writer at a time, ever: whoever holds its `run.lock`. That is the process training it, or
the scheduler for a moment (runs stopped before starting, or whose worker died). The lock is a POSIX record lock,
so the kernel drops it when its holder dies, however it dies. A stop request is a file (`STOP`) the trainer polls,
so it works across processes and nodes (the runs folder is shared) and survives nothing it should not.
"""

import fcntl
import logging
import os
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from inclet.trainer.run.config import RunConfig
from inclet.trainer.runs.folder import RunPaths, read_json, write_json

log = logging.getLogger("inclet.trainer")

Status = Literal["PENDING", "RUNNING", "SUCCEEDED", "FAILED", "STOPPED"]
INTERRUPTED = "interrupted: the trainer service stopped while the run was training"
LOCK_WAIT_S = 2.0  # a writer waits out one that holds the lock for a moment (an exiting worker, the scheduler)


class RunState(BaseModel):
    """What `GET /runs/{id}` shows; stored as the run folder's `status.json`."""

    id: str
    status: Status
    env: str
    method: str
    seed: int
    preset: str | None = Field(None, description="The preset the run's unset fields came from (`RunConfig.preset`).")
    total_steps: int
    steps: int = 0
    steps_per_s: float = 0.0
    eta_s: float | None = Field(None, description="Seconds left at the current speed.")
    stage: str | None = Field(None, description="What the run is doing now (fetching vectors, training, ...).")
    latest_evaluation: dict[str, Any] | None = Field(None, description="Summary of the newest evaluation.")
    encoder_traffic: dict[str, Any] | None = Field(
        None,
        description="An encoder method's requests so far: `requests`, `instructions` sent, `computed` by the "
        "encoder and `encoder_cache_hits`, `seconds` waited and the `slowest_s` request, `lookups` of a vector "
        "and `distinct` instructions met.",
    )
    error: str | None = Field(None, description="Why the run failed.")
    resumable: bool = Field(False, description="A checkpoint exists to resume from.")
    node: str | None = Field(None, description="Host that trains or trained the run (with its Ray node id on Ray).")
    pid: int | None = Field(None, description="Process that trains or trained the run, on that host.")
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    run_dir: str = Field(description="The run folder, where this trainer finds it (not stored: folders can move).")


# The longest file name the file systems a runs folder lives on take (ext4, xfs, NFS).
MAX_RUN_ID_CHARS = 255


def is_run_id(text: str) -> bool:
    """Whether `text` can name a run folder: one path part, not hidden, no control character, not too long."""
    return (
        0 < len(text.encode()) <= MAX_RUN_ID_CHARS
        and "/" not in text
        and "\\" not in text
        and not text.startswith(".")
        and text.isprintable()
    )


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def eval_summary(record: dict[str, Any]) -> dict[str, Any]:
    keep = ("episodes", "success_rate", "ci_low", "ci_high", "mean_return")
    return {"steps": record["steps"], **{s: {k: record[s][k] for k in keep} for s in ("train", "test") if s in record}}


class RunBusy(Exception):
    """The run cannot do that in its current state."""


@contextmanager
def run_lock(run_dir: Path, wait_s: float = 0.0) -> Iterator[None]:
    """Be the only writer of a run folder inside this block; `RunBusy` when another process still is after `wait_s`.

    `lockf`, not `flock`: the env processes a worker forks do not inherit the lock, so it is free once the worker
    is gone. The lock belongs to the process: never nest this for one folder (the inner exit would release it).
    """
    fd = os.open(RunPaths(run_dir).lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except (BlockingIOError, PermissionError):
                if time.monotonic() >= deadline:
                    raise RunBusy(f"run {run_dir.name} is being written by another process") from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)


def _file_identity(path: Path) -> tuple[int, int] | None:
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_ino, stat.st_mtime_ns


class RunStore:
    """Run folders under `root`: `config.json`, `status.json`, and whatever training writes."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        # States this process could not write (a full disk), with the identity of the status.json they supersede.
        self._unsaved: dict[str, tuple[RunState, tuple[int, int] | None]] = {}

    def dir(self, run_id: str) -> Path:
        return self.root / run_id

    def create(self, config: RunConfig, run_id: str | None = None) -> RunState:
        """A new PENDING run; `run_id` names its folder (default: time, env, method, seed and a random tag)."""
        run_id = run_id or (
            f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{config.env_name}-{config.method}-s{config.seed}-{secrets.token_hex(3)}"
        )
        run_dir = self.dir(run_id)
        run_dir.mkdir(parents=True)
        paths = RunPaths(run_dir)
        paths.lock.touch()  # so that the run can still be locked once its folder turns read-only
        write_json(paths.config, config.model_dump(mode="json"))
        state = RunState(
            id=run_id,
            status="PENDING",
            env=config.env_name,
            method=config.method,
            seed=config.seed,
            preset=config.preset,
            total_steps=config.total_steps,
            created_at=now(),
            run_dir=str(run_dir.resolve()),
        )
        self.save(state)
        return state

    def save(self, state: RunState) -> None:
        write_json(RunPaths(self.dir(state.id)).status, state.model_dump(mode="json", exclude={"run_dir"}))

    def keep(self, state: RunState) -> None:
        """Remember a state `status.json` could not take: `get` tells it until that file changes."""
        self._unsaved[state.id] = (state, _file_identity(RunPaths(self.dir(state.id)).status))

    def get(self, run_id: str) -> RunState | None:
        """The run's state; None for a run that does not exist, or for an id that cannot name a run folder."""
        if not is_run_id(run_id):
            return None
        path = RunPaths(self.dir(run_id)).status
        if run_id in self._unsaved:
            state, superseded = self._unsaved[run_id]
            if _file_identity(path) == superseded:
                return state
            self._unsaved.pop(run_id, None)  # written since: the file is newer
        data = read_json(path)
        return RunState.model_validate({**data, "run_dir": str(self.dir(run_id).resolve())}) if data else None

    def config(self, run_id: str) -> RunConfig:
        return RunConfig.model_validate(read_json(RunPaths(self.dir(run_id)).config))

    def all(self) -> list[RunState]:
        states = (self.get(p.name) for p in sorted(self.root.iterdir()) if p.is_dir())
        return [s for s in states if s is not None]

    def update(self, run_id: str, **fields: Any) -> RunState:
        state = self.get(run_id)
        assert state is not None, run_id
        state = state.model_copy(update=fields)
        self.save(state)
        return state


def request_stop(store: RunStore, run_id: str) -> None:
    RunPaths(store.dir(run_id)).stop_request.touch()
