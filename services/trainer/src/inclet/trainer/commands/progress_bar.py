"""A run's progress in the terminal: a tqdm bar over environment steps, stages and evaluations printed above it."""

from typing import Any

from inclet.trainer.outputs.terminal import progress
from inclet.trainer.run.listener import RunListener


class ProgressBar(RunListener):
    """A tqdm bar over environment steps; stages and evaluations are printed above it."""

    def __init__(self, total: int, initial: int = 0) -> None:
        self.bar = progress(total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True)
        super().__init__(stage=self._stage, progress=self._progress, evaluation=self._evaluation)

    def _stage(self, name: str) -> None:
        self.bar.set_description(name)

    def _progress(self, steps: int, total: int, steps_per_s: float) -> None:
        self.bar.update(max(0, min(steps, total) - self.bar.n))

    def _evaluation(self, record: dict[str, Any]) -> None:
        scores = ", ".join(
            f"on {split} instructions {record[split]['success_rate']:.2f} "
            f"[{record[split]['ci_low']:.2f}, {record[split]['ci_high']:.2f}]"
            for split in ("train", "test")
            if split in record
        )
        self.bar.write(f"eval @ {record['steps']} steps: success {scores}")

    def close(self) -> None:
        self.bar.close()
