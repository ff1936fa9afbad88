"""`inclet-trainer experiment`: a grid of runs on Ray, resumable by its folder, then its results and Figure 3."""

import argparse
import sys
from typing import Any

from inclet.client import EncoderError
from inclet.shared.errors import plain_error
from inclet.trainer.commands.encoder_process import encoder_unless_given
from inclet.trainer.commands.fetch_vectors import fetch_vectors
from inclet.trainer.commands.usage import EXIT_USAGE
from inclet.trainer.run.config import paper_steps
from inclet.trainer.runs.experiment import Experiment, ExperimentSpec
from inclet.trainer.runs.ray_runs import RayRuns, check_reachable, cluster_address
from inclet.trainer.settings import TrainerSettings


def experiment_command(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """`inclet-trainer experiment`: the grid, resumable by its folder, then results.{json,md} and figure3.png."""
    if args.results_only:
        return _write_results_only(args, overrides)
    check_reachable(cluster_address(settings))  # before minutes of encoding
    try:
        experiment = _open(args, overrides)
    except ValueError as exc:  # a bad grid, or the folder holds another experiment (`ExperimentMismatch`)
        print(f"experiment: {plain_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    spec = experiment.spec
    grid = f"{spec.methods} x seeds {spec.seeds}, {spec.total_steps:,} steps each"
    preset = spec.run_config(*spec.grid()[0]).preset
    print(f"experiment {args.out}: {spec.env_declaration.name}, {grid}, preset {preset}")
    # An env with open instructions meets new ones while its runs train: they ask the encoder then.
    missing = any(not experiment.vector_path(m).exists() for m in experiment.encoder_methods())
    needs_encoder = missing or (spec.env_declaration.open and bool(experiment.encoder_methods()))
    with encoder_unless_given(args.encoder_url, args.out / "encoder.log", needs_encoder, {}) as started:
        connection = settings.encoder(started or args.encoder_url)
        try:
            experiment.fetch_vectors(lambda config: fetch_vectors(config, connection))
        except EncoderError as exc:
            print(f"the encoder failed: {exc}", file=sys.stderr)
            return 1
        runs = RayRuns(experiment.store, connection, settings)
        try:
            failed = experiment.run(runs, log=print)
        except KeyboardInterrupt:  # Ctrl-C: close() checkpoints and stops the runs of a local Ray
            print(f"\nstopped; the same command resumes the experiment in {args.out}", file=sys.stderr)
            return 130
        finally:
            runs.close()
    paths = experiment.write_results()
    print(f"results: {paths['markdown'].resolve()}\nfigure: {paths['figure'].resolve()}")
    return 1 if failed else 0


def _write_results_only(args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """The results of an experiment folder as it stands: read, never trained or changed but for its results."""
    given = (args.env, args.methods, args.seeds, args.steps)
    if overrides or args.preset or any(v is not None for v in given):
        problem = "this command names a grid"
    elif not (args.out / "experiment.json").exists():
        problem = f"{args.out} holds no experiment.json"
    elif not any(p.is_dir() for p in (args.out / "runs").glob("*")):
        problem = f"{args.out} holds no run folders, so its results stay as they are"
    else:
        problem = None
    if problem:
        print(f"experiment: --results-only reads an experiment folder's runs; {problem}", file=sys.stderr)
        return EXIT_USAGE
    experiment = Experiment(args.out)
    paths = experiment.write_results()
    done = sum(experiment.status(m, s) == "SUCCEEDED" for m, s in experiment.spec.grid())
    print(f"{done} of {len(experiment.spec.grid())} runs finished\nresults: {paths['markdown'].resolve()}")
    return 0


def _open(args: argparse.Namespace, overrides: dict[str, Any]) -> Experiment:
    """The experiment in `args.out`: the saved one when the command names no grid, else the grid it names."""
    if args.preset:
        overrides = {**overrides, "preset": args.preset}
    given = {"env": args.env, "methods": args.methods, "seeds": args.seeds, "total_steps": args.steps}
    grid: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    if overrides:
        grid["overrides"] = overrides
    resuming = (args.out / "experiment.json").exists() and not grid
    if not resuming:
        grid.setdefault("total_steps", paper_steps(grid.get("env")))
    return Experiment(args.out, None if resuming else ExperimentSpec.model_validate(grid))
