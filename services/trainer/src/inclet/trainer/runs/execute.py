"""`execute_run`: one stored run trained in this process, its progress, outcome, report and clips recorded."""

import logging
import os
import socket
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from inclet.trainer.outputs.episodes import render_clips
from inclet.trainer.outputs.report import write_report
from inclet.trainer.run.listener import RunListener
from inclet.trainer.run.training import train
from inclet.trainer.runs.folder import RunPaths
from inclet.trainer.runs.store import LOCK_WAIT_S, RunStore, Status, eval_summary, now, run_lock
from inclet.trainer.vectors.connection import EncoderConnection

log = logging.getLogger("inclet.trainer")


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
    """The trainer's log records, and the encoder client's (its vector fetches), also go to `path` (the run's
    `train.log`) inside this block."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    loggers = [logging.getLogger(name) for name in ("inclet.trainer", "inclet.client")]
    for logger in loggers:
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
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
