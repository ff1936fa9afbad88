"""Runs on a real two-node Ray cluster (2 CPUs per node, on this machine): placement across nodes, runs waiting for
CPUs, a run whose worker is killed, stop freeing CPUs, and a trainer restarted while its run keeps training.

Each run here reserves 2 CPUs (2 env processes), so one fits per node and a third waits, PENDING.
"""

import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from tests.trainer.test_trainer_faults import checkpoint_steps, steps_of, trainer_on
from tests.trainer.test_trainer_service import finished, submit, wait_for

DENSE = {"eval_every": 512, "eval_episodes": 4}


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("ray-runs")


def free_cpus(client: httpx.Client) -> float:
    return client.get("/readyz").json()["cpus"]["free"]


def test_runs_spread_over_the_nodes_and_a_run_beyond_the_cpus_waits(runs_dir: Path, ray_cluster: str) -> None:
    with trainer_on(runs_dir, ray_cluster) as client:
        ready = client.get("/readyz").json()
        assert ready["ray"] == ray_cluster and ready["cpus"]["total"] == 4, ready
        body = {"env": "clevr_robot", "method": "oracle", "budget": 3072, "seeds": [0, 1, 2], "check_encoder": False}
        body["overrides"] = {"n_envs": 2, "ppo": {"batch_size": 64, "n_minibatches": 8}, **DENSE}
        response = client.post("/runs", json=body)
        assert response.status_code == 201, response.text
        ids = [r["id"] for r in response.json()]

        # Two train at once, one per node; the third has no CPUs left and waits.
        deadline = time.monotonic() + 120
        while True:
            states = [client.get(f"/runs/{i}").json() for i in ids]
            running = [s for s in states if s["status"] == "RUNNING" and s["steps"] > 0]
            if len(running) == 2:
                break
            assert time.monotonic() < deadline, states
            time.sleep(0.3)
        assert [s["status"] for s in states].count("PENDING") == 1, states
        assert running[0]["node"] != running[1]["node"], running  # different Ray nodes
        assert free_cpus(client) == 0

        finals = [wait_for(client, i, finished)[0] for i in ids]
    assert all(s["status"] == "SUCCEEDED" and s["steps"] == 3072 for s in finals), finals
    assert len({s["node"] for s in finals}) == 2
    for state in finals:
        run_dir = Path(state["run_dir"])
        assert steps_of(run_dir / "evaluations.json") == list(range(0, 3073, 512))
        assert (run_dir / "report.md").exists() and (run_dir / "learning_curve.png").exists()  # API runs report too


def test_a_run_whose_worker_is_killed_fails_with_the_reason_and_resumes(runs_dir: Path, ray_cluster: str) -> None:
    with trainer_on(runs_dir, ray_cluster) as client:
        run = submit(client, 4096, method="oracle", **DENSE)
        state, _ = wait_for(client, run["id"], lambda s: s["steps"] >= 1536 or finished(s))
        assert state["status"] == "RUNNING", state
        os.kill(state["pid"], signal.SIGKILL)  # its node's process dies, as with a lost machine
        state, _ = wait_for(client, run["id"], finished)
        assert state["status"] == "FAILED" and state["resumable"], state
        assert "the Ray worker training the run died" in state["error"], state["error"]
        run_dir = Path(state["run_dir"])
        killed_at = checkpoint_steps(run_dir)[-1]

        assert client.post(f"/runs/{run['id']}/resume").status_code == 202
        state, _ = wait_for(client, run["id"], finished)
    assert state["status"] == "SUCCEEDED" and state["steps"] == 4096 and state["error"] is None, state
    assert f"resuming from ppo_{killed_at}.zip ({killed_at} steps)" in (run_dir / "train.log").read_text()
    assert steps_of(run_dir / "evaluations.json") == list(range(0, 4097, 512))


def test_stop_checkpoints_and_frees_the_cpus(runs_dir: Path, ray_cluster: str) -> None:
    with trainer_on(runs_dir, ray_cluster) as client:
        run = submit(client, 65536, method="oracle")
        state, _ = wait_for(client, run["id"], lambda s: s["steps"] >= 1024 or finished(s))
        assert state["status"] == "RUNNING" and free_cpus(client) == 2, state
        assert client.post(f"/runs/{run['id']}/stop").status_code == 202
        state, _ = wait_for(client, run["id"], finished)
        assert state["status"] == "STOPPED" and state["resumable"], state
        deadline = time.monotonic() + 30
        while free_cpus(client) != 4:
            assert time.monotonic() < deadline, client.get("/readyz").json()
            time.sleep(0.3)
    assert checkpoint_steps(Path(state["run_dir"]))[-1] >= 1024


def test_a_restarted_trainer_finds_the_run_still_training_on_the_cluster(runs_dir: Path, ray_cluster: str) -> None:
    total = 16384  # long enough to go on through the trainer's shutdown and the 3 s below, on a fast host too
    with trainer_on(runs_dir, ray_cluster) as client:
        run = submit(client, total, method="oracle", **DENSE)
        state, _ = wait_for(client, run["id"], lambda s: s["steps"] >= 1024 or finished(s))
        assert state["status"] == "RUNNING", state
    # No trainer now: on a long-lived cluster the run goes on.
    status_file = Path(state["run_dir"]) / "status.json"
    before = json.loads(status_file.read_text())["steps"]
    time.sleep(3)
    during = json.loads(status_file.read_text())
    assert during["status"] == "RUNNING" and during["steps"] > before, during

    with trainer_on(runs_dir, ray_cluster) as client:
        state = client.get(f"/runs/{run['id']}").json()
        assert state["status"] in ("RUNNING", "SUCCEEDED"), state
        state, _ = wait_for(client, run["id"], finished)
    assert state["status"] == "SUCCEEDED" and state["steps"] == total, state
    run_dir = Path(state["run_dir"])
    assert "resuming" not in (run_dir / "train.log").read_text()  # one uninterrupted run
    assert steps_of(run_dir / "evaluations.json") == list(range(0, total + 1, 512))
