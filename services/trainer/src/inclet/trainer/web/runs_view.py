"""What the runs pages show beside a run's status: its success curve, and the experiment folders and their
results tables."""

from pathlib import Path
from typing import Any

from inclet.trainer.runs.folder import RunPaths, read_json

SPLITS = ("train", "test")
ACTIVE = ("PENDING", "RUNNING")


def curve(run_dir: Path) -> dict[str, list[float]]:
    """Success on train and test instructions at each evaluation so far (uPlot's columns)."""
    records = read_json(RunPaths(run_dir).evaluations, [])
    return {
        "steps": [r["steps"] for r in records],
        **{split: [r[split]["success_rate"] for r in records] for split in SPLITS},
    }


def experiment_folders(root: Path) -> list[str]:
    """Folders under `root` (one or two levels down) holding an experiment.json, as paths relative to it."""
    found = [*root.glob("*/experiment.json"), *root.glob("*/*/experiment.json")]
    return sorted(str(p.parent.relative_to(root)) for p in found)


def experiment_folder(root: Path, name: str) -> Path | None:
    """The experiment folder `name` names, or None: only a folder `experiment_folders` lists is served."""
    return root / name if name in experiment_folders(root) else None


def _cell(stat: dict[str, Any]) -> str:
    if stat.get("mean") is None:
        return "-"
    ci = f" (95% CI ±{stat['ci95']:.2f})" if stat.get("ci95") is not None else ""
    return f"{stat['mean']:.2f} ± {stat['std']:.2f}{ci}"


def experiment_results(folder: Path) -> dict[str, Any]:
    """The grid and one row per method (seeds done, steps, final train and test success) from results.json;
    no rows while the experiment has not written it yet."""
    spec = read_json(folder / "experiment.json", {})
    results = read_json(folder / "results.json", {"methods": {}})
    rows = [
        {
            "method": method,
            "seeds": f"{len(entry['seeds'])}/{len(spec.get('seeds', []))}",
            "steps": entry["final"].get("steps", 0),
            **{split: _cell(entry["final"][split]) for split in SPLITS},
        }
        for method, entry in results["methods"].items()
    ]
    return {"spec": spec, "rows": rows, "figure": (folder / "figure3.png").exists()}
