"""The run report: a markdown summary of the final evaluation, a learning-curve PNG (success vs steps) and the
clips of two episodes rendered after training (`episodes.render_clips`)."""

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from inclet.trainer.run.config import env_label  # noqa: E402
from inclet.trainer.runs.folder import RunPaths, read_json  # noqa: E402


@dataclass(frozen=True)
class Reference:
    """Success another policy reached (measured once, stated with its command and date), shown beside a run's."""

    label: str
    command: str
    date: str
    seeds: int
    success: dict[int, tuple[float, float]]  # evaluation step -> (train, test) mean success over seeds

    @classmethod
    def from_experiment(cls, results: Path, method: str, label: str, date: str) -> "Reference":
        """`method`'s mean curve in an experiment's `results.json` (KeyError when the experiment lacks it), and the
        command that ran the experiment, rebuilt from the grid the file records."""
        data = read_json(results)
        entry = data["methods"][method]
        success = {c["steps"]: (c["train"]["mean"], c["test"]["mean"]) for c in entry["curve"]}
        command = experiment_command(data["experiment"])
        return cls(label=label, command=command, date=date, seeds=len(entry["seeds"]), success=success)

    @classmethod
    def from_file(cls, path: Path, method: str) -> list["Reference"]:
        """The references a references file lists (`{"references": [{label, results, method, measured}]}`, each
        `results` an experiment's `results.json` relative to the file), but those of `method` itself."""
        if not path.is_file():
            raise ValueError(f"no references file {path}")
        data = read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("references"), list):
            raise ValueError(f"{path} is not a references file: no 'references' list")
        try:
            return [
                cls.from_experiment(path.parent / entry["results"], entry["method"], entry["label"], entry["measured"])
                for entry in data["references"]
                if entry["method"] != method
            ]
        except (KeyError, TypeError, OSError, ValueError) as exc:
            raise ValueError(f"{path}: a reference it lists cannot be read ({type(exc).__name__}: {exc})") from None

    def nearest(self, steps: int) -> tuple[int, tuple[float, float]]:
        step = min(self.success, key=lambda s: abs(s - steps))
        return step, self.success[step]


def experiment_command(grid: dict[str, Any]) -> str:
    """The `inclet-trainer experiment` arguments of a grid (an `experiment.json`), without its `--out`."""
    words = ["inclet-trainer experiment", f"--env {env_label(grid['env'])}", f"--methods {','.join(grid['methods'])}"]
    words += [f"--seeds {','.join(map(str, grid['seeds']))}", f"--steps {grid['total_steps']}"]
    words += [f"--set {key}={_cli_value(value)}" for key, value in _flat(grid.get("overrides", {}))]
    return " ".join(words)


def _cli_value(value: Any) -> str:
    """A value as `--set` reads it: JSON, a bare word for a string (what a shell leaves of `"linear"`)."""
    return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))


def _flat(overrides: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested overrides as the dotted keys `--set` takes (`{"ppo": {"ent_coef": 0}}` -> `ppo.ent_coef`)."""
    pairs: list[tuple[str, Any]] = []
    for key, value in overrides.items():
        if isinstance(value, dict):
            pairs += _flat(value, f"{prefix}{key}.")
        else:
            pairs.append((f"{prefix}{key}", value))
    return pairs


SPLIT_LABEL = {"train": "train instructions (seen)", "test": "test instructions (unseen)"}


def plot_learning_curve(records: list[dict[str, Any]], path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    steps = [r["steps"] for r in records]
    for split, colour in (("train", "tab:blue"), ("test", "tab:orange")):
        if split not in records[0]:  # an env with open instructions has no test split
            continue
        rate = [r[split]["success_rate"] for r in records]
        ax.plot(steps, rate, marker="o", color=colour, label=SPLIT_LABEL[split])
        ax.fill_between(
            steps,
            [r[split]["ci_low"] for r in records],
            [r[split]["ci_high"] for r in records],
            color=colour,
            alpha=0.15,
        )
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _pct(result: dict[str, Any]) -> str:
    return f"{100 * result['success_rate']:.1f}% [{100 * result['ci_low']:.1f}, {100 * result['ci_high']:.1f}]"


def write_report(run_dir: Path, extra: dict[str, str] | None = None, references: Sequence[Reference] = ()) -> Path:
    """`report.md` and `learning_curve.png` in `run_dir`, from its config and evaluations.

    With `references`, a table puts the run's final success beside each reference's at the nearest budget.
    """
    paths = RunPaths(run_dir)
    config = read_json(paths.config)
    records = read_json(paths.evaluations, [])
    final = read_json(paths.final_evaluation) or (records[-1] if records else None)
    title = f"{env_label(config['env'])} / {config['method']} / seed {config['seed']}"
    if records:
        plot_learning_curve(records, paths.learning_curve, title)
    lines = [f"# Training report: {title}", "", *_settings_lines(config, final, extra or {})]
    if final:
        lines += _final_lines(final)
        if references:
            lines += _reference_lines(config["method"], final, references)
        lines += _per_task_lines(final)
    traffic = (read_json(paths.status) or {}).get("encoder_traffic")
    if traffic:
        lines += _traffic_lines(traffic)
    if records:
        lines += _curve_lines(records, paths.learning_curve.name)
    clips = read_json(paths.clips)
    if clips is not None:
        lines += _clip_lines(clips)
    paths.report.write_text("\n".join(lines))
    return paths.report


def _settings_lines(config: dict[str, Any], final: dict[str, Any] | None, extra: dict[str, str]) -> list[str]:
    """The caller's facts (`extra`), then the run's method, budget and PPO settings."""
    encoder, ppo = config["encoder"], config["ppo"]
    return [
        *(f"- {k}: {v}" for k, v in extra.items()),
        f"- method: {config['method']} (k {encoder['k']}, n {encoder['n']}, seed {encoder['seed']}), "
        f"tasks: {', '.join(config['tasks']) if config['tasks'] else 'all'}",
        f"- steps: {final['steps'] if final else 0} of {config['total_steps']} "
        f"({config['n_envs']} envs, rollout {ppo['batch_size'] * ppo['n_minibatches']})",
        f"- PPO: lr {ppo['learning_rate']}, minibatch {ppo['batch_size']}, "
        f"entropy {ppo['ent_coef']}, nets {ppo['pi_layers']} tanh",
        "",
    ]


def _final_lines(final: dict[str, Any]) -> list[str]:
    return [
        f"## Final evaluation ({final['train']['episodes']} episodes per split, 95% Wilson interval)",
        "",
        "| split | success rate | mean return |",
        "|---|---|---|",
        *(f"| {SPLIT_LABEL[s]} | {_pct(final[s])} | {final[s]['mean_return']:.1f} |" for s in _splits(final)),
    ]


def _splits(record: dict[str, Any]) -> list[str]:
    """The splits an evaluation has: train, and test unless the env has open instructions."""
    return [s for s in ("train", "test") if s in record]


def _reference_lines(method: str, final: dict[str, Any], references: Sequence[Reference]) -> list[str]:
    """The run's final success beside each reference's at the nearest budget, and where each comes from."""
    lines = [
        "",
        "### Beside other policies at the same budget",
        "",
        "| policy | steps | train success | test success |",
        "|---|---|---|---|",
        f"| {method} (this run) | {final['steps']:,} | {100 * final['train']['success_rate']:.1f}% "
        f"| {100 * final['test']['success_rate']:.1f}% |",
    ]
    notes = []
    for reference in references:
        step, (train, test) = reference.nearest(final["steps"])
        lines.append(f"| {reference.label} | {step:,} | {100 * train:.1f}% | {100 * test:.1f}% |")
        notes.append(
            f"- {reference.label}: mean of {reference.seeds} seeds, measured {reference.date} with "
            f"`{reference.command}`."
        )
    return [*lines, "", *notes]


def _per_task_lines(final: dict[str, Any]) -> list[str]:
    per_task = {s: final[s]["per_task"] for s in _splits(final)}
    task_ids = dict.fromkeys(t for tasks in per_task.values() for t in tasks)  # a held-out task: test only
    if not task_ids:
        return []
    lines = ["", "### Per task", "", "| task | train success | test success |", "|---|---|---|"]
    for task_id in task_ids:
        cells = [_pct(per_task[s][task_id]) if task_id in per_task.get(s, {}) else "-" for s in ("train", "test")]
        lines.append(f"| {task_id} | {cells[0]} | {cells[1]} |")
    return [*lines, ""]


def _traffic_lines(traffic: dict[str, Any]) -> list[str]:
    deferred = traffic.get("deferred", 0)  # older traffic records have neither `deferred` nor `waited_s`
    redrawn = (
        f" {deferred} episodes redrawn while their instruction was fetched in the background "
        f"({traffic['background_s']:.1f} s of requests the rollouts did not wait for)."
        if deferred
        else ""
    )
    waited = traffic.get("waited_s")
    phases = (
        f": {waited['before_training']:.1f} before training, {waited['rollouts']:.1f} in rollouts, "
        f"{waited['evaluations']:.1f} in evaluations"
        if waited
        else ""
    )
    return [
        "## Encoder traffic",
        "",
        f"{traffic['distinct']} distinct instructions in hand; {traffic['instructions']} sent in "
        f"{traffic['requests']} requests ({traffic['computed']} computed, {traffic['encoder_cache_hits']} from the "
        f"encoder's cache), {traffic['seconds']:.1f} s waited{phases} (slowest request {traffic['slowest_s']:.1f} s); "
        f"{traffic['lookups']} vector lookups by episodes.{redrawn}",
        "",
    ]


def _curve_lines(records: list[dict[str, Any]], figure: str) -> list[str]:
    return [
        "## Learning curve",
        "",
        f"![success rate vs steps]({figure})",
        "",
        "| steps | train success | test success |",
        "|---|---|---|",
        *(f"| {r['steps']} | {_pct(r['train'])} | {_pct(r['test']) if 'test' in r else '-'} |" for r in records),
        "",
    ]


def _clip_lines(record: dict[str, Any]) -> list[str]:
    """The episode clips, or the one line that says why there are none."""
    if not record["clips"]:
        return ["## Episodes", "", f"No clips: {record['error']}", ""]
    lines = [
        "## Episodes",
        "",
        f"The final policy on one train and one test instruction (seed {record['seed']}, as it plays in evaluation; "
        f"rendered after training in {record['seconds']:.1f} s):",
        "",
    ]
    for clip in record["clips"]:
        steps = clip["frames"] - 1
        outcome = f"success after {steps} steps" if clip["success"] else f"no success in {steps} steps"
        lines += [
            f'- {SPLIT_LABEL[clip["split"]]}: "{clip["instruction"]}" (task `{clip["task"]}`), {outcome}',
            "",
            f"  ![{clip['split']} episode]({clip['file']})",
            "",
        ]
    return lines
