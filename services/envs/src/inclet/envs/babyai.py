"""BabyAI GoToLocal (the `minigrid` package): the level writes each episode's mission, and the split holds out
colour x object pairs.

The level places a target and distractors in one room and says which to reach ("go to the red ball"; "a" when
the room holds more than one such object). A task is the target's colour and object type (18 of them); the test
split is six pairs never trained, each colour held out once and each object type twice, so a test mission names
a colour and an object that training saw, only not together.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from inclet.envs import instructions as ins

LEVEL = "BabyAI-GoToLocal-v0"
# What the egocentric view's three channels hold at most (object index, colour index, door state), so that the
# state the policy sees lies in [0, 1].
_CHANNEL_MAX = np.array([10.0, 5.0, 2.0], dtype=np.float32)
_VIEW = 7
STATE_DIM = _VIEW * _VIEW * 3 + 4  # the view, and the agent's direction as a one-hot
# Resets tried for a mission of the episode's split before giving up (a train mission takes 1.5 on average, a
# test one 3, one fixed instruction about 40).
MAX_RESETS = 2_000


class BabyAIGoToLocalEnv(gym.Env):
    """Observation R^151: the 7x7x3 egocentric view scaled to [0, 1], then the direction one-hot; 7 actions.

    Reward is the level's own (1 - 0.9 x steps / 64 on reaching the target, else 0). ``reset`` draws the level's
    episodes until its mission is one of ``split``'s (``options`` may fix ``task_id`` or ``instruction``); ``info``
    has ``task_id``, ``task_index``, ``goal``, ``instruction``, ``split`` and ``is_success``.
    """

    metadata = {"render_modes": []}

    def __init__(self, split: ins.Split = "train", tasks: Sequence[str] | None = None):
        import minigrid  # noqa: F401  (registers the BabyAI levels)

        if split not in ins.SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {ins.SPLITS}")
        self.split = split
        self.tasks = ins.select_tasks(ins.BABYAI_GOTOLOCAL, tasks)
        self.level = gym.make(LEVEL)
        self.action_space = self.level.action_space
        self.observation_space = spaces.Box(0.0, 1.0, shape=(STATE_DIM,), dtype=np.float32)
        self._by_text = {s.text: s for s in ins.instructions(ins.BABYAI_GOTOLOCAL)}
        self._task: ins.Task = self.tasks[0]
        self._instruction: ins.Instruction = ins.instructions(ins.BABYAI_GOTOLOCAL, "all", self._task.id)[0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        wanted = self._wanted(options)
        for _ in range(MAX_RESETS):
            # The level prints each layout it rejects (an unreachable object) to stdout.
            with contextlib.redirect_stdout(io.StringIO()):
                obs, _ = self.level.reset(seed=int(self.np_random.integers(2**31)))
            sentence = self._by_text.get(obs["mission"])
            if sentence is not None and sentence.text in wanted:
                self._instruction = sentence
                self._task = ins.task(ins.BABYAI_GOTOLOCAL, sentence.task_id)
                return self._obs(obs), self._info(False)
        raise RuntimeError(f"{LEVEL} drew no mission of {sorted(wanted)[:3]}... in {MAX_RESETS} resets")

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, _ = self.level.step(action)
        success = bool(terminated and reward > 0)
        return self._obs(obs), float(reward), terminated, truncated, self._info(success)

    def close(self) -> None:
        self.level.close()

    def _wanted(self, options: dict[str, Any]) -> set[str]:
        """The missions an episode may start with: the fixed instruction, else the split's of the allowed tasks."""
        ids = {t.id for t in self.tasks}
        if "instruction" in options:
            text = options["instruction"]
            if text not in self._by_text or self._by_text[text].task_id not in ids:
                raise ValueError(f"instruction {text!r} is not one of this env's tasks")
            return {text}
        if "task_id" in options:
            if options["task_id"] not in ids:
                raise ValueError(f"task {options['task_id']!r} is not one of this env's tasks")
            ids = {options["task_id"]}
        split = options.get("split", self.split)
        texts = {s.text for s in ins.instructions(ins.BABYAI_GOTOLOCAL, split) if s.task_id in ids}
        if not texts:
            raise ValueError(f"no {split} mission for the tasks {sorted(ids)}")
        return texts

    def _obs(self, obs: dict[str, Any]) -> np.ndarray:
        view = (obs["image"].astype(np.float32) / _CHANNEL_MAX).ravel()
        direction = np.zeros(4, dtype=np.float32)
        direction[int(obs["direction"])] = 1.0
        return np.concatenate((view, direction))

    def _info(self, is_success: bool) -> dict[str, Any]:
        return ins.episode_info(self._task, self._instruction, is_success)
