"""A run's evaluations: both instruction splits at a step, appended to `evaluations.json` and TensorBoard."""

import logging
import time
from typing import Any

from stable_baselines3 import PPO

from inclet.envs.instructions import Split
from inclet.trainer.conditioning import VectorProvider, split_texts
from inclet.trainer.config import RunConfig
from inclet.trainer.env_factory import make_vec_env
from inclet.trainer.evaluation import EVAL_SEED_OFFSET, evaluate_split
from inclet.trainer.listener import RunListener
from inclet.trainer.run_folder import RunPaths, read_json, write_json

log = logging.getLogger("inclet.trainer")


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
        with self.provider.waiting_in("evaluations"):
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
