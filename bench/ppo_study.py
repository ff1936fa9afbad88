"""PPO study: variants of the run settings, each trained by the product's own `inclet-trainer experiment`.

A variant is a set of `--set` overrides on the trainer's defaults (`VARIANTS`). The study runs one experiment per
variant in `--out/<variant>/` (resumable: the same command continues each experiment where it stopped), then prints
and writes (`--out/study.md`) train / test success at each evaluation step, mean over seeds, a row per variant.

    .venv/bin/python bench/ppo_study.py --out bench/results/onehot_study --methods onehot \
        --variants default,linear16,train-linear16 --seeds 0,1 --steps 500000
    .venv/bin/python bench/ppo_study.py --out study --methods oracle --variants default,paper-table2 --steps 300000
"""

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

from inclet.trainer.runs.folder import read_json

TALAR = ["n_envs=2", "ppo.learning_rate=3e-4", "ppo.batch_size=512", "ppo.n_minibatches=2", "ppo.ent_coef=0"]
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "paper-table2": ["preset=paper-table2"],
    "talar-code": TALAR,  # the TALAR code's settings: 2 envs x 512, minibatch 512, no entropy bonus
    "lr-3e-4": ["ppo.learning_rate=3e-4"],
    "raw-rewards": ["ppo.normalize_reward=false"],
    "sb3-nets-64x64": ["ppo.pi_layers=[64,64]", "ppo.vf_layers=[64,64]"],  # SB3's default MLP, as TALAR's one-hot
    "wide-256": ["ppo.pi_layers=[256,256]", "ppo.vf_layers=[256,256]"],
    "vector-standardize": ["vector_scaling=standardize"],
    "vector-mlp-64": ["vector_layers=[64]"],
    # How the policy reads the vector: a trainable linear layer for every method, or none.
    "linear16": ["vector_input=linear"],
    "direct": ["vector_input=direct"],
    # The one-hot over the train strings only: an unseen instruction is the zero vector.
    "train-direct": ["vector_input=direct", "onehot_columns=train"],
    "train-linear16": ["vector_input=linear", "onehot_columns=train"],
    # The nets' first layers start at zero on the task vector: every instruction starts from one policy.
    "zero-task-columns": ["task_columns_init=zero"],
    # The same, the task vector's weights learning g times as fast (`task_input_gain`).
    "gain10-zero": ["task_columns_init=zero", "task_input_gain=10"],
    # TALAR's one-hot baseline as its code trains it (SPEC: SB3's default 64x64 MLP, TALAR's PPO settings).
    "talar-onehot": TALAR + ["ppo.pi_layers=[64,64]", "ppo.vf_layers=[64,64]"],
}


def run_variant(name: str, args: argparse.Namespace) -> int:
    command = [str(Path(sys.executable).parent / "inclet-trainer"), "experiment", "--out", str(args.out / name)]
    command += ["--methods", args.methods, "--seeds", args.seeds, "--steps", str(args.steps)]
    if args.encoder_url:
        command += ["--encoder-url", args.encoder_url]
    for override in VARIANTS[name]:
        command += ["--set", override]
    print(" ".join(command[1:]), flush=True)
    with (args.out / f"{name}.log").open("w") as log:
        return subprocess.run(command, stdout=log, stderr=subprocess.STDOUT).returncode


def table(out: Path, variants: list[str]) -> str:
    """Train / test success (mean over seeds) per variant and method at each evaluation step."""
    rows: list[tuple[str, str, dict[int, Any]]] = []
    for name in variants:
        results = read_json(out / name / "results.json")
        for method, entry in (results or {}).get("methods", {}).items():
            # Keyed to the nearest 10k: variants with other rollout sizes evaluate a few hundred steps apart.
            curve = {round(c["steps"], -4): c for c in entry["curve"]}
            rows.append((name, f"{method} ({len(entry['seeds'])} seeds)", curve))
    steps = sorted({s for *_, curve in rows for s in curve})
    lines = ["| variant | method | " + " | ".join(f"{s // 1000}k" for s in steps) + " |"]
    lines.append("|---|---|" + "---|" * len(steps))
    for name, method, curve in rows:
        cells = [f"{c['train']['mean']:.2f} / {c['test']['mean']:.2f}" if (c := curve.get(s)) else "-" for s in steps]
        lines.append(f"| {name} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="Folder of the study: one experiment per variant.")
    parser.add_argument("--variants", default="default", help=f"Comma-separated, of {list(VARIANTS)}.")
    parser.add_argument("--methods", default="oracle", help="Comma-separated methods, trained in every variant.")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--encoder-url", help="A running encoder (default: the experiment starts one if needed).")
    parser.add_argument(
        "--table-only",
        action="store_true",
        help="Print the table of what has been run: `--variants` names folders of `--out`, a variant's or any "
        "experiment's (e.g. one trained longer by `inclet-trainer experiment --out <out>/default_2m`).",
    )
    args = parser.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS and not (args.table_only and (args.out / v).is_dir())]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    failed = [] if args.table_only else [v for v in variants if run_variant(v, args)]
    text = "Train / test success, mean over seeds, at each evaluation step.\n\n" + table(args.out, variants)
    (args.out / "study.md").write_text(text + "\n")
    print(text)
    if failed:
        sys.exit(f"failed variants: {failed} (their logs: {args.out}/<variant>.log)")


if __name__ == "__main__":
    main()
