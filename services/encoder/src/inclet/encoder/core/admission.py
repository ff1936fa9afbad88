"""Admission control of model work: a bound on the samples waiting for (or running on) the model thread.

Cost is counted in demonstration samples, the unit of decoding time (a method without demos costs one per
instruction: a single forward pass). Past the bound new work is refused at once with an estimate of when to come
back, rather than queued behind minutes of decoding; cache hits and joins of identical work already queued cost
nothing and are never refused.
"""

import math
from dataclasses import dataclass


class Overloaded(Exception):
    """The model's queue is full; retry after `retry_after_s`."""

    def __init__(self, reason: str, retry_after_s: int) -> None:
        super().__init__(reason)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(Exception):
    """The request's deadline passed before its vectors were ready."""


@dataclass
class Admission:
    max_queued: int  # samples
    # A first guess, of SmolLM2's order on a small CPU (`bench/encoder_latency.md`), replaced by what is measured.
    seconds_per_sample: float = 0.5
    queued: int = 0
    observed: bool = False  # whether seconds_per_sample has been measured yet

    def admit(self, cost: int) -> None:
        """Count `cost` samples in, or raise `Overloaded`. An idle model takes any one request, however big."""
        if self.queued and self.queued + cost > self.max_queued:
            raise Overloaded(
                f"the encoder is busy: {self.queued} samples of model work are queued, this request adds {cost} "
                f"and the bound is {self.max_queued} (INCLET_ENCODER_MAX_QUEUED_SAMPLES); retry later",
                self.retry_after_s(),
            )
        self.queued += cost

    def done(self, cost: int) -> None:
        """Count `cost` samples out."""
        self.queued = max(0, self.queued - cost)

    def observe(self, cost: int, seconds: float) -> None:
        """Model work of `cost` samples took `seconds`: update the time estimate (a moving average)."""
        if cost > 0:
            measured = seconds / cost
            self.seconds_per_sample = measured if not self.observed else 0.8 * self.seconds_per_sample + 0.2 * measured
            self.observed = True

    def retry_after_s(self) -> int:
        """Whole seconds until the queued work is expected to be done (at least 1)."""
        return max(1, min(3600, math.ceil(self.queued * self.seconds_per_sample)))
