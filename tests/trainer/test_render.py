"""Watching a policy: real MuJoCo rendering offscreen (Mesa), a tiny real run, the GIF, the CLI and the report."""

import io
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from inclet.client import EncodeOptions, EncoderClient, EncoderError, EncodeResponse
from inclet.envs.instructions import instruction_texts, instructions
from inclet.trainer.cli import build_parser
from inclet.trainer.commands.render import render_command
from inclet.trainer.outputs import episodes
from inclet.trainer.outputs.episodes import RenderUnavailable, render_clips, render_episode
from inclet.trainer.outputs.report import write_report
from inclet.trainer.run.config import PPOConfig, RunConfig
from inclet.trainer.run.training import train
from inclet.trainer.runs.execute import execute_run
from inclet.trainer.runs.folder import RunPaths, read_json, write_json
from inclet.trainer.runs.store import RunStore
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.providers import EncoderVectors, split_texts

TRAIN = instructions("clevr_robot", "train")[0]  # "Push the red ball behind the blue ball"
TINY = RunConfig(
    env="clevr_robot",
    method="oracle",
    total_steps=1024,
    n_envs=2,
    eval_every=0,
    eval_episodes=2,
    ppo=PPOConfig(batch_size=64, n_minibatches=8, n_epochs=2),
)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny oracle run, trained and reported as every run is (clips included)."""
    store = RunStore(tmp_path_factory.mktemp("runs"))
    run_id = store.create(TINY).id
    assert execute_run(store, run_id, TrainerSettings().encoder()) == "SUCCEEDED"
    return store.dir(run_id)


def test_frames_have_the_size_asked_show_the_scene_and_repeat_for_a_seed(run_dir: Path) -> None:
    first = render_episode(run_dir, TRAIN.text, seed=3, width=160, height=120)
    again = render_episode(run_dir, TRAIN.text, seed=3, width=160, height=120)
    assert first.task == TRAIN.task_id and first.split == "train"
    assert len(first.frames) == len(first.actions) + 1 == len(first.rewards) + 1
    assert all(f.shape == (120, 160, 3) and f.dtype == np.uint8 for f in first.frames)
    assert len(np.unique(first.frames[0].reshape(-1, 3), axis=0)) > 10  # balls, walls, table: not one colour
    assert first.episode_return == pytest.approx(sum(first.rewards)) and first.render_ms_per_frame > 0
    assert first.actions == again.actions
    assert all(np.array_equal(a, b) for a, b in zip(first.frames, again.frames, strict=True))
    other = render_episode(run_dir, TRAIN.text, seed=4, width=160, height=120)
    assert not np.array_equal(other.frames[0], first.frames[0])  # the seed places the balls


def test_the_gif_decodes_to_every_frame_and_loops(run_dir: Path) -> None:
    episode = render_episode(run_dir, TRAIN.text, "blue_right_of_red", width=96, height=72)
    assert episode.task == "blue_right_of_red"  # scored against the task asked, told the train instruction
    gif = Image.open(io.BytesIO(episode.gif(fps=20)))
    assert gif.format == "GIF" and gif.size == (96, 72) and gif.info["loop"] == 0
    assert gif.n_frames == len(episode.frames)


def test_an_instruction_outside_the_catalogue_needs_a_task(run_dir: Path) -> None:
    episode = render_episode(
        run_dir, "Roll the red ball up behind the blue one", "red_behind_blue", width=64, height=48
    )
    assert episode.split is None and episode.task == "red_behind_blue"
    with pytest.raises(ValueError, match="pick a task to score it against, one of red_behind_blue, "):
        render_episode(run_dir, "Roll the red ball up behind the blue one")
    with pytest.raises(ValueError, match="unknown task 'red_under_blue'"):
        render_episode(run_dir, TRAIN.text, "red_under_blue")


@pytest.mark.parametrize("components", [None, 8])
def test_an_encoder_run_reads_its_vector_table_scaled_as_in_training(tmp_path: Path, components: int | None) -> None:
    # An encoder method's run without an encoder: its vectors come from a table, as an experiment's do.
    rng = np.random.default_rng(0)
    table = {text: rng.normal(3.0, 2.0, 16).tolist() for text in instruction_texts("clevr_robot")}
    write_json(tmp_path / "vectors.json", table)
    update = {"method": "inclet", "vector_table": str(tmp_path / "vectors.json"), "vector_components": components}
    config = TINY.model_copy(update=update)
    assert train(tmp_path / "run", config) == "SUCCEEDED"
    nowhere = EncoderConnection(url="http://127.0.0.1:9", deadline_s=0.2, timeout_s=0.1)
    first = render_episode(tmp_path / "run", TRAIN.text, connection=nowhere, width=64, height=48)
    again = render_episode(tmp_path / "run", TRAIN.text, connection=nowhere, width=64, height=48)
    assert first.actions == again.actions and len(first.frames) == len(first.actions) + 1

    trained = EncoderVectors(nowhere, config.encode_options())  # what training fed the policy
    trained.load_table(table, "the table")
    trained.standardize(split_texts(config, "train"), unit_norm=True, components=components)
    scored, known = episodes._resolve_task(config.declaration, TRAIN.text, None)
    rendered = episodes._task_vector(config, RunPaths(tmp_path / "run"), TRAIN.text, scored, known, nowhere, None)
    assert np.array_equal(rendered, trained.vector(TRAIN.text, 0)) and len(rendered) == (components or 16)
    with pytest.raises(EncoderError):  # outside the table: the encoder is asked
        render_episode(tmp_path / "run", "Dance", "red_behind_blue", connection=nowhere)


def test_an_encoder_run_asks_for_each_instruction_once_clips_included(
    tmp_path: Path, tiny_encoder_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The report's clips play with the vectors training fetched, not a second request to the encoder.
    asked: list[str] = []
    real_encode = EncoderClient.encode_batch  # every way of the client to the encoder goes through it

    def counted(self: EncoderClient, texts: Sequence[str], options: EncodeOptions | None = None) -> EncodeResponse:
        asked.extend(texts)
        return real_encode(self, texts, options)

    monkeypatch.setattr(EncoderClient, "encode_batch", counted)
    store = RunStore(tmp_path / "runs")
    config = TINY.model_copy(update={"method": "llm-rp"})
    run_id = store.create(config).id
    assert execute_run(store, run_id, TrainerSettings().encoder(tiny_encoder_url)) == "SUCCEEDED"
    clips = read_json(RunPaths(store.dir(run_id)).clips)
    assert [clip["split"] for clip in clips["clips"]] == ["train", "test"], clips
    assert sorted(asked) == sorted(instruction_texts("clevr_robot"))  # train, then test, then nothing more


def test_the_cli_renders_in_a_fresh_process_that_imported_mujoco_first(run_dir: Path, tmp_path: Path) -> None:
    # mujoco imported before the trainer package, MUJOCO_GL unset: it bound GLFW, and rendering must still work.
    script = "import mujoco, sys; from inclet.trainer.cli import main; main(sys.argv[1:])"
    out = tmp_path / "episode.gif"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    args = ["render", str(run_dir), "--instruction", TRAIN.text, "--seed", "1", "--out", str(out)]
    done = subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "on task red_behind_blue (a train instruction), return" in done.stdout
    assert " frames (" in done.stdout and "ms a frame" in done.stdout and Image.open(out).n_frames > 1
    assert "AttributeError" not in done.stderr  # the renderer was closed, not left to the garbage collector


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("no folder", "is not a run folder"),
        ("no checkpoint", "has no checkpoint yet"),
        ("unknown task", "unknown task 'nope' for clevr_robot; choose one of red_behind_blue"),
        ("outside the catalogue", "pick a task to score it against"),
        ("kitchen", "rendering franka_kitchen is not supported: only clevr_robot"),
    ],
)
def test_the_cli_says_what_is_wrong_in_one_line(
    case: str, message: str, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, instruction, task = run_dir, TRAIN.text, []
    if case == "no folder":
        folder = tmp_path / "missing"
    elif case == "no checkpoint":
        store = RunStore(tmp_path)
        folder = store.dir(store.create(TINY).id)
    elif case == "kitchen":
        store = RunStore(tmp_path)
        folder = store.dir(store.create(RunConfig(env="franka_kitchen", method="oracle", total_steps=1)).id)
    elif case == "unknown task":
        task = ["--task", "nope"]
    else:
        instruction = "Dance with the balls"
    args = build_parser().parse_args(["render", str(folder), "--instruction", instruction, *task])
    assert render_command(TrainerSettings(), args) == 2  # bad input, as every command's
    err = capsys.readouterr().err
    assert err.startswith("render: ") and message in err and err.count("\n") == 1


def test_the_report_links_a_train_and_a_test_clip(run_dir: Path) -> None:
    report = (run_dir / "report.md").read_text()
    assert "## Episodes" in report
    for split in ("train", "test"):
        assert f"![{split} episode](clip_{split}.gif)" in report
        clip = Image.open(run_dir / f"clip_{split}.gif")
        assert clip.size == (240, 180) and 1 < clip.n_frames <= 51  # at most an episode: 50 steps and the start


@pytest.mark.filterwarnings("ignore::glfw.GLFWError")  # GLFW's own complaint that there is no display
def test_without_gl_the_cli_fails_cleanly_and_the_report_says_so(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # GLFW without a display is what a machine without offscreen GL gives; once MUJOCO_GL is restored, the next
    # render binds EGL again.
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RenderUnavailable, match="libegl1 libegl-mesa0 libgl1-mesa-dri"):
        render_episode(run_dir, TRAIN.text, width=64, height=48)
    args = build_parser().parse_args(["render", str(run_dir), "--instruction", TRAIN.text])
    assert render_command(TrainerSettings(), args) == 1
    assert "render: MuJoCo cannot render offscreen" in capsys.readouterr().err
    copy = tmp_path / "run"
    copy.mkdir()
    for name in ("config.json", "evaluations.json", "final_evaluation.json"):
        (copy / name).write_bytes((run_dir / name).read_bytes())
    (copy / "checkpoints").symlink_to(run_dir / "checkpoints")
    assert render_clips(copy)["clips"] == []
    report = write_report(copy).read_text()
    (line,) = [line for line in report.splitlines() if line.startswith("No clips: ")]
    assert "cannot render offscreen" in line and not (copy / "clip_train.gif").exists()


def test_babyai_plays_in_its_own_frames_named_actions_and_all(tmp_path: Path) -> None:
    """A declared env renders through its own `rgb_array` frames: the built-in BabyAI GoToLocal, here, the policy
    told a held-out mission, the episode scored on its task and named in minigrid's actions."""
    config = TINY.model_copy(update={"env": "babyai_gotolocal", "total_steps": 512})
    assert train(tmp_path, config) == "SUCCEEDED"
    test = instructions("babyai_gotolocal", "test")[0]
    first = render_episode(tmp_path, test.text, seed=1, width=128, height=128)
    assert first.task == test.task_id and first.split == "test" and first.instruction == test.text
    assert all(f.shape == (128, 128, 3) and f.dtype == np.uint8 for f in first.frames)
    assert len(first.frames) == len(first.actions) + 1 and len(np.unique(first.frames[0].reshape(-1, 3), axis=0)) > 4
    minigrid_actions = {"left", "right", "forward", "pickup", "drop", "toggle", "done"}
    assert set(first.action_labels) <= minigrid_actions and len(first.action_labels) == len(first.actions)
    again = render_episode(tmp_path, test.text, seed=1, width=128, height=128)
    assert first.actions == again.actions and all(
        np.array_equal(a, b) for a, b in zip(first.frames, again.frames, strict=True)
    )
    other = render_episode(tmp_path, test.text, seed=2, width=128, height=128)
    assert not np.array_equal(other.frames[0], first.frames[0])  # the seed lays out the room
    clips = render_clips(tmp_path)["clips"]
    assert [c["split"] for c in clips] == ["train", "test"] and all(c["frames"] > 1 for c in clips)
