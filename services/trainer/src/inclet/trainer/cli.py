"""`inclet-trainer serve | train | experiment | evaluate-vectors | main | render`: the run service, and the commands
(`inclet.trainer.commands`, one module each)."""

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from inclet.shared.settings import load_settings
from inclet.trainer.commands.usage import EXIT_USAGE, UsageError
from inclet.trainer.run.config import DEFAULT_PRESET, METHODS, PRESETS
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.quality.sets import HARD_PART_CHOICES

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


class _Parser(argparse.ArgumentParser):
    """argparse, its errors in one line and a pointer to the help (not the whole usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _add_run_arguments(parser: argparse.ArgumentParser, encoder_help: str) -> None:
    parser.add_argument("--encoder-url", help=encoder_help)
    parser.add_argument(
        "--runs-dir", type=Path, help="Folder of run folders (default: INCLET_TRAINER_RUNS_DIR, else ./runs)."
    )
    parser.add_argument("--seed", type=int, default=0, help="Seed of PPO, the envs and evaluations (default: 0).")
    _add_set_option(parser, "Override a run-config field, e.g. --set n_envs=8 --set ppo.ent_coef=0.05 (JSON values).")


def _add_set_option(parser: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE`, repeatable, parsed into `args.overrides`."""
    parser.add_argument(
        "--set", dest="overrides", type=_parse_override, action="append", default=[], metavar="KEY=VALUE", help=help
    )


def _add_preset_options(parser: argparse.ArgumentParser, *, preset_default: str | None = DEFAULT_PRESET) -> None:
    presets = "; ".join(f"{name}: {preset.description}" for name, preset in PRESETS.items())
    parser.add_argument(
        "--method",
        choices=METHODS,
        metavar="METHOD",
        help=f"Task representation, one of {', '.join(METHODS)} (default: the preset's).",
    )
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=preset_default,
        help=f"Named defaults under the explicit options ({presets}; default: {DEFAULT_PRESET}).",
    )


def _command(commands: Any, name: str, summary: str, description: str) -> argparse.ArgumentParser:
    return commands.add_parser(name, help=summary, description=f"{summary} {description}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="inclet-trainer",
        description="Train PPO policies on task vectors from the InCLET encoder: one run, a grid, or the main job; "
        "serve the run service and its pages.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    serve = _command(
        commands,
        "serve",
        "Run the HTTP run service and its pages.",
        "Settings come from INCLET_TRAINER_* variables (docs/configuration.md); runs train on Ray.",
    )
    serve.add_argument("--host", help="Bind address (default: INCLET_TRAINER_HOST, else 127.0.0.1).")
    serve.add_argument("--port", type=int, help="Port (default: INCLET_TRAINER_PORT, else 8100).")

    train = _command(
        commands,
        "train",
        "Train one run in this process, with a progress bar.",
        "A new run gets a folder under --runs-dir; --resume continues one from its latest checkpoint. Ctrl-C "
        "checkpoints and stops.",
    )
    train.add_argument(
        "--env",
        type=_env,
        default="clevr_robot",
        help="clevr_robot, franka_kitchen, babyai_gotolocal, or an env declaration file ENV.json "
        "(default: clevr_robot).",
    )
    _add_preset_options(train)
    train.add_argument("--steps", type=int, help="Step budget (default: the paper's for the env: 2.5M, kitchen 4.5M).")
    train.add_argument("--resume", metavar="RUN_DIR", type=Path, help="Continue the run in RUN_DIR.")
    _add_run_arguments(train, "Encoder base URL (default: INCLET_TRAINER_ENCODER_URL, else http://127.0.0.1:8000).")

    experiment = _command(
        commands,
        "experiment",
        "Train a grid of methods x seeds on one env; write results.md and figure3.png.",
        "Resumable: the same command on the same folder skips finished runs and resumes the others.",
    )
    experiment.add_argument("--out", type=Path, required=True, help="Experiment folder (resumes when it exists).")
    experiment.add_argument(
        "--env",
        type=_env,
        help="clevr_robot, franka_kitchen, babyai_gotolocal, or an env declaration file (default: clevr_robot).",
    )
    experiment.add_argument(
        "--methods",
        type=_csv(str),
        help="Comma-separated (default: the paper's Figure 3 methods and the preset's method).",
    )
    experiment.add_argument("--seeds", type=_csv(int), help="Comma-separated seeds (default: 0,1,2).")
    experiment.add_argument("--steps", type=int, help="Steps per run (default: the paper's for the env).")
    experiment.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help=f"Named defaults of every run (default: {DEFAULT_PRESET}, or the saved grid's when resuming).",
    )
    experiment.add_argument("--encoder-url", help="Encoder base URL (default: start one when a method needs it).")
    experiment.add_argument(
        "--results-only",
        action="store_true",
        help="Write results.{json,md} and figure3.png of the runs finished so far, and train nothing (e.g. while "
        "the grid still trains).",
    )
    _add_set_option(experiment, "Override a run-config field of every run (JSON values).")

    vectors = _command(
        commands,
        "evaluate-vectors",
        "Score an encoder's task vectors offline: 1-NN, nearest centroid, silhouette, PCA figures.",
        "Every train, test and novel instruction of each env, and one part of its hard-phrasings split, is encoded "
        "through a running encoder.",
    )
    vectors.add_argument("--out", type=Path, required=True, help="Folder for results.{json,md}, PCA figures, demos.")
    vectors.add_argument(
        "--encoder-url", help="Encoder base URL (default: INCLET_TRAINER_ENCODER_URL, else http://127.0.0.1:8000)."
    )
    vectors.add_argument(
        "--envs",
        type=_csv(str),
        default=["clevr_robot", "franka_kitchen"],
        help="Comma-separated (default: clevr_robot,franka_kitchen).",
    )
    vectors.add_argument(
        "--methods", type=_csv(str), help="Comma-separated (default: sentence, llm, llm-rp, inclet and the preset's)."
    )
    components = PRESETS[DEFAULT_PRESET].read.get("vector_components", 0)
    vectors.add_argument(
        "--components",
        type=int,
        default=components,
        help="Also score on the train vectors' first K principal components, as a `vector_components=K` policy "
        f"reads them (default: {components}, the {DEFAULT_PRESET} preset's read; 0: not).",
    )
    vectors.add_argument(
        "--hard-part",
        choices=HARD_PART_CHOICES,
        default="selection",
        help="The part of the frozen hard-phrasings split scored, class by class (default: selection, the part "
        "levers are chosen on; evaluation: read once per configuration, after the choice; none: not scored).",
    )
    _add_set_option(vectors, "An encode option for every request, e.g. --set n=10 --set seed=1 (JSON values).")

    main = _command(
        commands,
        "main",
        "The main job: an encoder, a policy on CLEVR-Robot, its evaluation and report.",
        "Starts an embedded encoder unless --encoder-url names one, encodes the 144 instructions, trains, and "
        "writes the run's report.md.",
    )
    main.add_argument("--steps", type=int, default=MAIN_STEPS, help=f"Step budget (default: {MAIN_STEPS:,}).")
    main.add_argument(
        "--eval-every",
        type=int,
        default=MAIN_EVAL_EVERY,
        help=f"Steps between evaluations (default: {MAIN_EVAL_EVERY:,}).",
    )
    _add_preset_options(main)
    main.add_argument(
        "--references",
        type=Path,
        help="A references file (JSON listing experiments' results.json) whose policies the report shows beside the "
        "run's (default: none; `make run` passes bench/results/main_job/references.json).",
    )
    _add_run_arguments(main, "Encoder base URL (default: start an embedded encoder for the job).")

    render = _command(
        commands,
        "render",
        "Watch a trained run: one episode of its policy as an animated GIF.",
        "The latest checkpoint plays; the verdict, return and frame count are printed.",
    )
    render.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="The run folder (its latest checkpoint plays).")
    render.add_argument(
        "--instruction",
        help="What the policy is told, e.g. a catalogue instruction (required, but in an env declared without tasks, "
        "which plays the mission its seed draws).",
    )
    render.add_argument(
        "--task", help="Task id to score against (default: the instruction's own; required outside the catalogue)."
    )
    render.add_argument("--seed", type=int, default=0, help="Seed of the episode's start and actions (default: 0).")
    render.add_argument("--out", type=Path, default=Path("episode.gif"), help="The GIF (default: episode.gif).")
    render.add_argument(
        "--encoder-url", help="Encoder for an instruction outside the run's vector table (default: the run's own)."
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    from inclet.trainer.runs.ray_runs import RayUnavailable

    args = build_parser().parse_args(argv)
    try:
        _run(args)
    except (RayUnavailable, UsageError) as exc:
        print(f"inclet-trainer {args.command}: {exc}", file=sys.stderr)
        sys.exit(EXIT_USAGE)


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
    from inclet.trainer.runs.ray_runs import check_reachable, cluster_address

    check_reachable(cluster_address(settings))  # before uvicorn, which would report it as a traceback
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    serve(create_app(settings), settings, host=args.host or settings.host, port=args.port or settings.port)
