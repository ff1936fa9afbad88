"""One training run, start to finish: vectors -> envs -> PPO with progress, evaluation, checkpoints, stop, resume.

The whole loop is here on purpose (CleanRL spirit): `train()` reads top to bottom as paper Alg. 1 with the
vector lookups hoisted out of the rollout (every instruction of the split is fetched before the first step).
"""

import logging
import platform
import random
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import inclet.envs  # noqa: F401  (registers the Gymnasium ids)
from inclet.envs import instructions as ins
from inclet.trainer.conditioning import EncoderVectors, VectorProvider, build_provider, split_texts
from inclet.trainer.config import RunConfig
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.env_factory import env_threads, make_vec_env
from inclet.trainer.evaluation import evaluate_split
from inclet.trainer.policy import InstructionFeatures
from inclet.trainer.run_folder import RunPaths, read_json, write_atomic, write_json
from inclet.trainer.settings import TrainerSettings

log = logging.getLogger("inclet.trainer")

Outcome = Literal["SUCCEEDED", "STOPPED"]
EVAL_SEED_OFFSET = 1_000_000  # evaluation episodes never replay training seeds


@dataclass
class Hooks:
    """What a caller (the run service or the CLI) hears from a run, and how it asks it to stop."""

    stage: Callable[[str], None] = lambda name: None
    progress: Callable[[int, int, float], None] = lambda steps, total, steps_per_s: None
    evaluation: Callable[[dict[str, Any]], None] = lambda record: None
    should_stop: Callable[[], bool] = lambda: False


def environment_record(config: RunConfig) -> dict[str, Any]:
    """Seeds, package versions and git revision, saved with the run for reproducibility."""
    packages = [
        "torch",
        "stable-baselines3",
        "gymnasium",
        "mujoco",
        "numpy",
        "inclet-trainer",
        "inclet-envs",
        "inclet-shared",
    ]
    versions = {}
    for name in packages:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "seed": config.seed,
        "env_seeds": [config.seed + i for i in range(config.n_envs)],
        "eval_seed": EVAL_SEED_OFFSET + config.seed,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
        "git": git_revision(),
        "torch_threads": torch.get_num_threads(),
        "env_threads": env_threads(config) if config.vec_env == "batched" else None,
    }


def git_revision() -> dict[str, Any] | None:
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def make_train_env(config: RunConfig, provider: VectorProvider) -> VecEnv:
    """The training envs: episode statistics (VecMonitor, raw rewards), then reward normalisation if configured."""
    env: VecEnv = VecMonitor(make_vec_env(config, provider, "train", config.n_envs))
    if config.ppo.normalize_reward:
        # Rewards only: the policy sees raw states and vectors, so evaluation needs no statistics.
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=config.ppo.gamma)
    return env


def build_ppo(config: RunConfig, env: VecEnv, state_dim: int, tb_dir: Path) -> PPO:
    p = config.ppo
    policy_kwargs = {
        "features_extractor_class": InstructionFeatures,
        "features_extractor_kwargs": {
            "state_dim": state_dim,
            "linear_dim": config.vector_linear_dim,
            "vector_layers": list(config.vector_layers),
        },
        "share_features_extractor": False,  # policy and value nets fully separate (Table 2)
        "net_arch": {"pi": list(p.pi_layers), "vf": list(p.vf_layers)},
        "activation_fn": torch.nn.Tanh,
        # One multi-tensor Adam step instead of a Python loop over the parameters: the same update, and most of
        # the optimiser's cost for nets this small (bench/trainer_speed.md).
        "optimizer_kwargs": {"foreach": True},
    }
    return PPO(
        "MlpPolicy",
        env,
        learning_rate=p.learning_rate,
        n_steps=config.n_steps,
        batch_size=p.batch_size,
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs=policy_kwargs,
        tensorboard_log=str(tb_dir),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


class Evaluator:
    """Runs train- and test-instruction evaluations, appends them to `evaluations.json` and TensorBoard."""

    def __init__(self, config: RunConfig, provider: VectorProvider, paths: RunPaths, hooks: Hooks) -> None:
        self.config = config
        self.provider = provider
        self.paths = paths
        self.hooks = hooks
        self.task_ids = [t.id for t in ins.select_tasks(config.env, config.tasks)]
        self.records: list[dict[str, Any]] = read_json(paths.evaluations, [])

    def truncate(self, steps: int) -> None:
        """Forget evaluations newer than a checkpoint being resumed."""
        self.records = [r for r in self.records if r["steps"] <= steps]
        write_json(self.paths.evaluations, self.records)

    def done_at(self, steps: int) -> bool:
        return any(r["steps"] == steps for r in self.records)

    def __call__(self, model: PPO, steps: int) -> dict[str, Any]:
        self.hooks.stage("evaluating")
        start = time.perf_counter()
        record: dict[str, Any] = {"steps": steps, "time": time.time()}
        for split in ("train", "test"):
            self.provider.prefetch(split_texts(self.config, split))
            record[split] = evaluate_split(
                model,
                lambda s, n: make_vec_env(self.config, self.provider, s, n, autoreset=False),
                split,
                self.task_ids,
                self.config.eval_episodes,
                seed=EVAL_SEED_OFFSET + self.config.seed,
                deterministic=self.config.eval_deterministic,
            )
            model.logger.record(f"eval/{split}_success_rate", record[split]["success_rate"])
            model.logger.record(f"eval/{split}_mean_return", record[split]["mean_return"])
            for task_id, result in record[split]["per_task"].items():
                model.logger.record(f"eval_{split}_task/{task_id}", result["success_rate"])
        model.logger.dump(steps)
        record["seconds"] = time.perf_counter() - start
        self.records.append(record)
        write_json(self.paths.evaluations, self.records)
        log.info(
            "eval at %d steps: train success %.2f [%.2f, %.2f], test success %.2f [%.2f, %.2f] (%.1fs)",
            steps,
            record["train"]["success_rate"],
            record["train"]["ci_low"],
            record["train"]["ci_high"],
            record["test"]["success_rate"],
            record["test"]["ci_low"],
            record["test"]["ci_high"],
            record["seconds"],
        )
        self.hooks.evaluation(record)
        self.hooks.stage("training")
        return record


class RunCallback(BaseCallback):
    """Progress, periodic evaluation and checkpoints at rollout boundaries (the policy is consistent there), stop."""

    def __init__(self, config: RunConfig, paths: RunPaths, evaluator: Evaluator, hooks: Hooks) -> None:
        super().__init__()
        self.config = config
        self.paths = paths
        self.evaluator = evaluator
        self.hooks = hooks
        self.trained_steps = 0
        self.stopped = False
        self._last_report = 0.0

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
        every = self.config.checkpoint_every
        if self.trained_steps // every > previous // every:
            save_checkpoint(self.model, self.paths, self.trained_steps)
        if self.evaluation_due(self.trained_steps) and not self.evaluator.done_at(self.trained_steps):
            self.evaluator(self.model, self.trained_steps)
        if self.trained_steps:
            self._log_rollout()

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
            self.hooks.progress(self.num_timesteps, self.config.total_steps, self.steps_per_s())
            if self.hooks.should_stop():
                self.stopped = True
                log.info(
                    "stop requested at %d steps; keeping the policy trained on %d",
                    self.num_timesteps,
                    self.trained_steps,
                )
        return not self.stopped


def save_checkpoint(model: PPO, paths: RunPaths, steps: int) -> Path:
    """Each file atomically, the policy (whose file makes a checkpoint) last: a kill leaves every checkpoint whole."""
    paths.checkpoints.mkdir(parents=True, exist_ok=True)
    path = paths.checkpoint(steps)
    env = model.get_env()
    if isinstance(env, VecNormalize):  # the return statistics, so a resumed run scales rewards as before
        write_atomic(reward_stats_path(path), lambda tmp: env.save(str(tmp)))
    write_atomic(path, model.save)
    log.info("checkpoint %s", path.name)
    return path


def reward_stats_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.stem + "_vecnormalize.pkl")


def restore_reward_stats(env: VecEnv, checkpoint: Path) -> VecEnv:
    """Reload a checkpoint's reward-normalisation statistics into a fresh `VecNormalize`."""
    stats = reward_stats_path(checkpoint)
    if isinstance(env, VecNormalize) and stats.exists():
        return VecNormalize.load(str(stats), env.venv)
    return env


def train(
    run_dir: Path,
    config: RunConfig,
    *,
    connection: EncoderConnection | None = None,
    vectors: dict[str, list[float]] | None = None,
    hooks: Hooks | None = None,
) -> Outcome:
    """Train (or resume from the latest checkpoint in `run_dir`) until `config.total_steps` or a stop request.

    Encoder methods reach the encoder through `connection` (default: the settings of the environment), apart from
    the instructions `vectors` (or the table `config.vector_table` names) already holds. Raises on failure (e.g.
    `EncoderUnavailable` once the retry deadline passes); the caller records the reason.
    """
    hooks = hooks or Hooks()
    # One torch thread: these nets are too small to gain from more, and idle OpenMP threads spinning beside the
    # env's physics threads slow both down (bench/trainer_speed.md).
    torch.set_num_threads(1)
    # SB3 builds a torch distribution per forward; checking its arguments each time costs more than sampling.
    torch.distributions.Distribution.set_default_validate_args(False)
    paths = RunPaths(run_dir)
    paths.root.mkdir(parents=True, exist_ok=True)
    write_json(paths.config, config.model_dump(mode="json"))
    write_json(paths.environment, environment_record(config))
    random.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)

    # Alg. 1 line 3-12, hoisted: every train instruction gets its vector now, in one batched request; the test
    # instructions before the first evaluation (the evaluator prefetches them).
    hooks.stage("fetching train vectors")
    provider = build_provider(config, connection or TrainerSettings().encoder())
    if isinstance(provider, EncoderVectors):
        if vectors is not None:
            provider.load_table(vectors, "the vectors shipped with the run")
        elif config.vector_table:
            provider.load_table(read_json(Path(config.vector_table)), config.vector_table)
    provider.prefetch(split_texts(config, "train"))
    if isinstance(provider, EncoderVectors) and config.vector_scaling != "none":
        scaling = provider.standardize(split_texts(config, "train"), unit=config.vector_scaling == "unit")
        write_json(paths.vector_scaling, scaling)

    hooks.stage("starting envs")
    env = make_train_env(config, provider)
    state_dim = int(env.observation_space.shape[0]) - provider.dim
    evaluator = Evaluator(config, provider, paths, hooks)
    model: PPO | None = None
    try:
        checkpoint = paths.latest_checkpoint()
        if checkpoint is None:
            model = build_ppo(config, env, state_dim, paths.tensorboard)
            evaluator.truncate(0)
            resumed = False
        else:
            path, steps = checkpoint
            log.info("resuming from %s (%d steps)", path.name, steps)
            env = restore_reward_stats(env, path)
            model = PPO.load(path, env=env, device="cpu")
            model.num_timesteps = steps
            env.seed(config.seed + steps)  # fresh episodes, not a replay of the first ones
            evaluator.truncate(steps)
            resumed = True
        callback = RunCallback(config, paths, evaluator, hooks)
        callback.trained_steps = model.num_timesteps
        remaining = config.total_steps - model.num_timesteps
        hooks.stage("training")
        # Even with nothing left to train: learn() sets up the logger the final evaluation writes to (a run killed
        # between its last checkpoint and that evaluation resumes here).
        model.learn(max(remaining, 0), callback=callback, reset_num_timesteps=not resumed, tb_log_name="ppo")
        if callback.stopped:
            model.num_timesteps = callback.trained_steps  # the unfinished rollout is dropped
            save_checkpoint(model, paths, callback.trained_steps)
            return "STOPPED"
        steps = model.num_timesteps
        save_checkpoint(model, paths, steps)
        if not evaluator.done_at(steps):
            evaluator(model, steps)
        final = next(r for r in evaluator.records if r["steps"] == steps)
        write_json(paths.final_evaluation, final)
        write_atomic(paths.model, model.save)
        hooks.progress(steps, config.total_steps, callback.steps_per_s() if remaining > 0 else 0.0)
        log.info("finished: %d steps, model saved to %s", steps, paths.model)
        return "SUCCEEDED"
    finally:
        if model is not None and getattr(model, "_logger", None) is not None:
            model.logger.close()  # flush TensorBoard events
        env.close()
