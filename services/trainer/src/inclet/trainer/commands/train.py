"""`inclet-trainer train`: one run in this process under a progress bar, new or resumed from its folder."""

import argparse
import sys
from typing import Any

from inclet.shared.errors import plain_error
from inclet.trainer.commands.terminal_run import run_in_terminal
from inclet.trainer.commands.usage import EXIT_USAGE, UsageError
from inclet.trainer.run.config import RunConfig, merge_overrides, paper_steps, preset_line
from inclet.trainer.run.envs import check_env
from inclet.trainer.runs.folder import RunPaths, read_json
from inclet.trainer.runs.store import RunBusy, RunStore, run_lock
from inclet.trainer.settings import TrainerSettings


def train_command(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """`inclet-trainer train`: one run in this process; exit status 0 unless it failed (2: bad input, or the run
    is busy; nothing is created then)."""
    try:
        store, run_id, config = _resumed_run(args, overrides) if args.resume else _new_run(settings, args, overrides)
    except (RunBusy, ValueError) as exc:  # pydantic's ValidationError, a declaration that does not fit its env
        print(f"train: {plain_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    print(preset_line(config), flush=True)
    return 0 if run_in_terminal(store, run_id, settings) != "FAILED" else 1


def _new_run(
    settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]
) -> tuple[RunStore, str, RunConfig]:
    base = {"env": args.env, "total_steps": args.steps or paper_steps(args.env), "seed": args.seed}
    base |= {"preset": args.preset} | ({"method": args.method} if args.method else {})
    config = settings.encoder(args.encoder_url).resolve(RunConfig.model_validate(merge_overrides(base, overrides)))
    check_env(config)
    store = RunStore(settings.runs_dir)
    return store, store.create(config).id, config


def _resumed_run(args: argparse.Namespace, overrides: dict[str, Any]) -> tuple[RunStore, str, RunConfig]:
    """The run folder `args.resume` made PENDING again with `overrides` applied (`RunBusy` while another trains it)."""
    paths = RunPaths(args.resume.resolve())
    saved = read_json(paths.config) if paths.root.is_dir() else None
    if not isinstance(saved, dict):
        raise UsageError(f"--resume {args.resume}: not a run folder (no config.json)")
    config = RunConfig.model_validate(merge_overrides(saved, overrides))
    store = RunStore(paths.root.parent)
    with run_lock(paths.root):  # not while a service's worker trains it
        paths.config.write_text(config.model_dump_json(indent=2))
        paths.stop_request.unlink(missing_ok=True)  # an old stop request is not this resume's
        store.update(paths.root.name, status="PENDING", total_steps=config.total_steps)
    return store, paths.root.name, config
