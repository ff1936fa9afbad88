"""CLEVR-Robot on the ``mujoco`` bindings: five balls on a walled table, pushed by a point agent (SPEC §3)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from inclet.envs import instructions as ins

N_BALLS = 5
BALL_RADIUS = 0.13
# Centres a ball can take without entering a wall (walls at x = +-0.6, y = -0.3 and 0.7).
BOX_LOW = (-0.47, -0.17)
BOX_HIGH = (0.47, 0.57)
SUCCESS_DISTANCE = 0.39
TARGET_OFFSET = 0.195
PUSH_OFFSET = 0.15
SUBSTEPS = 40
DIRECTIONS = np.array(
    [[1, 0], [0, 1], [-1, 0], [0, -1], [0.8, 0.8], [-0.8, 0.8], [-0.8, -0.8], [0.8, -0.8]], dtype=np.float64
)
SUCCESS_BONUS = 100.0
TIMEOUT_PENALTY = -10.0
REWARD_SCALE = 10.0

_RGBA = {
    "red": "0.9 0.1 0.1 1",
    "blue": "0.1 0.2 0.9 1",
    "green": "0.1 0.7 0.2 1",
    "purple": "0.6 0.2 0.8 1",
    "cyan": "0.1 0.8 0.8 1",
}


def scene_xml() -> str:
    """MJCF of the scene. Collision bits: table/walls 1, agent 2, balls 1|2, so the agent only meets balls."""
    balls = "\n".join(
        f"""    <body name="ball_{c}" pos="0 0 {BALL_RADIUS}">
      <joint name="ball_{c}" type="free" damping="0.75"/>
      <geom type="sphere" size="{BALL_RADIUS}" density="1" rgba="{_RGBA[c]}" contype="3" conaffinity="3"/>
    </body>"""
        for c in ins.clevr_colours()
    )
    return f"""<mujoco model="clevr_robot">
  <option timestep="0.01" integrator="Euler" iterations="20" gravity="0 0 -9.81">
    <!-- The world body's five geoms are few enough that testing every pair beats walking their bounding-volume
         tree, and it finds the same contacts (bench/trainer_speed.md, "The scene's own cost"). -->
    <flag midphase="disable"/>
  </option>
  <default>
    <joint armature="0.04" damping="1"/>
    <geom friction="0.8 0.005 0.0001" margin="0.002" contype="1" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="wall_right" type="box" pos="0.65 0.2 0.15" size="0.05 0.6 0.15"/>
    <geom name="wall_left" type="box" pos="-0.65 0.2 0.15" size="0.05 0.6 0.15"/>
    <geom name="wall_front" type="box" pos="0 -0.35 0.15" size="0.7 0.05 0.15"/>
    <geom name="wall_back" type="box" pos="0 0.75 0.15" size="0.7 0.05 0.15"/>
{balls}
    <body name="agent" pos="0 0 {BALL_RADIUS}">
      <joint name="agent_x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="agent_y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.05" rgba="0.2 0.2 0.2 1" contype="2" conaffinity="2"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="agent_x" ctrlrange="-2 2" ctrllimited="true"/>
    <motor joint="agent_y" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


# qpos: 7 per free ball (x, y, z, quaternion), then the agent's two slides; qvel: 6 per ball, then the agent's.
BALL_XY = np.array([[7 * i, 7 * i + 1] for i in range(N_BALLS)]).ravel()
AGENT_QPOS = 7 * N_BALLS
AGENT_QVEL = 6 * N_BALLS


def sample_start(rng: np.random.Generator) -> np.ndarray:
    """Uniform ball centres inside the reachable box, pairwise at least one diameter apart, shape (5, 2)."""
    # Scalar draws, in the order and with the arithmetic of `rng.uniform(BOX_LOW, BOX_HIGH)` per candidate (the
    # same starts for a seed), without numpy's per-call cost: a reset rejects about a dozen candidates.
    (x_low, y_low), (x_high, y_high) = BOX_LOW, BOX_HIGH
    x_range, y_range = x_high - x_low, y_high - y_low
    xy: list[tuple[float, float]] = []
    while len(xy) < N_BALLS:
        x = x_low + x_range * rng.random()
        y = y_low + y_range * rng.random()
        if all(math.hypot(x - px, y - py) >= 2 * BALL_RADIUS for px, py in xy):
            xy.append((x, y))
    return np.array(xy)


def place_balls(model: mujoco.MjModel, data: mujoco.MjData, xy: np.ndarray) -> None:
    """Reset ``data`` with the balls at rest at ``xy`` (shape (5, 2)) and the agent parked outside the walls."""
    xy = np.asarray(xy, dtype=np.float64).reshape(N_BALLS, 2)
    mujoco.mj_resetData(model, data)
    qpos = data.qpos
    for i in range(N_BALLS):
        qpos[7 * i : 7 * i + 7] = (xy[i, 0], xy[i, 1], BALL_RADIUS, 1.0, 0.0, 0.0, 0.0)
    # Outside the walls the agent touches nothing until the first push.
    qpos[AGENT_QPOS : AGENT_QPOS + 2] = (0.0, -1.0)
    mujoco.mj_forward(model, data)


def push(model: mujoco.MjModel, data: mujoco.MjData, action: int) -> None:
    """One action: the agent jumps behind ball ``action // 8`` and pushes it along ``DIRECTIONS[action % 8]``
    for ``SUBSTEPS`` physics steps (the GIL is released while MuJoCo steps)."""
    ball, direction = divmod(action, len(DIRECTIONS))
    dx, dy = DIRECTIONS[direction]
    qpos = data.qpos
    qpos[AGENT_QPOS] = qpos[7 * ball] - PUSH_OFFSET * dx
    qpos[AGENT_QPOS + 1] = qpos[7 * ball + 1] - PUSH_OFFSET * dy
    data.qvel[AGENT_QVEL : AGENT_QVEL + 2] = 0.0
    data.ctrl[0] = dx
    data.ctrl[1] = dy
    mujoco.mj_step(model, data, SUBSTEPS)


def place_start(
    model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator, goal: tuple[int, tuple[float, float], int]
) -> np.ndarray:
    """Place the balls at a start drawn from ``rng`` in which ``goal`` (see :func:`task_goal`) does not hold yet,
    drawing again while it does; returns the ball centres ``(x0, y0, ..., x4, y4)``."""
    first, direction, second = goal
    while True:
        place_balls(model, data, sample_start(rng))
        xy = data.qpos[BALL_XY]
        if not relation_holds(xy[2 * first : 2 * first + 2], xy[2 * second : 2 * second + 2], direction):
            return xy


def task_goal(task: ins.Task) -> tuple[int, tuple[float, float], int]:
    """(moved ball, unit direction of the relation, reference ball) of a CLEVR-Robot task."""
    first, relation, second = task.goal
    colours = ins.clevr_colours()
    return colours.index(first), ins.clevr_relations()[relation], colours.index(second)


def relation_holds(first_xy: ArrayLike, second_xy: ArrayLike, direction: ArrayLike) -> np.ndarray:
    """Whether ``first`` lies in the 90-degree sector of ``second`` along ``direction`` and near enough.

    Broadcasts over leading axes (the last holds x, y), so one definition serves one scene and many."""
    d = np.asarray(first_xy) - np.asarray(second_xy)
    u = np.asarray(direction)
    along = d[..., 0] * u[..., 0] + d[..., 1] * u[..., 1]
    across = d[..., 1] * u[..., 0] - d[..., 0] * u[..., 1]
    return (along > np.abs(across)) & (np.hypot(d[..., 0], d[..., 1]) < SUCCESS_DISTANCE)


def target_distance(first_xy: ArrayLike, second_xy: ArrayLike, direction: ArrayLike) -> np.ndarray:
    """Distance of ``first`` to the point the relation asks for: ``second + TARGET_OFFSET * direction``."""
    gap = np.asarray(first_xy) - np.asarray(second_xy) - TARGET_OFFSET * np.asarray(direction)
    return np.hypot(gap[..., 0], gap[..., 1])


class ClevrRobotEnv(gym.Env):
    """Five balls, one instruction per episode; reward 10 x progress toward the goal's target point.

    Action ``a`` pushes ball ``a // 8`` in direction ``DIRECTIONS[a % 8]``. The observation is the ball
    centres ``(x0, y0, ..., x4, y4)``. ``info`` has ``task_id``, ``task_index``, ``goal``, ``instruction``,
    ``split`` and ``is_success``.
    """

    metadata = {"render_modes": []}

    def __init__(self, split: ins.Split = "train", tasks: Sequence[str] | None = None, max_steps: int = 50):
        if split not in ins.SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {ins.SPLITS}")
        self.split = split
        self.tasks = ins.select_tasks(ins.CLEVR_ROBOT, tasks)
        self.max_steps = max_steps
        self._goal_of = {t.id: task_goal(t) for t in self.tasks}

        self.model = mujoco.MjModel.from_xml_string(scene_xml())
        self.data = mujoco.MjData(self.model)

        self.action_space = spaces.Discrete(N_BALLS * len(DIRECTIONS))
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2 * N_BALLS,), dtype=np.float32)

        self._task: ins.Task = self.tasks[0]
        self._instruction: ins.Instruction = ins.instructions(ins.CLEVR_ROBOT, "all", self._task.id)[0]
        self._steps = 0
        self._distance = 0.0

    # --- state ---------------------------------------------------------------------------------------

    def ball_positions(self) -> np.ndarray:
        """Ball centres as a (5, 2) array."""
        return self.data.qpos[BALL_XY].reshape(N_BALLS, 2).copy()

    def set_ball_positions(self, xy: np.ndarray) -> np.ndarray:
        """Place the balls at rest at ``xy`` (shape (5, 2)); returns the observation. For tests and demos."""
        place_balls(self.model, self.data, xy)
        self._distance = self._target_distance()
        return self._obs()

    def is_success(self) -> bool:
        """Whether the current task's relation holds now."""
        return bool(relation_holds(*self._goal_points()))

    def _target_distance(self) -> float:
        return float(target_distance(*self._goal_points()))

    def _goal_points(self) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        first, direction, second = self._goal_of[self._task.id]
        xy = self.data.qpos[BALL_XY]
        return xy[2 * first : 2 * first + 2], xy[2 * second : 2 * second + 2], direction

    def _obs(self) -> np.ndarray:
        return self.data.qpos[BALL_XY].astype(np.float32)

    def _info(self, success: bool) -> dict[str, Any]:
        return ins.episode_info(self._task, self._instruction, success)

    # --- gym API -------------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options`` may fix ``task_id``, ``instruction`` (any split) or ``split``."""
        super().reset(seed=seed)
        task, sentence = ins.pick(ins.CLEVR_ROBOT, self.tasks, self.split, self.np_random, options or {})
        self._task, self._instruction = task, sentence
        self._steps = 0
        place_start(self.model, self.data, self.np_random, self._goal_of[task.id])
        self._distance = self._target_distance()
        return self._obs(), self._info(False)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        push(self.model, self.data, int(action))
        self._steps += 1

        distance = self._target_distance()
        reward = REWARD_SCALE * (self._distance - distance)
        self._distance = distance
        success = self.is_success()
        truncated = not success and self._steps >= self.max_steps
        if success:
            reward += SUCCESS_BONUS
        elif truncated:
            reward += TIMEOUT_PENALTY
        return self._obs(), reward, success, truncated, self._info(success)
