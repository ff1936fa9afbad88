"""An experiment's statistics and figures: success over seeds with 95% intervals, its results.md and the
paper's Figure 3 layout."""

import math
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from inclet.trainer.outputs.intervals import BASELINE, difference_text, wilson_interval
from inclet.trainer.run.config import (
    env_label,
)

# The paper's Figure 3 (the oracle, one-hot, BERT's stand-in, the LLM embedding with and without projection, the
# paper's InCLET), this project's grounded InCLET through the paper's 16-d projection, and the chosen method.

SPLITS = ("train", "test")
# Two-sided 97.5% quantiles of Student's t by degrees of freedom (a 95% interval of a mean over seeds).
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def mean_std_ci(values: list[float]) -> dict[str, float | int | None]:
    """Mean, sample std and the 95% t-interval half-width over seeds (None with one seed)."""
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "ci95": None}
    mean = float(np.mean(values))
    if n == 1:
        return {"n": 1, "mean": mean, "std": 0.0, "ci95": None}
    std = float(np.std(values, ddof=1))
    return {"n": n, "mean": mean, "std": std, "ci95": _T975.get(n - 1, 1.96) * std / math.sqrt(n)}


def curve_and_final(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Success per evaluation step (steps every run reached) and at each run's last evaluation."""
    if not runs:
        return {"curve": [], "final": {s: mean_std_ci([]) for s in SPLITS}}
    by_steps = [{e["steps"]: e for e in r["evaluations"]} for r in runs]
    common = sorted(set.intersection(*(set(b) for b in by_steps)))
    curve = [
        {"steps": steps, **{s: mean_std_ci([b[steps][s]["success_rate"] for b in by_steps]) for s in SPLITS}}
        for steps in common
    ]
    last = [r["evaluations"][-1] for r in runs if r["evaluations"]]
    final = {s: mean_std_ci([e[s]["success_rate"] for e in last]) for s in SPLITS}
    final["steps"] = min(e["steps"] for e in last) if last else 0
    return {"curve": curve, "final": final}


def hard_final(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Over the runs that evaluated the hard-phrasings split (`eval_hard_part`): per class and over all classes,
    success mean +- std over seeds with the t-interval, and every episode pooled with its Wilson interval; told the
    hard phrasings (`classes`) and, on the same episodes, the env's own (`own`)."""
    done = [r["hard_phrasings"] for r in runs if r.get("hard_phrasings")]
    if not done:
        return {}
    out: dict[str, Any] = {"part": done[0]["part"]}
    for key in ("classes", "own"):
        out[key] = {kind: _pooled([h[key][kind] for h in done]) for kind in done[0][key]}
        per_run = [[x for r in h[key].values() for x in r["successes"]] for h in done]
        out[key]["all"] = _pooled([{"success_rate": float(np.mean(s)), "successes": s} for s in per_run])
        out[key]["all"]["successes"] = [x for s in per_run for x in s]  # run by run: the pairs of a difference
    return {"hard_phrasings": out}


def _pooled(per_run: list[dict[str, Any]]) -> dict[str, Any]:
    """One class's success over runs: mean +- std of the runs' rates, and every episode pooled (Wilson)."""
    episodes = [s for r in per_run for s in r["successes"]]
    low, high = wilson_interval(sum(episodes), len(episodes))
    return {**mean_std_ci([r["success_rate"] for r in per_run]), "episodes": len(episodes),
            "pooled": float(np.mean(episodes)), "pooled_ci": [low, high]}  # fmt: skip


def _cell(stat: dict[str, Any]) -> str:
    if stat["mean"] is None:
        return "-"
    ci = f", 95% CI +-{stat['ci95']:.2f}" if stat["ci95"] is not None else ""
    return f"{stat['mean']:.2f} +- {stat['std']:.2f}{ci}"


def results_markdown(results: dict[str, Any]) -> str:
    spec = results["experiment"]
    lines = [
        f"# Experiment: {env_label(spec['env'])}, {spec['total_steps']:,} steps per run",
        "",
        f"Methods {', '.join(spec['methods'])}; seeds {', '.join(map(str, spec['seeds']))}. Success rate at each "
        "run's final evaluation: mean +- std over seeds, and the 95% t-interval of the mean.",
        "",
        "| method | seeds done | steps | train success | test success |",
        "|---|---|---|---|---|",
    ]
    for method, entry in results["methods"].items():
        final = entry["final"]
        lines.append(
            f"| {method} | {len(entry['seeds'])}/{len(spec['seeds'])} | {final.get('steps', 0):,} | "
            f"{_cell(final['train'])} | {_cell(final['test'])} |"
        )
    lines += _hard_lines(results["methods"])
    lines += ["", "![Figure 3: success vs steps](figure3.png)", "", "## Curves (mean over seeds)", ""]
    for method, entry in results["methods"].items():
        if entry["curve"]:
            points = ", ".join(
                f"{p['steps']:,}: {p['train']['mean']:.2f}/{p['test']['mean']:.2f}" for p in entry["curve"]
            )
            lines.append(f"- {method} (train/test): {points}")
    lines += ["", *wall_time_lines(results["runs"]), ""]
    return "\n".join(lines)


def _hard_lines(methods: dict[str, Any]) -> list[str]:
    """The hard-phrasings table, where runs evaluated it: per class, mean +- std over seeds (t-interval), and all
    episodes pooled with the Wilson interval; each method told the hard phrasings, then its env's own phrasings on
    the same episodes."""
    hard = {m: e["hard_phrasings"] for m, e in methods.items() if e.get("hard_phrasings")}
    if not hard:
        return []
    first = next(iter(hard.values()))
    kinds = list(first["classes"])
    lines = ["", f"## Hard phrasings ({first['part']} part): the policy told phrasings whose words do not name the "
             "task", "", "Per class: success mean +- std over seeds, 95% CI of the mean; `all`: every class, and "
             "its episodes pooled with the 95% Wilson interval. `own phrasings`: the same episodes (tasks, seeds) "
             "told a phrasing of the env's own catalogue.", "",
             f"The differences are paired, episode by episode (95% bootstrap interval): `minus own`, the hard "
             f"phrasings' success minus the same episodes' told the env's own; `minus {BASELINE}`, a method's minus "
             f"`{BASELINE}`'s on the same episodes.", "",
             f"| method | told | {' | '.join(kinds)} | all, pooled | minus own | minus `{BASELINE}` |",
             "|---" * (len(kinds) + 5) + "|"]  # fmt: skip
    for method, entry in hard.items():
        for key, told in (("classes", "hard phrasings"), ("own", "own phrasings")):
            cells = " | ".join(_cell(entry[key][k]) for k in kinds)
            pooled = entry[key]["all"]
            low, high = pooled["pooled_ci"]
            own = _difference(pooled, entry["own"]["all"]) if key == "classes" else "-"
            versus = _difference(pooled, hard[BASELINE][key]["all"]) if BASELINE in hard and method != BASELINE else "-"
            lines.append(f"| {method} | {told} | {cells} | {pooled['pooled']:.2f} [{low:.2f}, {high:.2f}] | {own} | "
                         f"{versus} |")  # fmt: skip
    return lines


def _difference(a: dict[str, Any], b: dict[str, Any]) -> str:
    """`a`'s pooled success minus `b`'s over the same episodes, with its paired 95% interval; '-' where the
    episodes differ (other seeds)."""
    if len(a.get("successes", [])) != len(b.get("successes", [])) or not a.get("successes"):
        return "-"
    return difference_text(a["successes"], b["successes"])


def wall_time_lines(runs: list[dict[str, Any]]) -> list[str]:
    """When the finished runs trained, and how long each took (its last spell: a resumed run's earlier ones are not
    counted)."""
    timed = [r for r in runs if r["status"] == "SUCCEEDED" and r.get("started_at") and r.get("finished_at")]
    if not timed:
        return []
    spans = {
        r["id"]: (
            datetime.fromisoformat(r["started_at"]),
            datetime.fromisoformat(r["finished_at"]),
        )
        for r in timed
    }
    first, last = min(s for s, _ in spans.values()), max(f for _, f in spans.values())
    each = ", ".join(f"{name} {(f - s).total_seconds() / 60:.1f}" for name, (s, f) in spans.items())
    return [
        "## Wall time",
        "",
        f"{len(timed)} finished runs trained from {first:%Y-%m-%d %H:%M} to {last:%Y-%m-%d %H:%M} UTC "
        f"({(last - first).total_seconds() / 3600:.2f} h, pauses included). Minutes per run: {each}.",
    ]


def plot_figure3(results: dict[str, Any], path: Path) -> dict[str, list[str]]:
    """The paper's Figure 3 layout: train and test panels, success vs steps, mean over seeds +- std shaded.

    Returns each panel's title with the labels of its lines.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120, sharey=True)
    for ax, split in zip(axes, SPLITS, strict=True):
        for i, (method, entry) in enumerate(results["methods"].items()):
            if not entry["curve"]:
                continue
            steps = np.array([p["steps"] for p in entry["curve"]])
            mean = np.array([p[split]["mean"] for p in entry["curve"]])
            std = np.array([p[split]["std"] for p in entry["curve"]])
            colour = f"C{i}"
            ax.plot(steps, mean, color=colour, label=f"{method} (n={len(entry['seeds'])})")
            ax.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=colour, alpha=0.2)
        ax.set_title(f"{split} instructions" + (" (unseen)" if split == "test" else ""))
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{env_label(results['experiment']['env'])}: success rate, mean +- std over seeds")
    fig.tight_layout()
    fig.savefig(path)
    panels = {ax.get_title(): [line.get_label() for line in ax.get_lines()] for ax in axes}
    plt.close(fig)
    return panels
