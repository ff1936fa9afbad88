"""PPO steps/s on CLEVR-Robot: `oracle` (no encoder) vs an encoder method with the encoder in the loop, warm.

Warm means the encoder has already served the instructions once (its cache is filled), as in any run after the
first; the run then fetches the split in one batched call and the rollout loop reads the per-process table.
The figure reported is the encoder's cost: 1 - (steps/s with the encoder) / (steps/s with oracle).

    .venv/bin/python bench/trainer_speed.py                    # starts a tiny-random encoder itself
    .venv/bin/python bench/trainer_speed.py --encoder-url URL  # an encoder already running (e.g. SmolLM2)
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from inclet.trainer.config import RunConfig
from inclet.trainer.jobs import encoder_process, resolve, warm_encoder
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.training import train


def measure(method: str, steps: int, n_envs: int, encoder_url: str | None, settings: TrainerSettings) -> float:
    config = resolve(
        RunConfig(
            env="clevr_robot",
            method=method,
            total_steps=steps,
            n_envs=n_envs,
            eval_every=0,
            eval_episodes=1,
            checkpoint_every=10**9,
        ),
        settings,
        encoder_url,
    )
    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        train(Path(run_dir), config)  # includes the batched prefetch of the train split
        return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=81_920, help="Steps per measurement (whole rollouts).")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--method", default="inclet")
    parser.add_argument("--repeats", type=int, default=2, help="Alternating measurements per method.")
    parser.add_argument("--encoder-url", help="A running encoder; unset: start one (INCLET_ENCODER_MODEL).")
    args = parser.parse_args()
    torch.set_num_threads(1)
    os.environ.setdefault("INCLET_ENCODER_MODEL", "tiny-random")
    settings = TrainerSettings()

    def run(url: str) -> None:
        config = resolve(RunConfig(env="clevr_robot", method=args.method, total_steps=1), settings, url)
        print(f"warming the encoder at {url}: {warm_encoder(config, settings):.1f}s", flush=True)
        # Alternate the two so that a load change on a shared machine hits both alike; report the best of each.
        oracle = encoded = 0.0
        for _ in range(args.repeats):
            oracle = max(oracle, measure("oracle", args.steps, args.n_envs, None, settings))
            encoded = max(encoded, measure(args.method, args.steps, args.n_envs, url, settings))
        print(f"PPO steps/s, CLEVR-Robot, {args.n_envs} envs, {args.steps} steps, best of {args.repeats}:")
        print(f"  oracle (no encoder):       {oracle:8.0f}")
        print(f"  {args.method + ' (encoder, warm):':26s} {encoded:8.0f}")
        print(f"  encoder overhead:          {100 * (1 - encoded / oracle):7.1f}%  (target < 10%)")

    if args.encoder_url:
        run(args.encoder_url)
    else:
        with tempfile.TemporaryDirectory() as logs, encoder_process(Path(logs) / "encoder.log") as url:
            run(url)


if __name__ == "__main__":
    sys.exit(main())
