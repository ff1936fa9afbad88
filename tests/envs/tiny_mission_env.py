"""A tiny language-conditioned env that knows nothing of this project: each episode writes its own mission, in
its observation, and says in its info whether the agent reached the side the mission names.

A corridor of 7 cells; the agent starts in the middle and steps left (0) or right (1); an episode ends at either
end (reward 1 at the named side) or after 12 steps. `render_mode="rgb_array"` draws the corridor: the named end
green, the agent red.
"""

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

MISSIONS = {
    "left": ["go left", "walk to the left end", "head to the left"],
    "right": ["go right", "walk to the right end", "head to the right"],
}
SIZE = 7
CELL = 16  # pixels a cell is drawn with
# What another process (the CLI, the service, its Ray workers) needs in its environment to import this module.
IMPORTABLE = {
    "PYTHONPATH": os.pathsep.join(
        filter(None, [str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH")])
    )
}


class GoToSide(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, max_steps: int = 12, render_mode: str | None = None) -> None:
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.observation_space = spaces.Dict(
            {
                "position": spaces.Box(0.0, SIZE - 1.0, shape=(1,), dtype=np.float32),
                "last_move": spaces.Discrete(3),  # none, left, right
                "mission": spaces.Text(64),
            }
        )
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.side = ("left", "right")[int(self.np_random.integers(2))]
        phrasings = MISSIONS[self.side]
        self.mission = phrasings[int(self.np_random.integers(len(phrasings)))]
        self.position, self.last_move, self.steps = SIZE // 2, 0, 0
        return self._obs(), {"reached_goal": False}

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        self.position += 1 if int(action) == 1 else -1
        self.last_move = 2 if int(action) == 1 else 1
        self.steps += 1
        at_end = self.position in (0, SIZE - 1)
        reached = at_end and (self.position == 0) == (self.side == "left")
        truncated = not at_end and self.steps >= self.max_steps
        return self._obs(), float(reached), at_end, truncated, {"reached_goal": reached}

    def render(self) -> np.ndarray:
        frame = np.full((CELL, SIZE * CELL, 3), 255, dtype=np.uint8)
        goal = 0 if self.side == "left" else SIZE - 1
        frame[:, goal * CELL : (goal + 1) * CELL] = (0, 160, 0)
        frame[4:-4, self.position * CELL + 4 : (self.position + 1) * CELL - 4] = (200, 0, 0)
        return frame

    def _obs(self) -> dict:
        position = np.array([self.position], dtype=np.float32)
        return {"position": position, "last_move": self.last_move, "mission": self.mission}


def declaration(**changes: Any) -> dict[str, Any]:
    """This env's declaration: the trainer's contract, written as a user would (the held-out phrasing is the third
    of each side)."""
    return {
        "name": "go_to_side",
        "gym_id": "tests.envs.tiny_mission_env:GoToSide",
        "instruction": {"observation": "mission"},
        "success": {"info": "reached_goal"},
        "state": ["position", "last_move"],
        "state_scale": {"position": [SIZE - 1.0]},
        "tasks": [{"id": side, "train": texts[:2], "test": texts[2:]} for side, texts in MISSIONS.items()],
        **changes,
    }
