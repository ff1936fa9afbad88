"""Start an `inclet-<service> serve` process on a free port and wait until it answers: the one helper behind the
trainer CLI's embedded encoder, the tests' real servers and the bench scripts."""

import ctypes
import functools
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx

PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent dies


def die_with_parent(parent_pid: int, signum: int = signal.SIGKILL) -> None:
    """In a child process: get `signum` as soon as the process that started it (`parent_pid`) dies, however it dies
    (a SIGKILLed job must not leave its encoder or its env processes running). Linux only; elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signum)
    if os.getppid() != parent_pid:  # it died before the line above
        os._exit(1)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Service:
    """A started service process; a context manager that stops it."""

    url: str
    process: subprocess.Popen
    log_path: Path

    def log_tail(self, chars: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-chars:]

    def stop(self, timeout_s: float = 20.0) -> None:
        """SIGTERM (a graceful shutdown), then SIGKILL after `timeout_s`."""
        self.process.terminate()
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_service(
    command: str,
    env: dict[str, str | None] | None = None,
    *,
    args: Sequence[str] = ("serve",),
    port: int | None = None,
    log_path: Path | None = None,
    ready_path: str = "/readyz",
    timeout_s: float = 180.0,
    on_wait: Callable[[], None] = lambda: None,
) -> Service:
    """Run `<command> <args> --host 127.0.0.1 --port <port>` (`command`: an entry point beside this Python) with
    `env` over this environment (a None value unsets the variable); return once `ready_path` answers 200.

    Output goes to `log_path` (default: a file in the temp folder named after the command and port). Raises
    `RuntimeError` with the log's tail when the process exits or is not ready in time; `on_wait` is called between
    polls (a spinner)."""
    port = port or free_port()
    log_path = log_path or Path(tempfile.gettempdir()) / f"{command}-{port}.log"
    executable = str(Path(sys.executable).parent / command)
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [executable, *args, "--host", "127.0.0.1", "--port", str(port)],
            env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None},
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=functools.partial(die_with_parent, os.getpid(), signal.SIGTERM),
        )
    service = Service(f"http://127.0.0.1:{port}", process, log_path)
    deadline = time.monotonic() + timeout_s
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"{command} exited with {process.returncode}; {log_path}:\n{service.log_tail()}")
        try:
            if httpx.get(service.url + ready_path, timeout=2).status_code == 200:
                return service
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            service.stop()
            raise RuntimeError(f"{command} was not ready after {timeout_s:.0f} s; {log_path}:\n{service.log_tail()}")
        on_wait()
        time.sleep(0.2)
