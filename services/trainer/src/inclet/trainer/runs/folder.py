"""The layout of a run folder, and the atomic JSON writes every reader of it relies on.

One place names every file, so the trainer, the run store, the report and the experiment agree on them.
"""

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class RunPaths:
    """The files of one run folder."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def status(self) -> Path:
        return self.root / "status.json"

    @property
    def environment(self) -> Path:
        return self.root / "environment.json"

    @property
    def vector_scaling(self) -> Path:
        return self.root / "vector_scaling.json"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def evaluations(self) -> Path:
        return self.root / "evaluations.json"

    @property
    def final_evaluation(self) -> Path:
        return self.root / "final_evaluation.json"

    @property
    def hard_phrasings(self) -> Path:
        """The policy's evaluation on the env's hard-phrasings split (`eval_hard_part`), class by class."""
        return self.root / "hard_phrasings.json"

    @property
    def model(self) -> Path:
        return self.root / "model.zip"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def log(self) -> Path:
        return self.root / "train.log"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    @property
    def learning_curve(self) -> Path:
        return self.root / "learning_curve.png"

    @property
    def clips(self) -> Path:
        """What the report's episode clips are (`episodes.render_clips`), or why there are none."""
        return self.root / "clips.json"

    def clip(self, split: str) -> Path:
        return self.root / f"clip_{split}.gif"

    def vector_table(self, name: str) -> Path:
        """The file a run's `vector_table` names: a relative name is the run folder's (an experiment's runs name
        `../../vectors/<method>.json`, so the experiment's folder can be moved or committed)."""
        return self.root / name  # an absolute `name` replaces the root

    @property
    def stop_request(self) -> Path:
        """Present while someone asks the run to checkpoint and stop; the trainer polls it."""
        return self.root / "STOP"

    @property
    def lock(self) -> Path:
        """Held (a POSIX record lock) by whoever writes the folder now."""
        return self.root / "run.lock"

    def checkpoint(self, steps: int) -> Path:
        return self.checkpoints / f"ppo_{steps}.zip"

    def latest_checkpoint(self) -> tuple[Path, int] | None:
        found = [(p, int(p.stem.split("_")[1])) for p in self.checkpoints.glob("ppo_*.zip")]
        return max(found, key=lambda item: item[1]) if found else None


def write_atomic(path: Path, write: Callable[[Path], Any]) -> None:
    """`write` a temporary file, then rename it over `path`: a reader (the API) or a run resumed after a kill sees
    the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2)))


def read_json(path: Path, default: Any = None) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return default
