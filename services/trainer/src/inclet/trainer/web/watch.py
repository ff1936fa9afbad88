"""What the watch page shows: one rendered episode of a run's policy (`inclet.trainer.render`) as a GIF, with its
actions, rewards and verdict; and the instructions and tasks to pick from."""

import base64
from pathlib import Path
from typing import Any

from inclet.envs import instructions
from inclet.envs.declaration import EnvDeclaration
from inclet.trainer import render
from inclet.trainer.connection import EncoderConnection

# CLEVR-Robot's action a pushes ball a // 8 in direction a % 8 (behind = +y, left of = -x).
DIRECTIONS = ("right", "behind", "left", "in front", "behind-right", "behind-left", "front-left", "front-right")


def choices(declaration: EnvDeclaration) -> dict[str, Any]:
    """The env's instructions by split, and its tasks (what a typed instruction can be scored against)."""
    return {
        "splits": {split: [i.text for i in declaration.instructions(split)] for split in ("train", "test")},
        "tasks": [t.id for t in declaration.task_list()],
    }


def describe(env: str, action: Any) -> str:
    if env == "clevr_robot":
        return f"push {instructions.clevr_colours()[int(action) // 8]} {DIRECTIONS[int(action) % 8]}"
    return str(action)


def episode_view(
    run_dir: Path, env: str, instruction: str, task: str | None, seed: int, connection: EncoderConnection
) -> dict[str, Any]:
    """Render one episode (blocking: seconds) and what the page shows of it."""
    episode = render.render_episode(run_dir, instruction, task, seed=seed, connection=connection)
    steps = [{"action": describe(env, a), "reward": r} for a, r in zip(episode.actions, episode.rewards, strict=True)]
    return {
        "episode": episode,
        "steps": steps,
        "gif": "data:image/gif;base64," + base64.b64encode(episode.gif()).decode(),
    }
