"""`inclet-trainer experiment`: a grid of methods x seeds on one env at one budget, and the paper's Figure 3.

One folder holds everything: `experiment.json` (the grid), `vectors/<method>.json` (each encoder method's
vectors, fetched once and shared by all its seeds), `runs/<method>-s<seed>/` (ordinary run folders),
`results.json`, `results.md` and `figure3.png`. Starting the same experiment again skips the runs that
succeeded and resumes the others from their checkpoints.
"""

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from inclet.envs.declaration import EnvDeclaration, resolve
from inclet.trainer.outputs.terminal import progress
from inclet.trainer.run.config import (
    DEFAULT_PRESET,
    ENV_DESCRIPTION,
    LOCAL_METHODS,
    PRESETS,
    EnvChoice,
    MethodName,
    RunConfig,
    merge_overrides,
    preset_name,
    refuse_owned_fields,
)
from inclet.trainer.run.envs import check_env
from inclet.trainer.runs.experiment_results import SPLITS, curve_and_final, hard_final, plot_figure3, results_markdown
from inclet.trainer.runs.folder import RunPaths, read_json, write_json
from inclet.trainer.runs.ray_runs import FINISHED, RayRuns
from inclet.trainer.runs.store import RunState, RunStore

# The paper's Figure 3 (the oracle, one-hot, BERT's stand-in, the LLM embedding with and without projection, the
# paper's InCLET) and this project's grounded InCLET through the paper's 16-d projection; a grid that names no
# methods adds its preset's method (`default_methods`).
FIGURE3_METHODS: list[MethodName] = [
    "oracle",
    "onehot",
    "sentence",
    "llm",
    "llm-rp",
    "inclet",
    "inclet-grounded",
]
DEFAULT_SEEDS = [0, 1, 2]


def default_methods(preset: str) -> list[str]:
    """The grid of an experiment that names no methods: Figure 3's, then the preset's own method."""
    name = preset_name(preset)
    method = PRESETS[name].method if name in PRESETS else PRESETS[DEFAULT_PRESET].method  # a bad name: refused later
    return list(dict.fromkeys([*FIGURE3_METHODS, method]))


class ExperimentMismatch(ValueError):
    """The folder holds a different experiment."""


class ExperimentSpec(BaseModel):
    """The grid; saved as `experiment.json`. `overrides` apply to every run (any `RunConfig` field but those the
    grid's own fields set)."""

    model_config = ConfigDict(extra="forbid")

    env: EnvChoice = Field("clevr_robot", description=ENV_DESCRIPTION)
    methods: list[MethodName] = Field(
        min_length=1, description="Methods to train; unset: the paper's Figure 3 and the preset's method."
    )
    seeds: list[int] = Field(default_factory=lambda: list(DEFAULT_SEEDS), min_length=1)
    total_steps: int = Field(gt=0)
    overrides: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _default_methods(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("methods") is None:
            overrides = data.get("overrides") if isinstance(data.get("overrides"), dict) else {}
            data = {**data, "methods": default_methods(overrides.get("preset", DEFAULT_PRESET))}
        return data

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
        with progress(
            total=total, initial=sum(self._steps(m, s) for m, s in grid), unit="step", unit_scale=True
        ) as bar:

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
                    "id": run_id(method, seed),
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
                    "hard_phrasings": read_json(RunPaths(self.store.dir(run_id(method, seed))).hard_phrasings),
                }
            )
        methods = {}
        for method in dict.fromkeys(self.spec.methods):
            finished = [r for r in runs if r["method"] == method and r["status"] == "SUCCEEDED"]
            methods[method] = {"seeds": [r["seed"] for r in finished], **curve_and_final(finished),
                               **hard_final(finished)}  # fmt: skip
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
