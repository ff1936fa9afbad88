"""The run store (one folder per run, `status.json` its state) and the scheduler that trains runs in worker processes.

A worker owns its run's `status.json` while it runs; the scheduler writes it only for runs no worker holds
(queued, stopped before starting, or whose worker died). A stop request is a file (`STOP`) the worker polls, so
it works across processes and survives nothing it should not.
"""

import logging
import multiprocessing as mp
import secrets
import threading
import time
from collections import deque
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from inclet.trainer.config import RunConfig
from inclet.trainer.training import Hooks, RunPaths, read_json, train, write_json

log = logging.getLogger("inclet.trainer")

Status = Literal["PENDING", "RUNNING", "SUCCEEDED", "FAILED", "STOPPED"]
STOP_FILE = "STOP"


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
    error: str | None = Field(None, description="Why the run failed.")
    resumable: bool = Field(False, description="A checkpoint exists to resume from.")
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    run_dir: str


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def eval_summary(record: dict[str, Any]) -> dict[str, Any]:
    keep = ("episodes", "success_rate", "ci_low", "ci_high", "mean_return")
    return {"steps": record["steps"], **{s: {k: record[s][k] for k in keep} for s in ("train", "test")}}


class RunBusy(Exception):
    """The run cannot do that in its current state."""


class RunStore:
    """Run folders under `root`: `config.json`, `status.json`, and whatever training writes."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def dir(self, run_id: str) -> Path:
        return self.root / run_id

    def create(self, config: RunConfig, run_id: str | None = None) -> RunState:
        """A new PENDING run; `run_id` names its folder (default: time, env, method, seed and a random tag)."""
        run_id = run_id or (
            f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{config.env}-{config.method}-s{config.seed}-{secrets.token_hex(3)}"
        )
        run_dir = self.dir(run_id)
        run_dir.mkdir(parents=True)
        write_json(run_dir / "config.json", config.model_dump(mode="json"))
        state = RunState(
            id=run_id,
            status="PENDING",
            env=config.env,
            method=config.method,
            seed=config.seed,
            total_steps=config.total_steps,
            created_at=now(),
            run_dir=str(run_dir.resolve()),
        )
        self.save(state)
        return state

    def save(self, state: RunState) -> None:
        write_json(self.dir(state.id) / "status.json", state.model_dump(mode="json"))

    def get(self, run_id: str) -> RunState | None:
        if "/" in run_id or run_id.startswith("."):
            return None
        data = read_json(self.dir(run_id) / "status.json")
        return RunState.model_validate(data) if data else None

    def config(self, run_id: str) -> RunConfig:
        return RunConfig.model_validate(read_json(self.dir(run_id) / "config.json"))

    def all(self) -> list[RunState]:
        states = (self.get(p.name) for p in sorted(self.root.iterdir()) if p.is_dir())
        return [s for s in states if s is not None]

    def update(self, run_id: str, **fields: Any) -> RunState:
        state = self.get(run_id)
        assert state is not None, run_id
        state = state.model_copy(update=fields)
        self.save(state)
        return state


# --- the worker process --------------------------------------------------------------------------------------


def execute_run(store: RunStore, run_id: str, encoder: dict[str, Any], listener: Hooks | None = None) -> Status:
    """Train one stored run in this process, recording progress and the outcome in its status.

    `listener` also hears every event (the CLI's progress bar); its `should_stop` is ignored: stopping goes
    through the run's `STOP` file, whoever asks.
    """
    listener = listener or Hooks()
    run_dir = store.dir(run_id)
    handler = logging.FileHandler(run_dir / "train.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    trainer_log = logging.getLogger("inclet.trainer")
    trainer_log.addHandler(handler)
    trainer_log.setLevel(logging.INFO)
    stop_file = run_dir / STOP_FILE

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

    hooks = Hooks(stage=stage, progress=progress, evaluation=evaluation, should_stop=stop_file.exists)
    try:
        config = store.config(run_id)
        store.update(run_id, status="RUNNING", started_at=now(), error=None, finished_at=None)
        log.info("run %s: %s", run_id, config.model_dump_json())
        outcome: Status = train(run_dir, config, hooks=hooks, **encoder)
    except Exception as exc:  # the reason must reach the status, whatever it was
        log.exception("run %s failed", run_id)
        store.update(
            run_id,
            status="FAILED",
            error=f"{type(exc).__name__}: {exc}",
            stage=None,
            finished_at=now(),
            resumable=RunPaths(run_dir).latest_checkpoint() is not None,
        )
        return "FAILED"
    finally:
        trainer_log.removeHandler(handler)
        handler.close()
    stop_file.unlink(missing_ok=True)
    store.update(
        run_id,
        status=outcome,
        stage=None,
        eta_s=None if outcome == "STOPPED" else 0.0,
        finished_at=now(),
        resumable=outcome == "STOPPED",
    )
    return outcome


def run_worker(runs_root: str, run_id: str, encoder: dict[str, Any]) -> None:
    """Entry point of a worker process."""
    if execute_run(RunStore(Path(runs_root)), run_id, encoder) == "FAILED":
        raise SystemExit(1)


def request_stop(store: RunStore, run_id: str) -> None:
    (store.dir(run_id) / STOP_FILE).touch()


# --- the scheduler --------------------------------------------------------------------------------------------


class RunManager:
    """Queues runs and trains at most `max_concurrent` at a time, each in its own (spawned) process."""

    def __init__(self, store: RunStore, *, max_concurrent: int, encoder: dict[str, Any]) -> None:
        self.store = store
        self.max_concurrent = max_concurrent
        self.encoder = encoder  # token, deadline and timeout, passed to every worker
        self._queue: deque[str] = deque()
        self._workers: dict[str, mp.process.BaseProcess] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._context = mp.get_context("spawn")  # a clean interpreter: no server threads or sockets inherited
        self._recover()
        self._thread = threading.Thread(target=self._loop, name="run-scheduler", daemon=True)

    def start(self) -> None:
        """Start scheduling: queued runs begin training."""
        self._thread.start()

    def _recover(self) -> None:
        """Runs left RUNNING by a previous service process were interrupted; PENDING ones queue again."""
        for state in self.store.all():
            if state.status == "RUNNING":
                self.store.update(
                    state.id,
                    status="FAILED",
                    error="interrupted: the trainer service stopped while the run was training",
                    stage=None,
                    finished_at=now(),
                    resumable=RunPaths(self.store.dir(state.id)).latest_checkpoint() is not None,
                )
            elif state.status == "PENDING":
                self._queue.append(state.id)

    def submit(self, config: RunConfig) -> RunState:
        with self._lock:
            state = self.store.create(config)
            self._queue.append(state.id)
        return state

    def stop(self, run_id: str) -> RunState:
        """Queued: stopped at once. Running: asked to checkpoint and stop (the status follows shortly)."""
        with self._lock:
            if run_id in self._queue:
                self._queue.remove(run_id)
                return self.store.update(
                    run_id,
                    status="STOPPED",
                    finished_at=now(),
                    resumable=RunPaths(self.store.dir(run_id)).latest_checkpoint() is not None,
                )
            if run_id in self._workers:
                request_stop(self.store, run_id)
            state = self.store.get(run_id)
            assert state is not None
            return state

    def resume(self, run_id: str) -> RunState:
        """Queue a stopped or failed run again; it continues from its latest checkpoint (from scratch if none).

        Raises `RunBusy` unless the run is STOPPED or FAILED and not queued. A worker that has just reported
        STOPPED may still be exiting: the run starts again once it has.
        """
        with self._lock:
            state = self.store.get(run_id)
            assert state is not None
            if run_id in self._queue or state.status not in ("STOPPED", "FAILED"):
                raise RunBusy(f"run {run_id} is {state.status}; only STOPPED or FAILED runs can be resumed")
            (self.store.dir(run_id) / STOP_FILE).unlink(missing_ok=True)
            state = self.store.update(run_id, status="PENDING", error=None, stage=None, finished_at=None)
            self._queue.append(run_id)
        return state

    def _loop(self) -> None:
        while not self._closed.wait(0.2):
            with self._lock:
                self._reap()
                ready = [r for r in self._queue if r not in self._workers]
                for run_id in ready[: max(0, self.max_concurrent - len(self._workers))]:
                    self._queue.remove(run_id)
                    self._start(run_id)

    def _start(self, run_id: str) -> None:
        process = self._context.Process(
            target=run_worker, args=(str(self.store.root), run_id, self.encoder), name=f"run-{run_id}", daemon=False
        )
        process.start()
        self._workers[run_id] = process
        log.info("run %s started in process %d", run_id, process.pid)

    def _reap(self) -> None:
        for run_id, process in list(self._workers.items()):
            if process.is_alive():
                continue
            process.join()
            del self._workers[run_id]
            state = self.store.get(run_id)
            if state is not None and state.status == "RUNNING":  # the worker died without saying why
                self.store.update(
                    run_id,
                    status="FAILED",
                    error=f"worker process exited with code {process.exitcode}",
                    stage=None,
                    finished_at=now(),
                    resumable=RunPaths(self.store.dir(run_id)).latest_checkpoint() is not None,
                )
            log.info("run %s finished: %s", run_id, state.status if state else "?")

    def close(self, timeout_s: float = 30.0) -> None:
        """Ask running workers to checkpoint and stop, wait for them, then stop scheduling."""
        self._closed.set()
        if self._thread.is_alive():
            self._thread.join()
        with self._lock:
            for run_id in self._workers:
                request_stop(self.store, run_id)
            deadline = time.monotonic() + timeout_s
            for process in self._workers.values():
                process.join(max(0.0, deadline - time.monotonic()))
                if process.is_alive():
                    process.terminate()
            self._reap()
