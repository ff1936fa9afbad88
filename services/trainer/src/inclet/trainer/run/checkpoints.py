"""Checkpoints of a run: the policy with its optimiser state, and the reward-normalisation statistics beside it.

Saved at rollout boundaries (every step so far trained on) and on stop; a run resumes from its latest.
"""

import logging
from pathlib import Path

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from inclet.trainer.run.ppo import RunPPO
from inclet.trainer.runs.folder import RunPaths, write_atomic

log = logging.getLogger("inclet.trainer")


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


def load_checkpoint(path: Path, steps: int, env: VecEnv, seed: int, update_threads: int) -> PPO:
    """The PPO saved at `path` after `steps` steps, training on `env` with the reward statistics saved beside it,
    its update on `update_threads` threads (this start's CPUs, not the first one's).

    The envs are reseeded with `seed + steps`: the resumed run plays fresh episodes, not a replay of its first.
    """
    log.info("resuming from %s (%d steps)", path.name, steps)
    env = restore_reward_stats(env, path)
    model = RunPPO.load(path, env=env, device="cpu", update_threads=update_threads)
    model.num_timesteps = steps
    env.seed(seed + steps)
    return model


def reward_stats_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.stem + "_vecnormalize.pkl")


def restore_reward_stats(env: VecEnv, checkpoint: Path) -> VecEnv:
    """Reload a checkpoint's reward-normalisation statistics into a fresh `VecNormalize`."""
    stats = reward_stats_path(checkpoint)
    if isinstance(env, VecNormalize) and stats.exists():
        return VecNormalize.load(str(stats), env.venv)
    return env
