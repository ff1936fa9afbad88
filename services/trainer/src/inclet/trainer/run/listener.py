"""What a caller of a run (the run service, the CLI's progress bar) hears from it while it trains."""

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class RunListener:
    """Told the stage a run enters, its progress (steps, total, steps/s), each evaluation's record and, when an
    encoder method's run ends, the vectors it played with (as the encoder gave them, before scaling); and, at
    each rollout, an encoder method's traffic so far (`EncoderVectors.traffic`)."""

    stage: Callable[[str], None] = lambda name: None
    progress: Callable[[int, int, float], None] = lambda steps, total, steps_per_s: None
    evaluation: Callable[[dict[str, Any]], None] = lambda record: None
    vectors: Callable[[Mapping[str, np.ndarray]], None] = lambda table: None
    traffic: Callable[[dict[str, Any]], None] = lambda counts: None
