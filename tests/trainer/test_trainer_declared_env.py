"""A user's env, declared only through the contract (a tiny env written in the tests, its missions drawn per
episode), trains through the CLI and through the service with its vectors fetched live from a real encoder (the
tiny model, the real Redis); a declaration that does not fit its env is refused before anything is written."""

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from inclet.envs.declaration import EnvDeclaration
from tests.conftest import running_service
from tests.envs.tiny_mission_env import IMPORTABLE, MISSIONS, declaration
from tests.trainer.test_trainer_service import AUTH, SMALL, TOKEN, finished, wait_for

BIN = Path(sys.executable).parent
SMALL_ARGS = [arg for key, value in {
    "n_envs": 2, "ppo.batch_size": 64, "ppo.n_minibatches": 8, "eval_every": 512, "eval_episodes": 4,
    "checkpoint_every": 512,
}.items() for arg in ("--set", f"{key}={value}")]  # fmt: skip
TRAIN_PHRASINGS, TEST_PHRASINGS = 4, 2


def cli(*args: str, runs_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, **IMPORTABLE, "INCLET_TRAINER_RUNS_DIR": str(runs_dir)}
    return subprocess.run([str(BIN / "inclet-trainer"), *args], env=env, capture_output=True, text=True, timeout=300)


def declaration_file(folder: Path, **changes: Any) -> str:
    path = folder / "go_to_side.json"
    path.write_text(json.dumps(declaration(**changes)))
    return str(path)


def only_run(runs_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    (run_dir,) = runs_dir.iterdir()
    return json.loads((run_dir / "status.json").read_text()), json.loads((run_dir / "evaluations.json").read_text())


def test_the_cli_trains_a_declared_env_each_instruction_encoded_once(tmp_path: Path, tiny_encoder_url: str) -> None:
    runs = tmp_path / "runs"
    env_file = declaration_file(tmp_path)
    done = cli("train", "--env", env_file, "--method", "llm-rp", "--steps", "2048", "--encoder-url", tiny_encoder_url,
               *SMALL_ARGS, runs_dir=runs)  # fmt: skip
    assert done.returncode == 0, done.stderr
    status, evaluations = only_run(runs)
    assert status["status"] == "SUCCEEDED" and status["env"] == "go_to_side" and status["id"].count("go_to_side") == 1
    final = evaluations[-1]
    assert final["steps"] == 2048
    assert set(final["train"]["per_task"]) == set(final["test"]["per_task"]) == {"left", "right"}
    traffic = status["encoder_traffic"]
    # Train phrasings before the first step, test ones before the first evaluation: each once, in two requests.
    assert traffic["distinct"] == traffic["instructions"] == TRAIN_PHRASINGS + TEST_PHRASINGS
    assert traffic["requests"] == 2 and traffic["computed"] + traffic["encoder_cache_hits"] == traffic["instructions"]
    assert traffic["lookups"] > traffic["distinct"]  # many episodes, no new request
    (run_dir,) = runs.iterdir()
    report = (run_dir / "report.md").read_text()
    assert "## Encoder traffic" in report and "6 distinct instructions in hand; 6 sent in 2 requests" in report
    saved = json.loads((run_dir / "config.json").read_text())["env"]  # the run carries its env: it can resume
    assert EnvDeclaration.model_validate(saved) == EnvDeclaration.model_validate(declaration())
    # The env's own frames make the report's clips: a train and a test phrasing, each an episode to its end.
    clips = json.loads((run_dir / "clips.json").read_text())["clips"]
    assert [(c["split"], c["instruction"]) for c in clips] == [("train", "go left"), ("test", "head to the right")]
    assert all(c["frames"] >= 4 and (run_dir / c["file"]).stat().st_size > 0 for c in clips)
    watched = cli("render", str(run_dir), "--instruction", "walk to the right end", "--out", str(tmp_path / "e.gif"),
                  runs_dir=runs)  # fmt: skip
    assert watched.returncode == 0, watched.stderr
    assert "on task right (a train instruction)" in watched.stdout and (tmp_path / "e.gif").stat().st_size > 0


def test_an_open_env_meets_its_instructions_live(tmp_path: Path, tiny_encoder_url: str) -> None:
    runs = tmp_path / "runs"
    env_file = declaration_file(tmp_path, tasks=[])
    refused = cli("train", "--env", env_file, "--method", "oracle", "--steps", "512", runs_dir=runs)
    assert refused.returncode == 2 and "oracle codes the env's declared tasks" in refused.stderr and not runs.exists()
    done = cli("train", "--env", env_file, "--method", "llm-rp", "--steps", "2048", "--encoder-url", tiny_encoder_url,
               *SMALL_ARGS, "--set", "open_sample_episodes=2", "--set", "state_history=2", "--set", "eval_every=0",
               runs_dir=runs)  # fmt: skip
    assert done.returncode == 0, done.stderr
    status, evaluations = only_run(runs)
    assert status["status"] == "SUCCEEDED" and all(set(e) >= {"train"} and "test" not in e for e in evaluations)
    traffic = status["encoder_traffic"]
    # Two episodes fit the scaling; the other missions came up in rollouts, their episodes were redrawn while
    # they were fetched in the background, once each.
    assert traffic["distinct"] == traffic["instructions"] == 6 and traffic["requests"] > 1
    assert traffic["deferred"] >= 4 and traffic["background_s"] > 0
    waited = traffic["waited_s"]  # the two sampled missions were fetched before the first step
    assert waited["before_training"] > 0 and sum(waited.values()) == pytest.approx(traffic["seconds"], abs=0.01)
    # No tasks to pick from: the clip and a watched episode play the missions the env draws.
    (run_dir,) = runs.iterdir()
    report = (run_dir / "report.md").read_text()
    assert "episodes redrawn while their instruction was fetched in the background" in report
    assert f"{waited['rollouts']:.1f} in rollouts, {waited['evaluations']:.1f} in evaluations" in report
    (clip,) = json.loads((run_dir / "clips.json").read_text())["clips"]  # no held-out missions: no test clip
    assert clip["split"] == "train" and clip["task"] is None and clip["instruction"] in sum(MISSIONS.values(), [])
    out = tmp_path / "own.gif"
    watched = cli("render", str(run_dir), "--seed", "3", "--out", str(out), "--encoder-url", tiny_encoder_url,
                  runs_dir=runs)  # fmt: skip
    assert watched.returncode == 0, watched.stderr
    assert "on its own mission '" in watched.stdout and out.stat().st_size > 0
    told = cli("render", str(run_dir), "--instruction", "go left", "--task", "left", runs_dir=runs)
    assert told.returncode == 2 and "declared without tasks" in told.stderr  # bad input


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"gym_id": "NoSuchLevel-v9"}, "is not a registered Gymnasium id"),
        ({"instruction": {"info": "mission"}}, "the reset info has no 'mission'"),
        ({"state": ["position", "mission"], "state_scale": {}}, "cannot be flattened"),
    ],
)
def test_the_cli_refuses_a_declaration_that_does_not_fit(tmp_path: Path, changes: dict, message: str) -> None:
    runs = tmp_path / "runs"
    bad = cli("train", "--env", declaration_file(tmp_path, **changes), "--method", "oracle", runs_dir=runs)
    assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr
    assert not runs.exists()


@pytest.fixture(scope="module")
def trainer(tiny_encoder_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[httpx.Client, Path]]:
    runs_dir = tmp_path_factory.mktemp("declared-runs")
    env = {
        "INCLET_TRAINER_RUNS_DIR": str(runs_dir),
        "INCLET_TRAINER_ENCODER_URL": tiny_encoder_url,
        "INCLET_TRAINER_API_TOKEN": TOKEN,
        **IMPORTABLE,
    }
    with running_service("inclet-trainer", env) as url, httpx.Client(base_url=url, headers=AUTH, timeout=60) as client:
        yield client, runs_dir


def test_the_service_trains_a_declared_env_and_refuses_bad_declarations(trainer: tuple[httpx.Client, Path]) -> None:
    client, runs_dir = trainer
    body = {"env": declaration(), "method": "llm-rp", "budget": 1024, "overrides": SMALL}
    for changes, message in [
        ({"gym_id": "NoSuchLevel-v9"}, "is not a registered Gymnasium id"),
        ({"instruction": {"observation": "goal_text"}}, "the observation has no field 'goal_text'"),
        ({"state": ["position", "mission"], "state_scale": {}}, "cannot be flattened"),
    ]:
        response = client.post("/runs", json={**body, "env": declaration(**changes)})
        assert response.status_code == 422 and message in response.json()["detail"][0]["msg"], response.text
    malformed = client.post("/runs", json={**body, "env": declaration(instruction={})})
    (error,) = malformed.json()["detail"]
    assert malformed.status_code == 422 and 'exactly one of "info" or "observation"' in error["msg"]
    assert error["loc"] == ["body", "env", "declaration", "instruction"]
    assert not any(runs_dir.iterdir())  # nothing written for a refused request

    response = client.post("/runs", json=body)
    assert response.status_code == 201, response.text
    (run,) = response.json()
    assert run["env"] == "go_to_side"
    state, _ = wait_for(client, run["id"], finished)
    assert state["status"] == "SUCCEEDED", state
    traffic = state["encoder_traffic"]
    assert traffic["distinct"] == traffic["instructions"] == TRAIN_PHRASINGS + TEST_PHRASINGS
    assert state["latest_evaluation"]["test"]["episodes"] == SMALL["eval_episodes"]
