"""What a caller of a run (the run service, the CLI's progress bar) hears from it while it trains."""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass
class RunListener:
    """Told the stage a run enters, its progress (steps, total, steps/s) and each evaluation's record."""

    stage: Callable[[str], None] = lambda name: None
    progress: Callable[[int, int, float], None] = lambda steps, total, steps_per_s: None
    evaluation: Callable[[dict[str, Any]], None] = lambda record: None
