"""`inclet-trainer serve | train | experiment | evaluate-vectors | main | render`: the run service, and the commands
(`inclet.trainer.commands`, one module each)."""

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from inclet.shared.settings import load_settings
from inclet.trainer.config import CHOSEN_METHOD, CHOSEN_READ, PRESETS
from inclet.trainer.settings import TrainerSettings

# The main job's budget: an experiment's 1M steps, evaluated as often, in about 15 minutes on 2 cores, encoding
# included (bench/main_job.md).
MAIN_STEPS = 1_000_000
MAIN_EVAL_EVERY = 100_000


def _parse_override(text: str) -> tuple[list[str], Any]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare string
    return key.split("."), parsed


def _csv(kind: type) -> Any:
    def parse(text: str) -> list[Any]:
        try:
            return [kind(item.strip()) for item in text.split(",") if item.strip()]
        except ValueError:
            message = f"expected a comma-separated list of {kind.__name__}, got {text!r}"
            raise argparse.ArgumentTypeError(message) from None

    return parse


def _env(text: str) -> str | dict[str, Any]:
    """A built-in env's name, or the declaration in a JSON file (a path ending in .json)."""
    if not text.endswith(".json"):
        return text
    try:
        return json.loads(Path(text).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise argparse.ArgumentTypeError(f"cannot read the env declaration {text}: {exc}") from None


def _overrides(pairs: list[tuple[list[str], Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for keys, value in pairs:
        node = out
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    return out


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--encoder-url", help="Encoder base URL (default: INCLET_TRAINER_ENCODER_URL).")
    parser.add_argument("--runs-dir", type=Path, help="Folder of run folders (default: INCLET_TRAINER_RUNS_DIR).")
    parser.add_argument("--seed", type=int, default=0)
    _add_set_option(parser, "Override a run-config field, e.g. --set n_envs=8 --set ppo.ent_coef=0.05 (JSON values).")


def _add_set_option(parser: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE`, repeatable, parsed into `args.overrides`."""
    parser.add_argument(
        "--set", dest="overrides", type=_parse_override, action="append", default=[], metavar="KEY=VALUE", help=help
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="inclet-trainer", description="InCLET trainer.")
    commands = parser.add_subparsers(dest="command", required=True)
    serve = commands.add_parser("serve", help="Run the HTTP run service (settings from INCLET_TRAINER_*).")
    serve.add_argument("--host", help="Bind address (default: INCLET_TRAINER_HOST or 127.0.0.1).")
    serve.add_argument("--port", type=int, help="Port (default: INCLET_TRAINER_PORT or 8100).")

    train = commands.add_parser("train", help="Train one run in this process, with a progress bar.")
    train.add_argument(
        "--env",
        type=_env,
        default="clevr_robot",
        help="clevr_robot, franka_kitchen, babyai_gotolocal, or an env declaration file (ENV.json).",
    )
    train.add_argument("--method", default="inclet", help="inclet, inclet-last, inclet-norp, llm, llm-rp, ...")
    train.add_argument("--steps", type=int, help="Step budget (default: the paper's for the env).")
    train.add_argument("--resume", metavar="RUN_DIR", type=Path, help="Continue the run in RUN_DIR.")
    train.add_argument("--preset", choices=sorted(PRESETS), help="Named run defaults (e.g. paper-table2).")
    _add_run_arguments(train)

    experiment = commands.add_parser(
        "experiment", help="A grid of methods x seeds on one env; results.md and figure3.png (resumable)."
    )
    experiment.add_argument("--out", type=Path, required=True, help="Experiment folder (resumes when it exists).")
    experiment.add_argument(
        "--env", type=_env, help="clevr_robot (default), franka_kitchen, babyai_gotolocal, or an env declaration file."
    )
    experiment.add_argument(
        "--methods", type=_csv(str), help="Comma-separated (default: the paper's Figure 3 and the grounded InCLET)."
    )
    experiment.add_argument("--seeds", type=_csv(int), help="Comma-separated seeds (default: 0,1,2).")
    experiment.add_argument("--steps", type=int, help="Steps per run (default: the paper's for the env).")
    experiment.add_argument("--preset", choices=sorted(PRESETS), help="Named run defaults (e.g. paper-table2).")
    experiment.add_argument("--encoder-url", help="Encoder base URL (default: start one when a method needs it).")
    experiment.add_argument(
        "--results-only",
        action="store_true",
        help="Write results.{json,md} and figure3.png of the runs finished so far, and train nothing (e.g. while "
        "the grid still trains).",
    )
    _add_set_option(experiment, "Override a run-config field of every run (JSON values).")

    vectors = commands.add_parser(
        "evaluate-vectors", help="Offline quality of an encoder's task vectors: 1-NN, centroid, silhouette, PCA."
    )
    vectors.add_argument("--out", type=Path, required=True, help="Folder for results.{json,md}, PCA figures, demos.")
    vectors.add_argument("--encoder-url", help="Encoder base URL (default: INCLET_TRAINER_ENCODER_URL).")
    vectors.add_argument("--envs", type=_csv(str), default=["clevr_robot", "franka_kitchen"], help="Comma-separated.")
    vectors.add_argument("--methods", type=_csv(str), help="Comma-separated (default: the baselines and both InCLETs).")
    vectors.add_argument(
        "--components",
        type=int,
        default=CHOSEN_READ["vector_components"],
        help="Also score on the train vectors' first K principal components, as a `vector_components=K` policy "
        f"reads them (default {CHOSEN_READ['vector_components']}, the chosen read; 0: not).",
    )
    _add_set_option(vectors, "An encode option for every request, e.g. --set n=10 --set seed=1 (JSON values).")

    main = commands.add_parser("main", help="The main job: encoder + InCLET on CLEVR-Robot + report.")
    main.add_argument("--steps", type=int, default=MAIN_STEPS, help=f"Step budget (default {MAIN_STEPS}).")
    main.add_argument("--eval-every", type=int, default=MAIN_EVAL_EVERY)
    main.add_argument("--method", default=CHOSEN_METHOD, help=f"Task representation (default {CHOSEN_METHOD}).")
    _add_run_arguments(main)

    render = commands.add_parser("render", help="Watch a trained run: one episode of its policy as an animated GIF.")
    render.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="The run folder (its latest checkpoint plays).")
    render.add_argument(
        "--instruction",
        help="What the policy is told, e.g. a catalogue instruction (required, but in an env declared without tasks, "
        "which plays the mission its seed draws).",
    )
    render.add_argument(
        "--task", help="Task id to score against (default: the instruction's own; required outside the catalogue)."
    )
    render.add_argument("--seed", type=int, default=0, help="Seed of the episode's start (and sampled actions).")
    render.add_argument("--out", type=Path, default=Path("episode.gif"), help="The GIF (default: episode.gif).")
    render.add_argument(
        "--encoder-url", help="Encoder for an instruction outside the run's vector table (default: the run's own)."
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    from inclet.trainer.scheduler import RayUnavailable

    args = build_parser().parse_args(argv)
    try:
        _run(args)
    except RayUnavailable as exc:
        print(f"inclet-trainer {args.command}: {exc}", file=sys.stderr)
        sys.exit(2)


def _run(args: argparse.Namespace) -> None:
    settings = load_settings(TrainerSettings)
    if args.command != "serve":
        # A SIGTERM unwinds the job like an error would, so an encoder it started is stopped too.
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    if getattr(args, "runs_dir", None):
        settings.runs_dir = args.runs_dir
    if args.command == "serve":
        _serve(settings, args)
    elif args.command == "train":
        from inclet.trainer.commands.train import train_command

        sys.exit(train_command(settings, args, _overrides(args.overrides)))
    elif args.command == "evaluate-vectors":
        from inclet.trainer.commands.evaluate_vectors import evaluate_vectors_command

        sys.exit(evaluate_vectors_command(settings, args, _overrides(args.overrides)))
    elif args.command == "experiment":
        from inclet.trainer.commands.experiment import experiment_command

        sys.exit(experiment_command(settings, args, _overrides(args.overrides)))
    elif args.command == "render":
        from inclet.trainer.commands.render import render_command

        sys.exit(render_command(settings, args))
    else:
        from inclet.trainer.commands.main_job import main_job

        sys.exit(main_job(settings, args, _overrides(args.overrides)))


def _serve(settings: TrainerSettings, args: argparse.Namespace) -> None:
    from inclet.shared.http import serve
    from inclet.trainer.main import create_app
    from inclet.trainer.scheduler import check_reachable, cluster_address

    check_reachable(cluster_address(settings))  # before uvicorn, which would report it as a traceback
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(create_app(settings), settings, host=args.host or settings.host, port=args.port or settings.port)
