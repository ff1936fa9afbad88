"""Stable-Baselines3 PPO on BabyAI GoToLocal, the policy told its mission as an InCLET task vector.

Six colour x object pairs are held out of training; the policy is scored on both the trained and the held-out
pairs. Needs a running encoder (`INCLET_ENCODER_URL`, default http://127.0.0.1:8000) and
`pip install './clients/python[gymnasium]' stable-baselines3 minigrid`.

    python examples/sb3_babyai.py --steps 400000 --method sentence --out sb3_babyai.json
"""

import argparse
import contextlib
import io
import json
from pathlib import Path

import gymnasium as gym
import minigrid  # noqa: F401  (registers the BabyAI levels)
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from inclet.client import EncodeOptions, EncoderClient, TaskVectors, with_task_vectors

COLOURS = ["red", "green", "blue", "purple", "yellow", "grey"]
OBJECTS = ["ball", "box", "key"]
HELD_OUT = {("red", "key"), ("green", "box"), ("blue", "ball"), ("purple", "key"), ("yellow", "box"), ("grey", "ball")}


def missions(split: str) -> list[str]:
    """The level's missions ("go to the red ball", "go to a red ball") of the trained or the held-out pairs."""
    pairs = [(c, o) for c in COLOURS for o in OBJECTS if ((c, o) in HELD_OUT) == (split == "test")]
    return [f"go to {article} {c} {o}" for c, o in pairs for article in ("the", "a")]


class SplitMissions(gym.Wrapper):
    """Draws the level's episodes until the mission is one of `split`'s, and puts it in the reset info."""

    def __init__(self, env: gym.Env, split: str) -> None:
        super().__init__(env)
        self.allowed = set(missions(split))

    def reset(self, **kwargs):
        with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints each room layout it rejects
            obs, info = self.env.reset(**kwargs)
            while obs["mission"] not in self.allowed:
                obs, info = self.env.reset()
        return obs, {**info, "instruction": obs["mission"]}


class OneHotView(gym.ObservationWrapper):
    """The 7x7 egocentric view as one-hots per cell (object, colour, door state) and the heading as a one-hot."""

    SIZES = (11, 6, 3)

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(7 * 7 * sum(self.SIZES) + 4,), dtype=np.float32)

    def observation(self, obs):
        image = obs["image"].reshape(-1, 3)
        parts = [np.eye(size, dtype=np.float32)[image[:, i]].ravel() for i, size in enumerate(self.SIZES)]
        return np.concatenate([*parts, np.eye(4, dtype=np.float32)[obs["direction"]]])


def make(split: str, vectors: TaskVectors) -> gym.Env:
    return with_task_vectors(OneHotView(SplitMissions(gym.make("BabyAI-GoToLocal-v0"), split)), vectors)


def success_rate(model: PPO, split: str, vectors: TaskVectors, episodes: int, seed: int) -> float:
    """Share of `episodes` in which the policy (sampled actions) reaches the target."""
    env = make(split, vectors)
    wins = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        wins += reward > 0
    return wins / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=400_000)
    parser.add_argument("--method", default="sentence", help="the encoder's method (GET /info lists them)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--out", type=Path, help="write the scores (JSON) here")
    args = parser.parse_args()
    torch.set_num_threads(1)

    # The train missions' vectors, fetched in one batched request, read as the policy will read them.
    options = EncodeOptions(method=args.method)
    vectors = TaskVectors.fit(EncoderClient(), missions("train"), options, unit_norm=True)
    envs = VecNormalize(make_vec_env(lambda: make("train", vectors), n_envs=16, seed=args.seed), norm_obs=False)
    model = PPO(
        "MlpPolicy",
        envs,
        n_steps=128,
        batch_size=256,
        learning_rate=3e-4,
        ent_coef=0.01,
        policy_kwargs={"net_arch": {"pi": [256, 256], "vf": [256, 256]}},
        seed=args.seed,
        verbose=0,
    )
    model.learn(total_timesteps=args.steps)

    scores = {split: success_rate(model, split, vectors, args.eval_episodes, args.seed) for split in ("train", "test")}
    print(json.dumps({"method": args.method, "steps": args.steps, "seed": args.seed, "success": scores}))
    if args.out:
        args.out.write_text(json.dumps({**vars(args), "out": str(args.out), "success": scores}, indent=2) + "\n")
        model.save(args.out.with_suffix(".zip"))
        vectors.save(args.out.with_suffix(".vectors.json"))  # what a player of this policy reads it with


if __name__ == "__main__":
    main()
