"""Watch a trained policy: one episode of a run's latest checkpoint, rendered offscreen to frames and a GIF.

The policy plays as the run's evaluation plays it (greedy or sampled, `eval_deterministic`), its sampled actions
drawn from a generator seeded with the episode's seed, so a seed always gives the same frames. CLEVR-Robot's scene
is rendered by MuJoCo on the CPU through Mesa (EGL by default, `MUJOCO_GL`); a declared env (BabyAI, a user's)
by its own `render_mode="rgb_array"`. Rendering is for demos and reports, never during training.
"""

import importlib
import io
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from numpy.typing import ArrayLike
from PIL import Image, ImageDraw
from pydantic import ValidationError
from stable_baselines3 import PPO

import inclet.envs  # noqa: F401  (registers the Gymnasium ids)
from inclet.client import EncoderError
from inclet.envs import instructions as ins
from inclet.envs.adapter import DeclaredEnv
from inclet.envs.declaration import EnvDeclaration
from inclet.trainer.run.config import RunConfig
from inclet.trainer.runs.folder import RunPaths, read_json, write_json
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.policy_input import policy_vectors
from inclet.trainer.vectors.providers import split_texts
from inclet.trainer.vectors.wrappers import StateHistory

log = logging.getLogger("inclet.trainer")

GL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri (MUJOCO_GL=egl) or libosmesa6 (MUJOCO_GL=osmesa)"
_GL_MODULES = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa"}  # MUJOCO_GL -> its context's module; else GLFW
CLIP_SIZE = (240, 180)  # width, height of the report's clips: small files, the balls still tell apart


class RenderUnavailable(RuntimeError):
    """MuJoCo cannot get an offscreen OpenGL context here."""


@dataclass(frozen=True)
class _View:
    """A free camera on the scene (none of the model's own cameras shows the whole table)."""

    lookat: tuple[float, float, float]
    distance: float
    elevation: float
    azimuth: float
    headlight: tuple[float, float] | None = None  # (ambient, diffuse); the scene has no lights of its own


# From the front (-y), so that "behind" is up the image and "left of" is to the left, as the instructions say.
_VIEWS = {
    "clevr_robot": _View(lookat=(0.0, 0.2, 0.0), distance=1.85, elevation=-70.0, azimuth=90.0, headlight=(0.45, 0.6))
}


@dataclass
class Episode:
    """One rendered episode: frame 0 is the start, frame i the scene after action i."""

    instruction: str
    task: str | None  # the goal the episode is scored against (the env's task id); None: an open env's own
    split: str | None  # "train", "test" or None for an instruction outside the env's catalogue
    frames: list[np.ndarray]  # H x W x 3 uint8
    actions: list[int]
    action_labels: list[str]  # what each action does, in the env's words
    rewards: list[float]
    success: bool
    episode_return: float
    render_ms_per_frame: float

    def gif(self, fps: int = 10) -> bytes:
        """An animated GIF (looping) with the step and, on the last frame, the verdict in a corner. The label also
        keeps each frame distinct: the GIF writer merges identical frames (a push against a wall moves nothing)."""
        images = []
        for i, frame in enumerate(self.frames):
            image = Image.fromarray(frame)
            label = f"{i}/{len(self.frames) - 1}"
            if i == len(self.frames) - 1:
                label += " success" if self.success else " no success"
            draw = ImageDraw.Draw(image)
            left, top, right, bottom = draw.textbbox((4, 2), label)
            draw.rectangle((left - 2, top - 2, right + 2, bottom + 2), fill=(255, 255, 255))
            draw.text((4, 2), label, fill=(0, 0, 0))
            images.append(image)
        # One palette for all frames, without dithering: a third of the bytes of per-frame dithered palettes.
        samples = [images[0], images[len(images) // 2], images[-1]]
        mosaic = Image.new("RGB", (images[0].width, images[0].height * len(samples)))
        for k, image in enumerate(samples):
            mosaic.paste(image, (0, image.height * k))
        palette = mosaic.quantize(colors=64, dither=Image.Dither.NONE)
        frames = [image.quantize(palette=palette, dither=Image.Dither.NONE) for image in images]
        out = io.BytesIO()
        frames[0].save(out, format="GIF", save_all=True, append_images=frames[1:], duration=1000 // fps, loop=0)
        return out.getvalue()


def render_episode(
    run_dir: Path,
    instruction: str | None,
    task: str | None = None,
    *,
    seed: int = 0,
    connection: EncoderConnection | None = None,
    width: int = 320,
    height: int = 240,
) -> Episode:
    """One episode of the latest checkpoint of the run in `run_dir`, conditioned on `instruction`, scored against
    `task` (default: the instruction's own task; required for an instruction outside the env's catalogue). An env
    declared without tasks plays its own episodes: of `instruction` (drawn until it comes), or when None, the
    first its `seed` draws.

    Encoder methods take the vector from the run's `vector_table` when it has the instruction, else from the
    encoder through `connection` (default: the run's own encoder URL and deadline, the environment's token).
    ValueError on bad input (no run, no checkpoint, an unknown task, ...), `RenderUnavailable` when OpenGL cannot
    be had, `EncoderError` from the encoder.
    """
    config, paths, policy = _load_run(Path(run_dir))
    return _episode(config, paths, policy, instruction, task, seed, connection, None, width, height)


def render_clips(
    run_dir: Path, connection: EncoderConnection | None = None, vectors: Mapping[str, ArrayLike] | None = None
) -> dict[str, Any]:
    """GIFs of one train and one test instruction's episode in the run folder, recorded in its `clips.json` for the
    report; when they cannot be rendered, the record says why. `vectors`: the table the run trained with, if any
    (else its `vector_table`, else the encoder, whose cache has the run's instructions)."""
    paths = RunPaths(Path(run_dir))
    start = time.perf_counter()
    try:
        config, _, policy = _load_run(paths.root)
        link = connection.for_run(config) if connection else None  # the encoder the run trained with
        clips = []
        for split, text in _clip_instructions(config):
            width, height = CLIP_SIZE
            episode = _episode(config, paths, policy, text, None, config.seed, link, vectors, width, height, split)
            paths.clip(split).write_bytes(episode.gif())
            clips.append(
                {
                    "split": split,
                    "instruction": episode.instruction,
                    "task": episode.task,
                    "file": paths.clip(split).name,
                    "success": episode.success,
                    "frames": len(episode.frames),
                    "render_ms_per_frame": round(episode.render_ms_per_frame, 2),
                }
            )
        record: dict[str, Any] = {"clips": clips, "seed": config.seed}
    except Exception as exc:  # a clip is the report's extra: whatever stops it must not fail a run that trained
        log.warning("no clips: %s", exc, exc_info=not isinstance(exc, RenderUnavailable | EncoderError | ValueError))
        record = {"clips": [], "error": f"{type(exc).__name__}: {exc}"}
    record["seconds"] = round(time.perf_counter() - start, 2)
    write_json(paths.clips, record)
    log.info("clips rendered in %.1fs", record["seconds"])
    return record


def _clip_instructions(config: RunConfig) -> list[tuple[str, str | None]]:
    """The first task's train instruction and the last task's test one: two different goals to watch. An env
    without tasks: an episode it draws on each split (None)."""
    declaration = config.declaration
    splits = ["train", "test"] if declaration.has_test_split else ["train"]
    if declaration.open:
        return [(split, None) for split in splits]
    texts = {split: split_texts(config, split) for split in splits}
    return [(split, texts[split][0 if split == "train" else -1]) for split in splits if texts[split]]


# --- the run, the task and the vector ---------------------------------------------------------------------------


def _load_run(run_dir: Path) -> tuple[RunConfig, RunPaths, PPO]:
    paths = RunPaths(run_dir)
    data = read_json(paths.config) if run_dir.is_dir() else None
    if data is None:
        raise ValueError(f"{run_dir} is not a run folder (no config.json)")
    try:
        config = RunConfig.model_validate(data)
    except ValidationError as exc:  # pydantic's own message runs over many lines
        raise ValueError(f"{paths.config} is not a config this trainer reads: {exc.errors()[0]['msg']}") from None
    if config.env_name not in _VIEWS and config.declaration.samples_split:
        # Refused: on a CPU FrankaKitchen's scene takes about a second a frame, minutes an episode.
        raise ValueError(
            f"rendering {config.env_name} is not supported: only {', '.join(_VIEWS)} and declared envs that render "
            "rgb_array frames"
        )
    checkpoint = paths.latest_checkpoint()
    if checkpoint is None:
        raise ValueError(f"run {run_dir.name} has no checkpoint yet: nothing to watch")
    return config, paths, PPO.load(checkpoint[0], device="cpu")


def _resolve_task(
    declaration: EnvDeclaration, instruction: str | None, task: str | None
) -> tuple[ins.Task | None, ins.Instruction | None]:
    """The task to score against and the catalogue entry of `instruction` (None outside the catalogue); an open
    env has neither: its episode's own mission is the goal."""
    env = declaration.name
    if declaration.open:
        if task is not None:
            raise ValueError(f"{env} is declared without tasks: its episodes are scored on their own missions")
        return None, None
    if instruction is None:
        raise ValueError(f"pick one of {env}'s instructions to play")
    known = next((s for s in declaration.instructions() if s.text == instruction), None)
    ids = [t.id for t in declaration.task_list()]
    if task is None:
        if known is None:
            raise ValueError(
                f"{instruction!r} is not one of {env}'s instructions: pick a task to score it against, one of "
                f"{', '.join(ids)}"
            )
        task = known.task_id
    elif task not in ids:
        raise ValueError(f"unknown task {task!r} for {env}; choose one of {', '.join(ids)}")
    return declaration.task(task), known


def _task_vector(
    config: RunConfig,
    paths: RunPaths,
    instruction: str,
    scored: ins.Task | None,
    known: ins.Instruction | None,
    connection: EncoderConnection | None,
    vectors: Mapping[str, ArrayLike] | None,
) -> np.ndarray:
    """The vector the run's policy reads for `instruction` (`policy_vectors`, as its training read them)."""
    if config.method == "onehot" and known is None:
        raise ValueError(f"a one-hot run codes only {config.env_name}'s own instructions, not {instruction!r}")
    if connection is None:
        connection = TrainerSettings().encoder()
    else:  # the caller's encoder, not the run's own
        config = config.model_copy(update={"encoder_url": None, "encoder_deadline_s": None})
    provider = policy_vectors(config, connection, paths, vectors, fit=False)
    # The goal the instruction names; outside the catalogue only the scored task can stand for it (an open env's
    # oracle parses the mission itself).
    index = known.task_index if known else (scored.index if scored else -1)
    return np.asarray(provider.vector(instruction, index), dtype=np.float32)


# --- playing and rendering -------------------------------------------------------------------------------------

# Sampled actions come from torch's global generator, seeded per episode: one episode at a time keeps a seed's
# frames the same when a threaded server renders for several callers.
_PLAYING = threading.Lock()


def _episode(
    config: RunConfig,
    paths: RunPaths,
    policy: PPO,
    instruction: str | None,
    task: str | None,
    seed: int,
    connection: EncoderConnection | None,
    vectors: Mapping[str, ArrayLike] | None,
    width: int,
    height: int,
    split: str = "all",
) -> Episode:
    scored, known = _resolve_task(config.declaration, instruction, task)
    expected = int(policy.observation_space.shape[0])
    frames: list[np.ndarray] = []
    actions: list[int] = []
    rewards: list[float] = []
    render_s = 0.0
    info: dict[str, Any] = {"is_success": False}
    with _PLAYING, torch.random.fork_rng(devices=[]), _scene(config, split, height, width) as scene:
        torch.manual_seed(seed)
        if scored is None:  # an open env: its own mission, the one asked for or the seed's
            options = {} if instruction is None else {"instruction": instruction}
        else:  # the task asked for; the policy is told `instruction`, whichever phrasing the env drew
            options = {"task_id": scored.id}
        obs, reset_info = scene.env.reset(seed=seed, options=options)
        instruction = instruction if instruction is not None else reset_info["instruction"]
        vector = _task_vector(config, paths, instruction, scored, known, connection, vectors)
        one_state = int(np.prod(scene.env.observation_space.shape))
        state_dim = one_state * config.state_history
        if state_dim + len(vector) != expected:
            raise ValueError(f"the vector has {len(vector)} dimensions, the run's policy reads {expected - state_dim}")
        history = StateHistory(1, config.state_history, one_state)
        history.start([0], np.asarray(obs, dtype=np.float32).reshape(1, -1))
        done = False
        while True:
            start = time.perf_counter()
            frames.append(scene.frame())
            render_s += time.perf_counter() - start
            if done:
                break
            seen = np.concatenate((history.stacked()[0], vector))
            action, _ = policy.predict(seen, deterministic=config.eval_deterministic)
            obs, reward, terminated, truncated, info = scene.env.step(int(action))
            history.push(np.asarray(obs, dtype=np.float32).reshape(1, -1))
            actions.append(int(action))
            rewards.append(float(reward))
            done = terminated or truncated
    return Episode(
        instruction=instruction,
        task=scored.id if scored else None,
        split=known.split if known else (config.declaration.split_of_mission(instruction) if scored is None else None),
        frames=frames,
        actions=actions,
        action_labels=[scene.label(a) for a in actions],
        rewards=rewards,
        success=bool(info["is_success"]),
        episode_return=float(sum(rewards)),
        render_ms_per_frame=1000 * render_s / len(frames),
    )


@dataclass
class _Scene:
    """The env an episode plays in, what renders its current frame, and what an action does in words."""

    env: gym.Env
    frame: Callable[[], np.ndarray]
    label: Callable[[int], str]


# CLEVR-Robot's action a pushes ball a // 8 in direction a % 8 (behind = +y, left of = -x).
_CLEVR_DIRECTIONS = ("right", "behind", "left", "in front", "behind-right", "behind-left", "front-left", "front-right")


@contextmanager
def _scene(config: RunConfig, split: str, height: int, width: int) -> Iterator[_Scene]:
    """CLEVR-Robot with every task, seen by MuJoCo's camera; else the declared env on `split`, by its own frames."""
    if config.env_name in _VIEWS:
        env = gym.make(config.gym_id, split="all")  # every task, whichever the run trained on
        try:
            renderer, camera, data = _renderer(env, config.env_name, height, width)
            try:

                def frame() -> np.ndarray:
                    renderer.update_scene(data, camera=camera)
                    return renderer.render()

                colours = ins.clevr_colours()
                yield _Scene(env, frame, lambda a: f"push {colours[a // 8]} {_CLEVR_DIRECTIONS[a % 8]}")
            finally:
                renderer.close()  # left to the garbage collector, mujoco's GL context prints an AttributeError at exit
        finally:
            env.close()
        return
    declared = DeclaredEnv(config.declaration, split, render_mode="rgb_array")  # type: ignore[arg-type]
    try:
        # Gymnasium's envs name their actions where they have names (minigrid: an IntEnum of turns and moves).
        names = getattr(declared.env.unwrapped, "actions", None)

        def label(action: int) -> str:
            try:
                return names(action).name.replace("_", " ") if names is not None else str(action)  # type: ignore[misc]
            except (TypeError, ValueError):
                return str(action)

        yield _Scene(declared, lambda: _env_frame(declared, height, width), label)
    finally:
        declared.close()


def _env_frame(env: DeclaredEnv, height: int, width: int) -> np.ndarray:
    """The env's own rgb_array frame, fitted into `width` x `height` with its proportions kept (black bars)."""
    frame = env.render()
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise RenderUnavailable(f"{env.declaration.gym_id} rendered no rgb_array frame (got {type(frame).__name__})")
    image = Image.fromarray(np.ascontiguousarray(frame[..., :3], dtype=np.uint8))
    scale = min(width / image.width, height / image.height)
    size = (max(1, round(image.width * scale)), max(1, round(image.height * scale)))
    # Nearest keeps a grid world's cells sharp when enlarged; a box filter keeps thin lines when shrunk.
    image = image.resize(size, Image.Resampling.NEAREST if scale >= 1 else Image.Resampling.BOX)
    canvas = Image.new("RGB", (width, height))
    canvas.paste(image, ((width - size[0]) // 2, (height - size[1]) // 2))
    return np.asarray(canvas)


def _renderer(env: gym.Env, env_name: str, height: int, width: int) -> tuple[Any, mujoco.MjvCamera, mujoco.MjData]:
    """An offscreen renderer (`mujoco.Renderer`) of `env`'s scene, the camera to render it with and its data."""
    inner = env.unwrapped
    model, data = inner.model, inner.data  # type: ignore[attr-defined]
    view = _VIEWS[env_name]
    if view.headlight is not None:  # the render env's own model: what the lights look like, not the physics
        model.vis.headlight.ambient[:] = view.headlight[0]
        model.vis.headlight.diffuse[:] = view.headlight[1]
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = view.lookat
    camera.distance, camera.elevation, camera.azimuth = view.distance, view.elevation, view.azimuth
    backend = os.environ.get("MUJOCO_GL", "")
    with _quiet_failed_gl_context():
        try:
            _bind_gl_backend(backend)
            # `mujoco.Renderer` itself, which mujoco leaves out when its GL import failed at its own import.
            from mujoco.rendering.classic.renderer import Renderer

            return Renderer(model, height, width), camera, data
        except Exception as exc:  # no display for GLFW, or Mesa's EGL / OSMesa absent: all mean no offscreen GL
            error = f"{type(exc).__name__}: {exc}"
        # Not chained: the traceback would keep the failed GL context alive past the quiet block.
    raise RenderUnavailable(
        f"MuJoCo cannot render offscreen (MUJOCO_GL={backend or 'unset'}: {error}); headless rendering needs the "
        f"Debian packages {GL_PACKAGES}"
    )


@contextmanager
def _quiet_failed_gl_context() -> Iterator[None]:
    """Drop the AttributeError that the `__del__` of mujoco's EGL or OSMesa `GLContext` raises when its
    `__init__` failed (Python would print it as "Exception ignored ... Traceback" beside our one-line error)."""
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        if not (isinstance(unraisable.exc_value, AttributeError) and "GLContext" in repr(unraisable.object)):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous


def _bind_gl_backend(backend: str) -> None:
    """Make MuJoCo's renderer use the backend MUJOCO_GL names now, even if mujoco was imported before it was chosen.

    mujoco binds its GL context class once, when `mujoco.rendering.classic.gl_context` is first imported, from
    MUJOCO_GL; unset, that is GLFW, which needs a display. The trainer package sets a headless default where it
    starts, but the envs may have imported mujoco before: bind again then.
    """
    from mujoco.rendering.classic import gl_context

    bound = getattr(getattr(gl_context, "GLContext", None), "__module__", None)
    if bound != _GL_MODULES.get(backend, "mujoco.glfw"):
        importlib.reload(gl_context)
