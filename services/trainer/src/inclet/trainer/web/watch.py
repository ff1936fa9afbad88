"""What the watch page shows: one rendered episode of a run's policy (`outputs.episodes`) as a GIF, with its
actions, rewards and verdict; and the instructions and tasks to pick from."""

import base64
from pathlib import Path
from typing import Any

from inclet.envs.declaration import EnvDeclaration
from inclet.trainer.outputs import episodes
from inclet.trainer.vectors.connection import EncoderConnection


def choices(declaration: EnvDeclaration) -> dict[str, Any]:
    """The env's instructions by split, and its tasks (what a typed instruction can be scored against); an env
    declared without tasks has neither: it plays its own missions."""
    return {
        "splits": {split: [i.text for i in declaration.instructions(split)] for split in ("train", "test")},
        "tasks": [t.id for t in declaration.task_list()],
        "open": declaration.open,
    }


def episode_view(
    run_dir: Path, instruction: str | None, task: str | None, seed: int, connection: EncoderConnection
) -> dict[str, Any]:
    """Render one episode (blocking: seconds) and what the page shows of it."""
    episode = episodes.render_episode(run_dir, instruction, task, seed=seed, connection=connection)
    steps = [{"action": a, "reward": r} for a, r in zip(episode.action_labels, episode.rewards, strict=True)]
    return {
        "episode": episode,
        "steps": steps,
        "gif": "data:image/gif;base64," + base64.b64encode(episode.gif()).decode(),
    }
