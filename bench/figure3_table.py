"""The README's Figure 3 table: experiments' success at 0.5M and 1M steps (mean ± the 95% interval over seeds)
beside the paper's CLEVR-Robot Figure 3 (Llama-3.1-8B, three seeds, read from the figure; the oracle from App. C.3),
and optionally the chosen rows drawn in one figure (the paper's layout, one line per method and read).

    .venv/bin/python bench/figure3_table.py bench/results/clevr_fig3_1m
    .venv/bin/python bench/figure3_table.py bench/results/clevr_fig3_1m:oracle,llm-rp \
        bench/results/clevr_pca16_1m --figure like_for_like.png

An argument is an experiment folder, or `folder:method,method` for some of its methods. Each budget reads the
curve's first evaluation at or past it, as `tests/stack/test_readme.py` checks.
"""

import argparse
from pathlib import Path
from typing import Any

from inclet.trainer.config import RunConfig
from inclet.trainer.experiment import ExperimentSpec, plot_figure3
from inclet.trainer.run_folder import read_json

BUDGETS = {"0.5M": 500_000, "1M": 1_000_000}
# method -> (the paper's name, train / test at 0.5M, at 1M); "-" where the paper has no such method.
PAPER = {
    "oracle": ("oracle", ".97 / .97", "1.0 / 1.0"),
    "onehot": ("one-hot", ".91 / .68", ".98 / .70"),
    "sentence": ("BERT", ".70 / .75", ".82 / .82"),
    "llm": ("LLM embedding", ".57 / .57", ".65 / .67"),
    "inclet": ("InCLET", ".90 / .87", ".98 / .93"),
}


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


def table(selected: list[tuple[str, str, dict[str, Any], RunConfig]]) -> str:
    lines = [
        "| result | method | seeds | train at 0.5M | test at 0.5M | train at 1M | test at 1M | the policy reads it | "
        "the paper's name | the paper, 0.5M | the paper, 1M |",
        "|---" * 11 + "|",
    ]
    for folder, method, entry, config in selected:
        points = [next(p for p in entry["curve"] if p["steps"] >= budget) for budget in BUDGETS.values()]
        here = " | ".join(cell(point[split]) for point in points for split in ("train", "test"))
        paper = " | ".join(PAPER.get(method, ("-", "-", "-")))
        lines.append(f"| `{folder}` | `{method}` | {len(entry['seeds'])} | {here} | {reads(config)} | {paper} |")
    return "\n".join(lines)


def figure(selected: list[tuple[str, str, dict[str, Any], RunConfig]], path: Path) -> None:
    """The rows in one figure, each line named by its method and, where it is not read directly, its read."""
    methods = {}
    for _, method, entry, config in selected:
        read = reads(config)
        methods[method if read == "directly" else f"{method}, {read.replace('principal components', 'PCs')}"] = entry
    plot_figure3({"experiment": {"env": selected[0][3].model_dump(mode="json")["env"]}, "methods": methods}, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiments", nargs="+", help="Experiment folders, or folder:method,method.")
    parser.add_argument("--figure", type=Path, help="Also draw the rows in one figure (PNG).")
    args = parser.parse_args()
    selected = [row for argument in args.experiments for row in rows(argument)]
    print(table(selected))
    if args.figure:
        figure(selected, args.figure)
        print(f"\nfigure: {args.figure}")


if __name__ == "__main__":
    main()
