"""`inclet-trainer experiment`: a grid of methods x seeds on one env at one budget, and the paper's Figure 3.

One folder holds everything: `experiment.json` (the grid), `vectors/<method>.json` (each encoder method's
vectors, fetched once and shared by all its seeds), `runs/<method>-s<seed>/` (ordinary run folders),
`results.json`, `results.md` and `figure3.png`. Starting the same experiment again skips the runs that
succeeded and resumes the others from their checkpoints.
"""

import json
import math
import os
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import ray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from tqdm import tqdm

from inclet.envs.declaration import EnvDeclaration, resolve
from inclet.trainer.config import (
    CHOSEN_METHOD,
    ENV_DESCRIPTION,
    LOCAL_METHODS,
    EnvChoice,
    MethodName,
    RunConfig,
    env_label,
    merge_overrides,
    refuse_owned_fields,
)
from inclet.trainer.env_factory import check_env
from inclet.trainer.run_folder import RunPaths, read_json, write_json
from inclet.trainer.runs import RunState, RunStore
from inclet.trainer.scheduler import FINISHED, RayRuns

# The paper's Figure 3 (the oracle, one-hot, BERT's stand-in, the LLM embedding with and without projection, the
# paper's InCLET), this project's grounded InCLET through the paper's 16-d projection, and the chosen method.
DEFAULT_METHODS: list[MethodName] = [
    "oracle",
    "onehot",
    "sentence",
    "llm",
    "llm-rp",
    "inclet",
    "inclet-grounded",
    CHOSEN_METHOD,
]
DEFAULT_SEEDS = [0, 1, 2]
SPLITS = ("train", "test")
# Two-sided 97.5% quantiles of Student's t by degrees of freedom (a 95% interval of a mean over seeds).
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


class ExperimentMismatch(ValueError):
    """The folder holds a different experiment."""


class ExperimentSpec(BaseModel):
    """The grid; saved as `experiment.json`. `overrides` apply to every run (any `RunConfig` field but those the
    grid's own fields set)."""

    model_config = ConfigDict(extra="forbid")

    env: EnvChoice = Field("clevr_robot", description=ENV_DESCRIPTION)
    methods: list[MethodName] = Field(default_factory=lambda: list(DEFAULT_METHODS), min_length=1)
    seeds: list[int] = Field(default_factory=lambda: list(DEFAULT_SEEDS), min_length=1)
    total_steps: int = Field(gt=0)
    overrides: dict[str, Any] = Field(default_factory=dict)

    @field_validator("overrides")
    @classmethod
    def _no_second_say(cls, value: dict[str, Any]) -> dict[str, Any]:
        owners = {"env": "env", "method": "methods", "total_steps": "total_steps", "seed": "seeds"}
        return refuse_owned_fields(value, owners)

    @model_validator(mode="after")
    def _has_test_split(self) -> "ExperimentSpec":
        if not self.env_declaration.has_test_split:
            raise ValueError(
                f"{self.env_declaration.name} declares no test phrasings: an experiment compares success on "
                "instructions held out of training (train single runs with `inclet-trainer train`)"
            )
        return self

    @property
    def env_declaration(self) -> EnvDeclaration:
        return resolve(self.env)

    def run_config(self, method: str, seed: int, **fields: Any) -> RunConfig:
        # One physics thread, so one CPU, per run: a grid then trains as many runs at once as there are cores, and
        # one run's PPO update overlaps another's physics, where a run given every core waits on its own update
        # (bench/trainer_speed.md). `--set env_threads=N` gives each run N.
        base = {"env": self.env, "method": method, "total_steps": self.total_steps, "seed": seed, "env_threads": 1}
        return RunConfig.model_validate(merge_overrides(merge_overrides(base, self.overrides), fields))

    def grid(self) -> list[tuple[str, int]]:
        return [(m, s) for m in dict.fromkeys(self.methods) for s in dict.fromkeys(self.seeds)]


def _grown(saved: ExperimentSpec, asked: ExperimentSpec, folder: Path) -> ExperimentSpec:
    """The saved grid, resumed as it is or grown by the methods and seeds `asked` adds; any other change (env,
    steps, overrides, or a method or seed left out) is another experiment, which needs a folder of its own."""
    same_runs = (saved.env, saved.total_steps, saved.overrides) == (asked.env, asked.total_steps, asked.overrides)
    if not same_runs or not (set(saved.methods) <= set(asked.methods) and set(saved.seeds) <= set(asked.seeds)):
        raise ExperimentMismatch(
            f"{folder} holds another experiment ({json.dumps(saved.model_dump(mode='json'))}); use a new folder, "
            "or the same grid to resume (more methods or seeds grow it)"
        )
    methods = [*saved.methods, *(m for m in asked.methods if m not in saved.methods)]
    seeds = [*saved.seeds, *(s for s in asked.seeds if s not in saved.seeds)]
    return saved.model_copy(update={"methods": methods, "seeds": seeds})


def run_id(method: str, seed: int) -> str:
    return f"{method}-s{seed}"


class Experiment:
    """An experiment folder: its grid, its runs, its results."""

    def __init__(self, folder: Path, spec: ExperimentSpec | None = None) -> None:
        self.folder = folder
        saved = read_json(folder / "experiment.json")
        if spec is None:
            if saved is None:
                raise ExperimentMismatch(f"{folder} holds no experiment.json: give the grid to start one")
            spec = ExperimentSpec.model_validate(saved)
        elif saved is not None:
            spec = _grown(ExperimentSpec.model_validate(saved), spec, folder)
        for method, seed in spec.grid():
            spec.run_config(method, seed)  # every run's config must validate before anything starts
        if saved is None:  # a new experiment: its declared env must fit before its folder is written
            check_env(spec.run_config(*spec.grid()[0]))
        self.spec = spec
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "experiment.json", spec.model_dump(mode="json"))
        self.store = RunStore(folder / "runs")

    # --- vectors ---------------------------------------------------------------------------------------------

    def vector_path(self, method: str) -> Path:
        return self.folder / "vectors" / f"{method}.json"

    def encoder_methods(self) -> list[str]:
        return [m for m in dict.fromkeys(self.spec.methods) if m not in LOCAL_METHODS]

    def fetch_vectors(self, fetch: Callable[[RunConfig], dict[str, list[float]]]) -> None:
        """Each encoder method's vectors, once for all its seeds (`fetch` asks the encoder for a run's texts)."""
        for method in self.encoder_methods():
            path = self.vector_path(method)
            if path.exists():
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json(path, fetch(self.spec.run_config(method, self.spec.seeds[0])))

    # --- runs --------------------------------------------------------------------------------------------------

    def status(self, method: str, seed: int) -> str | None:
        state = self.store.get(run_id(method, seed))
        return state.status if state else None

    def vector_refs(self) -> dict[str, ray.ObjectRef]:
        """Each encoder method's table, put once into Ray's object store: its runs read it from there, on any node."""
        return {m: ray.put(read_json(self.vector_path(m))) for m in self.encoder_methods()}

    def run(self, runs: RayRuns, log: Callable[[str], None] = print) -> int:
        """Hand every run not yet SUCCEEDED to Ray and wait for them all; returns the number of runs that failed.

        New runs are submitted, failed or stopped ones resumed from their checkpoints; runs still training on a
        cluster from an earlier invocation were adopted by `runs` and are waited for. Ray runs as many at once as
        the cluster's CPUs allow.
        """
        grid = self.spec.grid()
        done = [(m, s) for m, s in grid if self.status(m, s) == "SUCCEEDED"]
        # Seed by seed: a grid stopped part way has every method on its first seeds, a figure already.
        todo = sorted(((m, s) for m, s in grid if (m, s) not in done), key=lambda run: self.spec.seeds.index(run[1]))
        if done:
            log(f"{len(done)} of {len(grid)} runs already succeeded; running the other {len(todo)}")
        vectors = self.vector_refs() if todo else {}
        threads = self.threads_per_run(len(todo), runs.cluster_cpus()["total"], runs.largest_node_cpus())
        for (method, seed), run_threads in zip(todo, threads, strict=True):
            rid = run_id(method, seed)
            state = self.store.get(rid)
            if state is None:
                # Relative to the run folder, which `RunPaths.vector_table` reads it from: no machine path in a
                # folder that may be committed or moved.
                table = os.path.relpath(self.vector_path(method), self.store.dir(rid))
                fields: dict[str, Any] = {"vector_table": table} if method in vectors else {}
                # Not where the user set the threads, nor where every run's reservation is fixed (`run_cpus`):
                # there a shared round's threads would not get the CPUs to run on.
                if "env_threads" not in self.spec.overrides and not runs.run_cpus:
                    fields["env_threads"] = run_threads
                config = runs.connection.resolve(self.spec.run_config(method, seed, **fields))
                runs.submit(config, run_id=rid, vectors=vectors.get(method))
            elif state.status in ("FAILED", "STOPPED"):
                runs.resume(rid, vectors=vectors.get(method))
        total = len(grid) * self.spec.total_steps
        unreported = {run_id(m, s) for m, s in todo}
        with tqdm(total=total, initial=sum(self._steps(m, s) for m, s in grid), unit="step", unit_scale=True) as bar:

            def on_poll(states: list[RunState]) -> None:
                bar.update(max(0, sum(min(s.steps, s.total_steps) for s in states) - bar.n))
                finished = [s for s in states if s.status in FINISHED]
                running = ", ".join(s.id for s in states if s.status == "RUNNING") or "-"
                bar.set_description(f"runs done {len(finished)}/{len(grid)}, training {running}")
                for state in (s for s in finished if s.id in unreported):
                    unreported.discard(state.id)
                    bar.write(f"{state.id}: {state.status}" + (f" ({state.error})" if state.error else ""))

            runs.wait([run_id(m, s) for m, s in grid], on_poll)
        return sum(self.status(m, s) == "FAILED" for m, s in grid)

    @staticmethod
    def threads_per_run(runs: int, cluster_cpus: float, node_cpus: float) -> list[int]:
        """Each run's physics threads, in the order the runs are submitted: one, so that as many runs train at once
        as there are CPUs, but for the runs of a last round that would leave CPUs idle, which share them (at most
        a node's each). 15 runs on 2 CPUs: 14 train two at a time, then the 15th on both CPUs, not beside an
        idle one. A run's trajectories do not depend on its threads."""
        slots = max(1, int(cluster_cpus))
        last_round = runs % slots or slots
        if last_round == slots:
            return [1] * runs
        shared = max(1, min(int(node_cpus), slots // last_round))
        return [1] * (runs - last_round) + [shared] * last_round

    def _steps(self, method: str, seed: int) -> int:
        state = self.store.get(run_id(method, seed))
        return state.steps if state else 0

    # --- results -----------------------------------------------------------------------------------------------

    def evaluations(self, method: str, seed: int) -> list[dict[str, Any]]:
        return read_json(RunPaths(self.store.dir(run_id(method, seed))).evaluations, [])

    def results(self) -> dict[str, Any]:
        """Every evaluation of every run, and per method the success curve and final success over seeds."""
        runs = []
        for method, seed in self.spec.grid():
            records = self.evaluations(method, seed)
            state = self.store.get(run_id(method, seed))
            runs.append(
                {
                    "method": method,
                    "seed": seed,
                    "status": state.status if state else None,
                    # The run's last spell of training (a resumed run's earlier ones are not counted).
                    "started_at": state.started_at if state else None,
                    "finished_at": state.finished_at if state else None,
                    "evaluations": [
                        {"steps": r["steps"], **{s: {k: v for k, v in r[s].items() if k != "per_task"} for s in SPLITS}}
                        for r in records
                    ],
                }
            )
        methods = {}
        for method in dict.fromkeys(self.spec.methods):
            finished = [r for r in runs if r["method"] == method and r["status"] == "SUCCEEDED"]
            methods[method] = {"seeds": [r["seed"] for r in finished], **curve_and_final(finished)}
        return {"experiment": self.spec.model_dump(mode="json"), "methods": methods, "runs": runs}

    def write_results(self) -> dict[str, Path]:
        results = self.results()
        paths = {
            "json": self.folder / "results.json",
            "markdown": self.folder / "results.md",
            "figure": self.folder / "figure3.png",
        }
        write_json(paths["json"], results)
        paths["markdown"].write_text(results_markdown(results))
        plot_figure3(results, paths["figure"])
        return paths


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
    lines += ["", "![Figure 3: success vs steps](figure3.png)", "", "## Curves (mean over seeds)", ""]
    for method, entry in results["methods"].items():
        if entry["curve"]:
            points = ", ".join(
                f"{p['steps']:,}: {p['train']['mean']:.2f}/{p['test']['mean']:.2f}" for p in entry["curve"]
            )
            lines.append(f"- {method} (train/test): {points}")
    lines += ["", *wall_time_lines(results["runs"]), ""]
    return "\n".join(lines)


def wall_time_lines(runs: list[dict[str, Any]]) -> list[str]:
    """When the finished runs trained, and how long each took (its last spell: a resumed run's earlier ones are not
    counted)."""
    timed = [r for r in runs if r["status"] == "SUCCEEDED" and r.get("started_at") and r.get("finished_at")]
    if not timed:
        return []
    spans = {
        run_id(r["method"], r["seed"]): (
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
