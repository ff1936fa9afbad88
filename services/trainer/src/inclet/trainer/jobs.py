"""Command-line jobs: `inclet-trainer train` (one run, progress bar) and `inclet-trainer main` (the main job)."""

import argparse
import os
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

from inclet.shared.client import EncoderError
from inclet.shared.process import start_service
from inclet.trainer.config import LOCAL_METHODS, RunConfig, merge_overrides, paper_steps
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.report import Reference, write_report
from inclet.trainer.run_folder import RunPaths, read_json
from inclet.trainer.runs import RunBusy, RunStore, execute_run, request_stop, run_lock
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.training import Hooks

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


# Committed results the main job's report cites: a checkout's bench/results (an installed package has none, and
# its report then stands alone).
RESULTS_DIR = Path(__file__).resolve().parents[5] / "bench" / "results"
# label, experiment folder, method, command, date: the policies shown beside the main job's, at the nearest budget.
MAIN_REFERENCES = (
    (
        "oracle (ground-truth goal, same defaults)",
        "clevr_oracle_batched_500k",
        "oracle",
        "inclet-trainer experiment --methods oracle --seeds 0,1 --steps 500000",
        "2026-12-16",
    ),
    (
        "inclet (the paper's definition, same defaults)",
        "clevr_inclet_1m_unit",
        "inclet",
        "inclet-trainer experiment --methods inclet-grounded-norp,inclet --seeds 0,1 --steps 1000000",
        "2026-12-15",
    ),
)


def main_references(method: str) -> list[Reference]:
    """The committed references beside a main job on `method` (its own method left out), those found."""
    found = []
    for label, folder, ref_method, command, date in MAIN_REFERENCES:
        path = RESULTS_DIR / folder / "results.json"
        if ref_method != method and path.exists():
            found.append(Reference.from_experiment(path, ref_method, label, command, date))
    return found


class ProgressBar(Hooks):
    """A tqdm bar over environment steps; stages and evaluations are printed above it."""

    def __init__(self, total: int, initial: int = 0) -> None:
        self.bar = tqdm(total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True)
        super().__init__(stage=self._stage, progress=self._progress, evaluation=self._evaluation)

    def _stage(self, name: str) -> None:
        self.bar.set_description(name)

    def _progress(self, steps: int, total: int, steps_per_s: float) -> None:
        self.bar.update(max(0, min(steps, total) - self.bar.n))

    def _evaluation(self, record: dict[str, Any]) -> None:
        train, test = record["train"], record["test"]
        self.bar.write(
            f"eval @ {record['steps']} steps: success on train instructions {train['success_rate']:.2f} "
            f"[{train['ci_low']:.2f}, {train['ci_high']:.2f}], on test instructions {test['success_rate']:.2f} "
            f"[{test['ci_low']:.2f}, {test['ci_high']:.2f}]"
        )

    def close(self) -> None:
        self.bar.close()


@contextmanager
def stop_on_interrupt(store: RunStore, run_id: str) -> Iterator[None]:
    """Ctrl-C asks the run to checkpoint and stop (resumable), rather than killing it mid-update."""

    def handler(signum: int, frame: object) -> None:
        print("\nstopping after a checkpoint (Ctrl-C again to abort)", file=sys.stderr)
        request_stop(store, run_id)
        signal.signal(signal.SIGINT, previous)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run_with_progress(store: RunStore, run_id: str, settings: TrainerSettings) -> str:
    state = store.get(run_id)
    assert state is not None
    bar = ProgressBar(state.total_steps, initial=state.steps)
    try:
        with stop_on_interrupt(store, run_id):
            status = execute_run(store, run_id, settings.encoder(), listener=bar)
    finally:
        bar.close()
    state = store.get(run_id)
    assert state is not None
    print(f"run {run_id}: {status}" + (f" ({state.error})" if state.error else ""))
    print(f"run folder: {store.dir(run_id).resolve()}")
    return status


def train_command(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """`inclet-trainer train`: one run in this process; exit status 0 unless it failed."""
    if args.resume:
        paths = RunPaths(args.resume.resolve())
        store = RunStore(paths.root.parent)
        config = RunConfig.model_validate(merge_overrides(read_json(paths.config), overrides))
        try:
            with run_lock(paths.root):  # not while a service's worker trains it
                paths.config.write_text(config.model_dump_json(indent=2))
                paths.stop_request.unlink(missing_ok=True)  # an old stop request is not this resume's
                store.update(paths.root.name, status="PENDING", total_steps=config.total_steps)
        except RunBusy as exc:
            print(f"train: {exc}", file=sys.stderr)
            return 2
        run_id = paths.root.name
    else:
        base = {
            "env": args.env,
            "method": args.method,
            "total_steps": args.steps or paper_steps(args.env),
            "seed": args.seed,
        }
        if args.preset:
            base["preset"] = args.preset
        config = settings.encoder(args.encoder_url).resolve(RunConfig.model_validate(merge_overrides(base, overrides)))
        store = RunStore(settings.runs_dir)
        run_id = store.create(config).id
    return 0 if run_with_progress(store, run_id, settings) != "FAILED" else 1


@contextmanager
def encoder_process(log_path: Path, defaults: dict[str, str] | None = None, timeout_s: float = 600.0) -> Iterator[str]:
    """Start `inclet-encoder serve` and wait until ready; `defaults` are INCLET_ENCODER_* values the caller's
    environment does not set (the model is SmolLM2 unless INCLET_ENCODER_MODEL says otherwise)."""
    env = {**(defaults or {}), **os.environ}
    with tqdm(desc="starting the encoder (loading the LLM)", bar_format="{desc}: {elapsed}") as spinner:
        service = start_service(
            "inclet-encoder", env, log_path=log_path, timeout_s=timeout_s, on_wait=lambda: spinner.update(0)
        )
    with service:
        yield service.url


def fetch_vectors(config: RunConfig, connection: EncoderConnection) -> dict[str, list[float]]:
    """Every instruction of the run (train, then test) through the encoder, in chunks of 12 under a progress bar.

    A cold instruction costs seconds of LLM decoding, far more than a request, so chunking costs little.
    """
    from inclet.trainer.conditioning import split_texts

    texts = split_texts(config, "train") + split_texts(config, "test")
    table: dict[str, list[float]] = {}
    with (
        connection.for_run(config).client() as client,
        tqdm(total=len(texts), desc=f"encoding instructions ({config.method}, train then test)", unit="instr") as bar,
    ):
        for i in range(0, len(texts), 12):
            chunk = texts[i : i + 12]
            vectors = client.encode(chunk, **config.encoder_request_options())
            table.update({t: [float(x) for x in v] for t, v in zip(chunk, vectors, strict=True)})
            bar.update(len(chunk))
    return table


def experiment_command(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """`inclet-trainer experiment`: the grid, resumable by its folder, then results.{json,md} and figure3.png."""
    from inclet.trainer.experiment import Experiment, ExperimentMismatch, ExperimentSpec
    from inclet.trainer.scheduler import RayRuns, check_reachable, cluster_address

    check_reachable(cluster_address(settings))  # before minutes of encoding

    if args.preset:
        overrides = {**overrides, "preset": args.preset}
    given = {"env": args.env, "methods": args.methods, "seeds": args.seeds, "total_steps": args.steps}
    grid: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    if overrides:
        grid["overrides"] = overrides
    try:
        resuming = (args.out / "experiment.json").exists() and not grid
        if not resuming:
            grid.setdefault("total_steps", paper_steps(grid.get("env")))
        experiment = Experiment(args.out, None if resuming else ExperimentSpec.model_validate(grid))
    except (ValueError, ExperimentMismatch) as exc:
        print(f"experiment: {exc}", file=sys.stderr)
        return 2
    spec = experiment.spec
    print(f"experiment {args.out}: {spec.env}, {spec.methods} x seeds {spec.seeds}, {spec.total_steps:,} steps each")
    needs_encoder = any(not experiment.vector_path(m).exists() for m in experiment.encoder_methods())
    with _maybe_encoder(args.encoder_url, args.out / "encoder.log", needs_encoder, {}) as started:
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


def evaluate_vectors_command(settings: TrainerSettings, args: argparse.Namespace, options: dict[str, Any]) -> int:
    """`inclet-trainer evaluate-vectors`: encode every instruction set, score and draw; exit 1 on encoder errors."""
    from pydantic import ValidationError

    from inclet.envs import instructions as ins
    from inclet.shared.schemas import EncodeRequest
    from inclet.trainer.representations import DEFAULT_METHODS, evaluate

    methods = args.methods or DEFAULT_METHODS
    try:
        for method in methods:
            EncodeRequest(instruction="check", method=method, **options)
        bad_envs = [e for e in args.envs if e not in ins.ENVS]
        if bad_envs:
            raise ValueError(f"unknown envs {bad_envs}; expected some of {list(ins.ENVS)}")
    except (ValidationError, ValueError, TypeError) as exc:
        print(f"evaluate-vectors: {exc}", file=sys.stderr)
        return 2
    try:
        with settings.encoder(args.encoder_url).client() as client:
            results = evaluate(client, args.envs, methods, options, args.out)
    except EncoderError as exc:
        print(f"the encoder failed: {exc}", file=sys.stderr)
        return 1
    print(f"{results['model']}: {args.out / 'results.md'}")
    return 0


def main_job(settings: TrainerSettings, args: argparse.Namespace, overrides: dict[str, Any]) -> int:
    """Encoder up -> vectors -> PPO on CLEVR-Robot -> evaluation on train and test instructions -> report."""
    started = time.perf_counter()
    store = RunStore(settings.runs_dir)
    base = {
        "env": "clevr_robot",
        "method": args.method,
        "total_steps": args.steps,
        "seed": args.seed,
        "eval_every": args.eval_every,
    }
    config = RunConfig.model_validate(merge_overrides(base, overrides))
    print(f"[1/4] encoder: {args.encoder_url or 'starting an embedded one'}", flush=True)
    needed = config.method not in LOCAL_METHODS
    with _maybe_encoder(args.encoder_url, store.root / "encoder.log", needed, MAIN_ENCODER_DEFAULTS) as url:
        connection = settings.encoder(url)
        config = connection.resolve(config)
        encode_s = 0.0
        if config.method not in LOCAL_METHODS:
            print("[2/4] task vectors for every instruction", flush=True)
            try:
                start = time.perf_counter()
                fetch_vectors(config, connection)  # warms the encoder's cache; the run's own fetch then hits it
                encode_s = time.perf_counter() - start
            except EncoderError as exc:
                print(f"the encoder failed: {exc}", file=sys.stderr)
                return 1
        run_id = store.create(config).id
        print(f"[3/4] training {config.total_steps} steps, run {run_id}", flush=True)
        train_start = time.perf_counter()
        status = run_with_progress(store, run_id, settings)
        train_s = time.perf_counter() - train_start
    if status != "SUCCEEDED":
        return 1
    print("[4/4] report", flush=True)
    state = store.get(run_id)
    assert state is not None
    report = write_report(
        store.dir(run_id),
        extra={
            "encoder": config.encoder_url or "none (method needs no LLM)",
            "time encoding instructions": f"{encode_s:.0f} s",
            "time training and evaluating": f"{train_s:.0f} s",
            "total time": f"{time.perf_counter() - started:.0f} s",
        },
        references=main_references(config.method),
    )
    print(f"report: {report.resolve()}")
    return 0


@contextmanager
def _maybe_encoder(url: str | None, log_path: Path, needed: bool, defaults: dict[str, str]) -> Iterator[str | None]:
    """`url` when given or when no encoder is `needed`; otherwise an embedded encoder's URL while it runs."""
    if url or not needed:
        yield url
        return
    with encoder_process(log_path, defaults) as started:
        yield started
