"""How often a random arm earns FrankaKitchen's object reward: why the env adds a gripper-to-handle term.

    .venv/bin/python bench/kitchen_reward.py [--episodes 8]

Per task, uniform random joint velocities for whole episodes with the object-only reward (`reach_weight=0`):
successes, the share of steps whose reward is not zero, and how far the object moved per episode.
"""

import argparse

import numpy as np

from inclet.envs import instructions as ins
from inclet.envs.franka_kitchen import FrankaKitchenEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8)
    args = parser.parse_args()
    env = FrankaKitchenEnv(reach_weight=0.0)
    rng = np.random.default_rng(0)
    print("| task | successes | steps with object reward | mean object progress per episode |")
    print("|---|---|---|---|")
    for task in ins.tasks("franka_kitchen"):
        rewarded = successes = steps = 0
        progress = []
        for episode in range(args.episodes):
            _, info = env.reset(seed=episode, options={"task_id": task.id})
            start, done = info["distance"], False
            while not done:
                _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 9).astype(np.float32))
                done = terminated or truncated
                steps += 1
                rewarded += abs(reward) > 1e-4
            successes += info["is_success"]
            progress.append(start - info["distance"])
        print(f"| {task.id} | {successes}/{args.episodes} | {rewarded}/{steps} ({100 * rewarded / steps:.1f}%) | "
              f"{np.mean(progress):.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
