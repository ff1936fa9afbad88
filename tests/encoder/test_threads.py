"""The model thread's width follows the cores other processes leave free (real processes, real /proc)."""

import os
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from inclet.encoder.backends.registry import thread_count_setter
from inclet.encoder.core.cpu import FreeCores
from inclet.encoder.core.encoder import ModelThread

CORES = len(os.sched_getaffinity(0))


def settles(condition: Callable[[], bool], timeout_s: float = 10) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def test_busy_neighbours_leave_one_thread_and_idle_gives_all_back() -> None:
    free = FreeCores(max_threads=CORES, every_s=0.2)
    try:
        assert settles(lambda: free.threads() == CORES), free.threads()
        burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(CORES)]
        try:
            assert settles(lambda: free.threads() == 1), free.threads()  # never 0: the model still runs
        finally:
            for burner in burners:
                burner.kill()
                burner.wait()
        assert settles(lambda: free.threads() == CORES), free.threads()
    finally:
        free.close()


def test_own_work_does_not_count_as_a_neighbour() -> None:
    free = FreeCores(max_threads=CORES, every_s=0.2)
    try:
        deadline = time.monotonic() + 1.5
        seen = set()
        x = torch.randn(512, 512)
        while time.monotonic() < deadline:  # this process keeps its cores busy itself
            x = torch.tanh(x @ x.T / 512)
            seen.add(free.threads())
        assert free.threads() == CORES and seen == {CORES}, seen
    finally:
        free.close()


def test_each_work_item_runs_on_the_thread_count_asked_for_then() -> None:
    wanted = iter([1, 2, 1])
    thread = ModelThread(thread_count_setter(lambda: next(wanted)))
    try:
        counts = [thread.submit(torch.get_num_threads).result(timeout=10) for _ in range(3)]
    finally:
        thread.shutdown()
    assert counts == [1, 2, 1]
