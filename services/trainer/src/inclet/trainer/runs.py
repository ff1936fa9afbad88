"""The run store (one folder per run, `status.json` its state) and the scheduler that trains runs in worker processes.

A run folder has one writer at a time, ever: whoever holds its `run.lock`. That is the worker while it trains, or
the scheduler for a moment (queued runs, stopped before starting, or whose worker died). The lock is a POSIX
record lock, so the kernel drops it when its holder dies, however it dies. A worker whose service is gone (even
SIGKILLed) checkpoints and stops, and a restarted service leaves a run alone until no process holds it. A stop
request is a file (`STOP`) the worker polls, so it works across processes and survives nothing it should not.
"""

import fcntl
import logging
import multiprocessing as mp
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Literal, NamedTuple

from pydantic import BaseModel, Field

from inclet.trainer.config import RunConfig
from inclet.trainer.training import Hooks, RunPaths, read_json, train, write_json

log = logging.getLogger("inclet.trainer")

Status = Literal["PENDING", "RUNNING", "SUCCEEDED", "FAILED", "STOPPED"]
STOP_FILE = "STOP"
LOCK_FILE = "run.lock"
INTERRUPTED = "interrupted: the trainer service stopped while the run was training"
LOCK_WAIT_S = 2.0  # a writer waits out one that holds the lock for a moment (an exiting worker, the scheduler)
ORPHAN_GRACE_S = 30.0  # an orphaned worker that has not checkpointed and stopped by then exits outright
# A pipe holds 64 KiB and the scheduler reads a worker's last words once it has exited: more would block the worker.
LAST_WORDS_CHARS = 4000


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


@contextmanager
def run_lock(run_dir: Path, wait_s: float = 0.0) -> Iterator[None]:
    """Be the only writer of a run folder inside this block; `RunBusy` when another process still is after `wait_s`.

    `lockf`, not `flock`: the env processes a worker forks do not inherit the lock, so it is free once the worker
    is gone. The lock belongs to the process: never nest this for one folder (the inner exit would release it).
    """
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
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
            f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{config.env}-{config.method}-s{config.seed}-{secrets.token_hex(3)}"
        )
        run_dir = self.dir(run_id)
        run_dir.mkdir(parents=True)
        (run_dir / LOCK_FILE).touch()  # so that the run can still be locked once its folder turns read-only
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

    def keep(self, state: RunState) -> None:
        """Remember a state `status.json` could not take: `get` tells it until that file changes."""
        self._unsaved[state.id] = (state, _file_identity(self.dir(state.id) / "status.json"))

    def get(self, run_id: str) -> RunState | None:
        if "/" in run_id or run_id.startswith("."):
            return None
        path = self.dir(run_id) / "status.json"
        if run_id in self._unsaved:
            state, superseded = self._unsaved[run_id]
            if _file_identity(path) == superseded:
                return state
            self._unsaved.pop(run_id, None)  # written since: the file is newer
        data = read_json(path)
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


def execute_run(
    store: RunStore,
    run_id: str,
    encoder: dict[str, Any],
    listener: Hooks | None = None,
    orphaned: threading.Event | None = None,
) -> Status:
    """Train one stored run in this process, recording progress and the outcome in its status.

    Holds the run's lock throughout: `RunBusy`, with nothing written, when another process has it. `listener` also
    hears every event (the CLI's progress bar); its `should_stop` is ignored: stopping goes through the run's
    `STOP` file, whoever asks. `orphaned` set (see `watch_parent`) also stops the run at a checkpoint, which then
    ends FAILED as interrupted, resumable. A failure even `status.json` cannot record is raised, for the caller
    to pass on.
    """
    with run_lock(store.dir(run_id), LOCK_WAIT_S):
        return _execute_locked(store, run_id, encoder, listener or Hooks(), orphaned or threading.Event())


def _execute_locked(
    store: RunStore, run_id: str, encoder: dict[str, Any], listener: Hooks, orphaned: threading.Event
) -> Status:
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

    def should_stop() -> bool:
        return stop_file.exists() or orphaned.is_set()

    hooks = Hooks(stage=stage, progress=progress, evaluation=evaluation, should_stop=should_stop)
    try:
        config = store.config(run_id)
        store.update(run_id, status="RUNNING", started_at=now(), error=None, finished_at=None)
        log.info("run %s: %s", run_id, config.model_dump_json())
        outcome: Status = train(run_dir, config, hooks=hooks, **encoder)
    except Exception as exc:  # the reason must reach the status, whatever it was
        log.exception("run %s failed", run_id)
        try:
            store.update(
                run_id,
                status="FAILED",
                error=f"{type(exc).__name__}: {exc}",
                stage=None,
                finished_at=now(),
                resumable=RunPaths(run_dir).latest_checkpoint() is not None,
            )
        except OSError:
            log.exception("run %s: status.json cannot record the failure", run_id)
            raise exc from None
        return "FAILED"
    finally:
        trainer_log.removeHandler(handler)
        handler.close()
    stop_file.unlink(missing_ok=True)
    if outcome == "STOPPED" and orphaned.is_set():
        store.update(run_id, status="FAILED", error=INTERRUPTED, stage=None, finished_at=now(), resumable=True)
        return "FAILED"
    store.update(
        run_id,
        status=outcome,
        stage=None,
        eta_s=None if outcome == "STOPPED" else 0.0,
        finished_at=now(),
        resumable=outcome == "STOPPED",
    )
    return outcome


def run_worker(runs_root: str, run_id: str, encoder: dict[str, Any], parent_pid: int, last_words: Connection) -> None:
    """Entry point of a worker process. A failure its run's status cannot record (a full disk) it tells the
    scheduler through `last_words`, a pipe: that needs no disk."""
    orphaned = threading.Event()
    threading.Thread(target=watch_parent, args=(parent_pid, orphaned), name="watch-parent", daemon=True).start()
    try:
        outcome = execute_run(RunStore(Path(runs_root)), run_id, encoder, orphaned=orphaned)
    except Exception as exc:
        last_words.send(f"{type(exc).__name__}: {exc}"[:LAST_WORDS_CHARS])
        raise
    if outcome == "FAILED":
        raise SystemExit(1)


def watch_parent(parent_pid: int, orphaned: threading.Event) -> None:
    """Once the service that started this worker is gone, even SIGKILLed, set `orphaned` (the run checkpoints and
    stops); exit outright if it has not within `ORPHAN_GRACE_S` (stuck retrying the encoder, say). Every file a run
    writes is replaced atomically, so either way its folder stays consistent for a resume.

    Polling the parent pid, which the parent passed in, has no start-up race; PR_SET_PDEATHSIG would fire when the
    parent's scheduler thread ends rather than the parent itself.
    """
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    log.warning("the trainer service (pid %d) is gone: checkpointing and stopping", parent_pid)
    orphaned.set()
    time.sleep(ORPHAN_GRACE_S)
    log.error("still running %.0f s after the trainer service died: exiting", ORPHAN_GRACE_S)
    os._exit(1)


def request_stop(store: RunStore, run_id: str) -> None:
    (store.dir(run_id) / STOP_FILE).touch()


# --- the scheduler --------------------------------------------------------------------------------------------


class Worker(NamedTuple):
    process: mp.process.BaseProcess
    last_words: Connection  # what the worker could not write to its run's status, if anything


def said(connection: Connection) -> str | None:
    """What a finished worker sent before exiting, if anything (EOF: nothing)."""
    try:
        return connection.recv() if connection.poll() else None
    except EOFError:
        return None


class RunManager:
    """Queues runs and trains at most `max_concurrent` at a time, each in its own (spawned) process."""

    def __init__(self, store: RunStore, *, max_concurrent: int, encoder: dict[str, Any]) -> None:
        self.store = store
        self.max_concurrent = max_concurrent
        self.encoder = encoder  # token, deadline and timeout, passed to every worker
        self._queue: deque[str] = deque()
        self._workers: dict[str, Worker] = {}
        self._elsewhere: set[str] = set()  # RUNNING or PENDING runs another process may hold (an old worker)
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._context = mp.get_context("spawn")  # a clean interpreter: no server threads or sockets inherited
        self._recover()
        self._thread = threading.Thread(target=self._loop, name="run-scheduler", daemon=True)

    def start(self) -> None:
        """Start scheduling: queued runs begin training."""
        self._thread.start()

    def _recover(self) -> None:
        """Runs left RUNNING by a previous service process were interrupted; PENDING ones queue again. Both wait while
        another process still holds them (a worker of the old service, checkpointing before it stops)."""
        self._elsewhere.update(s.id for s in self.store.all() if s.status in ("RUNNING", "PENDING"))
        self._adopt()
        for run_id in sorted(self._elsewhere):
            log.warning("run %s is held by another process; it is left alone until that lets go", run_id)

    def _adopt(self) -> None:
        """Take over the runs of `_elsewhere` no other process holds any more."""
        for run_id in sorted(self._elsewhere):
            try:
                state = self._transition(
                    run_id,
                    ("RUNNING",),
                    status="FAILED",
                    error=INTERRUPTED,
                    stage=None,
                    finished_at=now(),
                    resumable=self._resumable(run_id),
                )
            except RunBusy:
                continue
            self._elsewhere.discard(run_id)
            if state is not None and state.status == "PENDING" and run_id not in self._queue:
                self._queue.append(run_id)

    def _resumable(self, run_id: str) -> bool:
        return RunPaths(self.store.dir(run_id)).latest_checkpoint() is not None

    def _transition(
        self, run_id: str, allowed: tuple[Status, ...], wait_s: float = 0.0, **fields: Any
    ) -> RunState | None:
        """Update a run's status as its writer of the moment (holding its lock), if it is one of `allowed`.

        Returns the run's state, updated or not (None: its folder is gone); `RunBusy` while another process holds
        the run. A state the disk refuses (full, read-only) is kept in memory, so the API still tells it.
        """
        try:
            with run_lock(self.store.dir(run_id), wait_s):
                return self._apply(run_id, allowed, fields, save=True)
        except OSError as exc:
            log.error("run %s: cannot write its status (%s: %s); keeping it in memory", run_id, type(exc).__name__, exc)
            return self._apply(run_id, allowed, fields, save=False)

    def _apply(
        self, run_id: str, allowed: tuple[Status, ...], fields: dict[str, Any], *, save: bool
    ) -> RunState | None:
        state = self.store.get(run_id)
        if state is None or state.status not in allowed:
            return state
        state = state.model_copy(update=fields)
        if save:
            self.store.save(state)
        else:
            self.store.keep(state)
        return state

    def submit(self, config: RunConfig) -> RunState:
        with self._lock:
            state = self.store.create(config)
            self._queue.append(state.id)
        return state

    def stop(self, run_id: str) -> RunState:
        """Queued: stopped at once. Running: asked to checkpoint and stop (the status follows shortly)."""
        with self._lock:
            if run_id in self._queue:
                fields = {"status": "STOPPED", "finished_at": now(), "resumable": self._resumable(run_id)}
                state = self._transition(run_id, ("PENDING",), LOCK_WAIT_S, **fields)
                self._queue.remove(run_id)
                assert state is not None
                return state
            if run_id in self._workers or run_id in self._elsewhere:  # whichever process trains it polls the file
                request_stop(self.store, run_id)
            state = self.store.get(run_id)
            assert state is not None
            return state

    def resume(self, run_id: str) -> RunState:
        """Queue a stopped or failed run again; it continues from its latest checkpoint (from scratch if none).

        Raises `RunBusy` unless the run is STOPPED or FAILED, not queued and no other process holds it (a worker of
        a previous service still stopping). A worker that has just reported STOPPED may still be exiting: the run
        starts again once it has.
        """
        with self._lock:
            state = self.store.get(run_id)
            assert state is not None
            resumable: tuple[Status, ...] = ("STOPPED", "FAILED")
            if run_id in self._queue or state.status not in resumable:
                raise RunBusy(f"run {run_id} is {state.status}; only STOPPED or FAILED runs can be resumed")
            fields = {"status": "PENDING", "error": None, "stage": None, "finished_at": None}
            state = self._transition(run_id, resumable, LOCK_WAIT_S, **fields)
            assert state is not None
            if state.status != "PENDING":  # its previous writer changed it meanwhile
                raise RunBusy(f"run {run_id} is {state.status}; only STOPPED or FAILED runs can be resumed")
            self._elsewhere.discard(run_id)
            (self.store.dir(run_id) / STOP_FILE).unlink(missing_ok=True)
            self._queue.append(run_id)
        return state

    def _loop(self) -> None:
        while not self._closed.wait(0.2):
            with self._lock:
                self._reap()
                self._adopt()
                ready = [r for r in self._queue if r not in self._workers]
                for run_id in ready[: max(0, self.max_concurrent - len(self._workers))]:
                    self._queue.remove(run_id)
                    self._start(run_id)

    def _start(self, run_id: str) -> None:
        last_words, tell = self._context.Pipe(duplex=False)
        process = self._context.Process(
            target=run_worker,
            args=(str(self.store.root), run_id, self.encoder, os.getpid(), tell),
            name=f"run-{run_id}",
            daemon=False,
        )
        process.start()
        tell.close()  # the worker has its copy; with ours closed, EOF says it sent nothing
        self._workers[run_id] = Worker(process, last_words)
        log.info("run %s started in process %d", run_id, process.pid)

    def _reap(self) -> None:
        for run_id, (process, last_words) in list(self._workers.items()):
            if process.is_alive():
                continue
            process.join()
            del self._workers[run_id]
            reason = said(last_words) or f"worker process exited with code {process.exitcode}"
            last_words.close()
            # Still RUNNING, or PENDING and not queued again: the worker died without recording why.
            unfinished: tuple[Status, ...] = ("RUNNING",) if run_id in self._queue else ("RUNNING", "PENDING")
            fields = {"status": "FAILED", "error": reason, "stage": None, "finished_at": now()}
            try:
                state = self._transition(run_id, unfinished, resumable=self._resumable(run_id), **fields)
            except RunBusy:  # another process took the run (this worker could not): look again once it lets go
                self._elsewhere.add(run_id)
                state = self.store.get(run_id)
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
            for process, _ in self._workers.values():
                process.join(max(0.0, deadline - time.monotonic()))
                if process.is_alive():
                    process.terminate()
            self._reap()
