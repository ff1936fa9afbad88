"""Env steps per second: CLEVR-Robot (one process, batched in one process, Gymnasium's async processes) and
FrankaKitchen (wrapper vs bare v1, and batched on threads).

    python bench/envs_speed.py [--clevr-steps N] [--kitchen-steps N] [--rounds R] [--workers W] [--threads T]

Random actions; resets are counted inside the timed loop, as in training.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import inclet.envs
from inclet.envs.vector import make_vec


def single(env: gym.Env, steps: int) -> float:
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def vectorised(env_id: str, workers: int, steps: int) -> float:
    envs = gym.make_vec(env_id, num_envs=workers, vectorization_mode="async")
    envs.reset(seed=0)
    envs.action_space.seed(0)
    rounds = steps // workers
    actions = [envs.action_space.sample() for _ in range(rounds)]
    start = time.perf_counter()
    for action in actions:  # autoreset happens inside the workers
        envs.step(action)
    elapsed = time.perf_counter() - start
    envs.close()
    return rounds * workers / elapsed


def batched(env_id: str, num_envs: int, threads: int, steps: int) -> float:
    """Steps/s of `num_envs` scenes in this process (inclet.envs.vector.make_vec), physics on `threads` threads."""
    envs = make_vec(env_id, num_envs, threads=threads)
    envs.seed(0)
    envs.reset()
    rng = np.random.default_rng(0)
    rounds = max(1, steps // num_envs)
    if isinstance(envs.action_space, gym.spaces.Discrete):
        actions = rng.integers(envs.action_space.n, size=(rounds, num_envs))
    else:
        actions = rng.uniform(-1, 1, size=(rounds, num_envs, *envs.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    elapsed = time.perf_counter() - start
    envs.close()
    return rounds * num_envs / elapsed


def main() -> None:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--clevr-steps", type=int, default=20_000)
    parser.add_argument("--kitchen-steps", type=int, default=6_000)
    parser.add_argument("--rounds", type=int, default=12, help="kitchen: alternations of bare and wrapper")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="physics threads of the batched envs")
    args = parser.parse_args()

    from inclet.envs.clevr_robot import ClevrRobotEnv

    print(f"CLEVR-Robot, raw env, 1 process:      {single(ClevrRobotEnv(), args.clevr_steps):8.0f} steps/s")
    env = gym.make(inclet.envs.CLEVR_ROBOT_ID)
    print(f"CLEVR-Robot, gym.make, 1 process:     {single(env, args.clevr_steps):8.0f} steps/s")
    rate = vectorised(inclet.envs.CLEVR_ROBOT_ID, args.workers, args.clevr_steps)
    print(f"CLEVR-Robot, AsyncVectorEnv x{args.workers}:       {rate:8.0f} steps/s")
    rate = batched(inclet.envs.CLEVR_ROBOT_ID, 16, args.threads, args.clevr_steps)
    print(f"CLEVR-Robot, 16 batched, {args.threads} threads:   {rate:8.0f} steps/s")

    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    bare_env, our_env = gym.make("FrankaKitchen-v1"), gym.make(inclet.envs.FRANKA_KITCHEN_ID)
    # Interleaved short rounds, best of each: load from other processes then hits both alike.
    bare = ours = 0.0
    for _ in range(args.rounds):
        bare = max(bare, single(bare_env, args.kitchen_steps // args.rounds))
        ours = max(ours, single(our_env, args.kitchen_steps // args.rounds))
    print(f"FrankaKitchen-v1 (bare), 1 process:   {bare:8.0f} steps/s")
    gap = 100 * (ours / bare - 1)
    print(f"inclet/FrankaKitchen-v0, 1 process:   {ours:8.0f} steps/s ({gap:+.1f}% vs bare)")
    rate = batched(inclet.envs.FRANKA_KITCHEN_ID, 4, args.threads, args.kitchen_steps // 2)
    print(f"inclet/FrankaKitchen-v0, 4 batched, {args.threads} threads: {rate:6.0f} steps/s")


if __name__ == "__main__":
    main()
