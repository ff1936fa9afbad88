"""`inclet-trainer main`, the main job: encoder up -> vectors -> PPO on CLEVR-Robot -> evaluation -> report."""

import argparse
import sys
import time
from typing import Any

from inclet.client import EncoderError
from inclet.shared.errors import plain_error
from inclet.trainer.commands.encoder_process import encoder_unless_given
from inclet.trainer.commands.fetch_vectors import fetch_vectors
from inclet.trainer.commands.terminal_run import run_in_terminal
from inclet.trainer.commands.usage import EXIT_USAGE
from inclet.trainer.outputs.report import Reference, write_report
from inclet.trainer.run.config import LOCAL_METHODS, RunConfig, merge_overrides, preset_line
from inclet.trainer.runs.folder import RunPaths, read_json
from inclet.trainer.runs.store import RunStore
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.connection import EncoderConnection

# The main job's embedded encoder: imagining demos is most of the job's time on a CPU (bench/encoder_profile.md),
# so its demos are shorter and a demo that does not parse or stays off topic is used as it is, not drawn again.
# An experiment's embedded encoder keeps the encoder's own defaults, the vectors its methods define. The caller's
# INCLET_ENCODER_* variables win over both.
MAIN_ENCODER_DEFAULTS = {
    "INCLET_ENCODER_MAX_NEW_TOKENS": "48",
    "INCLET_ENCODER_SAMPLES_PER_DEMO": "1",
    "INCLET_ENCODER_OVERSAMPLE": "0",
    "INCLET_ENCODER_SHARE_BATCHES": "true",
}


def main_job(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """Encoder up -> vectors -> PPO on CLEVR-Robot -> evaluation on train and test instructions -> report."""
    started = time.perf_counter()
    try:  # bad input is refused before anything is created
        config = main_config(args, overrides)
        references = Reference.from_file(args.references, config.method) if args.references else []
    except ValueError as exc:
        print(f"main: {plain_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    store = RunStore(settings.runs_dir)
    print(preset_line(config), flush=True)
    needed = config.method not in LOCAL_METHODS
    print(f"[1/4] encoder: {args.encoder_url or ('starting an embedded one' if needed else 'none needed')}", flush=True)
    with encoder_unless_given(args.encoder_url, store.root / "encoder.log", needed, MAIN_ENCODER_DEFAULTS) as url:
        connection = settings.encoder(url)
        config = connection.resolve(config)
        try:
            encode_s = _encode_instructions(config, connection)
        except EncoderError as exc:
            print(f"the encoder failed: {exc}", file=sys.stderr)
            return 1
        run_id = store.create(config).id
        print(f"[3/4] training {config.total_steps} steps, run {run_id}", flush=True)
        train_start = time.perf_counter()
        status = run_in_terminal(store, run_id, settings)
        train_s = time.perf_counter() - train_start
    if status != "SUCCEEDED":
        return 1
    print("[4/4] report", flush=True)
    clip_s = read_json(RunPaths(store.dir(run_id)).clips, {}).get("seconds", 0.0)  # rendered after training
    extra = {
        "encoder": config.encoder_url or "none (method needs no LLM)",
        "time encoding instructions": f"{encode_s:.0f} s",
        "time training and evaluating": f"{train_s - clip_s:.0f} s",
        "time rendering the clips": f"{clip_s:.1f} s",
        "total time": f"{time.perf_counter() - started:.0f} s",
    }
    report = write_report(store.dir(run_id), extra=extra, references=references)
    print(f"report: {report.resolve()}")
    return 0


def main_config(args: argparse.Namespace, overrides: dict[str, Any]) -> RunConfig:
    """The main job's run on CLEVR-Robot, under its preset (the recommended one unless `--preset` names another)."""
    base = {"env": "clevr_robot", "total_steps": args.steps, "seed": args.seed, "eval_every": args.eval_every}
    base |= {"preset": args.preset} | ({"method": args.method} if args.method else {})
    return RunConfig.model_validate(merge_overrides(base, overrides))


def _encode_instructions(config: RunConfig, connection: EncoderConnection) -> float:
    """Seconds spent encoding every instruction of the run (none for a method that needs no encoder). It warms
    the encoder's cache: the run's own fetch then hits it."""
    if config.method in LOCAL_METHODS:
        return 0.0
    print("[2/4] task vectors for every instruction", flush=True)
    start = time.perf_counter()
    fetch_vectors(config, connection)
    return time.perf_counter() - start
