"""The in-process VecEnvs give exactly the single envs' trajectories and follow SB3's VecEnv conventions."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import inclet.envs
from inclet.envs.clevr_robot import ClevrRobotEnv
from inclet.envs.clevr_robot_vec import ClevrRobotVecEnv
from inclet.envs.vector import ThreadedVecEnv, make_vec

INFO_KEYS = ("task_id", "task_index", "instruction", "split", "is_success", "TimeLimit.truncated")


def assert_same_steps(reference: VecEnv, candidate: VecEnv, actions: np.ndarray) -> int:
    """Step both with the same actions; every observation, reward, done and episode info alike. Episodes ended."""
    assert np.array_equal(reference.reset(), candidate.reset())
    assert [i["instruction"] for i in reference.reset_infos] == [i["instruction"] for i in candidate.reset_infos]
    episodes = 0
    for t, action in enumerate(actions):
        ref_obs, ref_rew, ref_done, ref_infos = reference.step(action)
        obs, rew, done, infos = candidate.step(action)
        assert np.array_equal(ref_obs, obs), f"step {t}: observations differ"
        np.testing.assert_allclose(rew, ref_rew, rtol=1e-6, atol=1e-6, err_msg=f"step {t}")
        assert np.array_equal(ref_done, done), f"step {t}"
        for i in np.flatnonzero(done):
            episodes += 1
            assert {k: infos[i][k] for k in INFO_KEYS} == {k: ref_infos[i][k] for k in INFO_KEYS}, f"step {t}"
            assert np.array_equal(infos[i]["terminal_observation"], ref_infos[i]["terminal_observation"])
            assert candidate.reset_infos[i]["instruction"] == reference.reset_infos[i]["instruction"]
    return episodes


@pytest.mark.parametrize(("seed", "threads"), [(0, 1), (7, 2), (123, 3)])
def test_clevr_robot_vec_env_replays_the_single_env(seed: int, threads: int) -> None:
    n = 6
    reference = DummyVecEnv([lambda: ClevrRobotEnv(max_steps=20)] * n)
    candidate = ClevrRobotVecEnv(n, max_steps=20, threads=threads)
    for env in (reference, candidate):
        env.seed(seed)
        env.set_options([{}, {"task_id": "red_behind_blue"}, {"split": "test"}, {}, {}, {}])
    actions = np.random.default_rng(seed).integers(40, size=(300, n))
    episodes = assert_same_steps(reference, candidate, actions)
    assert episodes >= 3 * n  # resets, by success and by time limit, are part of what was compared
    candidate.close()


def test_threaded_franka_kitchen_replays_the_single_env() -> None:
    n = 2
    make = lambda: gym.make(inclet.envs.FRANKA_KITCHEN_ID, max_steps=15)  # noqa: E731
    reference = DummyVecEnv([make] * n)
    candidate = make_vec(inclet.envs.FRANKA_KITCHEN_ID, n, threads=2, max_steps=15)
    assert isinstance(candidate, ThreadedVecEnv)
    for env in (reference, candidate):
        env.seed(3)
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, size=(40, n, 9)).astype(np.float32)
    assert assert_same_steps(reference, candidate, actions) >= 2 * n
    candidate.close()


def test_make_vec_picks_the_native_batched_env() -> None:
    env = make_vec(inclet.envs.CLEVR_ROBOT_ID, 3, threads=2, split="test")
    assert isinstance(env, ClevrRobotVecEnv) and env.threads == 2 and env.split == "test"
    env.close()


def test_vec_env_conventions() -> None:
    env = ClevrRobotVecEnv(4, max_steps=3, threads=2)
    env.seed(1)
    obs = env.reset()
    assert obs.shape == (4, 10) and obs.dtype == np.float32
    assert all(env.observation_space.contains(o) for o in obs)
    obs, rewards, dones, infos = env.step(np.zeros(4, dtype=np.int64))
    assert rewards.shape == (4,) and rewards.dtype == np.float32 and dones.dtype == bool
    assert len(infos) == 4
    for _ in range(2):
        obs, rewards, dones, infos = env.step(np.full(4, 9))
    # Every episode hit its 3-step limit: reported as a truncation, and the next episode has begun.
    assert dones.all()
    for i, info in enumerate(infos):
        if not info["is_success"]:
            assert info["TimeLimit.truncated"] and rewards[i] < 0
        terminal = info["terminal_observation"]
        assert terminal.shape == (10,) and not np.array_equal(terminal, obs[i])
    assert len(env.reset_infos) == 4 and all("instruction" in i for i in env.reset_infos)
    env.close()


def test_seeds_and_options_apply_to_the_next_reset_only() -> None:
    env = ClevrRobotVecEnv(3)
    env.seed(5)
    first = env.reset()
    env.seed(5)
    assert np.array_equal(env.reset(), first)
    assert not np.array_equal(env.reset(), first)  # seeds are used once
    env.set_options({"task_id": env.tasks[3].id})
    env.reset()
    assert {i["task_id"] for i in env.reset_infos} == {env.tasks[3].id}


def test_run_once_mode_freezes_finished_envs() -> None:
    """autoreset=False (evaluation): an env whose episode ended is no longer stepped and reports nothing more."""
    env = ClevrRobotVecEnv(3, max_steps=4, autoreset=False)
    env.seed(0)
    env.reset()
    for _ in range(4):
        obs, rewards, dones, infos = env.step(np.array([3, 3, 3]))
    assert dones.all() and not env.active.any()
    assert all("terminal_observation" not in i for i in infos)
    frozen = [d.qpos.copy() for d in env.datas]
    obs2, rewards2, dones2, infos2 = env.step(np.array([5, 5, 5]))
    assert np.array_equal(obs2, obs) and not rewards2.any() and not dones2.any() and infos2 == [{}, {}, {}]
    assert all(np.array_equal(d.qpos, q) for d, q in zip(env.datas, frozen, strict=True))
    env.reset()
    assert env.active.all()


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="split"):
        ClevrRobotVecEnv(2, split="validation")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least 1"):
        ClevrRobotVecEnv(0)
    with pytest.raises(KeyError):
        ClevrRobotVecEnv(2, tasks=["no_such_task"])
