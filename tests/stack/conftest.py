"""Real servers for the stack tests: both services with a shared API token and a small body limit; the figures
the compose stack test measured, in pytest's summary."""

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import TINY_ENCODER_ENV, running_service
from tests.stack._engine import FACTS

TOKEN = "stack-test-token"
BODY_LIMIT = 65_536  # small enough to test cheaply, large enough for every valid request the fuzzer makes


@pytest.fixture(scope="package")
def encoder_url(redis_url: str) -> Iterator[str]:
    env = {
        **TINY_ENCODER_ENV,
        "INCLET_ENCODER_REDIS_URL": redis_url,
        "INCLET_ENCODER_API_TOKEN": TOKEN,
        "INCLET_ENCODER_MAX_BODY_BYTES": str(BODY_LIMIT),
    }
    with running_service("inclet-encoder", env, ready_path="/healthz") as url:
        yield url


@pytest.fixture(scope="package")
def trainer_url(encoder_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    runs: Path = tmp_path_factory.mktemp("stack-runs")
    env = {
        "INCLET_TRAINER_RUNS_DIR": str(runs),
        "INCLET_TRAINER_ENCODER_URL": encoder_url,
        "INCLET_TRAINER_ENCODER_TOKEN": TOKEN,
        "INCLET_TRAINER_ENCODER_DEADLINE_S": "5",
        "INCLET_TRAINER_API_TOKEN": TOKEN,
        "INCLET_TRAINER_MAX_BODY_BYTES": str(BODY_LIMIT),
    }
    with running_service("inclet-trainer", env, ready_path="/healthz") as url:
        yield url


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if FACTS:
        terminalreporter.write_sep("-", "compose stack: measured")
        terminalreporter.write_line(json.dumps(FACTS, indent=2))
