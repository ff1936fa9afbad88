"""The SB3 example (examples/sb3_babyai.py) against the project's own trainer, same method, seed and budget:
the trainer's final policy re-scored on more episodes than its run's evaluations, beside the example's scores.

    python bench/client_vs_trainer.py --run RUNS/<run> --example sb3_babyai.json --episodes 1000 \
        --out bench/results/client/babyai_sb3_vs_trainer.json

`--run`: a finished `inclet-trainer train` folder; `--example`: the `--out` file of the example, run with
`--eval-episodes` as many. The trainer's policy is played by the trainer's own evaluation (tasks in turn, sampled
actions, the run's vector reading); the encoder named by `INCLET_TRAINER_ENCODER_URL` serves the vectors.
"""

import argparse
import json
from pathlib import Path

from stable_baselines3 import PPO

from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import make_vec_env
from inclet.trainer.run.evaluation import EVAL_SEED_OFFSET, evaluate_split
from inclet.trainer.runs.folder import RunPaths, read_json
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.policy_input import policy_vectors


def rescore(run: Path, episodes: int) -> dict[str, dict]:
    """Success per split of the run's final policy over `episodes` episodes (with Wilson 95% intervals)."""
    paths = RunPaths(run)
    config = RunConfig.model_validate(read_json(paths.config))
    provider = policy_vectors(config, TrainerSettings().encoder(config.encoder_url), paths, fit=False)
    model = PPO.load(run / "model.zip", device="cpu")
    declaration = config.declaration
    scores = {}
    for split in ("train", "test"):
        tasks = [t.id for t in declaration.select_tasks(config.tasks) if declaration.instructions(split, t.id)]
        result = evaluate_split(
            model,
            lambda s, n: make_vec_env(config, provider, s, n, autoreset=False),
            split,
            tasks,
            episodes,
            seed=EVAL_SEED_OFFSET + config.seed + 7,  # other episodes than the run's own evaluations
            deterministic=config.eval_deterministic,
        )
        scores[split] = {k: round(result[k], 3) for k in ("success_rate", "ci_low", "ci_high")} | {"episodes": episodes}
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--example", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    example = json.loads(args.example.read_text())
    config = read_json(RunPaths(args.run).config)
    trainer = rescore(args.run, args.episodes)
    figures = {
        "env": config["env"],
        "method": config["method"],
        "seed": config["seed"],
        "steps": config["total_steps"],
        "trainer": trainer,
        "trainer_run_final_evaluation": {
            split: read_json(RunPaths(args.run).final_evaluation)[split]["success_rate"] for split in ("train", "test")
        },
        "sb3_example": {"success": example["success"], "episodes": example["eval_episodes"]},
        "held_out_gap": round(example["success"]["test"] - trainer["test"]["success_rate"], 3),
    }
    print(json.dumps(figures, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
