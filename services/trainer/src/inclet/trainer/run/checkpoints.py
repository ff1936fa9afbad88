"""Checkpoints of a run: the policy with its optimiser state, the reward-normalisation statistics, and the rest of
training's state, so that a resumed run takes the very steps the uninterrupted run would have taken.

Saved at rollout boundaries (every step so far trained on) and on stop; a run resumes from its latest. Beside the
policy (`ppo_<steps>.zip`) a checkpoint holds:
- `ppo_<steps>_vecnormalize.pkl`: the reward statistics;
- `ppo_<steps>_state.pkl` (zlib-compressed): the envs mid-episode (their scenes, generators and step counts), the
  vectors, instructions and state histories of their episodes, the running returns the reward scaling divides by,
  PPO's last observations, and Python's, NumPy's and torch's generators (action sampling, minibatch order).

Without a state file (envs in other processes, an env that does not pickle, a checkpoint from before) a resumed run
reseeds its envs and plays fresh episodes.
"""

import copyreg
import io
import logging
import pickle
import random
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.utils.ezpickle import EzPickle
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import (
    SubprocVecEnv,
    VecEnv,
    VecEnvWrapperT,
    VecMonitor,
    VecNormalize,
    unwrap_vec_wrapper,
)

from inclet.envs.vector import InProcessVecEnv
from inclet.trainer.run.ppo import RunPPO
from inclet.trainer.runs.folder import RunPaths, write_atomic
from inclet.trainer.vectors.wrappers import VecInstructionConditioned

log = logging.getLogger("inclet.trainer")


def save_checkpoint(model: PPO, paths: RunPaths, steps: int, state: bytes | None) -> Path:
    """Each file atomically, the policy (whose file makes a checkpoint) last: a kill leaves every checkpoint whole.

    `state`: `training_state(model)` taken at the rollout boundary of `steps` (none: resuming reseeds the envs).
    """
    paths.checkpoints.mkdir(parents=True, exist_ok=True)
    path = paths.checkpoint(steps)
    env = model.get_env()
    if isinstance(env, VecNormalize):  # the return statistics, so a resumed run scales rewards as before
        write_atomic(reward_stats_path(path), lambda tmp: env.save(str(tmp)))
    if state is not None:
        packed = zlib.compress(state, 1)  # mostly the scenes' physics arrays: ~25x smaller, in milliseconds
        write_atomic(training_state_path(path), lambda tmp: tmp.write_bytes(packed))
    else:
        training_state_path(path).unlink(missing_ok=True)
    write_atomic(path, model.save)
    log.info("checkpoint %s", path.name)
    return path


def load_checkpoint(path: Path, steps: int, env: VecEnv, seed: int, update_threads: int, env_threads: int) -> PPO:
    """The PPO saved at `path` after `steps` steps, training on `env` with the state saved beside it, its update on
    `update_threads` threads and its envs on `env_threads` (this start's CPUs, not the first one's).

    Where the checkpoint has no training state, the envs are reseeded with `seed + steps`: the resumed run plays
    fresh episodes, not a replay of its first.
    """
    log.info("resuming from %s (%d steps)", path.name, steps)
    env = restore_reward_stats(env, path)
    model = RunPPO.load(path, env=env, device="cpu", update_threads=update_threads)
    model.num_timesteps = steps
    state = read_training_state(path)
    if state is not None:
        restore_training_state(model, state, env_threads)
    else:
        log.info("no training state in the checkpoint: the envs start fresh episodes")
        env.seed(seed + steps)
    return model


def reward_stats_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.stem + "_vecnormalize.pkl")


def training_state_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(checkpoint.stem + "_state.pkl")


def restore_reward_stats(env: VecEnv, checkpoint: Path) -> VecEnv:
    """Reload a checkpoint's reward-normalisation statistics into a fresh `VecNormalize`."""
    stats = reward_stats_path(checkpoint)
    if isinstance(env, VecNormalize) and stats.exists():
        return VecNormalize.load(str(stats), env.venv)
    return env


def training_state(model: PPO) -> bytes | None:
    """What a resumed run needs, beyond the policy and reward statistics, to go on exactly where `model` is now (a
    rollout boundary); None where the envs cannot be saved (their own processes, or an env that does not pickle)."""
    env = model.get_env()
    conditioned = _wrapper(env, VecInstructionConditioned)
    if isinstance(conditioned.venv, SubprocVecEnv):
        return None
    monitor = _wrapper(env, VecMonitor)
    state = {
        "envs": conditioned.venv,
        "episodes": conditioned.episode_state(),
        "monitor": (monitor.episode_returns, monitor.episode_lengths, monitor.episode_count),
        "returns": env.returns if isinstance(env, VecNormalize) else None,
        "last_obs": model._last_obs,
        "last_episode_starts": model._last_episode_starts,
        "rng": (random.getstate(), np.random.get_state(), torch.get_rng_state()),
    }
    buffer = io.BytesIO()
    try:
        _StatePickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(state)
    except (pickle.PicklingError, TypeError, AttributeError) as error:
        log.warning("the envs cannot be saved with the checkpoints (%s): a resumed run starts fresh episodes", error)
        return None
    return buffer.getvalue()


def read_training_state(checkpoint: Path) -> dict[str, Any] | None:
    """The training state saved beside `checkpoint` (`training_state`'s), None where it has none."""
    path = training_state_path(checkpoint)
    if not path.exists():
        return None
    return pickle.loads(zlib.decompress(path.read_bytes()))  # the run's own folder, written by `save_checkpoint`


def restore_training_state(model: PPO, saved: dict[str, Any], env_threads: int) -> None:
    """Put a freshly loaded `model` and its envs back where `training_state` found them (`saved`)."""
    env = model.get_env()
    if isinstance(saved["envs"], InProcessVecEnv):
        saved["envs"].use_threads(env_threads)
    _wrapper(env, VecInstructionConditioned).restore_episodes(saved["envs"], saved["episodes"])
    monitor = _wrapper(env, VecMonitor)
    monitor.episode_returns, monitor.episode_lengths, monitor.episode_count = saved["monitor"]
    if isinstance(env, VecNormalize) and saved["returns"] is not None:
        env.returns = saved["returns"]
    model._last_obs = saved["last_obs"]
    model._last_episode_starts = saved["last_episode_starts"]
    python, numpy, torch_state = saved["rng"]  # after loading, which seeds them all afresh
    random.setstate(python)
    np.random.set_state(numpy)
    torch.set_rng_state(torch_state)


def _wrapper(env: VecEnv, kind: type[VecEnvWrapperT]) -> VecEnvWrapperT:
    found = unwrap_vec_wrapper(env, kind)
    if found is None:
        raise TypeError(f"the run's envs have no {kind.__name__}")
    return found


def _set_attributes(obj: Any, state: dict[str, Any]) -> None:
    obj.__dict__.update(state)


class _StatePickler(pickle.Pickler):
    """Pickles an env that pickles itself by its constructor's arguments (Gymnasium's `EzPickle`, e.g. its MuJoCo
    envs), by its attributes instead: their current state, not a new episode's."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, EzPickle) and not isinstance(obj, type):
            return copyreg.__newobj__, (type(obj),), dict(obj.__dict__), None, None, _set_attributes
        return NotImplemented
