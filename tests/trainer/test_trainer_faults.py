"""Trainer faults, with real parts: the service (and the local Ray it started) SIGKILLed mid-run and restarted, the
service stopped mid-run, a run folder another process still holds, a full disk, an unwritable run folder. Oracle
runs on CLEVR-Robot: no encoder needed."""

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import httpx
import pytest

from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.training import train
from inclet.trainer.runs.store import RunStore, run_lock
from tests.conftest import running_service, wait_until
from tests.trainer.test_trainer_service import AUTH, SMALL, TOKEN, finished, submit, wait_for

# On top of SMALL (rollouts of 512, a checkpoint each): an evaluation each rollout too, 4 episodes per split.
DENSE = {"eval_every": 512, "eval_episodes": 4}


@contextmanager
def trainer_on(runs_dir: Path, ray_address: str | None = None) -> Iterator[httpx.Client]:
    """A real trainer service (uvicorn process) on `runs_dir`, on its own local Ray unless `ray_address` is given."""
    env = {"INCLET_TRAINER_RUNS_DIR": str(runs_dir), "INCLET_TRAINER_API_TOKEN": TOKEN}
    if ray_address:
        env["INCLET_TRAINER_RAY_ADDRESS"] = ray_address
    with running_service("inclet-trainer", env) as url, httpx.Client(base_url=url, headers=AUTH, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def trainer(tmp_path_factory: pytest.TempPathFactory, ray_cluster: str) -> Iterator[httpx.Client]:
    with trainer_on(tmp_path_factory.mktemp("runs"), ray_cluster) as client:
        yield client


# --- processes, from /proc (the service fixture keeps its Popen to itself) -------------------------------------


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name: state, ppid, ...; None once the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None


def _pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def service_pid(client: httpx.Client) -> int:
    """The `inclet-trainer serve` process listening on the client's port."""
    port = str(client.base_url.port).encode()
    for pid in _pids():
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except (FileNotFoundError, ProcessLookupError):
            continue
        if b"serve" in argv and port in argv and argv[argv.index(port) - 1] == b"--port":
            return pid
    raise AssertionError(f"no trainer service on port {port.decode()}")


def descendants(pid: int) -> set[int]:
    children = {p for p in _pids() if (fields := _stat(p)) is not None and int(fields[1]) == pid}
    return children.union(*(descendants(c) for c in children))


def alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")  # a zombie has exited, its new parent not yet reaped


def snapshot(run_dir: Path) -> dict[str, int]:
    return {str(p.relative_to(run_dir)): p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}


def steps_of(path: Path) -> list[int]:
    return [e["steps"] for e in json.loads(path.read_text())]


def checkpoint_steps(run_dir: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in (run_dir / "checkpoints").glob("ppo_*.zip"))


# --- the service killed ------------------------------------------------------------------------------------------


def test_service_sigkilled_mid_run_then_restarted_resumes_without_lost_or_duplicated_evaluations(
    tmp_path: Path,
) -> None:
    """The local Ray shares the service's fate: SIGKILLed, its runs die with it, mid-update. The restarted service
    marks the run interrupted and resumes it from its last checkpoint, each evaluation step exactly once."""
    # Long enough that the run cannot end in the seconds its worker outlives the service, on a fast host too.
    total = 16384
    with trainer_on(tmp_path) as client:
        # Forked env processes (the `subproc` option), so the kill must take them down too.
        run = submit(client, total, method="oracle", vec_env="subproc", **DENSE)
        state, _ = wait_for(client, run["id"], lambda s: s["steps"] >= 1536 or finished(s))
        assert state["status"] == "RUNNING", state
        worker = state["pid"]
        trainers = descendants(worker) | {worker}  # the run's Ray worker and its env processes
        os.kill(service_pid(client), signal.SIGKILL)
        killed_at = time.monotonic()
        while any(alive(p) for p in trainers):
            assert time.monotonic() - killed_at < 30, f"still alive after the service died: {trainers}"
            time.sleep(0.2)
    run_dir = Path(state["run_dir"])
    before = snapshot(run_dir)
    time.sleep(2)
    assert snapshot(run_dir) == before, "the run folder changed after its worker exited"

    assert json.loads((run_dir / "status.json").read_text())["status"] == "RUNNING"  # it had no time to say
    stopped_at = checkpoint_steps(run_dir)[-1]
    assert 1024 <= stopped_at < total and checkpoint_steps(run_dir) == list(range(512, stopped_at + 1, 512))
    evaluations = [e for e in json.loads((run_dir / "evaluations.json").read_text()) if e["steps"] <= stopped_at]

    with trainer_on(tmp_path) as client:
        state = client.get(f"/runs/{run['id']}").json()
        assert state["status"] == "FAILED" and "interrupted" in state["error"] and state["resumable"], state
        assert client.post(f"/runs/{run['id']}/resume").status_code == 202
        state, _ = wait_for(client, run["id"], finished)
    assert state["status"] == "SUCCEEDED" and state["steps"] == total, state

    log = (run_dir / "train.log").read_text()
    assert f"resuming from ppo_{stopped_at}.zip ({stopped_at} steps)" in log
    resumed = json.loads((run_dir / "evaluations.json").read_text())
    assert [e["steps"] for e in resumed] == list(range(0, total + 1, 512))  # each step once, none missing
    assert resumed[: len(evaluations)] == evaluations  # those up to the checkpoint kept, not redone
    assert checkpoint_steps(run_dir) == list(range(512, total + 1, 512))
    after = snapshot(run_dir)
    kept = [f"checkpoints/ppo_{s}.zip" for s in range(512, stopped_at + 1, 512)]
    assert all(after[name] == before[name] for name in kept)  # continued from the last checkpoint, none rewritten
    assert [p.name for p in (run_dir / "tb").iterdir()] == ["ppo_1"]


def test_stopping_the_service_checkpoints_and_stops_the_runs_of_its_local_ray(tmp_path: Path) -> None:
    with trainer_on(tmp_path) as client:
        run = submit(client, 65536, method="oracle")
        state, _ = wait_for(client, run["id"], lambda s: s["steps"] >= 1024 or finished(s))
        assert state["status"] == "RUNNING", state
        worker = state["pid"]
    # The service has exited (SIGTERM): its run checkpointed, said so and ended with it.
    run_dir = Path(state["run_dir"])
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "STOPPED" and status["resumable"], status
    assert checkpoint_steps(run_dir)[-1] >= 1024
    # Ray reaps its worker processes after its shutdown returns: the worker goes within seconds, not with the run
    wait_until(lambda: not alive(worker), what="the run's Ray worker gone")
    assert "stop requested at" in (run_dir / "train.log").read_text()


@pytest.mark.parametrize("cut", [512, 1024], ids=["mid-run", "final"])
def test_resume_makes_up_the_evaluation_a_kill_cut_short(tmp_path: Path, cut: int) -> None:
    """What a SIGKILL leaves between the checkpoint at `cut` steps and the evaluation at `cut` (too narrow to hit
    by timing): the resumed run evaluates that step, once."""
    overrides = {**SMALL, **DENSE, "vec_env": "dummy"}
    config = RunConfig.model_validate({"env": "clevr_robot", "method": "oracle", "total_steps": 1024, **overrides})
    assert train(tmp_path, config) == "SUCCEEDED"
    evaluations = json.loads((tmp_path / "evaluations.json").read_text())
    (tmp_path / "evaluations.json").write_text(json.dumps([e for e in evaluations if e["steps"] < cut]))
    for later in (p for p in (tmp_path / "checkpoints").iterdir() if int(p.name.split("_")[1].split(".")[0]) > cut):
        later.unlink()
    (tmp_path / "model.zip").unlink()
    (tmp_path / "final_evaluation.json").unlink()

    assert train(tmp_path, config) == "SUCCEEDED"
    assert steps_of(tmp_path / "evaluations.json") == [0, 512, 1024]
    assert checkpoint_steps(tmp_path) == [512, 1024]


def evaluations_of(run_dir: Path) -> list[dict]:
    """The run's evaluations without their timings."""
    records = json.loads((run_dir / "evaluations.json").read_text())
    return [{k: v for k, v in r.items() if k not in ("time", "seconds")} for r in records]


@pytest.mark.parametrize(
    ("env", "vec_env", "cut"),
    [("clevr_robot", "batched", 512), ("clevr_robot", "batched", 0), ("babyai_gotolocal", "dummy", 512)],
    ids=["clevr-batched-from-checkpoint", "clevr-from-scratch", "babyai-from-checkpoint"],
)
def test_a_run_killed_and_resumed_evaluates_as_its_uninterrupted_twin(
    tmp_path: Path, env: str, vec_env: str, cut: int
) -> None:
    """A kill right after the checkpoint at `cut` (none at 0: the run starts again, its step-0 evaluation kept):
    the resumed run takes the same steps as a twin never stopped, so every evaluation after is the twin's. The
    evaluations sample their actions, so that their draws are exercised too; a reward-normalised batched env on
    two threads keeps its scenes mid-episode."""
    overrides = {**SMALL, **DENSE, "vec_env": vec_env, "env_threads": 2, "eval_deterministic": False}
    config = RunConfig.model_validate({"env": env, "method": "oracle", "total_steps": 1536, **overrides})
    twin, run = tmp_path / "twin", tmp_path / "run"
    assert train(twin, config) == "SUCCEEDED"
    assert train(run, config) == "SUCCEEDED"
    (run / "evaluations.json").write_text(
        json.dumps([e for e in json.loads((run / "evaluations.json").read_text()) if e["steps"] <= cut])
    )
    for later in (p for p in (run / "checkpoints").iterdir() if int(p.name.split("_")[1].split(".")[0]) > cut):
        later.unlink()
    (run / "model.zip").unlink()
    (run / "final_evaluation.json").unlink()

    assert train(run, config) == "SUCCEEDED"
    assert steps_of(run / "evaluations.json") == [0, 512, 1024, 1536]
    assert evaluations_of(run) == evaluations_of(twin)
    if cut:
        assert (run / "checkpoints" / f"ppo_{cut}_state.pkl").exists()


def test_restarted_service_leaves_alone_a_run_another_process_still_holds(tmp_path: Path, ray_cluster: str) -> None:
    store = RunStore(tmp_path)
    overrides = {**SMALL, **DENSE}
    config = RunConfig.model_validate({"env": "clevr_robot", "method": "oracle", "total_steps": 1024, **overrides})
    run_id = store.update(store.create(config).id, status="RUNNING", steps=300).id
    with ExitStack() as holding:
        holding.enter_context(run_lock(store.dir(run_id)))  # this test stands for a worker of a killed service
        with trainer_on(tmp_path, ray_cluster) as client:
            time.sleep(1.5)  # a few scheduler rounds
            state = client.get(f"/runs/{run_id}").json()
            assert state["status"] == "RUNNING" and state["steps"] == 300, state
            refused = client.post(f"/runs/{run_id}/resume")
            assert refused.status_code == 409, refused.text

            holding.close()  # the old worker exits
            state, _ = wait_for(client, run_id, lambda s: s["status"] != "RUNNING", timeout_s=30)
            assert state["status"] == "FAILED" and "interrupted" in state["error"], state
            assert not state["resumable"]  # no checkpoint: a resume starts over
            assert client.post(f"/runs/{run_id}/resume").status_code == 202
            state, _ = wait_for(client, run_id, finished)
    assert state["status"] == "SUCCEEDED" and state["steps"] == 1024, state
    assert steps_of(store.dir(run_id) / "evaluations.json") == [0, 512, 1024]


# --- the disk refuses --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["evaluations.json", "status.json"])
def test_a_full_disk_fails_the_run_with_the_reason(trainer: httpx.Client, target: str) -> None:
    """Every write of `target` goes to a temporary file first; pointing that at /dev/full makes it fail as a full
    disk does (ENOSPC, from the kernel). With `status.json` nothing can record the failure on disk."""
    run = submit(trainer, 1024, method="oracle", **DENSE)
    run_dir = Path(run["run_dir"])
    trap = run_dir / f"{target}.tmp"
    trap.symlink_to("/dev/full")  # before the worker has started: it takes seconds to import torch
    state, _ = wait_for(trainer, run["id"], finished, timeout_s=120)
    assert state["status"] == "FAILED" and "No space left on device" in state["error"], state
    on_disk = json.loads((run_dir / "status.json").read_text())
    if target == "status.json":  # the service tells what the run's Ray actor raised
        assert on_disk["status"] == "PENDING"
    else:  # the worker recorded it
        assert (on_disk["status"], on_disk["error"]) == ("FAILED", state["error"])

    trap.unlink()  # space again: the run resumes
    assert trainer.post(f"/runs/{run['id']}/resume").status_code == 202
    state, _ = wait_for(trainer, run["id"], finished)
    assert state["status"] == "SUCCEEDED", state
    assert steps_of(run_dir / "evaluations.json") == [0, 512, 1024]


def test_an_unwritable_run_folder_fails_the_run_with_the_reason(trainer: httpx.Client) -> None:
    run = submit(trainer, 1024, method="oracle", **DENSE)
    run_dir = Path(run["run_dir"])
    with ExitStack() as restore:
        if os.geteuid() == 0:  # root writes through permission bits, not into an immutable folder
            try:
                made = subprocess.run(["chattr", "+i", str(run_dir)], capture_output=True, text=True)
            except FileNotFoundError:
                pytest.skip("running as root without chattr: cannot make a folder unwritable")
            if made.returncode:
                pytest.skip(f"running as root and chattr +i refused: {made.stderr.strip()}")
            restore.callback(subprocess.run, ["chattr", "-i", str(run_dir)], check=True)
            reason = "Operation not permitted"
        else:
            run_dir.chmod(0o555)
            restore.callback(run_dir.chmod, 0o755)
            reason = "Permission denied"
        state, _ = wait_for(trainer, run["id"], finished, timeout_s=120)
    assert state["status"] == "FAILED" and reason in state["error"], state
    assert json.loads((run_dir / "status.json").read_text())["status"] == "PENDING"  # nothing could be written


def test_a_runs_folder_that_refuses_new_runs_gets_507_with_the_reason(tmp_path: Path, ray_cluster: str) -> None:
    with trainer_on(tmp_path, ray_cluster) as trainer, ExitStack() as restore:
        if os.geteuid() == 0:
            made = subprocess.run(["chattr", "+i", str(tmp_path)], capture_output=True, text=True)
            if made.returncode:
                pytest.skip(f"running as root and chattr +i refused: {made.stderr.strip()}")
            restore.callback(subprocess.run, ["chattr", "-i", str(tmp_path)], check=True)
        else:
            tmp_path.chmod(0o555)
            restore.callback(tmp_path.chmod, 0o755)
        body = {"env": "clevr_robot", "method": "oracle", "budget": 1024, "seeds": [0], "check_encoder": False}
        response = trainer.post("/runs", json=body)
        assert response.status_code == 507, response.text
        assert "cannot create the run folder" in response.json()["detail"]
        assert trainer.get("/readyz").status_code in (200, 503)  # the service is still up
