"""FrankaKitchen (gymnasium-robotics ``FrankaKitchen-v1``): one subtask and one instruction per episode."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium_robotics.envs.franka_kitchen import franka_env
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (
    BONUS_THRESH,
    OBS_ELEMENT_GOALS,
    OBS_ELEMENT_INDICES,
    KitchenEnv,
)

from inclet.envs import instructions as ins

N_ROBOT_JOINTS = 9
# The inner observation is robot qpos (9), robot qvel (9), object qpos (21), object qvel (20).
_ROBOT_QPOS = slice(0, N_ROBOT_JOINTS)
_OBJECT_QPOS = slice(2 * N_ROBOT_JOINTS, 2 * N_ROBOT_JOINTS + 21)
SUCCESS_BONUS = 1.0
_PHYSICS = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step reads: a restored scene steps on exactly
_REBUILT = frozenset({"robot_env", "model", "data", "mujoco_renderer"})  # made again by the inner env's constructor
# Where the gripper must go to act on each task's object (sites of the gymnasium-robotics model; the bottom
# burner is knob 2). Without this term a random arm almost never touches the burner, switch or cabinet, so the
# object-only reward is zero nearly everywhere and PPO has nothing to climb (bench/ppo_study.md).
TASK_SITE = {
    "bottom burner": "knob2_site",
    "kettle": "kettle_site",
    "light switch": "light_site",
    "slide cabinet": "slide_site",
}


def robot_joint_obs(
    model: mujoco.MjModel, data: mujoco.MjData, joint_names: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """The robot's joint positions and velocities, as gymnasium-robotics' ``robot_get_obs`` reads them, by address.

    Its reader asserts ``model.jnt_type[j] in (mjJNT_HINGE, mjJNT_SLIDE)``, which fails on MuJoCo 4 (its enums
    compare unequal to numpy's integers). The robot's joints are all hinges and slides, one value each.
    """
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names if n.startswith("robot")]
    if any(int(model.jnt_type[j]) not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE) for j in ids):
        raise ValueError("the robot's joints must be hinges or slides")
    return data.qpos[model.jnt_qposadr[ids]], data.qvel[model.jnt_dofadr[ids]]


# The robot reads its observation through this module-level name (`FrankaRobot._get_obs`).
franka_env.robot_get_obs = robot_joint_obs


class FrankaKitchenEnv(gym.Env):
    """One of the four subtasks per episode; observation R^30 = robot qpos + object qpos, action R^9.

    Reward is the decrease of the distance of the task's object to its goal posture plus, with weight
    ``reach_weight``, the decrease of the gripper's distance to the object's handle (a potential-based term: it
    guides exploration and leaves the optimal policy as it is), +1 on success (object distance < gymnasium-
    robotics' threshold, 0.3), which ends the episode. ``info`` has ``task_id``, ``task_index``, ``goal``,
    ``instruction``, ``split``, ``is_success``, ``distance`` and ``reach``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        split: ins.Split = "train",
        tasks: Sequence[str] | None = None,
        max_steps: int = 280,
        reach_weight: float = 1.0,
        **kitchen_kwargs: Any,
    ):
        if split not in ins.SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {ins.SPLITS}")
        self.split = split
        self.tasks = ins.select_tasks(ins.FRANKA_KITCHEN, tasks)
        self.max_steps = max_steps
        self.reach_weight = reach_weight
        # One inner env tracks every subtask, so switching task per episode needs no model rebuild; its own
        # termination and task bookkeeping are switched off and success is judged here for one task.
        self.kitchen = KitchenEnv(
            tasks_to_complete=[t.goal[0] for t in ins.tasks(ins.FRANKA_KITCHEN)],
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
            **kitchen_kwargs,
        )
        # float32 as SB3 prefers (the inner space is float64); the bounds are the inner env's.
        low, high = self.kitchen.action_space.low, self.kitchen.action_space.high
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(30,), dtype=np.float32)

        self._task: ins.Task = self.tasks[0]
        self._instruction: ins.Instruction = ins.instructions(ins.FRANKA_KITCHEN, "all", self._task.id)[0]
        self._steps = 0
        self._distance = 0.0
        self._reach = 0.0

    # --- state ---------------------------------------------------------------------------------------

    def distance(self) -> float:
        """Distance of the current task's object to its goal posture (noise-free joint positions)."""
        element = self._task.goal[0]
        qpos = self.kitchen.data.qpos[OBS_ELEMENT_INDICES[element]]
        return float(np.linalg.norm(qpos - OBS_ELEMENT_GOALS[element]))

    def reach(self) -> float:
        """Distance of the gripper (end-effector site) to the current task's handle site."""
        data = self.kitchen.data
        return float(np.linalg.norm(data.site("end_effector").xpos - data.site(TASK_SITE[self._task.goal[0]]).xpos))

    def set_object_qpos(self, task_id: str, qpos: Sequence[float]) -> None:
        """Put the object of ``task_id`` at joint positions ``qpos``, at rest. For tests and demos."""
        indices = OBS_ELEMENT_INDICES[ins.task(ins.FRANKA_KITCHEN, task_id).goal[0]]
        data = self.kitchen.data
        data.qpos[indices] = qpos
        data.qvel[:] = 0.0
        mujoco.mj_forward(self.kitchen.model, data)
        self._distance = self.distance()
        self._reach = self.reach()

    def _info(self, distance: float) -> dict[str, Any]:
        success = distance < BONUS_THRESH
        return {**ins.episode_info(self._task, self._instruction, success), "distance": distance, "reach": self._reach}

    @staticmethod
    def _flatten(obs: dict[str, Any]) -> np.ndarray:
        inner = obs["observation"]
        return np.concatenate((inner[_ROBOT_QPOS], inner[_OBJECT_QPOS])).astype(np.float32)

    # --- pickling -----------------------------------------------------------------------------------

    # Pickled (a checkpoint's envs mid-episode), the env keeps the inner env's physics state and bookkeeping, not
    # its model and data (57 MB each, with the meshes); unpickled, it builds the inner env again from its
    # arguments and puts that state back, so that the episode goes on as it would have.
    def __getstate__(self) -> dict[str, Any]:
        kitchen, robot = self.kitchen, self.kitchen.robot_env
        physics = np.empty(mujoco.mj_stateSize(robot.model, _PHYSICS))
        mujoco.mj_getState(robot.model, robot.data, physics, _PHYSICS)
        return {
            **{key: value for key, value in vars(self).items() if key != "kitchen"},
            "_kitchen": {key: value for key, value in vars(kitchen).items() if key not in _REBUILT},
            "_robot": {key: value for key, value in vars(robot).items() if key not in _REBUILT},
            "_physics": physics,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        kitchen_state, robot_state, physics = state.pop("_kitchen"), state.pop("_robot"), state.pop("_physics")
        self.__dict__.update(state)
        self.kitchen = KitchenEnv(*kitchen_state["_ezpickle_args"], **kitchen_state["_ezpickle_kwargs"])
        self.kitchen.__dict__.update(kitchen_state)
        robot = self.kitchen.robot_env
        robot.__dict__.update(robot_state)
        mujoco.mj_setState(robot.model, robot.data, physics, _PHYSICS)
        mujoco.mj_forward(robot.model, robot.data)  # the derived quantities (site positions) for the state
        mujoco.mj_setState(robot.model, robot.data, physics, _PHYSICS)  # and the warm start as it was

    # --- gym API -------------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options`` may fix ``task_id``, ``instruction`` (any split) or ``split``."""
        super().reset(seed=seed)
        self._task, self._instruction = ins.pick(
            ins.FRANKA_KITCHEN, self.tasks, self.split, self.np_random, options or {}
        )
        obs, _ = self.kitchen.reset(seed=seed)
        self._steps = 0
        self._distance = self.distance()
        self._reach = self.reach()
        return self._flatten(obs), self._info(self._distance)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, _, _, _, _ = self.kitchen.step(action)
        self._steps += 1
        distance, reach = self.distance(), self.reach()
        reward = (self._distance - distance) + self.reach_weight * (self._reach - reach)
        self._distance, self._reach = distance, reach
        success = distance < BONUS_THRESH
        if success:
            reward += SUCCESS_BONUS
        truncated = not success and self._steps >= self.max_steps
        return self._flatten(obs), float(reward), success, truncated, self._info(distance)

    def close(self) -> None:
        self.kitchen.close()
