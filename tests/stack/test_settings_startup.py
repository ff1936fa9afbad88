"""A service started with an invalid setting stops at once, non-zero, naming the variable."""

import os
import subprocess

import pytest

from tests.conftest import BIN, free_port

CASES = [
    ("inclet-encoder", "INCLET_ENCODER_PORT", "notaport"),
    ("inclet-encoder", "INCLET_ENCODER_PORT", "70000"),
    ("inclet-encoder", "INCLET_ENCODER_TORCH_THREADS", "0"),
    ("inclet-encoder", "INCLET_ENCODER_DTYPE", "float8"),
    ("inclet-encoder", "INCLET_ENCODER_MAX_BODY_BYTES", "10"),
    ("inclet-encoder", "INCLET_ENCODER_LOG_LEVEL", "loud"),
    ("inclet-trainer", "INCLET_TRAINER_PORT", "notaport"),
    ("inclet-trainer", "INCLET_TRAINER_RUN_CPUS", "0"),
    ("inclet-trainer", "INCLET_TRAINER_ENCODER_DEADLINE_S", "-1"),
    ("inclet-trainer", "INCLET_TRAINER_LOG_LEVEL", "loud"),
]


def start(command: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("INCLET_")}
    # a port nothing listens on, in case a bug let the service start: it would then be killed by the timeout
    return subprocess.run(
        [str(BIN / command), "serve", "--host", "127.0.0.1", "--port", "1"],
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(("command", "variable", "value"), CASES)
def test_invalid_setting_stops_the_service(command: str, variable: str, value: str) -> None:
    result = start(command, {variable: value})
    assert result.returncode == 2, result.stderr[-2000:]
    assert variable in result.stderr
    assert "Traceback" not in result.stderr  # a message, not a crash


@pytest.mark.parametrize("command", ["inclet-encoder", "inclet-trainer"])
def test_unparsable_list_setting_names_the_variable(command: str) -> None:
    variable = f"INCLET_{command.removeprefix('inclet-').upper()}_CORS_ORIGINS"
    result = start(command, {variable: "https://a.example, https://b.example"})
    assert result.returncode == 2 and variable in result.stderr and "Traceback" not in result.stderr, result.stderr


def test_a_ray_cluster_that_does_not_answer_stops_the_trainer_with_the_reason() -> None:
    address = f"127.0.0.1:{free_port()}"
    for args in (["serve", "--host", "127.0.0.1", "--port", "1"], ["experiment", "--out", "/tmp/none", "--steps", "1"]):
        clean = {k: v for k, v in os.environ.items() if not k.startswith(("INCLET_", "RAY_ADDRESS"))}
        result = subprocess.run(
            [str(BIN / "inclet-trainer"), *args],
            env={**clean, "INCLET_TRAINER_RAY_ADDRESS": address},
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 2, result.stderr[-2000:]
        assert f"the Ray cluster at {address} does not answer" in result.stderr and "Traceback" not in result.stderr
