"""The run service end to end: a real trainer server, a real encoder (tiny model) with the real Redis, MuJoCo."""

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import TINY_ENCODER_ENV, free_port, running_service

TOKEN = "trainer-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# A few thousand steps in CI: rollouts of 512 over 2 env processes, small evaluations.
SMALL = {
    "n_envs": 2,
    "ppo": {"batch_size": 64, "n_minibatches": 8},
    "eval_every": 1024,
    "eval_episodes": 8,
    "checkpoint_every": 512,
}


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def trainer(tiny_encoder_url: str, runs_dir: Path) -> Iterator[httpx.Client]:
    env = {
        "INCLET_TRAINER_RUNS_DIR": str(runs_dir),
        "INCLET_TRAINER_ENCODER_URL": tiny_encoder_url,
        "INCLET_TRAINER_API_TOKEN": TOKEN,
    }
    with running_service("inclet-trainer", env) as url, httpx.Client(base_url=url, headers=AUTH, timeout=30) as client:
        yield client


def submit(client: httpx.Client, budget: int, *, check_encoder: bool = True, **overrides: Any) -> dict[str, Any]:
    body = {
        "env": "clevr_robot",
        "method": overrides.pop("method", "inclet"),
        "budget": budget,
        "seeds": [0],
        "overrides": {**SMALL, **overrides},
        "check_encoder": check_encoder,
    }
    response = client.post("/runs", json=body)
    assert response.status_code == 201, response.text
    (run,) = response.json()
    return run


def wait_for(
    client: httpx.Client, run_id: str, done: Callable[[dict[str, Any]], bool], timeout_s: float = 300
) -> tuple[dict[str, Any], list[str]]:
    """Poll the run until `done(state)`; also returns the statuses seen on the way."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while True:
        state = client.get(f"/runs/{run_id}").json()
        if not seen or seen[-1] != state["status"]:
            seen.append(state["status"])
        if done(state):
            return state, seen
        assert time.monotonic() < deadline, f"run {run_id} stuck: {state}"
        time.sleep(0.3)


def finished(state: dict[str, Any]) -> bool:
    return state["status"] in ("SUCCEEDED", "FAILED", "STOPPED")


def test_auth_health_and_validation(trainer: httpx.Client) -> None:
    assert httpx.get(f"{trainer.base_url}/healthz").status_code == 200  # health stays open
    assert httpx.get(f"{trainer.base_url}/runs").status_code == 401
    assert httpx.get(f"{trainer.base_url}/runs", headers={"Authorization": "Bearer nope"}).status_code == 403
    good = {"env": "clevr_robot", "method": "oracle", "budget": 100}
    for bad in ({"env": "atari"}, {"method": "gpt-5"}, {"budget": 0}, {"budget": -5}, {"overrides": {"n_envs": 7}}):
        response = trainer.post("/runs", json={**good, **bad})
        assert response.status_code == 422, (bad, response.text)
    # An override may not say again what the request's own fields say (three identical runs otherwise).
    response = trainer.post("/runs", json={**good, "seeds": [0, 1, 2], "overrides": {"seed": 5, "total_steps": 9}})
    assert response.status_code == 422
    assert "'seed' (use 'seeds')" in response.text and "'total_steps' (use 'budget')" in response.text
    dead = f"http://127.0.0.1:{free_port()}"
    response = trainer.post("/runs", json={**good, "method": "inclet", "overrides": {"encoder_url": dead}})
    assert response.status_code == 422
    assert "unreachable" in response.text and dead in response.text
    assert trainer.get("/runs/nope").status_code == 404
    too_big = trainer.post("/runs", content=b"x" * 2_000_000, headers={"content-type": "application/json"})
    assert too_big.status_code == 413


def test_inclet_run_end_to_end(trainer: httpx.Client) -> None:
    run = submit(trainer, 2048)
    assert run["status"] == "PENDING"
    state, seen = wait_for(trainer, run["id"], finished)
    assert state["status"] == "SUCCEEDED", state
    assert seen[-2:] == ["RUNNING", "SUCCEEDED"] and seen[0] in ("PENDING", "RUNNING")
    assert state["steps"] == 2048 and state["steps_per_s"] > 0 and state["eta_s"] == 0
    assert state["latest_evaluation"]["steps"] == 2048
    assert any(r["id"] == run["id"] for r in trainer.get("/runs").json())

    run_dir = Path(state["run_dir"])
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == "inclet" and config["encoder_url"] and config["ppo"]["ent_coef"] == 0.01
    environment = json.loads((run_dir / "environment.json").read_text())
    assert environment["packages"]["stable-baselines3"] and environment["git"]["revision"]
    assert environment["seed"] == 0 and environment["torch_threads"] == 1
    assert environment["update_threads"] == min(2, environment["env_threads"])  # one thread per net at most
    assert list((run_dir / "tb").rglob("events.out.tfevents.*"))
    assert (run_dir / "model.zip").exists() and list((run_dir / "checkpoints").glob("ppo_*.zip"))

    evaluations = json.loads((run_dir / "evaluations.json").read_text())
    assert [e["steps"] for e in evaluations] == [0, 1024, 2048]
    final = json.loads((run_dir / "final_evaluation.json").read_text())
    for split in ("train", "test"):
        result = final[split]
        assert result["episodes"] == 8
        assert 0 <= result["ci_low"] <= result["success_rate"] <= result["ci_high"] <= 1
        assert len(result["per_task"]) == 8 and sum(t["episodes"] for t in result["per_task"].values()) == 8

    logs = trainer.get(f"/runs/{run['id']}/logs", params={"tail": 1000}).json()["lines"]
    text = "\n".join(logs)
    assert "fetched 72 vectors (dim 16, " in text  # the train split in one batched prefetch, k=16
    assert "fetched 72 vectors" in text.split("fetched 72 vectors (dim 16, ", 1)[1]  # then the test split
    assert "finished: 2048 steps" in text


def test_stop_and_resume_continue_from_the_checkpoint(trainer: httpx.Client) -> None:
    run = submit(trainer, 8192, method="oracle")
    state, _ = wait_for(trainer, run["id"], lambda s: s["steps"] >= 1536 or finished(s))
    assert state["status"] == "RUNNING", state
    assert trainer.post(f"/runs/{run['id']}/stop").status_code == 202
    state, _ = wait_for(trainer, run["id"], finished)
    assert state["status"] == "STOPPED" and state["resumable"], state
    run_dir = Path(state["run_dir"])
    checkpoints = sorted(int(p.stem.split("_")[1]) for p in (run_dir / "checkpoints").glob("ppo_*.zip"))
    stopped_at = checkpoints[-1]
    assert 1536 <= stopped_at < 8192 and stopped_at % 512 == 0
    assert not (run_dir / "model.zip").exists()

    assert trainer.post(f"/runs/{run['id']}/resume").status_code == 202
    assert trainer.post(f"/runs/{run['id']}/resume").status_code == 409  # already queued or running
    state, seen = wait_for(trainer, run["id"], finished)
    assert state["status"] == "SUCCEEDED", state
    assert "RUNNING" in seen and state["steps"] == 8192
    text = "\n".join(trainer.get(f"/runs/{run['id']}/logs", params={"tail": 5000}).json()["lines"])
    assert f"resuming from ppo_{stopped_at}.zip ({stopped_at} steps)" in text
    steps = [e["steps"] for e in json.loads((run_dir / "evaluations.json").read_text())]
    assert steps == sorted(set(steps)) and steps[-1] == 8192
    assert [p.name for p in (run_dir / "tb").iterdir()] == ["ppo_1"]  # one continued TensorBoard run


def test_run_fails_clearly_when_the_encoder_stays_down(trainer: httpx.Client) -> None:
    dead = f"http://127.0.0.1:{free_port()}"
    run = submit(trainer, 1024, check_encoder=False, encoder_url=dead, encoder_deadline_s=3)
    state, _ = wait_for(trainer, run["id"], finished)
    assert state["status"] == "FAILED"
    assert "EncoderUnavailable" in state["error"] and dead in state["error"], state["error"]
    text = "\n".join(trainer.get(f"/runs/{run['id']}/logs").json()["lines"])
    assert "EncoderUnavailable" in text


def test_run_recovers_when_the_encoder_comes_back_within_the_deadline(trainer: httpx.Client, redis_url: str) -> None:
    port = free_port()
    run = submit(trainer, 1024, check_encoder=False, encoder_url=f"http://127.0.0.1:{port}", encoder_deadline_s=180)
    state, _ = wait_for(trainer, run["id"], lambda s: s["stage"] == "fetching train vectors" or finished(s))
    assert state["status"] == "RUNNING", state
    time.sleep(2)  # a few failed attempts while the encoder is down
    with running_service("inclet-encoder", {**TINY_ENCODER_ENV, "INCLET_ENCODER_REDIS_URL": redis_url}, port=port):
        state, _ = wait_for(trainer, run["id"], finished)
    assert state["status"] == "SUCCEEDED", state
    assert state["error"] is None
