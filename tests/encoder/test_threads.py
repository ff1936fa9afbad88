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
    # This process keeps every core busy itself. Counted as a neighbour, that work would hold threads() at 1 in
    # every window; a real neighbour on a shared host may do so in some, so one clean window of several suffices.
    free = FreeCores(max_threads=CORES, every_s=0.2)
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(CORES)
    x = torch.randn(512, 512)

    def busy_window(seconds: float) -> set[int]:
        nonlocal x
        seen = set()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            x = torch.tanh(x @ x.T / 512)
            seen.add(free.threads())
        return seen

    try:
        busy_window(0.5)  # the first samples already include this work, not the idle start value
        windows = []
        while len(windows) < 6 and {CORES} not in windows:
            windows.append(busy_window(1.0))
        assert {CORES} in windows, windows
    finally:
        torch.set_num_threads(torch_threads)
        free.close()


def test_each_work_item_runs_on_the_thread_count_asked_for_then() -> None:
    wanted = iter([1, 2, 1])
    thread = ModelThread(thread_count_setter(lambda: next(wanted)))
    try:
        counts = [thread.submit(torch.get_num_threads).result(timeout=10) for _ in range(3)]
    finally:
        thread.shutdown()
    assert counts == [1, 2, 1]
