"""FrankaKitchen wrapper: flat observation, shaped reward, per-task success, limits and seeding."""

import pickle

import numpy as np
import pytest
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

from inclet.envs import instructions as ins
from inclet.envs.franka_kitchen import FrankaKitchenEnv, robot_joint_obs

TASKS = ins.tasks("franka_kitchen")


@pytest.fixture(scope="module")
def env():
    env = FrankaKitchenEnv(split="all")
    yield env
    env.close()


def test_spaces_and_observation_layout(env):
    assert env.observation_space.shape == (30,) and env.action_space.shape == (9,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"task_id", "instruction", "is_success", "task_index", "goal", "split"}
    qpos = env.kitchen.data.qpos
    # Robot joints carry the env's observation noise (amplitude 0.01 x 0.1); object joints far less.
    assert np.allclose(obs[:9], qpos[:9], atol=2e-3)
    assert np.allclose(obs[9:], qpos[9:30], atol=1e-4)


def test_the_robot_reads_its_nine_joints_by_name(env):
    env.reset(seed=3)
    env.step(env.action_space.sample())
    model, data = env.kitchen.model, env.kitchen.data
    names = env.kitchen.robot_env.model_names.joint_names
    qpos, qvel = robot_joint_obs(model, data, names)
    robot = [n for n in names if n.startswith("robot")]
    assert len(robot) == 9 and np.any(qvel != 0.0)
    assert np.array_equal(qpos, [data.joint(n).qpos[0] for n in robot])
    assert np.array_equal(qvel, [data.joint(n).qvel[0] for n in robot])
    qpos += 1.0  # the robot adds its noise in place: the reads are copies
    assert not np.array_equal(qpos, [data.joint(n).qpos[0] for n in robot])


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.id)
def test_success_only_at_the_goal_posture(env, task):
    element = task.goal[0]
    obs, info = env.reset(seed=1, options={"task_id": task.id})
    assert not info["is_success"]
    for _ in range(3):
        *_, terminated, _, info = env.step(np.zeros(9, dtype=np.float32))
        assert not info["is_success"] and not terminated
    start = env.kitchen.data.qpos[OBS_ELEMENT_INDICES[element]].copy()
    goal = OBS_ELEMENT_GOALS[element]
    # Just outside the success radius on the way to the goal: still not solved.
    gap = goal - start
    env.set_object_qpos(task.id, goal - 0.35 * gap / np.linalg.norm(gap))
    *_, terminated, _, info = env.step(np.zeros(9, dtype=np.float32))
    assert not info["is_success"] and not terminated
    env.set_object_qpos(task.id, goal)
    previous, previous_reach = env.distance(), env.reach()
    _, reward, terminated, truncated, info = env.step(np.zeros(9, dtype=np.float32))
    assert info["is_success"] and terminated and not truncated
    assert info["task_id"] == task.id
    assert reward == pytest.approx(previous - info["distance"] + previous_reach - info["reach"] + 1.0)


def test_other_objects_do_not_count(env):
    env.reset(seed=2, options={"task_id": "kettle"})
    env.set_object_qpos("slide_cabinet", OBS_ELEMENT_GOALS["slide cabinet"])
    *_, terminated, _, info = env.step(np.zeros(9, dtype=np.float32))
    assert not info["is_success"] and not terminated


def test_reward_is_progress_of_the_object_and_of_the_gripper_toward_its_handle(env):
    env.reset(seed=3, options={"task_id": "slide_cabinet"})
    rng = np.random.default_rng(0)
    previous, previous_reach = env.distance(), env.reach()
    moved = 0.0
    for _ in range(5):
        _, reward, *_, info = env.step(rng.uniform(-1, 1, 9).astype(np.float32))
        assert reward == pytest.approx(previous - info["distance"] + previous_reach - info["reach"])
        moved += abs(previous_reach - info["reach"])
        previous, previous_reach = info["distance"], info["reach"]
    assert moved > 0.01  # random joint velocities move the gripper, so the reach term is not idle


def test_reach_is_the_gripper_distance_to_the_task_handle(env):
    env.reset(seed=0, options={"task_id": "bottom_burner"})
    data = env.unwrapped.kitchen.data
    expected = np.linalg.norm(data.site("end_effector").xpos - data.site("knob2_site").xpos)
    assert env.reach() == pytest.approx(expected) and 0.1 < env.reach() < 2.0


def test_episode_limit():
    env = FrankaKitchenEnv(max_steps=4)
    env.reset(seed=0)
    flags = [env.step(np.zeros(9, dtype=np.float32))[3] for _ in range(4)]
    assert flags == [False, False, False, True]
    env.close()


def test_seeding_and_task_switching_reuse_one_model(env):
    model = env.kitchen.model
    first, info_a = env.reset(seed=5)
    seen = {env.reset(seed=s)[1]["task_id"] for s in range(30)}
    second, info_b = env.reset(seed=5)
    assert np.array_equal(first, second) and info_a["instruction"] == info_b["instruction"]
    assert seen == {t.id for t in TASKS}
    assert env.kitchen.model is model


def test_split_and_instruction_options():
    env = FrankaKitchenEnv(split="test", tasks=["light_switch"])
    for seed in range(10):
        _, info = env.reset(seed=seed)
        assert info["task_id"] == "light_switch" and info["split"] == "test"
    _, info = env.reset(options={"instruction": "Please turn on the lights"})
    assert info["split"] == "train"
    with pytest.raises(ValueError):
        env.reset(options={"task_id": "kettle"})
    env.close()


def test_a_pickled_kitchen_goes_on_with_its_episode_as_the_original_would() -> None:
    # A checkpoint saves the envs mid-episode: the copy must step exactly as the original, noise included, and
    # leave the inner env's model and data (57 MB each) out of the pickle.
    original = FrankaKitchenEnv(split="all")
    original.reset(seed=5, options={"task_id": TASKS[1].id})
    rng = np.random.default_rng(0)
    for _ in range(7):
        original.step(rng.uniform(-1, 1, 9).astype(np.float32))
    saved = pickle.dumps(original)
    copy = pickle.loads(saved)
    assert len(saved) < 1_000_000 and copy.kitchen is not original.kitchen
    for _ in range(10):
        action = rng.uniform(-1, 1, 9).astype(np.float32)
        ours, theirs = original.step(action), copy.step(action)
        assert np.array_equal(ours[0], theirs[0]) and ours[1:4] == theirs[1:4]
    ours, theirs = original.reset(), copy.reset()  # the episode after: drawn from the same generators
    assert np.array_equal(ours[0], theirs[0]) and ours[1] == theirs[1]
    original.close()
    copy.close()
