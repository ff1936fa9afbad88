"""The run store (one folder per run, `status.json` its state) and `execute_run`, which trains one stored run.

A run folder has one writer at a time, ever: whoever holds its `run.lock`. That is the process training it, or
the scheduler for a moment (runs stopped before starting, or whose worker died). The lock is a POSIX record lock,
so the kernel drops it when its holder dies, however it dies. A stop request is a file (`STOP`) the trainer polls,
so it works across processes and nodes (the runs folder is shared) and survives nothing it should not.
"""

import fcntl
import logging
import os
import secrets
import socket
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from inclet.trainer.config import RunConfig
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.listener import RunListener
from inclet.trainer.render import render_clips
from inclet.trainer.report import write_report
from inclet.trainer.run_folder import RunPaths, read_json, write_json
from inclet.trainer.training import train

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
        if "/" in run_id or run_id.startswith("."):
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


# --- training one run ------------------------------------------------------------------------------------------


def execute_run(
    store: RunStore,
    run_id: str,
    connection: EncoderConnection,
    *,
    vectors: dict[str, list[float]] | None = None,
    listener: RunListener | None = None,
    node: str | None = None,
) -> Status:
    """Train one PENDING stored run in this process, recording progress, the outcome and a report with clips.

    Holds the run's lock throughout: `RunBusy`, with nothing written, when another process has it; a run that is
    no longer PENDING (stopped before it started) is left as it is. `listener` also hears every event (the CLI's
    progress bar); stopping goes through the run's `STOP` file, whoever asks. `node` names the host in the status
    (default: this one). A failure even `status.json` cannot record is raised, for the caller to pass on.
    """
    with run_lock(store.dir(run_id), LOCK_WAIT_S):
        state = store.get(run_id)
        if state is None or state.status != "PENDING":
            return state.status if state else "FAILED"
        listener = listener or RunListener()
        return _execute_locked(store, run_id, connection, vectors, listener, node or socket.gethostname())


def _execute_locked(
    store: RunStore,
    run_id: str,
    connection: EncoderConnection,
    vectors: dict[str, list[float]] | None,
    listener: RunListener,
    node: str,
) -> Status:
    paths = RunPaths(store.dir(run_id))
    with _logging_to(paths.log):
        try:
            config = store.config(run_id)
            store.update(
                run_id, status="RUNNING", started_at=now(), error=None, finished_at=None, node=node, pid=os.getpid()
            )
            log.info("run %s on %s (pid %d): %s", run_id, node, os.getpid(), config.model_dump_json())
            played: dict[str, np.ndarray] = {}  # the vectors training played with, which the clips reuse
            recording = _recording_listener(store, run_id, listener, played)
            outcome = train(
                paths.root,
                config,
                connection=connection,
                vectors=vectors,
                listener=recording,
                should_stop=paths.stop_request.exists,
            )
            if outcome == "SUCCEEDED":
                recording.stage("rendering clips")  # after training, outside its timings
                render_clips(paths.root, connection, played or vectors)
                write_report(paths.root)
        except Exception as exc:  # the reason must reach the status, whatever it was
            _record_failure(store, run_id, exc)
            return "FAILED"
    paths.stop_request.unlink(missing_ok=True)
    store.update(
        run_id,
        status=outcome,
        stage=None,
        eta_s=None if outcome == "STOPPED" else 0.0,
        finished_at=now(),
        resumable=outcome == "STOPPED",
    )
    return outcome


@contextmanager
def _logging_to(path: Path) -> Iterator[None]:
    """The trainer's log records also go to `path` (the run's `train.log`) inside this block."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    trainer_log = logging.getLogger("inclet.trainer")
    trainer_log.addHandler(handler)
    trainer_log.setLevel(logging.INFO)
    try:
        yield
    finally:
        trainer_log.removeHandler(handler)
        handler.close()


def _recording_listener(
    store: RunStore, run_id: str, listener: RunListener, played: dict[str, np.ndarray]
) -> RunListener:
    """A listener that records each event in the run's `status.json` (the vectors in `played`), then passes it on
    to `listener`."""

    def stage(name: str) -> None:
        store.update(run_id, stage=name)
        listener.stage(name)

    def progress(steps: int, total: int, steps_per_s: float) -> None:
        eta = (total - steps) / steps_per_s if steps_per_s > 0 else None
        store.update(run_id, steps=steps, steps_per_s=round(steps_per_s, 1), eta_s=eta)
        listener.progress(steps, total, steps_per_s)

    def evaluation(record: dict[str, Any]) -> None:
        store.update(run_id, latest_evaluation=eval_summary(record))
        listener.evaluation(record)

    def vectors(table: Mapping[str, np.ndarray]) -> None:
        played.update(table)
        listener.vectors(table)

    def traffic(counts: dict[str, Any]) -> None:
        store.update(run_id, encoder_traffic=counts)
        listener.traffic(counts)

    return RunListener(stage=stage, progress=progress, evaluation=evaluation, vectors=vectors, traffic=traffic)


def _record_failure(store: RunStore, run_id: str, exc: Exception) -> None:
    """Record why the run failed in its status; `exc` itself is raised when even that write fails."""
    log.exception("run %s failed", run_id)
    try:
        store.update(
            run_id,
            status="FAILED",
            error=f"{type(exc).__name__}: {exc}",
            stage=None,
            finished_at=now(),
            resumable=RunPaths(store.dir(run_id)).latest_checkpoint() is not None,
        )
    except OSError:
        log.exception("run %s: status.json cannot record the failure", run_id)
        raise exc from None


def request_stop(store: RunStore, run_id: str) -> None:
    RunPaths(store.dir(run_id)).stop_request.touch()
