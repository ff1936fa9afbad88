"""Success rate and return on the train and, separately, the test instructions, per task and overall."""

import math
from collections import defaultdict
from collections.abc import Callable
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from inclet.envs import instructions as ins


class Predictor(Protocol):
    """What evaluation needs of a policy (an SB3 model has it)."""

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[Any, Any]: ...


class RandomPolicy:
    """Uniform random actions: the baseline a trained policy must beat."""

    def __init__(self, action_space: gym.Space, seed: int = 0) -> None:
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[Any, None]:
        return self.action_space.sample(), None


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
    make_env: Callable[[str], gym.Env],
    split: ins.Split,
    task_ids: list[str],
    episodes: int,
    *,
    seed: int,
    deterministic: bool = True,
) -> dict[str, Any]:
    """`episodes` episodes on instructions of `split`, tasks taken in turn so each gets an equal share."""
    env = make_env(split)
    per_task: dict[str, tuple[list[bool], list[float]]] = defaultdict(lambda: ([], []))
    all_success: list[bool] = []
    all_returns: list[float] = []
    try:
        for episode in range(episodes):
            task_id = task_ids[episode % len(task_ids)]
            obs, info = env.reset(seed=seed + episode, options={"task_id": task_id})
            total, done = 0.0, False
            while not done:
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, reward, terminated, truncated, info = env.step(action)
                total += float(reward)
                done = terminated or truncated
            success = bool(info["is_success"])
            per_task[task_id][0].append(success)
            per_task[task_id][1].append(total)
            all_success.append(success)
            all_returns.append(total)
    finally:
        env.close()
    result = summarise(all_success, all_returns)
    result["per_task"] = {t: summarise(*per_task[t]) for t in task_ids if t in per_task}
    return result
