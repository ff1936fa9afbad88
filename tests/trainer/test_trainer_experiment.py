"""`inclet-trainer experiment` end to end on a tiny budget: real runs, a real encoder (tiny model), the files."""

import json
import os
import subprocess
import sys
from pathlib import Path

from inclet.envs.instructions import hard_classes, hard_phrasings, instruction_texts, instructions
from inclet.trainer.runs.experiment import Experiment
from inclet.trainer.runs.experiment_results import plot_figure3
from inclet.trainer.runs.folder import RunPaths
from tests.envs.tiny_mission_env import IMPORTABLE, MISSIONS, declaration

BIN = Path(sys.executable).parent
SMALL = [
    "--set", "n_envs=2", "--set", "ppo.batch_size=64", "--set", "ppo.n_minibatches=8", "--set", "vec_env=dummy",
    "--set", "eval_every=512", "--set", "eval_episodes=4", "--set", "checkpoint_every=512",
]  # fmt: skip
GRID = ["--methods", "oracle,inclet", "--seeds", "0,1", "--steps", "1024"]
RUNS = ["oracle-s0", "oracle-s1", "inclet-s0", "inclet-s1"]


def experiment(*args: str, runs_dir: Path, **env_vars: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "INCLET_TRAINER_RUNS_DIR": str(runs_dir), **env_vars}
    command = [str(BIN / "inclet-trainer"), "experiment", *args]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)


def status(out: Path, run: str) -> dict:
    return json.loads((out / "runs" / run / "status.json").read_text())


def test_experiment_writes_results_and_figure_then_resumes(tmp_path: Path, tiny_encoder_url: str) -> None:
    out = tmp_path / "exp"
    first = experiment("--out", str(out), *GRID, "--encoder-url", tiny_encoder_url, *SMALL, runs_dir=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    for name in ("experiment.json", "results.json", "results.md", "figure3.png", "vectors/inclet.json"):
        assert (out / name).exists(), name
    assert not (out / "vectors" / "oracle.json").exists()  # local methods need no encoder
    assert (out / "figure3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(RUNS)
    assert all(status(out, run)["status"] == "SUCCEEDED" for run in RUNS)

    # The inclet vectors were fetched once, for both seeds: every CLEVR instruction, k=16 each.
    table = json.loads((out / "vectors" / "inclet.json").read_text())
    assert set(table) == set(instruction_texts("clevr_robot")) and {len(v) for v in table.values()} == {16}
    for run in ("inclet-s0", "inclet-s1"):
        config = json.loads((out / "runs" / run / "config.json").read_text())
        # Named from the run folder, so the experiment's folder can be moved or committed without a machine path.
        assert config["vector_table"] == "../../vectors/inclet.json"
        assert (
            RunPaths(out / "runs" / run).vector_table(config["vector_table"]).resolve()
            == (out / "vectors" / "inclet.json").resolve()
        )
        log = (out / "runs" / run / "train.log").read_text()
        # From Ray's object store (put there once for both seeds); no encoder call of its own.
        assert "loaded 144 vectors (dim 16) from the vectors shipped with the run" in log and "fetched" not in log

    # One physics thread a run, but for a last round too small to fill the CPUs (local Ray: every CPU here).
    submitted = ["oracle-s0", "inclet-s0", "oracle-s1", "inclet-s1"]  # seed by seed
    threads = [json.loads((out / "runs" / run / "config.json").read_text())["env_threads"] for run in submitted]
    cpus = os.cpu_count() or 1
    assert threads == Experiment.threads_per_run(4, cpus, cpus)

    results = json.loads((out / "results.json").read_text())
    assert [(r["method"], r["seed"]) for r in results["runs"]] == [
        ("oracle", 0), ("oracle", 1), ("inclet", 0), ("inclet", 1)
    ]  # fmt: skip
    assert all([e["steps"] for e in r["evaluations"]] == [0, 512, 1024] for r in results["runs"])
    for method in ("oracle", "inclet"):
        entry = results["methods"][method]
        assert entry["seeds"] == [0, 1] and [p["steps"] for p in entry["curve"]] == [0, 512, 1024]
        for split in ("train", "test"):
            final = entry["final"][split]
            assert final["n"] == 2 and 0 <= final["mean"] <= 1 and final["std"] >= 0 and final["ci95"] >= 0
            seeds = [r["evaluations"][-1][split]["success_rate"] for r in results["runs"] if r["method"] == method]
            assert abs(final["mean"] - sum(seeds) / 2) < 1e-9
    markdown = (out / "results.md").read_text()
    assert "| oracle | 2/2 | 1,024 |" in markdown and "| inclet | 2/2 | 1,024 |" in markdown
    assert all(r["started_at"] <= r["finished_at"] for r in results["runs"])
    assert "4 finished runs trained from " in markdown and "Minutes per run: oracle-s0 " in markdown

    panels = plot_figure3(results, tmp_path / "again.png")
    assert list(panels) == ["train instructions", "test instructions (unseen)"]
    assert all(labels == ["oracle (n=2)", "inclet (n=2)"] for labels in panels.values())

    # Same folder again: nothing is trained twice.
    models = {run: (out / "runs" / run / "model.zip").stat().st_mtime_ns for run in RUNS}
    again = experiment("--out", str(out), runs_dir=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "4 of 4 runs already succeeded" in again.stdout
    assert models == {run: (out / "runs" / run / "model.zip").stat().st_mtime_ns for run in RUNS}

    # A run that failed half-way resumes from its checkpoint; the others stay as they are.
    store = Experiment(out).store
    store.update("oracle-s1", status="FAILED", error="killed")
    (out / "runs" / "oracle-s1" / "model.zip").unlink()
    for stale in (out / "runs" / "oracle-s1" / "checkpoints").glob("ppo_1024*"):
        stale.unlink()
    # The results as they stand, nothing trained: the failed run is left out and left as it is.
    so_far = experiment("--out", str(out), "--results-only", runs_dir=tmp_path)
    assert so_far.returncode == 0 and "3 of 4 runs finished" in so_far.stdout, so_far.stderr[-3000:]
    assert json.loads((out / "results.json").read_text())["methods"]["oracle"]["seeds"] == [0]
    assert status(out, "oracle-s1")["status"] == "FAILED" and not (out / "runs" / "oracle-s1" / "model.zip").exists()
    named = experiment("--out", str(out), "--results-only", "--seeds", "0", runs_dir=tmp_path)
    assert named.returncode == 2 and "names a grid" in named.stderr
    resumed = experiment("--out", str(out), *GRID, *SMALL, runs_dir=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "3 of 4 runs already succeeded; running the other 1" in resumed.stdout
    assert status(out, "oracle-s1")["status"] == "SUCCEEDED"
    assert "resuming from ppo_512.zip (512 steps)" in (out / "runs" / "oracle-s1" / "train.log").read_text()
    assert models["oracle-s0"] == (out / "runs" / "oracle-s0" / "model.zip").stat().st_mtime_ns


def test_experiment_refuses_another_grid_in_the_same_folder_and_grows_by_more_seeds(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    first = experiment("--out", str(out), "--methods", "oracle", "--seeds", "0", "--steps", "512", *SMALL,
                       runs_dir=tmp_path)  # fmt: skip
    assert first.returncode == 0, first.stderr[-3000:]
    other = experiment("--out", str(out), "--methods", "onehot", "--seeds", "0", "--steps", "512", runs_dir=tmp_path)
    assert other.returncode == 2 and "holds another experiment" in other.stderr
    longer = experiment("--out", str(out), "--methods", "oracle", "--seeds", "0", "--steps", "1024", *SMALL,
                        runs_dir=tmp_path)  # fmt: skip
    assert longer.returncode == 2 and "holds another experiment" in longer.stderr
    # More seeds grow the grid: the run done stays, only the new seed trains.
    model = out / "runs" / "oracle-s0" / "model.zip"
    trained_at = model.stat().st_mtime_ns
    grown = experiment("--out", str(out), "--methods", "oracle", "--seeds", "1,0", "--steps", "512", *SMALL,
                       runs_dir=tmp_path)  # fmt: skip
    assert grown.returncode == 0 and "1 of 2 runs already succeeded; running the other 1" in grown.stdout
    assert json.loads((out / "experiment.json").read_text())["seeds"] == [0, 1]
    assert model.stat().st_mtime_ns == trained_at and status(out, "oracle-s1")["status"] == "SUCCEEDED"
    bad = experiment("--out", str(tmp_path / "bad"), "--methods", "gpt", "--steps", "512", runs_dir=tmp_path)
    assert bad.returncode == 2 and "gpt" in bad.stderr and "Traceback" not in bad.stderr
    nothing = experiment("--out", str(tmp_path / "none"), "--results-only", runs_dir=tmp_path)
    assert nothing.returncode == 2 and "holds no experiment.json" in nothing.stderr
    assert not (tmp_path / "none").exists()


def test_experiment_runs_on_franka_kitchen(tmp_path: Path) -> None:
    out = tmp_path / "kitchen"
    done = experiment("--out", str(out), "--env", "franka_kitchen", "--methods", "oracle", "--seeds", "0",
                      "--steps", "512", *SMALL, runs_dir=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"]["env"] == "franka_kitchen"
    config = json.loads((out / "runs" / "oracle-s0" / "config.json").read_text())
    assert config["env"] == "franka_kitchen" and status(out, "oracle-s0")["status"] == "SUCCEEDED"
    assert [p["steps"] for p in results["methods"]["oracle"]["curve"]] == [0, 512]


def test_experiment_runs_on_babyai_and_evaluates_the_held_out_pairs(tmp_path: Path) -> None:
    out = tmp_path / "babyai"
    done = experiment("--out", str(out), "--env", "babyai_gotolocal", "--methods", "oracle,onehot", "--seeds", "0",
                      "--steps", "512", *SMALL, "--set", "eval_episodes=6", runs_dir=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    held_out = {s.task_id for s in instructions("babyai_gotolocal", "test")}
    for run in ("oracle-s0", "onehot-s0"):
        assert status(out, run)["status"] == "SUCCEEDED"
        last = json.loads((out / "runs" / run / "evaluations.json").read_text())[-1]
        # six test episodes, one per held-out pair; the train episodes only on pairs training sees
        assert set(last["test"]["per_task"]) == held_out
        assert set(last["train"]["per_task"]) and not set(last["train"]["per_task"]) & held_out
    results = json.loads((out / "results.json").read_text())
    assert [p["steps"] for p in results["methods"]["oracle"]["curve"]] == [0, 512]


def test_experiment_on_an_open_declared_env_meets_held_out_missions_live(tmp_path: Path, tiny_encoder_url: str) -> None:
    env_file = tmp_path / "go_to_side.json"
    # Every "right" mission held out; the oracle reads each mission's side.
    env_file.write_text(
        json.dumps(declaration(tasks=[], held_out=["right"], mission_parts={"side": ["left", "right"]}))
    )
    out = tmp_path / "open"
    done = experiment("--out", str(out), "--env", str(env_file), "--methods", "oracle,llm-rp", "--seeds", "0",
                      "--steps", "1024", "--encoder-url", tiny_encoder_url, *SMALL, runs_dir=tmp_path,
                      **IMPORTABLE)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert set(json.loads((out / "vectors" / "llm-rp.json").read_text())) == set(MISSIONS["left"])  # the sample's
    run = status(out, "llm-rp-s0")
    assert run["status"] == "SUCCEEDED" and run["env"] == "go_to_side"
    # The held-out missions came up in the test evaluations and were fetched then, once each.
    assert run["encoder_traffic"]["instructions"] == len(MISSIONS["right"]) and run["encoder_traffic"]["distinct"] == 6
    last = json.loads((out / "runs" / "llm-rp-s0" / "evaluations.json").read_text())[-1]
    assert last["test"]["episodes"] == 4 and last["test"]["per_task"] == {}
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"]["env"]["name"] == "go_to_side"
    assert status(out, "oracle-s0")["status"] == "SUCCEEDED" and set(results["methods"]) == {"oracle", "llm-rp"}


def test_an_experiment_evaluates_its_policies_on_the_hard_phrasings_class_by_class(
    tmp_path: Path, tiny_encoder_url: str
) -> None:
    out = tmp_path / "hard"
    done = experiment("--out", str(out), "--methods", "oracle,inclet", "--seeds", "0", "--steps", "512",
                      "--encoder-url", tiny_encoder_url, *SMALL, "--set", "eval_hard_part=selection",
                      runs_dir=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    for run in ("oracle-s0", "inclet-s0"):
        hard = json.loads((out / "runs" / run / "hard_phrasings.json").read_text())
        assert hard["part"] == "selection" and list(hard["classes"]) == list(hard_classes("clevr_robot"))
        for kind, result in hard["classes"].items():
            told = [p.text for p in hard_phrasings("clevr_robot", "selection", kind)]
            # eval_episodes=4 rounded up to one turn of the class's 8 phrasings, each scored on its own task
            assert result["phrasings"] == told and result["episodes"] == len(result["successes"]) == 8
            assert hard["own"][kind]["episodes"] == 8 and hard["own"][kind]["phrasings"] == [None] * 8
        assert hard["all"]["episodes"] == 32 == hard["own_all"]["episodes"]
    oracle = json.loads((out / "runs" / "oracle-s0" / "hard_phrasings.json").read_text())
    # The oracle reads the task, not the words: the same episodes succeed whichever phrasing it is told.
    assert all(oracle["classes"][k]["successes"] == oracle["own"][k]["successes"] for k in oracle["classes"])
    results = json.loads((out / "results.json").read_text())
    entry = results["methods"]["inclet"]["hard_phrasings"]
    assert entry["part"] == "selection" and entry["classes"]["all"]["episodes"] == 32
    markdown = (out / "results.md").read_text()
    assert "## Hard phrasings (selection part)" in markdown
    assert "| inclet | hard phrasings |" in markdown and "| inclet | own phrasings |" in markdown
    # Paired, episode by episode: the oracle loses nothing to the hard phrasings; no sentence run to compare with.
    oracle_row = next(line for line in markdown.splitlines() if line.startswith("| oracle | hard phrasings |"))
    assert oracle_row.endswith("| +0.00 [+0.00, +0.00] | - |")


def test_a_one_hot_run_refuses_the_hard_phrasings(tmp_path: Path) -> None:
    done = experiment("--out", str(tmp_path / "x"), "--methods", "onehot", "--seeds", "0", "--steps", "512",
                      *SMALL, "--set", "eval_hard_part=selection", runs_dir=tmp_path)  # fmt: skip
    assert done.returncode == 2 and "one-hot codes only" in done.stderr and "Traceback" not in done.stderr
