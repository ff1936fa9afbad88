"""A run's evaluations: success rate and return on the train and, separately, the test instructions, per task
and overall, at a step; appended to `evaluations.json` and TensorBoard."""

import logging
import math
import random
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from inclet.envs.instructions import Split, hard_classes, hard_phrasings
from inclet.trainer.outputs.intervals import wilson_interval
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import make_vec_env
from inclet.trainer.run.listener import RunListener
from inclet.trainer.runs.folder import RunPaths, read_json, write_json
from inclet.trainer.vectors.providers import VectorProvider, split_texts
from inclet.trainer.vectors.wrappers import VecInstructionConditioned

log = logging.getLogger("inclet.trainer")

EVAL_SEED_OFFSET = 1_000_000  # a run's evaluation episodes are seeded apart from its training episodes


@contextmanager
def own_generators(seed: int) -> Iterator[None]:
    """Python's, NumPy's and torch's global generators, seeded with `seed` inside and as they were after.

    An evaluation's sampled actions then depend on its step alone, and training's draws do not depend on whether
    an evaluation ran: one kept from before a resume, or played again after it, leaves the run's numbers alone.
    """
    python, numpy = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
        try:
            yield
        finally:
            random.setstate(python)
            np.random.set_state(numpy)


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
    told: list[str | None] | None = None,
) -> dict[str, Any]:
    """`episodes` episodes on instructions of `split`, side by side in one VecEnv of that many envs
    (`make_envs(split, episodes)`); tasks taken in turn so each gets an equal share; episode `e` is seeded
    `seed + e`. Each env's first episode counts (a VecEnv that runs its envs once stops stepping them). With no
    `task_ids` (an env with open instructions) the env draws every episode's task itself, and none is reported.
    `told` (beside `task_ids`, in the same turn): the instruction episode `e`'s policy is told, `told[e % len]`, in
    place of the phrasing its env drew for the task (None: that phrasing); the result then lists each episode's
    success (`successes`)."""
    env = make_envs(split, episodes)
    if told is not None:
        if not isinstance(env, VecInstructionConditioned) or len(told) != len(task_ids):
            raise ValueError("told: one instruction per task id, for an instruction-conditioned VecEnv")
        env.told = [told[e % len(told)] for e in range(episodes)]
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
    if told is not None:
        result["successes"] = success.astype(int).tolist()
    return result


class Evaluator:
    """Runs train- and test-instruction evaluations, appends them to `evaluations.json` and TensorBoard."""

    def __init__(self, config: RunConfig, provider: VectorProvider, paths: RunPaths, listener: RunListener) -> None:
        self.config = config
        self.provider = provider
        self.paths = paths
        self.listener = listener
        declaration = config.declaration
        # The splits evaluated: train, and test where the env declares test phrasings (an open env has train only).
        self.splits: tuple[Split, ...] = ("train", "test") if declaration.has_test_split else ("train",)
        # Per split, the run's tasks that have instructions in it (a held-out task has test ones only); none for
        # an open env, whose episodes come as the env draws them.
        self.task_ids = {
            split: [t.id for t in declaration.select_tasks(config.tasks) if declaration.instructions(split, t.id)]
            for split in self.splits
        }
        self.records: list[dict[str, Any]] = read_json(paths.evaluations, [])

    def truncate(self, steps: int) -> None:
        """Forget evaluations newer than a checkpoint being resumed."""
        self.records = [r for r in self.records if r["steps"] <= steps]
        write_json(self.paths.evaluations, self.records)

    def done_at(self, steps: int) -> bool:
        return any(r["steps"] == steps for r in self.records)

    def record_at(self, model: PPO, steps: int) -> dict[str, Any]:
        """The evaluation at `steps`: the one recorded, else one run now."""
        if not self.done_at(steps):
            return self(model, steps)
        return next(r for r in self.records if r["steps"] == steps)

    def __call__(self, model: PPO, steps: int) -> dict[str, Any]:
        """Evaluate `model` on its splits now, record it as the evaluation at `steps` and tell the listener."""
        self.listener.stage("evaluating")
        start = time.perf_counter()
        record: dict[str, Any] = {"steps": steps, "time": time.time()}
        with self.provider.waiting_in("evaluations"), own_generators(EVAL_SEED_OFFSET + self.config.seed + steps):
            for split in self.splits:
                record[split] = self._evaluate(model, split)
        self._log_tensorboard(model, record)
        record["seconds"] = time.perf_counter() - start
        self.records.append(record)
        write_json(self.paths.evaluations, self.records)
        scores = ", ".join(
            f"{split} success {r['success_rate']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"
            for split, r in ((s, record[s]) for s in self.splits)
        )
        log.info("eval at %d steps: %s (%.1fs)", steps, scores, record["seconds"])
        self.listener.evaluation(record)
        self.listener.stage("training")
        return record

    def hard_phrasings(self, model: PPO) -> dict[str, Any]:
        """The policy told each phrasing of the config's part of the env's hard split (`eval_hard_part`), class by
        class: every phrasing of a class in turn, `eval_episodes` rounded up to a whole number of turns, on the
        train evaluation's seeds, each episode scored on its phrasing's task. Beside each class, `own`: the same
        episodes (tasks, seeds) told a phrasing of the env's own catalogue, as its env drew it, for a paired
        comparison; `all`: every class pooled."""
        env = self.config.env_name
        ids = {t.id for t in self.config.declaration.select_tasks(self.config.tasks)}
        out: dict[str, Any] = {"part": self.config.eval_hard_part, "classes": {}, "own": {}}
        seed = EVAL_SEED_OFFSET + self.config.seed
        with self.provider.waiting_in("evaluations"):
            for kind in hard_classes(env):
                phrasings = [p for p in hard_phrasings(env, self.config.eval_hard_part, kind) if p.task_id in ids]
                self.provider.prefetch([p.text for p in phrasings])
                self.provider.prefetch(split_texts(self.config, "all"))
                episodes = math.ceil(self.config.eval_episodes / len(phrasings)) * len(phrasings)
                for key, told in (("classes", [p.text for p in phrasings]), ("own", [None] * len(phrasings))):
                    with own_generators(seed):  # the same action draws for both: a paired comparison
                        result = evaluate_split(
                            model,
                            lambda s, n: make_vec_env(self.config, self.provider, s, n, autoreset=False),
                            "all",  # a task held out of the train split (BabyAI's pairs) has test phrasings only
                            [p.task_id for p in phrasings],
                            episodes,
                            seed=seed,
                            deterministic=self.config.eval_deterministic,
                            told=told,
                        )
                    out[key][kind] = {**result, "phrasings": told}
        for key, name in (("classes", "all"), ("own", "own_all")):
            successes = [s for r in out[key].values() for s in r["successes"]]
            out[name] = summarise([bool(s) for s in successes], [])
        told = ", ".join(f"{kind} {r['success_rate']:.2f}" for kind, r in out["classes"].items())
        log.info("hard phrasings (%s part): %s; own phrasings, same episodes: %.2f", out["part"], told,
                 out["own_all"]["success_rate"])  # fmt: skip
        return out

    def _evaluate(self, model: PPO, split: Split) -> dict[str, Any]:
        self.provider.prefetch(split_texts(self.config, split))
        return evaluate_split(
            model,
            lambda s, n: make_vec_env(self.config, self.provider, s, n, autoreset=False),
            split,
            self.task_ids[split],
            self.config.eval_episodes,
            seed=EVAL_SEED_OFFSET + self.config.seed,
            deterministic=self.config.eval_deterministic,
        )

    def _log_tensorboard(self, model: PPO, record: dict[str, Any]) -> None:
        for split in self.splits:
            model.logger.record(f"eval/{split}_success_rate", record[split]["success_rate"])
            model.logger.record(f"eval/{split}_mean_return", record[split]["mean_return"])
            for task_id, result in record[split]["per_task"].items():
                model.logger.record(f"eval_{split}_task/{task_id}", result["success_rate"])
        model.logger.dump(record["steps"])
