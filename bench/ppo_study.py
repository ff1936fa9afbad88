"""PPO study on CLEVR-Robot: which settings learn at the paper's pace, with the oracle's or any method's vectors.

Each variant trains SB3 PPO, built as the trainer builds it, in one process (DummyVecEnv, one torch thread) on
the project's env with the oracle's vectors, per-instruction one-hots (`--vectors onehot`) or a vector table an
experiment fetched (`--vectors <experiment>/vectors/<method>.json`, standardised as the trainer does), and
every `--eval-every` steps scores 48 episodes with sampled actions and the same 48 with greedy ones (the two
evaluation modes), plus the success of the last 100 training episodes. One JSON line
per evaluation goes to `--out`; a markdown table of success at each step is printed at the end.

    .venv/bin/python bench/ppo_study.py --variants default,paper-table2 --seeds 0,1 --steps 300000
    .venv/bin/python bench/ppo_study.py --variants default,vector-unit --vectors fig3/vectors/sentence.json

Variants are override sets on top of the trainer's defaults (`inclet.trainer.config`); see `VARIANTS`.
"""

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

import inclet.envs  # noqa: F401
from inclet.envs import instructions as ins
from inclet.envs.clevr_robot_vec import ClevrRobotVecEnv
from inclet.trainer.conditioning import (
    EncoderVectors,
    InstructionConditioned,
    OneHotVectors,
    OracleVectors,
    VecInstructionConditioned,
    VectorProvider,
)
from inclet.trainer.config import RunConfig
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.evaluation import evaluate_split
from inclet.trainer.run_folder import read_json
from inclet.trainer.training import build_ppo

TALAR = {"n_envs": 2, "ppo": {"learning_rate": 3e-4, "batch_size": 512, "n_minibatches": 2, "ent_coef": 0.0}}
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper-table2": {"preset": "paper-table2"},
    "talar-code": TALAR,  # the TALAR code's settings: 2 envs x 512, minibatch 512, no entropy bonus
    "lr-3e-4": {"ppo": {"learning_rate": 3e-4}},  # the defaults at Table 2's learning rate
    "lr-3e-4-ent-0.1": {"ppo": {"learning_rate": 3e-4, "ent_coef": 0.1}},
    "lr-3e-4-raw-rewards": {"ppo": {"learning_rate": 3e-4, "normalize_reward": False}},
    "raw-rewards": {"ppo": {"normalize_reward": False}},
    # Policy input: how the net reads the task vector (for vectors that are not one-hot goals).
    "vector-mlp-64": {"vector_layers": [64]},
    "vector-mlp-64x2": {"vector_layers": [64, 64]},
    "wide-256": {"ppo": {"pi_layers": [256, 256], "vf_layers": [256, 256]}},
    "vector-standardize": {"vector_scaling": "standardize"},  # the default before 2026-12-14 (rows "default@...")
    "vector-unit": {"vector_scaling": "unit"},  # the default since
    "vector-unit-mlp-64": {"vector_scaling": "unit", "vector_layers": [64]},
    "vector-unit-wide-256": {"vector_scaling": "unit", "ppo": {"pi_layers": [256, 256], "vf_layers": [256, 256]}},
    # Harness only (not a trainer option): observations normalised by running statistics.
    "norm-obs": {"harness": {"norm_obs": True}},
}
EPISODES = 48  # 6 per goal


def load_vectors(table: Path | None, scaling: str) -> VectorProvider:
    """Oracle vectors, or a `{instruction: vector}` table (an experiment's `vectors/<method>.json`, raw when its
    name is a raw method's) scaled on the train instructions as the trainer does (`RunConfig.vector_scaling`)."""
    if table is None:
        return OracleVectors("clevr_robot")
    if str(table) == "onehot":
        return OneHotVectors("clevr_robot")
    nowhere = EncoderConnection(url="http://unused", deadline_s=1, timeout_s=1)  # every vector is in the table
    vectors = EncoderVectors(nowhere, {"method": table.stem})  # the name only decides `raw`
    vectors.load_table(read_json(table), str(table))
    if scaling != "none":
        vectors.standardize([s.text for s in ins.instructions("clevr_robot", "train")], unit=scaling == "unit")
    return vectors


def train_variant(
    name: str, seed: int, steps: int, eval_every: int, out: Path, table: Path | None = None
) -> list[dict[str, Any]]:
    variant = dict(VARIANTS[name])
    harness = variant.pop("harness", {})
    config = RunConfig.model_validate(
        {"env": "clevr_robot", "method": "oracle", "total_steps": steps, "seed": seed, **variant}
    )
    torch.set_num_threads(1)
    vectors = load_vectors(table, config.vector_scaling)
    name = f"{name}@{table.stem}" if table else name
    p = config.ppo

    def make(split: str = "train") -> gym.Env:
        return InstructionConditioned(gym.make(config.gym_id, split=split), vectors)

    def make_eval(split: str, n: int) -> VecEnv:
        return VecInstructionConditioned(ClevrRobotVecEnv(n, split=split, autoreset=False), vectors)

    env = DummyVecEnv([lambda: Monitor(make())] * config.n_envs)
    env.seed(seed)
    if p.normalize_reward:
        env = VecNormalize(env, norm_obs=harness.get("norm_obs", False), norm_reward=True, gamma=p.gamma)
    model = build_ppo(config, env, state_dim=10, tb_dir=out.parent / "tb")
    task_ids = [t.id for t in ins.tasks("clevr_robot")]
    records: list[dict[str, Any]] = []
    start = time.perf_counter()

    class Normalised:  # the policy as it sees observations during training (norm-obs)
        def predict(self, obs: np.ndarray, deterministic: bool = False) -> Any:
            return model.predict(
                env.normalize_obs(obs) if harness.get("norm_obs") else obs, deterministic=deterministic
            )

    def evaluate(steps: int) -> None:
        scores = {
            mode: evaluate_split(
                Normalised(), make_eval, "train", task_ids, EPISODES, seed=10**6, deterministic=mode == "greedy"
            )
            for mode in ("sampled", "greedy")
        }
        recent = model.ep_success_buffer
        record = {
            "variant": name, "seed": seed, "steps": steps,
            "sampled": scores["sampled"]["success_rate"], "greedy": scores["greedy"]["success_rate"],
            "training_episodes": float(np.mean(recent)) if recent else None,
            "wall_s": round(time.perf_counter() - start, 1),
        }  # fmt: skip
        records.append(record)
        with out.open("a") as f:
            f.write(json.dumps(record) + "\n")
        print(json.dumps(record), flush=True)

    class Every(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next = 0

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= self.next:
                self.next += eval_every
                evaluate(self.num_timesteps)

        def _on_step(self) -> bool:
            return True

    model.learn(steps, callback=Every())
    evaluate(model.num_timesteps)
    return records


def table(records: list[dict[str, Any]], eval_every: int) -> str:
    """Success per variant (mean over seeds, sampled / greedy) at each evaluation step, binned to eval_every."""
    rows: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for r in records:
        rows.setdefault(r["variant"], {}).setdefault(round(r["steps"] / eval_every) * eval_every, []).append(r)
    steps = sorted({s for by in rows.values() for s in by})
    header = "| variant | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " |"
    lines = [header, "|---|---|" + "---|" * len(steps)]
    for variant, by in rows.items():
        cells = []
        for s in steps:
            group = by.get(s, [])
            cells.append(
                f"{np.mean([g['sampled'] for g in group]):.2f} / {np.mean([g['greedy'] for g in group]):.2f}"
                if group
                else "-"
            )
        seeds = len({g["seed"] for group in by.values() for g in group})
        lines.append(f"| {variant} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default="default,paper-table2", help=f"Comma-separated, of {list(VARIANTS)}.")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--eval-every", type=int, default=50_000)
    parser.add_argument("--out", type=Path, default=Path("ppo_study.jsonl"))
    parser.add_argument(
        "--vectors", type=Path, help="`onehot`, or an experiment's vectors/<method>.json (default: oracle)."
    )
    args = parser.parse_args()
    unknown = [v for v in args.variants.split(",") if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    records = []
    for variant in args.variants.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            records += train_variant(variant, seed, args.steps, args.eval_every, args.out, args.vectors)
    print("\nsuccess on train instructions, sampled / greedy actions, mean over seeds\n")
    print(table(records, args.eval_every))


if __name__ == "__main__":
    main()
