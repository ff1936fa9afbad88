"""Oracle PPO on CLEVR-Robot learns: after a CI-sized budget its success on train instructions clearly beats a
uniform random policy measured on the same evaluation episodes."""

import json
from pathlib import Path

import gymnasium as gym

from inclet.trainer.conditioning import OracleVectors
from inclet.trainer.config import RunConfig
from inclet.trainer.env_factory import make_vec_env
from inclet.trainer.evaluation import RandomPolicy, evaluate_split
from inclet.trainer.training import EVAL_SEED_OFFSET, train

TASKS = ["red_behind_blue"]  # one goal: learnable in tens of thousands of steps (all eight need far more)
EPISODES = 60


def test_oracle_ppo_beats_a_random_policy(tmp_path: Path) -> None:
    config = RunConfig(
        env="clevr_robot",
        method="oracle",
        tasks=TASKS,
        total_steps=61_440,
        n_envs=8,
        eval_every=0,
        eval_episodes=EPISODES,
        checkpoint_every=10**9,
    )
    assert train(tmp_path, config) == "SUCCEEDED"
    trained = json.loads((tmp_path / "final_evaluation.json").read_text())["train"]

    env_id_space = gym.make(config.gym_id).action_space
    random = evaluate_split(
        RandomPolicy(env_id_space),
        lambda split, n: make_vec_env(config, OracleVectors(config.env), split, n, autoreset=False),
        "train",
        TASKS,
        EPISODES,
        seed=EVAL_SEED_OFFSET + config.seed,  # the very episodes the trained policy was scored on
    )
    assert trained["episodes"] == random["episodes"] == EPISODES
    assert trained["success_rate"] >= random["success_rate"] + 0.2, (trained, random)
    assert trained["ci_low"] > random["ci_high"], (trained, random)  # the 95% intervals do not overlap
