"""The real Docker engine and compose client, for the test that builds and runs the stack."""

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.stack._static import ROOT

COMPOSE_FILE = ROOT / "docker-compose.yml"
LOCAL_BASES = ROOT / "docker" / "build-local-bases.sh"
LOCAL_ENV = ROOT / "docker" / "local.env"
FACTS: dict[str, Any] = {}  # what the stack test measured, shown in pytest's summary (conftest.py)


def binary(name: str, hint: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed ({hint})")
    return path


def require_engine() -> str:
    """The docker client, once the engine answers; a failure with the engine's reason otherwise (never a skip)."""
    docker = binary("docker", "make test installs Debian's docker.io and starts dockerd")
    result = subprocess.run([docker, "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.fail(f"the Docker engine does not answer (make test starts dockerd): {result.stderr.strip()}")
    return docker


def run(args: list[str], *, env: dict[str, str] | None = None, timeout: float = 120) -> str:
    """Run a command; its stdout, or a test failure that shows what it printed."""
    result = subprocess.run(args, env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        pytest.fail(f"{' '.join(args)} exited with {result.returncode}:\n{(result.stdout + result.stderr)[-4000:]}")
    return result.stdout


@dataclass
class Compose:
    """One compose project of docker-compose.yml, with the environment it was brought up with."""

    project: str
    env: dict[str, str]
    docker: str
    env_file: Path | None = None
    binary: str = field(default_factory=lambda: binary("docker-compose", "apt-get install docker-compose"))

    def __call__(self, *args: str, timeout: float = 120) -> str:
        command = [self.binary, "-p", self.project, "-f", str(COMPOSE_FILE)]
        if self.env_file is not None:
            command += ["--env-file", str(self.env_file)]
        return run([*command, *args], env=self.env, timeout=timeout)

    def container(self, service: str) -> str:
        return self("ps", "-q", service).strip()

    def inspect(self, service: str) -> dict:
        return json.loads(run([self.docker, "inspect", self.container(service)]))[0]

    def health(self, service: str) -> str:
        state = self.inspect(service)["State"]
        return state["Health"]["Status"] if "Health" in state else state["Status"]

    def wait_healthy(self, services: list[str], timeout_s: float = 600) -> None:
        """Poll until every service is healthy; a failure with its logs if one dies or the wait runs out."""
        waiting = list(services)
        deadline = time.monotonic() + timeout_s
        while waiting:
            for service in list(waiting):
                status = self.health(service)
                if status == "healthy":
                    waiting.remove(service)
                elif status in ("unhealthy", "exited", "dead"):
                    pytest.fail(f"{service} is {status}:\n{self('logs', '--tail', '40', service)}")
            if waiting and time.monotonic() > deadline:
                logs = {s: self("logs", "--tail", "20", s) for s in waiting}
                pytest.fail(f"not healthy after {timeout_s}s: {logs}")
            time.sleep(0.5)

    def exec(self, service: str, *command: str) -> str:
        return self("exec", "-T", service, *command)

    def events(self, since: float, until: float) -> list[tuple[int, str, str]]:
        """The engine's container events of this project between two wall-clock times: (ns, service, action)."""
        args = ["--since", f"{since:.3f}", "--until", f"{until + 1:.3f}", "--format", "{{json .}}"]
        lines = run([self.docker, "events", *args, "--filter", f"label=com.docker.compose.project={self.project}"])
        out = []
        for event in map(json.loads, lines.splitlines()):
            if event.get("Type") == "container":
                service = event["Actor"]["Attributes"].get("com.docker.compose.service", "")
                out.append((event["timeNano"], service, event["Action"]))
        return sorted(out)

    def volumes(self) -> set[str]:
        """The project's volumes, by their name in the compose file."""
        project = f"label=com.docker.compose.project={self.project}"
        names = run(
            [self.docker, "volume", "ls", "--filter", project, "--format", '{{.Label "com.docker.compose.volume"}}']
        )
        return set(names.split())


def compose_env(**values: str) -> dict[str, str]:
    """The caller's environment without INCLET_ settings (the stack must run on its own defaults), plus `values`."""
    return {**{k: v for k, v in os.environ.items() if not k.startswith("INCLET_")}, **values}


def image_size_mb(docker: str, image: str) -> float:
    return round(int(run([docker, "image", "inspect", "-f", "{{.Size}}", image])) / 1e6, 1)


def local_bases() -> Path:
    """Build the registry-free base images (cached per machine); the env file that selects them."""
    run([str(LOCAL_BASES)], timeout=900)
    return LOCAL_ENV
