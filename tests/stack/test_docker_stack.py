"""`docker compose up`, for real: the images built by the Docker engine, Redis + encoder (SmolLM2) + trainer started
in compose's order and used from the host over the published ports, then restarted and taken down.

Base images: where no container registry is reachable (as on CI), docker/build-local-bases.sh makes them from
Debian's packages and docker/local.env selects them; INCLET_STACK_BASES=public builds on python:3.11-slim and
redis:7-alpine instead. make test starts the engine; without one these tests fail with the reason, never skip.
The measured facts (image sizes, build and start-up times) are printed in pytest's summary, and written as JSON
to $INCLET_STACK_REPORT when it is set.
"""

import json
import os
import re
import secrets
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from inclet.envs import instructions as ins
from tests.conftest import free_port
from tests.stack._engine import FACTS, Compose, compose_env, image_size_mb, local_bases, require_engine

PROJECT = "inclet-stack-test"
SERVICES = ["redis", "encoder", "trainer"]
TASK = "red_behind_blue"  # one CLEVR goal: its 18 instructions are what the InCLET runs encode
ENCODER_OPTIONS = {"method": "inclet", "n": 5, "k": 16, "seed": 0, "projection_seed": 0}
SMALL_RUN = {
    "n_envs": 2,
    "tasks": [TASK],
    "ppo": {"batch_size": 64, "n_minibatches": 8},
    "eval_every": 0,
    "eval_episodes": 4,
    "checkpoint_every": 1024,
}


class Stack:
    def __init__(self, compose: Compose, token: str, encoder_port: int, trainer_port: int) -> None:
        self.compose = compose
        self.first_up: list[tuple[int, str, str]] = []  # the engine's events of the first `up`
        headers = {"Authorization": f"Bearer {token}"}
        self.encoder = httpx.Client(base_url=f"http://127.0.0.1:{encoder_port}", headers=headers, timeout=600)
        self.trainer = httpx.Client(base_url=f"http://127.0.0.1:{trainer_port}", headers=headers, timeout=60)

    def up(self, *services: str) -> dict[str, float]:
        """Start (or restart) services and wait until they are healthy; seconds from each container's start to its
        first healthy report, from the engine's events (those of the first `up` kept in `self.first_up`)."""
        since = time.time()
        self.compose(*(("restart", *services) if services else ("up", "-d")), timeout=300)
        self.compose.wait_healthy(list(services) or SERVICES)
        events = self.compose.events(since, time.time())
        if not services:
            self.first_up = events
        first = first_events(events)
        return {
            service: round((first[(service, "health_status: healthy")] - first[(service, "start")]) / 1e9, 1)
            for service in (services or SERVICES)
        }

    def encoder_metric(self, name: str) -> float:
        text = self.encoder.get("/metrics").text
        match = re.search(rf"^{name}_total (\S+)$", text, re.MULTILINE)
        assert match, f"{name} missing from /metrics"
        return float(match.group(1))

    def submit(self, method: str, seed: int, budget: int = 1024) -> dict[str, Any]:
        """Submit a short CLEVR-Robot run of one task; its state."""
        body = {"env": "clevr_robot", "method": method, "budget": budget, "seeds": [seed], "overrides": SMALL_RUN}
        response = self.trainer.post("/runs", json=body)
        assert response.status_code == 201, response.text
        (run,) = response.json()
        return run

    def wait(self, run_id: str, timeout_s: float = 600) -> dict[str, Any]:
        """Wait for the run to succeed; its final state."""
        deadline = time.monotonic() + timeout_s
        while (state := self.trainer.get(f"/runs/{run_id}").json())["status"] not in ("SUCCEEDED", "FAILED"):
            assert time.monotonic() < deadline, f"run {run_id} not finished after {timeout_s}s: {state}"
            time.sleep(1)
        logs = "\n".join(self.trainer.get(f"/runs/{run_id}/logs", params={"tail": 40}).json()["lines"])
        assert state["status"] == "SUCCEEDED", f"{state}\n{logs}"
        return state


def first_events(events: list[tuple[int, str, str]]) -> dict[tuple[str, str], int]:
    """When each (service, action) first happened, counting a health report only after its container started."""
    first: dict[tuple[str, str], int] = {}
    for when, service, action in events:
        if action == "start" or (service, "start") in first:
            first.setdefault((service, action), when)
    return first


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    docker = require_engine()
    public = os.environ.get("INCLET_STACK_BASES") == "public"
    started = time.monotonic()
    env_file = None if public else local_bases()
    FACTS["bases_s"] = round(time.monotonic() - started, 1)
    token, encoder_port, trainer_port = secrets.token_hex(8), free_port(), free_port()
    compose = Compose(
        PROJECT,
        compose_env(
            INCLET_API_TOKEN=token,
            INCLET_ENCODER_PUBLISH=f"127.0.0.1:{encoder_port}",
            INCLET_TRAINER_PUBLISH=f"127.0.0.1:{trainer_port}",
        ),
        docker,
        env_file=env_file,
    )
    compose("down", "-v", "--remove-orphans")  # what an interrupted run left
    FACTS["build_s"] = {}
    for service in ("encoder", "trainer"):
        started = time.monotonic()
        compose("build", service, timeout=1800)
        FACTS["build_s"][service] = round(time.monotonic() - started, 1)
    stack = Stack(compose, token, encoder_port, trainer_port)
    try:
        FACTS["start_to_healthy_s"] = stack.up()
        yield stack
    finally:
        compose("down", "-v", "--remove-orphans")
        stack.encoder.close()
        stack.trainer.close()
        if os.environ.get("INCLET_STACK_REPORT"):
            with open(os.environ["INCLET_STACK_REPORT"], "w") as out:
                out.write(json.dumps(FACTS, indent=2) + "\n")


# The first test pays for the stack's setup (Debian bases, two image builds, start): 450-600 s here, above the
# suite's 600 s per test on a busy host.
@pytest.mark.timeout(1500)
def test_images_run_as_their_users_and_turn_healthy(stack: Stack) -> None:
    compose = stack.compose
    users = {service: compose.exec(service, "id", "-un").strip() for service in SERVICES}
    assert users == {"redis": "redis", "encoder": "inclet", "trainer": "inclet"}
    FACTS["users"] = {service: compose.exec(service, "id").strip() for service in SERVICES}
    for service in ("encoder", "trainer"):
        image = compose.inspect(service)["Config"]
        assert image["Healthcheck"]["Test"][0] == "CMD" and "/healthz" in " ".join(image["Healthcheck"]["Test"])
        assert compose.health(service) == "healthy"
    # the trainer's image carries no transformers, the encoder's does
    probe = "import importlib.util as u; print(u.find_spec('transformers') is not None)"
    assert compose.exec("trainer", "python", "-c", probe).strip() == "False"
    assert compose.exec("encoder", "python", "-c", probe).strip() == "True"
    FACTS["image_mb"] = {
        service: image_size_mb(compose.docker, compose.inspect(service)["Config"]["Image"]) for service in SERVICES
    }


def test_services_start_in_the_order_compose_declares(stack: Stack) -> None:
    """Each service's container started only after the one it depends on reported healthy (the engine's events)."""
    first = first_events(stack.first_up)
    assert first[("redis", "health_status: healthy")] < first[("encoder", "start")]
    assert first[("encoder", "health_status: healthy")] < first[("trainer", "start")]
    assert ("trainer", "health_status: healthy") in first


def test_encode_over_the_published_port(stack: Stack) -> None:
    assert httpx.get(f"{stack.encoder.base_url}/info").status_code == 401  # the token set by INCLET_API_TOKEN
    assert stack.encoder.get("/info").json()["model"].startswith("SmolLM2")
    ready = stack.encoder.get("/readyz").json()
    assert ready["cache"] == "redis" and ready["cache_status"] == "ok", ready  # Redis is the other container
    text = ins.instructions("clevr_robot", "train", TASK)[0].text
    started = time.monotonic()
    body = stack.encoder.post("/encode", json={"instruction": text, **ENCODER_OPTIONS}).json()
    FACTS["cold_encode_s"] = round(time.monotonic() - started, 2)
    (result,) = body["results"]
    assert body["dim"] == 16 and len(result["vector"]) == 16 and not result["cached"]
    assert stack.encoder_metric("inclet_encoder_computed_instructions") == 1


def test_oracle_and_inclet_runs_through_the_stack(stack: Stack) -> None:
    started = time.monotonic()
    oracle, inclet = stack.submit("oracle", seed=0), stack.submit("inclet", seed=0)
    finals = {"oracle": stack.wait(oracle["id"]), "inclet": stack.wait(inclet["id"])}
    FACTS["two_runs_s"] = round(time.monotonic() - started, 1)
    for state in finals.values():
        evaluation = state["latest_evaluation"]
        assert evaluation["steps"] == 1024
        assert 0 <= evaluation["train"]["success_rate"] <= 1 and 0 <= evaluation["test"]["success_rate"] <= 1
    FACTS["success_train_test"] = {
        method: [state["latest_evaluation"][split]["success_rate"] for split in ("train", "test")]
        for method, state in finals.items()
    }
    # The InCLET run's vectors came from the encoder container: all 18 of the task's instructions were asked for,
    # one of them already computed by the test above, and Redis holds every vector.
    texts = {s.text for s in ins.instructions("clevr_robot", "all", TASK)}
    assert stack.encoder_metric("inclet_encoder_computed_instructions") == len(texts)
    assert stack.encoder_metric("inclet_encoder_cache_hits") >= 1
    keys = int(stack.compose.exec("redis", "redis-cli", "dbsize"))
    assert keys >= len(texts)


def test_the_pages_and_the_report_clips_work_in_the_trainer_image(stack: Stack) -> None:
    base = stack.trainer.base_url
    login = httpx.get(f"{base}/ui/", follow_redirects=True)  # no session cookie: the login form
    assert login.status_code == 200 and 'name="token"' in login.text, login.text[:500]
    htmx = httpx.get(f"{base}/ui/static/vendor/htmx.min.js")  # fetched at the image build, served by the service
    assert htmx.status_code == 200 and htmx.text.startswith("var htmx"), htmx.text[:200]
    # The oracle run above rendered its report's clips inside the container: the image's Mesa renders offscreen.
    run = next(s for s in stack.trainer.get("/runs").json() if s["method"] == "oracle")
    clips = json.loads(stack.compose.exec("trainer", "cat", f"/data/runs/{run['id']}/clips.json"))
    assert [clip["split"] for clip in clips["clips"]] == ["train", "test"], clips


def test_restarted_redis_and_encoder_keep_the_vectors(stack: Stack) -> None:
    FACTS["restart_to_healthy_s"] = {**stack.up("redis"), **stack.up("encoder")}
    # a fresh encoder process: nothing computed, nothing in its in-process cache
    assert stack.encoder_metric("inclet_encoder_computed_instructions") == 0
    state = stack.wait(stack.submit("inclet", seed=1)["id"])
    assert state["latest_evaluation"]["steps"] == 1024
    texts = {s.text for s in ins.instructions("clevr_robot", "all", TASK)}
    # every vector came out of the restarted Redis's volume: no computation, each of them a Redis hit, asked once
    # (the report's clips play with the vectors training fetched)
    assert stack.encoder_metric("inclet_encoder_computed_instructions") == 0
    assert stack.encoder_metric("inclet_encoder_cache_l1_hits") == 0
    assert stack.encoder_metric("inclet_encoder_cache_hits") >= len(texts)


def test_down_keeps_the_named_volumes(stack: Stack) -> None:
    compose = stack.compose
    compose("down", timeout=300)
    assert compose("ps", "-q").strip() == ""
    assert compose.volumes() == {"redis-data", "model-cache", "runs"}
