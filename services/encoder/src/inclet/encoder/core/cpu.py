"""How many cores other processes leave free, so the model can run on those alone.

On a host shared with busy neighbours (the PPO workers of the compose stack), an OpenMP pool as wide as the
machine waits at every barrier for a thread the scheduler has parked: one forward pass then takes many times its
idle time. Fewer threads than free cores avoid that; all of them are used while the host is idle.
"""

import os
import threading
import time


def _host_busy_s() -> tuple[float, int]:
    """CPU seconds all cores have spent busy since boot, and the number of cores (from /proc/stat)."""
    with open("/proc/stat") as stat:
        lines = stat.read().splitlines()
    # user nice system idle iowait irq softirq steal (guest time is already inside user and nice)
    fields = [int(x) for x in lines[0].split()[1:9]]
    busy = sum(fields) - fields[3] - fields[4]
    cores = sum(1 for line in lines[1:] if line.startswith("cpu"))
    return busy / os.sysconf("SC_CLK_TCK"), cores


def _own_cpu_s() -> float:
    times = os.times()
    return times.user + times.system


class FreeCores:
    """Samples, every `every_s`, the cores other processes kept busy over the last interval; `threads()` is the
    number of threads to use now: the free cores, at least 1, at most `max_threads`."""

    def __init__(self, max_threads: int, every_s: float = 0.5) -> None:
        self.max_threads = max_threads
        self._threads = max_threads
        self._stop = threading.Event()
        threading.Thread(target=self._sample, args=(every_s,), name="free-cores", daemon=True).start()

    def threads(self) -> int:
        return self._threads

    def close(self) -> None:
        self._stop.set()

    def _sample(self, every_s: float) -> None:
        try:
            busy, cores = _host_busy_s()
        except (OSError, ValueError, IndexError):
            return  # no /proc/stat (not Linux): always max_threads
        own, wall = _own_cpu_s(), time.monotonic()
        while not self._stop.wait(every_s):
            busy_now, cores = _host_busy_s()
            own_now, wall_now = _own_cpu_s(), time.monotonic()
            others = max(0.0, (busy_now - busy) - (own_now - own)) / max(wall_now - wall, 1e-3)
            self._threads = max(1, min(self.max_threads, round(cores - others)))
            busy, own, wall = busy_now, own_now, wall_now
