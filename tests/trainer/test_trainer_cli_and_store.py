"""The CLI path of a run (progress bar, resume) and the run store's recovery after a service restart."""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from inclet.trainer.outputs.report import Reference, write_report
from inclet.trainer.run.config import RunConfig
from inclet.trainer.runs.ray_runs import RayRuns
from inclet.trainer.runs.store import RunStore
from inclet.trainer.settings import TrainerSettings
from tests.stack._static import ROOT

BIN = Path(sys.executable).parent
SMALL = [
    "--set", "n_envs=2", "--set", "ppo.batch_size=64", "--set", "ppo.n_minibatches=8",
    "--set", "eval_every=512", "--set", "eval_episodes=4", "--set", "checkpoint_every=512",
]  # fmt: skip


def cli(*args: str, runs_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "INCLET_TRAINER_RUNS_DIR": str(runs_dir)}
    return subprocess.run([str(BIN / "inclet-trainer"), *args], env=env, capture_output=True, text=True, timeout=300)


def test_cli_train_then_resume_with_a_larger_budget(tmp_path: Path) -> None:
    done = cli("train", "--env", "clevr_robot", "--method", "oracle", "--steps", "1024", *SMALL, runs_dir=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "SUCCEEDED" in done.stdout and "step" in done.stderr  # tqdm draws on stderr
    (run_dir,) = tmp_path.iterdir()
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "SUCCEEDED" and status["steps"] == 1024

    more = cli("train", "--resume", str(run_dir), "--set", "total_steps=2048", runs_dir=tmp_path)
    assert more.returncode == 0, more.stderr
    log = (run_dir / "train.log").read_text()
    assert "resuming from ppo_1024.zip (1024 steps)" in log
    assert json.loads((run_dir / "status.json").read_text())["steps"] == 2048
    steps = [e["steps"] for e in json.loads((run_dir / "evaluations.json").read_text())]
    assert steps == [0, 512, 1024, 1536, 2048]

    ceiling = Reference("oracle (same defaults)", "inclet-trainer experiment ...", "2026-12-13", 2,
                        {1_000: (0.5, 0.25), 300_000: (0.9, 0.95)})  # fmt: skip
    # the main job's, from the committed references file `make run` passes (`main --references`)
    committed = Reference.from_file(ROOT / "bench/results/main_job/references.json", "inclet-grounded-copy")
    assert [r.label.split()[0] for r in committed] == ["oracle", "inclet"]
    assert committed[1].command == (  # rebuilt from the grid its results.json records
        "inclet-trainer experiment --env clevr_robot --methods inclet-grounded-norp,inclet --seeds 0,1 --steps 1000000"
    )
    report = write_report(run_dir, extra={"note": "test"}, references=[ceiling, *committed]).read_text()
    assert "| train instructions (seen) |" in report and "| test instructions (unseen) |" in report
    assert "| 2048 |" in report and "- note: test" in report
    final = json.loads((run_dir / "final_evaluation.json").read_text())
    this_run = f"| oracle (this run) | 2,048 | {100 * final['train']['success_rate']:.1f}% |"
    assert this_run in report and "| oracle (same defaults) | 1,000 | 50.0% | 25.0% |" in report  # nearest step
    assert f"| {committed[1].label} | 0 | 16.2% | 18.8% |" in report  # the committed curve's first evaluation
    assert "mean of 2 seeds, measured 2026-12-13 with `inclet-trainer experiment ...`" in report
    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_rejects_a_bad_override(tmp_path: Path) -> None:
    bad = cli("train", "--method", "oracle", "--steps", "1024", "--set", "n_envs=7", runs_dir=tmp_path)
    assert bad.returncode != 0 and "n_envs=7 must divide" in bad.stderr


def test_restart_marks_interrupted_runs_failed_and_submits_pending_ones_again(tmp_path: Path, ray_cluster: str) -> None:
    store = RunStore(tmp_path)
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=512, n_envs=2, vec_env="dummy")
    interrupted = store.update(store.create(config).id, status="RUNNING")
    (store.dir(interrupted.id) / "checkpoints").mkdir()
    (store.dir(interrupted.id) / "checkpoints" / "ppo_512.zip").write_bytes(b"")
    pending = store.create(config)
    settings = TrainerSettings(runs_dir=tmp_path, ray_address=ray_cluster)
    runs = RayRuns(store, settings.encoder(), settings)  # not started: only the recovery is under test
    try:
        state = store.get(interrupted.id)
        assert state is not None and state.status == "FAILED" and state.resumable
        assert "interrupted" in (state.error or "")
        assert list(runs._tracked) == [pending.id]  # handed to Ray again
        assert runs.stop(pending.id).status in ("STOPPED", "RUNNING")
    finally:
        runs.close()


def test_a_run_store_can_move_and_its_status_files_name_no_path(tmp_path: Path) -> None:
    store = RunStore(tmp_path / "here")
    state = store.create(RunConfig(env="clevr_robot", method="oracle", total_steps=512), run_id="oracle-s0")
    assert state.run_dir == str((tmp_path / "here" / "oracle-s0").resolve())
    assert "run_dir" not in json.loads((tmp_path / "here" / "oracle-s0" / "status.json").read_text())
    (tmp_path / "here").rename(tmp_path / "there")  # e.g. an experiment folder committed and checked out elsewhere
    moved = RunStore(tmp_path / "there").get("oracle-s0")
    assert moved is not None and moved.status == "PENDING"
    assert moved.run_dir == str((tmp_path / "there" / "oracle-s0").resolve())


BAD_INPUTS = [
    (["train", "--resume", "{tmp}/missing"], "not a run folder"),
    (["train", "--set", "nonsense=1"], "nonsense: Extra inputs are not permitted"),
    (["train", "--set", "ppo.batch_size=-1"], "ppo.batch_size"),
    (["train", "--method", "bogus"], "invalid choice: 'bogus'"),
    (["train", "--env", "{tmp}/missing.json"], "cannot read the env declaration"),
    (["train", "--env", "{tmp}/bad_env.json"], "env.declaration"),
    (["main", "--set", "nonsense=1"], "nonsense: Extra inputs are not permitted"),
    (["main", "--method", "bogus"], "invalid choice: 'bogus'"),
    (["main", "--references", "{tmp}/missing.json"], "no references file"),
    (["experiment", "--out", "{tmp}/runs/exp", "--methods", "bogus"], "methods.0"),
    (["experiment", "--out", "{tmp}/runs/exp", "--set", "nonsense=1"], "nonsense"),
    (["evaluate-vectors", "--out", "{tmp}/runs/ev", "--methods", "bogus"], "method"),
    (["evaluate-vectors", "--out", "{tmp}/runs/ev", "--set", "n=99"], "less than or equal to 16"),
    (["render", "{tmp}/missing"], "not a run folder"),
]


@pytest.mark.parametrize(("args", "says"), BAD_INPUTS, ids=[" ".join(a[:3]) for a, _ in BAD_INPUTS])
def test_bad_input_exits_2_with_a_plain_line_and_creates_nothing(tmp_path: Path, args: list[str], says: str) -> None:
    (tmp_path / "bad_env.json").write_text('{"name": "x"}')
    runs = tmp_path / "runs"
    done = cli(*(a.format(tmp=tmp_path) for a in args), runs_dir=runs)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert 1 <= len(lines) <= 2 and says in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and "errors.pydantic.dev" not in done.stderr
    assert not runs.exists()


def test_every_subcommand_and_option_says_what_it_does() -> None:
    from inclet.trainer.cli import build_parser

    parser = build_parser()
    (commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for name, sub in commands.choices.items():
        assert sub.description and len(sub.description) > 30, name
        for action in sub._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, (name, action.option_strings)
                # an option with a default names it in its help
                if action.default not in (None, [], False):
                    assert "default" in action.help, (name, action.option_strings)
