"""What a run does between PPO's steps: progress, periodic evaluation and checkpoints, stopping on request.

Evaluations and checkpoints happen at rollout boundaries, where the policy has been trained on every step so far.
"""

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from inclet.trainer.run.checkpoints import save_checkpoint, training_state
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.evaluation import Evaluator
from inclet.trainer.run.listener import RunListener
from inclet.trainer.runs.folder import RunPaths

log = logging.getLogger("inclet.trainer")


class RunCallback(BaseCallback):
    """Progress, periodic evaluation and checkpoints at rollout boundaries (the policy is consistent there), stop.

    `trained_steps` is the step count the policy has been trained on (the model's, at the start), and
    `boundary_state` training's state then (`checkpoints.training_state`); `stopped` tells whether `should_stop`
    ended training early.
    """

    def __init__(
        self,
        config: RunConfig,
        paths: RunPaths,
        evaluator: Evaluator,
        listener: RunListener,
        should_stop: Callable[[], bool],
        trained_steps: int,
    ) -> None:
        super().__init__()
        self.config = config
        self.paths = paths
        self.evaluator = evaluator
        self.listener = listener
        self.should_stop = should_stop
        self.trained_steps = trained_steps
        self.boundary_state: bytes | None = None
        self.stopped = False
        self._last_report = 0.0
        self._last_traffic: dict[str, Any] | None = None

    def _on_training_start(self) -> None:
        self._start_steps = self.num_timesteps
        self._start_time = time.monotonic()

    def steps_per_s(self) -> float:
        elapsed = time.monotonic() - self._start_time
        return (self.num_timesteps - self._start_steps) / elapsed if elapsed > 0 else 0.0

    def evaluation_due(self, steps: int) -> bool:
        """Step 0 and the first rollout boundary at or past each multiple of `eval_every`. Decided by the step alone,
        so a run resumed from a checkpoint whose evaluation a kill cut short makes that evaluation up."""
        every = self.config.eval_every
        return bool(every) and (steps == 0 or steps // every > (steps - self.config.ppo.rollout_size) // every)

    def _on_rollout_start(self) -> None:
        # Every step so far has been trained on: a checkpoint or evaluation here reflects a whole update.
        previous, self.trained_steps = self.trained_steps, self.num_timesteps
        self.boundary_state = training_state(self.model)  # a stop before the next boundary checkpoints this
        every = self.config.checkpoint_every
        if self.trained_steps // every > previous // every:
            save_checkpoint(self.model, self.paths, self.trained_steps, self.boundary_state)
        if self.evaluation_due(self.trained_steps) and not self.evaluator.done_at(self.trained_steps):
            self.evaluator(self.model, self.trained_steps)
        if self.trained_steps:
            self._log_rollout()
        traffic = self.evaluator.provider.traffic
        if traffic is not None and traffic != self._last_traffic:  # an instruction met live was fetched
            self._last_traffic = traffic
            self.listener.traffic(traffic)

    def _log_rollout(self) -> None:
        success = self.model.ep_success_buffer
        returns = [e["r"] for e in self.model.ep_info_buffer]
        log.info(
            "steps %d/%d, %.0f steps/s, recent episodes: success %.2f, return %.1f",
            self.trained_steps,
            self.config.total_steps,
            self.steps_per_s(),
            float(np.mean(success)) if success else float("nan"),
            float(np.mean(returns)) if returns else float("nan"),
        )

    def _on_step(self) -> bool:
        now = time.monotonic()
        if now - self._last_report >= 1.0:
            self._last_report = now
            self.listener.progress(self.num_timesteps, self.config.total_steps, self.steps_per_s())
            if self.should_stop():
                self.stopped = True
                log.info(
                    "stop requested at %d steps; keeping the policy trained on %d",
                    self.num_timesteps,
                    self.trained_steps,
                )
        return not self.stopped
