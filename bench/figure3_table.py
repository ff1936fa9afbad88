"""The README's Figure 3 table: an experiment's success at 0.5M and 1M steps (mean ± the 95% interval over seeds)
beside the paper's CLEVR-Robot Figure 3 (Llama-3.1-8B, three seeds, read from the figure; the oracle from App. C.3).

    .venv/bin/python bench/figure3_table.py bench/results/clevr_fig3_1m

Each budget reads the curve's first evaluation at or past it, as `tests/stack/test_readme.py` checks.
"""

import argparse
from pathlib import Path
from typing import Any

from inclet.trainer.config import RunConfig
from inclet.trainer.experiment import ExperimentSpec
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


def table(folder: Path) -> str:
    results = read_json(folder / "results.json")
    spec = ExperimentSpec.model_validate(results["experiment"])
    lines = [
        "| result | method | seeds | train at 0.5M | test at 0.5M | train at 1M | test at 1M | the policy reads it | "
        "the paper's name | the paper, 0.5M | the paper, 1M |",
        "|---" * 11 + "|",
    ]
    for method, entry in results["methods"].items():
        if not entry["seeds"]:
            continue
        points = [next(p for p in entry["curve"] if p["steps"] >= budget) for budget in BUDGETS.values()]
        here = " | ".join(cell(point[split]) for point in points for split in ("train", "test"))
        paper = " | ".join(PAPER.get(method, ("-", "-", "-")))
        read = reads(spec.run_config(method, entry["seeds"][0]))
        lines.append(f"| `{folder.name}` | `{method}` | {len(entry['seeds'])} | {here} | {read} | {paper} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="An experiment folder (its results.json).")
    print(table(parser.parse_args().folder))


if __name__ == "__main__":
    main()
