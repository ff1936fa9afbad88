"""N CLEVR-Robot scenes in one process: one ``MjModel``, an ``MjData`` per scene, pushes stepped on threads.

Each scene follows exactly the trajectory :class:`~inclet.envs.clevr_robot.ClevrRobotEnv` would with the same
seed and actions (the same push on the same ``MjData``, the same random draws at reset); rewards, success and
time limits are computed in numpy over all scenes at once. Resets stay per scene: each draws from its own
generator, as the single env does, so that the trajectories match.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from inclet.envs import instructions as ins
from inclet.envs.clevr_robot import (
    BALL_XY,
    DIRECTIONS,
    N_BALLS,
    REWARD_SCALE,
    SUCCESS_BONUS,
    TIMEOUT_PENALTY,
    place_start,
    push,
    relation_holds,
    scene_xml,
    target_distance,
    task_goal,
)
from inclet.envs.vector import InProcessVecEnv


class ClevrRobotVecEnv(InProcessVecEnv):
    """``num_envs`` CLEVR-Robot scenes as an SB3 ``VecEnv``: observations (N, 10), actions (N,) in [0, 40).

    ``threads`` is how many threads step the physics (the caller's included). Options and seeds for the next
    ``reset()`` are set with SB3's ``seed()`` / ``set_options()``; options may fix ``task_id``,
    ``instruction`` or ``split`` per scene, as the single env's ``reset`` options do.
    """

    def __init__(
        self,
        num_envs: int,
        split: ins.Split = "train",
        tasks: Sequence[str] | None = None,
        max_steps: int = 50,
        *,
        threads: int = 1,
        autoreset: bool = True,
    ) -> None:
        if split not in ins.SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {ins.SPLITS}")
        self.split = split
        self.tasks = ins.select_tasks(ins.CLEVR_ROBOT, tasks)
        self.max_steps = max_steps
        self.model = mujoco.MjModel.from_xml_string(scene_xml())
        self.datas = [mujoco.MjData(self.model) for _ in range(num_envs)]
        self._rngs: list[np.random.Generator | None] = [None] * num_envs
        self._goal_of = {t.id: task_goal(t) for t in self.tasks}
        self._episodes: list[tuple[ins.Task, ins.Instruction]] = [None] * num_envs  # type: ignore[list-item]
        self._first = np.zeros(num_envs, dtype=np.intp)
        self._second = np.zeros(num_envs, dtype=np.intp)
        self._direction = np.zeros((num_envs, 2))
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._distance = np.zeros(num_envs)
        self._xy = np.zeros((num_envs, 2 * N_BALLS))
        self._rows = np.arange(num_envs)
        super().__init__(
            num_envs,
            spaces.Box(-1.0, 1.0, shape=(2 * N_BALLS,), dtype=np.float32),
            spaces.Discrete(N_BALLS * len(DIRECTIONS)),
            threads=threads,
            autoreset=autoreset,
        )

    def _goal_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        balls = self._xy.reshape(self.num_envs, N_BALLS, 2)
        return balls[self._rows, self._first], balls[self._rows, self._second], self._direction

    def _advance(self, indices: np.ndarray, actions: np.ndarray) -> None:
        for i in indices:
            data = self.datas[i]
            push(self.model, data, int(actions[i]))
            self._xy[i] = data.qpos[BALL_XY]

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        self._steps += self.active
        points = self._goal_points()
        distance = target_distance(*points)
        rewards = REWARD_SCALE * (self._distance - distance)
        self._distance = np.where(self.active, distance, self._distance)
        success = relation_holds(*points)
        truncated = ~success & (self._steps >= self.max_steps)
        rewards += np.where(success, SUCCESS_BONUS, np.where(truncated, TIMEOUT_PENALTY, 0.0))
        return self._xy.astype(np.float32), rewards, success, truncated

    def _reset_env(self, index: int, seed: int | None, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
        if seed is not None or self._rngs[index] is None:  # as gymnasium's Env.reset seeds its np_random
            self._rngs[index] = seeding.np_random(seed)[0]
        rng = self._rngs[index]
        task, sentence = ins.pick(ins.CLEVR_ROBOT, self.tasks, self.split, rng, options)
        self._episodes[index] = (task, sentence)
        goal = self._goal_of[task.id]
        first, direction, second = goal
        self._first[index], self._direction[index], self._second[index] = goal
        self._steps[index] = 0
        xy = place_start(self.model, self.datas[index], rng, goal)
        self._xy[index] = xy
        self._distance[index] = target_distance(
            xy[2 * first : 2 * first + 2], xy[2 * second : 2 * second + 2], direction
        )
        return xy.astype(np.float32), ins.episode_info(task, sentence, False)

    def _final_info(self, index: int, terminated: bool) -> dict[str, Any]:
        return ins.episode_info(*self._episodes[index], terminated)
