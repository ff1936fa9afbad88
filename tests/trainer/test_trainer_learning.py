"""Oracle PPO on CLEVR-Robot learns: after a CI-sized budget its success on train instructions clearly beats a
uniform random policy measured on the same evaluation episodes, and on four goals it beats the same policy given
a constant task vector (so the policy reads the vector)."""

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import gymnasium as gym

from inclet.envs.instructions import instruction_texts
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import make_vec_env
from inclet.trainer.run.evaluation import EVAL_SEED_OFFSET, RandomPolicy, evaluate_split
from inclet.trainer.run.training import train
from inclet.trainer.vectors.providers import OracleVectors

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


# Four goals on four different ball pairs. A policy blind to the goal can still try them one after another until
# the episode ends in success (two goals are easily done in turn within 50 pushes); four in turn cost it dearly.
FOUR_GOALS = ["red_behind_blue", "green_in_front_of_purple", "purple_right_of_cyan", "blue_left_of_green"]


def _train_four_goals(run_dir: Path, method: str) -> str:
    """One of the two runs below, in a process of its own (one physics thread): the two train side by side."""
    common = {
        "env": "clevr_robot",
        "tasks": FOUR_GOALS,
        "total_steps": 122_880,
        "n_envs": 8,
        "env_threads": 1,
        "eval_every": 0,
        "eval_episodes": 200,
        "checkpoint_every": 10**9,
    }
    if method == "oracle":
        return train(run_dir, RunConfig(method="oracle", **common))
    # An encoder method whose every instruction has the same vector (shipped with the run: no encoder involved).
    constant = RunConfig(method="inclet", vector_scaling="none", **common)
    return train(run_dir, constant, vectors={text: [0.25] * 16 for text in instruction_texts("clevr_robot")})


def test_the_policy_reads_the_task_vector(tmp_path: Path) -> None:
    """The oracle-conditioned policy beats the same policy given one constant vector for every instruction, the
    95% intervals apart (measured here: .84 [.78, .88] against .52 [.45, .59])."""
    names = ("oracle", "constant")
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        outcomes = list(pool.map(_train_four_goals, [tmp_path / n for n in names], names))
    assert outcomes == ["SUCCEEDED", "SUCCEEDED"]
    scores = {n: json.loads((tmp_path / n / "final_evaluation.json").read_text())["train"] for n in names}
    assert scores["oracle"]["ci_low"] > scores["constant"]["ci_high"], scores
