"""Success rate and return on the train and, separately, the test instructions, per task and overall."""

import math
from collections import defaultdict
from collections.abc import Callable
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from inclet.envs.instructions import Split

EVAL_SEED_OFFSET = 1_000_000  # a run's evaluation episodes are seeded apart from its training episodes


class Predictor(Protocol):
    """What evaluation needs of a policy (an SB3 model has it)."""

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[Any, Any]: ...


class RandomPolicy:
    """Uniform random actions (one per row of a batch of observations): the baseline a trained policy must beat."""

    def __init__(self, action_space: gym.Space, seed: int = 0) -> None:
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[Any, None]:
        return np.array([self.action_space.sample() for _ in range(len(observation))]), None


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (sane at 0 and n, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarise(successes: list[bool], returns: list[float]) -> dict[str, Any]:
    low, high = wilson_interval(sum(successes), len(successes))
    return {
        "episodes": len(successes),
        "success_rate": float(np.mean(successes)) if successes else 0.0,
        "ci_low": low,
        "ci_high": high,
        "mean_return": float(np.mean(returns)) if returns else 0.0,
    }


def evaluate_split(
    model: Predictor,
    make_envs: Callable[[str, int], VecEnv],
    split: Split,
    task_ids: list[str],
    episodes: int,
    *,
    seed: int,
    deterministic: bool = True,
) -> dict[str, Any]:
    """`episodes` episodes on instructions of `split`, side by side in one VecEnv of that many envs
    (`make_envs(split, episodes)`); tasks taken in turn so each gets an equal share; episode `e` is seeded
    `seed + e`. Each env's first episode counts (a VecEnv that runs its envs once stops stepping them). With no
    `task_ids` (an env with open instructions) the env draws every episode's task itself, and none is reported."""
    env = make_envs(split, episodes)
    env.seed(seed)
    env.set_options([{"task_id": task_ids[e % len(task_ids)]} if task_ids else {} for e in range(episodes)])
    returns = np.zeros(episodes)
    success = np.zeros(episodes, dtype=bool)
    finished = np.zeros(episodes, dtype=bool)
    try:
        obs = env.reset()
        while not finished.all():
            actions, _ = model.predict(obs, deterministic=deterministic)
            obs, rewards, dones, infos = env.step(actions)
            returns += np.where(finished, 0.0, rewards)
            for i in np.flatnonzero(dones & ~finished):
                success[i] = bool(infos[i]["is_success"])
                finished[i] = True
    finally:
        env.close()
    result = summarise(success.tolist(), returns.tolist())
    per_task: dict[str, tuple[list[bool], list[float]]] = defaultdict(lambda: ([], []))
    for e in range(episodes if task_ids else 0):
        task = per_task[task_ids[e % len(task_ids)]]
        task[0].append(bool(success[e]))
        task[1].append(float(returns[e]))
    result["per_task"] = {t: summarise(*per_task[t]) for t in task_ids if t in per_task}
    return result
