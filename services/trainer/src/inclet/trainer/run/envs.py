"""The VecEnvs a run trains and evaluates on, conditioned on its task vectors, sized to the CPUs it reserved."""

import os
import sys
from typing import Literal

import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor, VecNormalize

from inclet.envs.adapter import DeclaredEnv, probe
from inclet.envs.declaration import EnvDeclaration
from inclet.envs.instructions import Split
from inclet.envs.vector import ThreadedVecEnv, make_vec
from inclet.shared.process import die_with_parent
from inclet.trainer.run.config import RunConfig
from inclet.trainer.vectors.providers import VectorProvider
from inclet.trainer.vectors.wrappers import VecInstructionConditioned


def reserved_cpus() -> int:
    """CPUs this run may use: what Ray reserved for it inside a Ray worker, else the CPUs this process may run on."""
    ray = sys.modules.get("ray")  # only a Ray worker has it imported; importing it here would cost seconds
    if ray is not None and ray.is_initialized():
        cpus = ray.get_runtime_context().get_assigned_resources().get("CPU")
        if cpus:
            return max(1, int(cpus))
    return len(os.sched_getaffinity(0))


def env_threads(config: RunConfig) -> int:
    """Threads that step a batched env's physics: the setting, else one per reserved CPU."""
    return config.env_threads or reserved_cpus()


def make_vec_env(
    config: RunConfig,
    provider: VectorProvider,
    split: Split,
    num_envs: int,
    *,
    autoreset: bool = True,
    live: Literal["wait", "redraw"] = "wait",
) -> VecEnv:
    """`num_envs` envs of the run's env on `split`, observing `[state, vector]`.

    `batched` (the default): all in this process, their physics on `env_threads(config)` threads; `subproc`:
    one forked process per env (for a user's env that is not thread-safe); `dummy`: in this process, one after
    another. `autoreset=False` (evaluation): a batched env runs each env's episode once; the others keep
    resetting (the caller counts first episodes), and evaluation never forks. A declared env that does not draw
    its own split's episodes is wrapped in `DeclaredEnv`, which does. `live`: what an episode whose instruction
    has no vector yet does (`VecInstructionConditioned`).
    """
    declaration = config.declaration
    if declaration.samples_split:  # the env draws its own split's episodes and reports them in the standard info

        def make_one() -> gym.Env:
            return gym.make(declaration.gym_id, split=split, tasks=config.tasks)

    else:

        def make_one() -> gym.Env:
            return DeclaredEnv(declaration, split, config.tasks)

    if config.vec_env == "batched":
        if declaration.samples_split:  # a native batched VecEnv where the env has one
            env = make_vec(
                declaration.gym_id,
                num_envs,
                threads=env_threads(config),
                autoreset=autoreset,
                split=split,
                tasks=config.tasks,
            )
        else:
            env = ThreadedVecEnv([make_one] * num_envs, threads=env_threads(config), autoreset=autoreset)
    elif config.vec_env == "subproc" and num_envs > 1 and autoreset:
        trainer_pid = os.getpid()

        def factory() -> gym.Env:
            # In a forked env process: die with the trainer. Otherwise the env processes of a SIGKILLed trainer
            # wait forever, each holding the others' pipes and the trainer's sockets open, so that nobody (Ray
            # included) sees the trainer's process end.
            die_with_parent(trainer_pid)
            return make_one()

        env = SubprocVecEnv([factory] * num_envs, start_method="fork")
    else:
        env = DummyVecEnv([make_one] * num_envs)
    return VecInstructionConditioned(env, provider, live=live, history=config.state_history)


def make_train_env(config: RunConfig, provider: VectorProvider) -> VecEnv:
    """The training envs: episode statistics (VecMonitor, raw rewards), then reward normalisation if configured."""
    env: VecEnv = VecMonitor(make_vec_env(config, provider, "train", config.n_envs, live=config.live_instructions))
    if config.ppo.normalize_reward:
        # Rewards only: the policy sees raw states and vectors, so evaluation needs no statistics.
        env = VecNormalize(env, norm_obs=False, norm_reward=True, gamma=config.ppo.gamma)
    return env


def sample_instructions(config: RunConfig) -> list[str]:
    """The distinct instructions of `config.open_sample_episodes` train episodes of the run's env, drawn with the
    run's seed (what an open instruction set is known by before training)."""
    env = DeclaredEnv(config.declaration, "train", config.tasks)
    try:
        texts = [env.reset(seed=config.seed)[1]["instruction"]]
        texts += [env.reset()[1]["instruction"] for _ in range(config.open_sample_episodes - 1)]
    finally:
        env.close()
    return list(dict.fromkeys(texts))


def check_env(config: RunConfig) -> None:
    """Raise `DeclarationError` (a ValueError) when the run's own env declaration does not fit its env: made once
    and one episode started, before the run writes anything. The built-in envs fit theirs."""
    if isinstance(config.env, EnvDeclaration):
        probe(config.env, config.tasks)
