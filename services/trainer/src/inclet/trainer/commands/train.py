"""`inclet-trainer train`: one run in this process under a progress bar, new or resumed from its folder."""

import argparse
import sys
from typing import Any

from inclet.trainer.commands.terminal_run import run_in_terminal
from inclet.trainer.config import RunConfig, merge_overrides, paper_steps
from inclet.trainer.env_factory import check_env
from inclet.trainer.run_folder import RunPaths, read_json
from inclet.trainer.runs import RunBusy, RunStore, run_lock
from inclet.trainer.settings import TrainerSettings


def train_command(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """`inclet-trainer train`: one run in this process; exit status 0 unless it failed (2: the run is busy)."""
    if args.resume:
        try:
            store, run_id = _resumed_run(args, overrides)
        except RunBusy as exc:
            print(f"train: {exc}", file=sys.stderr)
            return 2
    else:
        try:
            store, run_id = _new_run(settings, args, overrides)
        except ValueError as exc:  # pydantic's ValidationError and a declaration that does not fit its env
            print(f"train: {exc}", file=sys.stderr)
            return 2
    return 0 if run_in_terminal(store, run_id, settings) != "FAILED" else 1


def _new_run(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> tuple[RunStore, str]:
    base = {
        "env": args.env,
        "method": args.method,
        "total_steps": args.steps or paper_steps(args.env),
        "seed": args.seed,
    }
    if args.preset:
        base["preset"] = args.preset
    config = settings.encoder(args.encoder_url).resolve(RunConfig.model_validate(merge_overrides(base, overrides)))
    check_env(config)
    store = RunStore(settings.runs_dir)
    return store, store.create(config).id


def _resumed_run(args: argparse.Namespace, overrides: dict[str, Any]) -> tuple[RunStore, str]:
    """The run folder `args.resume` made PENDING again with `overrides` applied (`RunBusy` while another trains it)."""
    paths = RunPaths(args.resume.resolve())
    store = RunStore(paths.root.parent)
    config = RunConfig.model_validate(merge_overrides(read_json(paths.config), overrides))
    with run_lock(paths.root):  # not while a service's worker trains it
        paths.config.write_text(config.model_dump_json(indent=2))
        paths.stop_request.unlink(missing_ok=True)  # an old stop request is not this resume's
        store.update(paths.root.name, status="PENDING", total_steps=config.total_steps)
    return store, paths.root.name
