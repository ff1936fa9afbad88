"""`start_service`: the one helper that starts a service and waits for it; what it starts dies with its starter."""

import os
import signal
import subprocess
import sys
import time

from tests.conftest import TINY_ENCODER_ENV
from tests.trainer.test_trainer_faults import alive

STARTER = """
import sys
from inclet.shared.process import start_service
env = dict(a.split("=", 1) for a in sys.argv[1:])
service = start_service("inclet-encoder", {**env, "INCLET_ENCODER_REDIS_URL": None})
print(service.process.pid, service.url, flush=True)
sys.stdin.read()
"""


def test_a_service_whose_starter_is_sigkilled_stops_too() -> None:
    settings = [f"{k}={v}" for k, v in TINY_ENCODER_ENV.items()]
    starter = subprocess.Popen(
        [sys.executable, "-c", STARTER, *settings], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert starter.stdout is not None
    pid, url = starter.stdout.readline().split()
    assert url.startswith("http://127.0.0.1:")
    os.kill(starter.pid, signal.SIGKILL)  # no finally, no atexit: only the kernel can tell the service
    starter.wait()
    deadline = time.monotonic() + 30
    while alive(int(pid)):
        assert time.monotonic() < deadline, f"service {pid} outlived its starter"
        time.sleep(0.2)
