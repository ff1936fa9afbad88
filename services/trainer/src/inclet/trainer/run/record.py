"""A run's `environment.json`: seeds, package versions, git revision and threads, saved for reproducibility."""

import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import env_threads
from inclet.trainer.run.evaluation import EVAL_SEED_OFFSET
from inclet.trainer.run.ppo import update_threads

PACKAGES = (
    "torch",
    "stable-baselines3",
    "gymnasium",
    "mujoco",
    "numpy",
    "inclet-trainer",
    "inclet-envs",
    "inclet-shared",
)


def environment_record(config: RunConfig) -> dict[str, Any]:
    """Seeds, package versions and git revision, saved with the run for reproducibility."""
    return {
        "seed": config.seed,
        "env_seeds": [config.seed + i for i in range(config.n_envs)],
        "eval_seed": EVAL_SEED_OFFSET + config.seed,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": {name: package_version(name) for name in PACKAGES},
        "git": git_revision(),
        "torch_threads": torch.get_num_threads(),
        "env_threads": env_threads(config) if config.vec_env == "batched" else None,
        "update_threads": update_threads(config),
    }


def package_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def git_revision() -> dict[str, Any] | None:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
