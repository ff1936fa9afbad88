"""Runs on Ray: each run is one Ray actor that reserves the run's CPUs. Ray's scheduler places it on any node with
room, and a run that fits nowhere yet waits, PENDING, until one has: concurrency is what the cluster allows.

By default the trainer starts a local Ray of its own and stops it with itself; stopping the trainer checkpoints
and stops its runs. With `INCLET_TRAINER_RAY_ADDRESS` (or `RAY_ADDRESS`) it joins a long-lived cluster instead:
there runs are detached actors named after their folder, so they keep training while the trainer is away, and a
restarted trainer finds them by name. Run folders live under one path every node can write: status, evaluations
and checkpoints are files, whichever node trains the run.

Why actors: a Ray task is owned by the process that submitted it and dies with it, and cannot be looked up later;
a detached actor outlives its submitter and has a name. Ray Tune would add a trial runner with its own
checkpoints and results beside the run folders the API already serves; one actor per run keeps the run what it
is in the CLI (`execute_run`), only placed by Ray.
"""

import contextlib
import hashlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import ray
from ray.exceptions import RayActorError, RayError, RayTaskError

from inclet.trainer.run.config import RunConfig
from inclet.trainer.runs.execute import execute_run
from inclet.trainer.runs.folder import RunPaths
from inclet.trainer.runs.store import (
    INTERRUPTED,
    LOCK_WAIT_S,
    RunBusy,
    RunState,
    RunStore,
    Status,
    now,
    request_stop,
    run_lock,
)
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.connection import EncoderConnection

log = logging.getLogger("inclet.trainer")

FINISHED: tuple[Status, ...] = ("SUCCEEDED", "FAILED", "STOPPED")
# A finished run's actor that no trainer collects (the trainer is gone) exits after this, freeing its CPUs.
LINGER_S = 300.0
# The local Ray's object store holds vector tables only (one vector per instruction): keep it small.
LOCAL_OBJECT_STORE_BYTES = 128 * 2**20


class RayUnavailable(RuntimeError):
    """The Ray cluster the settings name does not answer."""


def cluster_address(settings: TrainerSettings) -> str | None:
    """The long-lived cluster to join (the setting, else RAY_ADDRESS), or None for a local Ray of the trainer's."""
    return settings.ray_address or os.environ.get("RAY_ADDRESS") or None


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """`RayUnavailable`, with what to do, when nothing listens at a `host:port` address (Ray itself would wait for
    minutes); `auto` and Ray Client (`ray://`) addresses are left to Ray."""
    if not address or address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except (OSError, ValueError) as exc:
        raise RayUnavailable(
            f"the Ray cluster at {address} does not answer ({type(exc).__name__}: {exc}); start it (`ray start "
            "--head`) or unset INCLET_TRAINER_RAY_ADDRESS and RAY_ADDRESS to run on a local Ray"
        ) from None


def connect(settings: TrainerSettings) -> str | None:
    """Start or join Ray; returns the cluster's address when it is a long-lived one, None for a local Ray of ours.

    `ray.init` replaces the SIGTERM handler with one that exits at once; the caller's (uvicorn's graceful shutdown,
    which stops the runs first) is put back.
    """
    address = cluster_address(settings)
    check_reachable(address)
    sigterm = signal.getsignal(signal.SIGTERM)
    if address:
        ray.init(address=address, namespace=settings.ray_namespace, log_to_driver=False)
    else:
        ray.init(
            address="local",
            num_cpus=settings.ray_cpus or os.cpu_count(),
            namespace=settings.ray_namespace,
            include_dashboard=False,
            log_to_driver=False,
            object_store_memory=LOCAL_OBJECT_STORE_BYTES,
        )
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, sigterm)
    return address


@ray.remote(max_concurrency=4)
class RunActor:
    """Trains one stored run from the moment Ray places it: the constructor starts training, so a run whose trainer
    has gone meanwhile still trains; `result` waits for the outcome (or raises what `execute_run` raised)."""

    def __init__(
        self, runs_root: str, run_id: str, connection: EncoderConnection, vectors: dict[str, list[float]] | None
    ) -> None:
        self._done = threading.Event()
        self._outcome: Status | None = None
        self._error: Exception | None = None
        store = RunStore(Path(runs_root))
        node = f"{ray.util.get_node_ip_address()} (Ray node {ray.get_runtime_context().get_node_id()[:12]})"
        args = (store, run_id, connection, vectors, node)
        threading.Thread(target=self._train, args=args, name=f"run-{run_id}", daemon=True).start()

    def _train(
        self,
        store: RunStore,
        run_id: str,
        connection: EncoderConnection,
        vectors: dict[str, list[float]] | None,
        node: str,
    ) -> None:
        try:
            self._outcome = execute_run(store, run_id, connection, vectors=vectors, node=node)
        except Exception as exc:  # told to whoever collects the result
            self._error = exc
        finally:
            self._done.set()
            threading.Timer(LINGER_S, os._exit, args=(0,)).start()

    def result(self) -> Status:
        self._done.wait()
        if self._error is not None:
            raise self._error
        assert self._outcome is not None
        return self._outcome


class Tracked(NamedTuple):
    actor: Any  # ray.actor.ActorHandle
    result: ray.ObjectRef


def failure_reason(error: RayError) -> str:
    """What a run's actor said when it failed: the run's own exception, or how its worker died."""
    if isinstance(error, RayTaskError):
        cause = error.cause
        return f"{type(cause).__name__}: {cause}" if cause is not None else str(error).splitlines()[0]
    if isinstance(error, RayActorError):
        detail = " ".join(str(error).split())[:400]
        return f"the Ray worker training the run died: {detail}"
    return f"{type(error).__name__}: {error}"


class RayRuns:
    """Submits stored runs to Ray, one actor each, and records what Ray says of them (a worker that died, an
    error the run could not write down) in their status."""

    def __init__(self, store: RunStore, connection: EncoderConnection, settings: TrainerSettings) -> None:
        self.store = store
        self.connection = connection
        self.run_cpus = settings.run_cpus
        self.cluster = connect(settings)  # None: a local Ray that ends with this object
        self.namespace = settings.ray_namespace
        self._prefix = "run-" + hashlib.sha1(str(store.root.resolve()).encode()).hexdigest()[:10] + "-"
        self._tracked: dict[str, Tracked] = {}
        self._elsewhere: set[str] = set()  # RUNNING runs another process still holds (a worker on its way out)
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="ray-runs", daemon=True)
        with self._lock:
            self._recover()

    def start(self) -> None:
        """Start recording outcomes in the background (the service); `wait` does it in the caller otherwise."""
        self._thread.start()

    # --- Ray's side of a run ------------------------------------------------------------------------------------

    def _name(self, run_id: str) -> str:
        return self._prefix + run_id

    def _find(self, run_id: str) -> Any:
        """The run's live actor on the cluster, or None."""
        try:
            return ray.get_actor(self._name(run_id), namespace=self.namespace)
        except ValueError:
            return None

    def cpus(self, config: RunConfig) -> float:
        """CPUs to reserve: the setting, else one per physics thread of a batched env (`env_threads`, else one per
        env) or per env process, at most what the largest node has."""
        if self.run_cpus:
            return self.run_cpus
        wanted = {"batched": config.env_threads or config.n_envs, "subproc": config.n_envs}.get(config.vec_env, 1)
        return max(1.0, min(float(wanted), self.largest_node_cpus()))

    def largest_node_cpus(self) -> float:
        """CPUs of the cluster's largest live node: the most one run can reserve."""
        return max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n["Alive"]), default=1.0)

    def _launch(self, run_id: str, vectors: ray.ObjectRef | None = None) -> None:
        stale = self._find(run_id)  # a finished attempt's actor nobody collected
        if stale is not None:
            ray.kill(stale)
        options: dict[str, Any] = {
            "name": self._name(run_id),
            "namespace": self.namespace,
            "num_cpus": self.cpus(self.store.config(run_id)),
            "max_restarts": 0,
        }
        if self.cluster:
            options["lifetime"] = "detached"  # outlives this trainer: it keeps training, and is found by name
        actor = RunActor.options(**options).remote(str(self.store.root.resolve()), run_id, self.connection, vectors)
        self._tracked[run_id] = Tracked(actor, actor.result.remote())
        log.info("run %s submitted to Ray (%s CPUs)", run_id, options["num_cpus"])

    def cluster_cpus(self) -> dict[str, float]:
        """CPUs of the Ray cluster (or local Ray) the runs are placed on, in all and not reserved by a run now."""
        return {
            "total": float(ray.cluster_resources().get("CPU", 0.0)),
            "free": float(ray.available_resources().get("CPU", 0.0)),
        }

    def _recover(self) -> None:
        """Runs a previous trainer left RUNNING or PENDING: adopt their actors where Ray still has them; submit
        PENDING ones again; RUNNING ones without an actor were interrupted (once no process holds them)."""
        for state in self.store.all():
            if state.status not in ("RUNNING", "PENDING"):
                continue
            actor = self._find(state.id)
            if actor is not None:
                self._tracked[state.id] = Tracked(actor, actor.result.remote())
                log.info("run %s: found its Ray actor again", state.id)
            elif state.status == "PENDING":
                self._launch(state.id)
            else:
                self._elsewhere.add(state.id)
        self._adopt()

    def _adopt(self) -> None:
        """Mark the RUNNING runs of `_elsewhere` interrupted once no process holds them any more."""
        for run_id in sorted(self._elsewhere):
            fields = {"status": "FAILED", "error": INTERRUPTED, "stage": None, "finished_at": now()}
            try:
                self._transition(run_id, ("RUNNING",), resumable=self._resumable(run_id), **fields)
            except RunBusy:
                continue
            self._elsewhere.discard(run_id)

    def _collect(self, run_id: str) -> None:
        """Record the outcome of a run whose actor has finished (or died), and free its CPUs."""
        actor, result = self._tracked.pop(run_id)
        try:
            ray.get(result)
            reason = None
        except RayError as exc:
            reason = failure_reason(exc)
        with contextlib.suppress(RayError):  # already gone
            ray.kill(actor)
        if reason is None:
            return
        # Still RUNNING or PENDING: the run could not record why it ended (its worker died, the disk refused).
        fields = {"status": "FAILED", "error": reason, "stage": None, "finished_at": now()}
        try:
            state = self._transition(run_id, ("RUNNING", "PENDING"), resumable=self._resumable(run_id), **fields)
        except RunBusy:  # its worker's process still holds the folder: mark it once that lets go
            self._elsewhere.add(run_id)
            return
        log.info("run %s ended: %s", run_id, state.status if state else "?")

    def _reap(self, timeout_s: float = 0.0) -> None:
        by_ref = {t.result: run_id for run_id, t in self._tracked.items()}
        if not by_ref:
            return
        ready, _ = ray.wait(list(by_ref), num_returns=len(by_ref), timeout=timeout_s)
        for ref in ready:
            self._collect(by_ref[ref])

    def _loop(self) -> None:
        while not self._closed.wait(0.5):
            with self._lock:
                self._reap()
                self._adopt()

    # --- the run store's side -----------------------------------------------------------------------------------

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

    # --- what callers ask -----------------------------------------------------------------------------------------

    def submit(self, config: RunConfig, run_id: str | None = None, vectors: ray.ObjectRef | None = None) -> RunState:
        """A new PENDING run, handed to Ray; `vectors` (an object-store table) spares it the encoder."""
        with self._lock:
            state = self.store.create(config, run_id)
            self._launch(state.id, vectors)
        return state

    def stop(self, run_id: str) -> RunState:
        """Not started yet: stopped at once, its reservation cancelled. Running: asked to checkpoint and stop (the
        status follows shortly); its CPUs are freed once it has."""
        with self._lock:
            fields = {"status": "STOPPED", "finished_at": now(), "resumable": self._resumable(run_id)}
            try:
                state = self._transition(run_id, ("PENDING",), LOCK_WAIT_S, **fields)
            except RunBusy:  # it is training: whoever trains it polls the stop file
                state = None
            if state is not None and state.status == "STOPPED" and run_id in self._tracked:
                actor, _ = self._tracked.pop(run_id)
                ray.kill(actor)  # placed or not, it would find the run STOPPED and leave it
            elif state is None or state.status == "RUNNING":
                request_stop(self.store, run_id)
            state = self.store.get(run_id)
            assert state is not None
            return state

    def resume(self, run_id: str, vectors: ray.ObjectRef | None = None) -> RunState:
        """Submit a stopped or failed run again; it continues from its latest checkpoint (from scratch if none).

        Raises `RunBusy` unless the run is STOPPED or FAILED and no process still holds it (a worker on its way out).
        """
        with self._lock:
            if run_id in self._tracked:  # it has just finished: collect its actor first
                self._reap(timeout_s=LOCK_WAIT_S)
            state = self.store.get(run_id)
            assert state is not None
            resumable: tuple[Status, ...] = ("STOPPED", "FAILED")
            if run_id in self._tracked or state.status not in resumable:
                raise RunBusy(f"run {run_id} is {state.status}; only STOPPED or FAILED runs can be resumed")
            fields = {"status": "PENDING", "error": None, "stage": None, "finished_at": None}
            state = self._transition(run_id, resumable, LOCK_WAIT_S, **fields)
            assert state is not None
            if state.status != "PENDING":  # its previous writer changed it meanwhile
                raise RunBusy(f"run {run_id} is {state.status}; only STOPPED or FAILED runs can be resumed")
            self._elsewhere.discard(run_id)
            RunPaths(self.store.dir(run_id)).stop_request.unlink(missing_ok=True)
            self._launch(run_id, vectors)
        return state

    def wait(self, run_ids: Iterable[str], on_poll: Callable[[list[RunState]], None] = lambda states: None) -> None:
        """Block until every run in `run_ids` has finished, recording outcomes; `on_poll` hears their states."""
        run_ids = list(run_ids)
        while True:
            with self._lock:
                self._reap(timeout_s=0.5)
                self._adopt()
                states = [s for s in (self.store.get(r) for r in run_ids) if s is not None]
            on_poll(states)
            if all(s.status in FINISHED for s in states) and not any(r in self._tracked for r in run_ids):
                return
            # Runs last minutes and Ray starts the queued ones itself: polling faster only takes CPU from them.
            time.sleep(1.5)

    def close(self, timeout_s: float = 30.0) -> None:
        """A local Ray: checkpoint and stop the running runs, then stop Ray (PENDING runs are submitted again by the
        next trainer). A long-lived cluster: leave every run training there and disconnect."""
        self._closed.set()
        if self._thread.is_alive():
            self._thread.join()
        with self._lock:
            if not self.cluster:
                running = [r for r in self._tracked if (s := self.store.get(r)) and s.status == "RUNNING"]
                for run_id in running:
                    request_stop(self.store, run_id)
                deadline = time.monotonic() + timeout_s
                while any(r in self._tracked for r in running) and time.monotonic() < deadline:
                    self._reap(timeout_s=0.5)
            else:  # runs that have just finished: free their CPUs now, not when their actors time out
                self._reap(timeout_s=1.0)
            self._tracked.clear()
        ray.shutdown()
