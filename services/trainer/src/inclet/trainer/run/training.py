"""One training run, start to finish: vectors -> envs -> PPO with progress, evaluation, checkpoints, stop, resume.

`train()` reads top to bottom as paper Alg. 1 (CleanRL spirit), with the vector lookups hoisted out of the rollout
(every train instruction is fetched before the first step). Its parts live beside it, one job a module: the
vectors its policy reads (`vectors.policy_input`), the envs (`envs`), the PPO (`ppo`), evaluations
(`evaluation`), what happens between steps (`callbacks`), checkpoints (`checkpoints`) and the run folder's records
(`record`, `runs.folder`).
"""

import logging
import random
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from stable_baselines3 import PPO

import inclet.envs  # noqa: F401  (registers the Gymnasium ids)
from inclet.trainer.run.callbacks import RunCallback
from inclet.trainer.run.checkpoints import load_checkpoint, save_checkpoint, training_state
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import env_threads, make_train_env
from inclet.trainer.run.evaluation import Evaluator
from inclet.trainer.run.listener import RunListener
from inclet.trainer.run.ppo import build_ppo, configure_torch, update_threads
from inclet.trainer.run.record import environment_record
from inclet.trainer.runs.folder import RunPaths, read_json, write_atomic, write_json
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.policy_input import policy_vectors
from inclet.trainer.vectors.providers import EncoderVectors

log = logging.getLogger("inclet.trainer")


def train(
    run_dir: Path,
    config: RunConfig,
    *,
    connection: EncoderConnection | None = None,
    vectors: dict[str, list[float]] | None = None,
    listener: RunListener | None = None,
    should_stop: Callable[[], bool] = lambda: False,
) -> Literal["SUCCEEDED", "STOPPED"]:
    """Train (or resume from the latest checkpoint in `run_dir`) until `config.total_steps` or `should_stop()`.

    Encoder methods reach the encoder through `connection` (default: the settings of the environment), apart from
    the instructions `vectors` (or the table `config.vector_table` names) already holds. `listener` hears the
    stages, progress and evaluations. Raises on failure (e.g. `EncoderUnavailable` once the retry deadline
    passes); the caller records the reason.
    """
    listener = listener or RunListener()
    paths = RunPaths(run_dir)
    configure_torch()
    paths.root.mkdir(parents=True, exist_ok=True)
    write_json(paths.config, config.model_dump(mode="json"))
    write_json(paths.environment, environment_record(config))
    seed_everything(config.seed)

    # Alg. 1 line 3-12, hoisted: every train instruction gets its vector now, in one batched request; the test
    # instructions before the first evaluation (the evaluator prefetches them).
    listener.stage("fetching train vectors")
    provider = policy_vectors(config, connection or TrainerSettings().encoder(), paths, vectors, fit=True)

    listener.stage("starting envs")
    env = make_train_env(config, provider)
    evaluator = Evaluator(config, provider, paths, listener)
    model: PPO | None = None
    try:
        checkpoint = paths.latest_checkpoint()
        if checkpoint is None:
            model = build_ppo(config, env, int(env.observation_space.shape[0]) - provider.dim, paths.tensorboard)
        else:
            model = load_checkpoint(*checkpoint, env, config.seed, update_threads(config), env_threads(config))
        evaluator.truncate(model.num_timesteps)
        callback = RunCallback(config, paths, evaluator, listener, should_stop, trained_steps=model.num_timesteps)
        remaining = config.total_steps - model.num_timesteps

        listener.stage("training")
        # Even with nothing left to train: learn() sets up the logger the final evaluation writes to (a run killed
        # between its last checkpoint and that evaluation resumes here).
        with provider.waiting_in("rollouts"):
            model.learn(max(remaining, 0), callback=callback, reset_num_timesteps=checkpoint is None, tb_log_name="ppo")
        if callback.stopped:
            model.num_timesteps = callback.trained_steps  # the unfinished rollout is dropped
            save_checkpoint(model, paths, callback.trained_steps, callback.boundary_state)
            return "STOPPED"

        steps = model.num_timesteps
        save_checkpoint(model, paths, steps, training_state(model))
        write_json(paths.final_evaluation, evaluator.record_at(model, steps))
        if config.eval_hard_part != "none" and read_json(paths.hard_phrasings) is None:
            write_json(paths.hard_phrasings, evaluator.hard_phrasings(model))
        write_atomic(paths.model, model.save)
        listener.progress(steps, config.total_steps, callback.steps_per_s() if remaining > 0 else 0.0)
        if isinstance(provider, EncoderVectors):
            listener.vectors(provider.table)
            listener.traffic(provider.traffic)
        log.info("finished: %d steps, model saved to %s in the run folder", steps, paths.model.name)
        return "SUCCEEDED"
    finally:
        if model is not None and getattr(model, "_logger", None) is not None:
            model.logger.close()  # flush TensorBoard events
        env.close()
        if isinstance(provider, EncoderVectors):
            provider.close()


def seed_everything(seed: int) -> None:
    """Python's, NumPy's and torch's global generators (PPO seeds its own and the envs' from `config.seed`)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
