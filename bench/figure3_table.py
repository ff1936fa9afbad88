"""The README's comparison tables: experiments' success at two budgets (mean ± the 95% interval over seeds) beside
the paper's figures for the env (Llama-3.1-8B, three seeds, read from the figures), and optionally the chosen rows
drawn in one figure (the paper's layout, one line per method and read).

- CLEVR-Robot: 0.5M and 1M steps, beside the paper's Figure 3 at the same budgets (the oracle from App. C.3).
- FrankaKitchen: 0.2M and 0.3M steps (where the oracle saturates here), beside the paper's Fig. 5 and Fig. 7
  (InCLET and its ablations) at its 4.5M steps.

    .venv/bin/python bench/figure3_table.py bench/results/clevr_fig3_1m
    .venv/bin/python bench/figure3_table.py bench/results/clevr_fig3_1m:oracle,llm-rp \
        bench/results/clevr_pca16_1m --figure like_for_like.png

An argument is an experiment folder, or `folder:method,method` for some of its methods; all of one env. Each
budget reads the curve's first evaluation at or past it, as `tests/stack/test_readme.py` checks.
"""

import argparse
from pathlib import Path
from typing import Any, NamedTuple

from inclet.trainer.run.config import RunConfig, env_label
from inclet.trainer.runs.experiment import ExperimentSpec
from inclet.trainer.runs.experiment_results import plot_figure3
from inclet.trainer.runs.folder import read_json


class Comparison(NamedTuple):
    budgets: tuple[str, ...]  # ours, in millions of steps ("0.5M")
    paper_budgets: tuple[str, ...]
    paper: dict[str, tuple[str, ...]]  # method -> (the paper's name, train / test at each paper budget)


COMPARISONS = {
    "clevr_robot": Comparison(
        ("0.5M", "1M"),
        ("0.5M", "1M"),
        {
            "oracle": ("oracle", ".97 / .97", "1.0 / 1.0"),
            "onehot": ("one-hot", ".91 / .68", ".98 / .70"),
            "sentence": ("BERT", ".70 / .75", ".82 / .82"),
            "llm": ("LLM embedding", ".57 / .57", ".65 / .67"),
            "inclet": ("InCLET", ".90 / .87", ".98 / .93"),
        },
    ),
    # Fig. 7's ablations give train / test; the text calls BERT's and the raw embeddings' scores low (Fig. 5: ~.10).
    "franka_kitchen": Comparison(
        ("0.2M", "0.3M"),
        ("4.5M",),
        {
            "oracle": ("oracle", "not stated"),
            "sentence": ("BERT", "low, not stated"),
            "inclet": ("InCLET", ".95 / .69"),
            "inclet-norp": ("InCLET w/o RP", ".62 / .54"),
            "llm-rp": ("InCLET w/o ICL", ".275 / .265"),
            "llm": ("w/o RP and ICL; raw embedding", ".105 / .102"),
        },
    ),
}


def steps(budget: str) -> int:
    """`0.5M` -> 500,000."""
    return round(float(budget.removesuffix("M")) * 1_000_000)


def _rate(value: float) -> str:
    return f"{value:.2f}".removeprefix("0")


def cell(stat: dict[str, Any]) -> str:
    """`.85 ± .10`: the mean and the 95% interval's half-width (the mean alone with one seed)."""
    return _rate(stat["mean"]) + (f" ± {_rate(stat['ci95'])}" if stat["ci95"] is not None else "")


def reads(config: RunConfig) -> str:
    """How the run's policy reads its task vector."""
    if config.vector_components is not None:
        return f"{config.vector_components} principal components"
    return "linear layer" if config.vector_linear_dim else "directly"


def rows(argument: str) -> list[tuple[str, str, dict[str, Any], RunConfig]]:
    """(folder name, method, its results entry, its run config) for each finished method an argument names."""
    folder, _, names = argument.partition(":")
    results = read_json(Path(folder) / "results.json")
    if results is None:
        raise SystemExit(f"{folder}: no results.json (an experiment folder is expected)")
    spec = ExperimentSpec.model_validate(results["experiment"])
    methods = names.split(",") if names else list(results["methods"])
    unknown = [m for m in methods if m not in results["methods"]]
    if unknown:
        raise SystemExit(f"{folder} has no methods {unknown}; it has {list(results['methods'])}")
    entries = [(m, results["methods"][m]) for m in methods]
    return [(Path(folder).name, m, e, spec.run_config(m, e["seeds"][0])) for m, e in entries if e["seeds"]]


def table(selected: list[tuple[str, str, dict[str, Any], RunConfig]], comparison: Comparison) -> str:
    names = [
        "result", "method", "seeds",
        *(f"{split} at {budget}" for budget in comparison.budgets for split in ("train", "test")),
        "the policy reads it", "the paper's name", *(f"the paper, {budget}" for budget in comparison.paper_budgets),
    ]  # fmt: skip
    lines = ["| " + " | ".join(names) + " |", "|---" * len(names) + "|"]
    missing = ("-",) * (1 + len(comparison.paper_budgets))
    for folder, method, entry, config in selected:
        points = [next(p for p in entry["curve"] if p["steps"] >= steps(budget)) for budget in comparison.budgets]
        here = " | ".join(cell(point[split]) for point in points for split in ("train", "test"))
        paper = " | ".join(comparison.paper.get(method, missing))
        lines.append(f"| `{folder}` | `{method}` | {len(entry['seeds'])} | {here} | {reads(config)} | {paper} |")
    return "\n".join(lines)


def env_of(selected: list[tuple[str, str, dict[str, Any], RunConfig]]) -> str:
    """The one built-in env the rows share."""
    envs = {env_label(config.env) for _, _, _, config in selected}
    if len(envs) != 1:
        raise SystemExit(f"the experiments are of several envs: {sorted(envs)}")
    (env,) = envs
    if env not in COMPARISONS:
        raise SystemExit(f"no paper figures for env {env!r}; known: {sorted(COMPARISONS)}")
    return env


def figure(selected: list[tuple[str, str, dict[str, Any], RunConfig]], env: str, path: Path) -> None:
    """The rows in one figure, each line named by its method and, where it is not read directly, its read."""
    methods = {}
    for _, method, entry, config in selected:
        read = reads(config)
        methods[method if read == "directly" else f"{method}, {read.replace('principal components', 'PCs')}"] = entry
    plot_figure3({"experiment": {"env": env}, "methods": methods}, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiments", nargs="+", help="Experiment folders, or folder:method,method.")
    parser.add_argument("--figure", type=Path, help="Also draw the rows in one figure (PNG).")
    args = parser.parse_args()
    selected = [row for argument in args.experiments for row in rows(argument)]
    env = env_of(selected)
    print(table(selected, COMPARISONS[env]))
    if args.figure:
        figure(selected, env, args.figure)
        print(f"\nfigure: {args.figure}")


if __name__ == "__main__":
    main()
