"""Registered ids, a light package import, and the Gymnasium and SB3 environment checkers."""

import subprocess
import sys
import warnings

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import inclet.envs

IDS = [inclet.envs.CLEVR_ROBOT_ID, inclet.envs.FRANKA_KITCHEN_ID]


def test_ids_are_the_public_names():
    assert IDS == ["inclet/ClevrRobot-v0", "inclet/FrankaKitchen-v0"]
    assert all(i in gym.registry for i in IDS)


def test_import_is_light():
    code = (
        "import sys, inclet.envs, inclet.envs.instructions; "
        "print(sorted(m for m in ('mujoco', 'gymnasium_robotics') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("env_id", IDS)
def test_checkers_pass(env_id):
    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 warns on spaces it handles poorly (e.g. float64 actions)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_trains_directly(env_id):
    env = gym.make(env_id)
    PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, device="cpu").learn(64)
    env.close()
