"""One training run, start to finish: vectors -> envs -> PPO with progress, evaluation, checkpoints, stop, resume.

`train()` reads top to bottom as paper Alg. 1 (CleanRL spirit), with the vector lookups hoisted out of the rollout
(every train instruction is fetched before the first step). Its parts live beside it, one job a module: the
vectors (`conditioning`), the envs (`env_factory`), the PPO (`ppo`), evaluations (`evaluator`), what happens
between steps (`callbacks`), checkpoints (`checkpoints`) and the run folder's records (`environment_record`,
`run_folder`).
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
from inclet.trainer.callbacks import RunCallback
from inclet.trainer.checkpoints import load_checkpoint, save_checkpoint
from inclet.trainer.conditioning import EncoderVectors, VectorProvider, build_provider, split_texts
from inclet.trainer.config import RunConfig
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.env_factory import make_train_env, sample_instructions
from inclet.trainer.environment_record import environment_record
from inclet.trainer.evaluator import Evaluator
from inclet.trainer.listener import RunListener
from inclet.trainer.ppo import build_ppo, configure_torch, update_threads
from inclet.trainer.run_folder import RunPaths, read_json, write_atomic, write_json
from inclet.trainer.settings import TrainerSettings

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
    provider = vector_provider(config, connection or TrainerSettings().encoder(), vectors, paths)

    listener.stage("starting envs")
    env = make_train_env(config, provider)
    evaluator = Evaluator(config, provider, paths, listener)
    model: PPO | None = None
    try:
        checkpoint = paths.latest_checkpoint()
        if checkpoint is None:
            model = build_ppo(config, env, int(env.observation_space.shape[0]) - provider.dim, paths.tensorboard)
        else:
            model = load_checkpoint(*checkpoint, env, config.seed, update_threads(config))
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
            save_checkpoint(model, paths, callback.trained_steps)
            return "STOPPED"

        steps = model.num_timesteps
        save_checkpoint(model, paths, steps)
        write_json(paths.final_evaluation, evaluator.record_at(model, steps))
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


def vector_provider(
    config: RunConfig, connection: EncoderConnection, vectors: dict[str, list[float]] | None, paths: RunPaths
) -> VectorProvider:
    """The run's vector provider, every train instruction's vector in hand, standardised as `vector_scaling` says
    (its statistics saved in the run folder). For an env without declared tasks, "every train instruction" is
    those of `open_sample_episodes` episodes drawn with the run's seed: they fit the scaling, and an instruction
    met later is fetched when met (`VecInstructionConditioned`), scaled by the same statistics."""
    provider = build_provider(config, connection)
    if isinstance(provider, EncoderVectors):
        if vectors is not None:
            provider.load_table(vectors, "the vectors shipped with the run")
        elif config.vector_table:
            provider.load_table(read_json(paths.vector_table(config.vector_table)), config.vector_table)
    # An open env's instructions cannot be listed: those of its first episodes stand for them.
    train_texts = sample_instructions(config) if config.declaration.open else split_texts(config, "train")
    provider.prefetch(train_texts)
    if isinstance(provider, EncoderVectors) and config.vector_scaling != "none":
        unit_norm = config.vector_scaling == "unit-norm"
        scaling = provider.standardize(train_texts, unit_norm=unit_norm, components=config.vector_components)
        write_json(paths.vector_scaling, scaling)
    return provider
