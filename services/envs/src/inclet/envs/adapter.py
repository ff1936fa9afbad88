"""A declared env (:mod:`inclet.envs.declaration`) adapted to the form the trainer reads: a flat float32 state, and an
``info`` with ``instruction``, ``task_id``, ``task_index``, ``split`` and ``is_success``, whatever the env's
own observation and info look like.
"""

from __future__ import annotations

import contextlib
import importlib
import io
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

from inclet.envs.declaration import EnvDeclaration
from inclet.envs.instructions import SPLITS, Instruction, Split, Task

_FLAT_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


class DeclarationError(ValueError):
    """A declaration that does not fit its env (unknown id, missing instruction, a state that cannot be flat)."""


def make_env(declaration: EnvDeclaration, **kwargs: Any) -> gym.Env:
    """The env a declaration names, as the env's package makes it (`kwargs` beside the declared ones)."""
    for module in declaration.imports:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise DeclarationError(f"imports: cannot import {module!r}: {exc}") from None
    gym_id, kwargs = declaration.gym_id, {**declaration.kwargs, **kwargs}
    if gym_id in gym.registry:
        env = gym.make(gym_id, **kwargs)
    elif ":" in gym_id:
        module, name = gym_id.split(":", 1)
        try:
            target = getattr(importlib.import_module(module), name, None)
        except ImportError as exc:
            raise DeclarationError(f"gym_id {gym_id!r}: cannot import {module!r}: {exc}") from None
        if name in gym.registry:  # Gymnasium's own `module:EnvId` form
            env = gym.make(name, **kwargs)
        elif isinstance(target, type) and issubclass(target, gym.Env):
            env = target(**kwargs)
        else:
            raise DeclarationError(f"gym_id {gym_id!r}: {module} has no registered id or gymnasium.Env {name!r}")
    else:
        raise DeclarationError(
            f"gym_id {gym_id!r} is not a registered Gymnasium id (is its package installed and named in imports?) "
            "nor module:Class"
        )
    return TimeLimit(env, declaration.max_episode_steps) if declaration.max_episode_steps else env


def state_fields(declaration: EnvDeclaration, space: spaces.Space) -> list[str] | None:
    """The dict observation's fields that form the state, in order (None: the observation is flattened whole);
    raises `DeclarationError` for a field that is missing or cannot be flattened."""
    if not isinstance(space, spaces.Dict):
        if declaration.instruction.observation is not None:
            raise DeclarationError(
                f"instruction: the observation is a {type(space).__name__}, it has no field "
                f"{declaration.instruction.observation!r}"
            )
        if not isinstance(space, _FLAT_SPACES):
            raise DeclarationError(f"the observation, a {type(space).__name__}, cannot be flattened into a state")
        return None
    key = declaration.instruction.observation
    if key is not None and key not in space.spaces:
        raise DeclarationError(f"instruction: the observation has no field {key!r}; it has {sorted(space.spaces)}")
    fields = declaration.state or [k for k in space.spaces if k != key]
    for name in fields:
        if name not in space.spaces:
            raise DeclarationError(f"state: the observation has no field {name!r}; it has {sorted(space.spaces)}")
        if not isinstance(space[name], _FLAT_SPACES):
            raise DeclarationError(
                f"state: the observation field {name!r}, a {type(space[name]).__name__}, cannot be flattened "
                "(Box, Discrete, MultiDiscrete and MultiBinary can); leave it out of state"
            )
    return fields


class DeclaredEnv(gym.Env):
    """The declared env on `split`, restricted to `tasks` (all when None).

    ``reset`` draws the env's episodes until the instruction is one of the split's phrasings of those tasks
    (``options`` may fix ``task_id`` or ``instruction``); an open declaration (no tasks) takes every episode of
    the split, or only those of a given ``instruction``. The state is the declared observation fields flattened
    (discrete ones as one-hots) and scaled. ``render_mode="rgb_array"`` renders the env's own frames.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        declaration: EnvDeclaration,
        split: Split = "train",
        tasks: Sequence[str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
        self.declaration = declaration
        self.split = split
        self.tasks = declaration.select_tasks(tasks)
        self.render_mode = render_mode
        self.env = make_env(declaration, **({"render_mode": render_mode} if render_mode else {}))
        self._fields = state_fields(declaration, self.env.observation_space)
        encoders = self._state_encoders()
        self._encoders = [encode for _, encode in encoders]
        dim = sum(size for size, _ in encoders)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = self.env.action_space
        self._by_text = {s.text: s for s in declaration.instructions()}
        self._instruction: Instruction | None = None
        self._text = ""
        self._task: Task | None = None
        self._succeeded = False

    # Pickled (a checkpoint's envs mid-episode), the env leaves out its state encoders, closures made from the
    # declaration, and makes them again.
    def __getstate__(self) -> dict[str, Any]:
        return {key: value for key, value in self.__dict__.items() if key != "_encoders"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._encoders = [encode for _, encode in self._state_encoders()]

    def _state_encoders(self) -> list[tuple[int, Callable[[Any], np.ndarray]]]:
        """Per state part (the declared fields, else the whole observation): its size and what flattens it."""
        inner = self.env.observation_space
        if self._fields:
            return [self._encoder(field, inner[field]) for field in self._fields]
        return [self._encoder(None, inner)]

    def _encoder(self, field: str | None, space: spaces.Space) -> tuple[int, Callable[[Any], np.ndarray]]:
        """The size of a state part and what flattens it: one-hots per entry of the last axis (`state_onehot`),
        else Gymnasium's flattening, divided by `state_scale`."""
        sizes = self.declaration.state_onehot.get(field) if field is not None else None
        if sizes is not None:
            if not isinstance(space, spaces.Box) or space.shape[-1:] != (len(sizes),):
                raise DeclarationError(
                    f"state_onehot: {field!r} must be a Box whose last axis has {len(sizes)} entries, not {space}"
                )
            return _onehot_encoder(space.shape, np.asarray(sizes))
        scale = self.declaration.state_scale.get(field) if field is not None else None
        divisor = None if scale is None else np.asarray(scale, dtype=np.float32)

        def encode(value: Any) -> np.ndarray:
            flat = np.asarray(spaces.flatten(space, value), dtype=np.float32)
            if divisor is None:
                return flat
            return (flat.reshape(-1, divisor.size) / divisor).ravel()

        return spaces.flatdim(space), encode

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        accepts, wanted = self._accepts(options or {})
        text = ""
        for _ in range(self.declaration.max_resets):
            # Some levels print each layout they reject (BabyAI: an unreachable object).
            with contextlib.redirect_stdout(io.StringIO()):
                obs, info = self.env.reset(seed=int(self.np_random.integers(2**31)))
            text = self._read_instruction(obs, info)
            if accepts(text):
                self._text = text
                self._instruction = self._by_text.get(text)
                self._task = self.declaration.task(self._instruction.task_id) if self._instruction else None
                self._succeeded = False
                return self._state(obs), self._info(False)
        raise RuntimeError(
            f"{self.declaration.gym_id} drew no instruction of {wanted} in {self.declaration.max_resets} resets "
            f"(its last: {text!r})"
        )

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        rule = self.declaration.success
        if rule.reward_above is not None:
            self._succeeded |= float(reward) > rule.reward_above
        elif terminated or truncated:
            if rule.info not in info:
                raise KeyError(f"the env's last info of an episode has no {rule.info!r} (the declared success key)")
            self._succeeded = bool(info[rule.info])
        return self._state(obs), float(reward), bool(terminated), bool(truncated), self._info(self._succeeded)

    def render(self) -> np.ndarray | None:
        return self.env.render()  # type: ignore[return-value]

    def close(self) -> None:
        self.env.close()

    def _accepts(self, options: dict[str, Any]) -> tuple[Callable[[str], bool], str]:
        """Which instructions an episode may start with, and those words for an error."""
        split = options.get("split", self.split)
        if self.declaration.open:
            if options.get("task_id") is not None:
                raise ValueError("an env declared without tasks has no task to fix an episode's goal by")
            if options.get("instruction") is not None:  # the env's own missions: drawn until it comes
                text = options["instruction"]
                return {text}.__contains__, repr(text)
            if split == "all" or not self.declaration.held_out:
                return (lambda text: True), "any"
            return (lambda text: self.declaration.split_of_mission(text) == split), f"the {split} split"
        ids = {t.id for t in self.tasks}
        if "instruction" in options:
            text = options["instruction"]
            if text not in self._by_text or self._by_text[text].task_id not in ids:
                raise ValueError(f"instruction {text!r} is not one of this env's tasks")
            return {text}.__contains__, repr(text)
        if "task_id" in options:
            if options["task_id"] not in ids:
                raise ValueError(f"task {options['task_id']!r} is not one of this env's tasks")
            ids = {options["task_id"]}
        texts = {s.text for s in self.declaration.instructions(split) if s.task_id in ids}
        if not texts:
            raise ValueError(f"no {split} phrasing for the tasks {sorted(ids)}")
        return texts.__contains__, f"{sorted(texts)[:3]}..."

    def _read_instruction(self, obs: Any, info: dict[str, Any]) -> str:
        source = self.declaration.instruction
        if source.observation is not None:
            text = obs[source.observation]
        elif source.info in info:
            text = info[source.info]
        else:
            raise DeclarationError(f"instruction: the reset info has no {source.info!r}; it has {sorted(info)}")
        if not isinstance(text, str) or not text.strip():
            raise DeclarationError(f"instruction: expected a non-empty string, got {text!r}")
        return text

    def _state(self, obs: Any) -> np.ndarray:
        if self._fields is None:
            return self._encoders[0](obs)
        return np.concatenate([encode(obs[field]) for field, encode in zip(self._fields, self._encoders, strict=True)])

    def _info(self, is_success: bool) -> dict[str, Any]:
        task = self._task
        return {
            "task_id": task.id if task else None,
            "task_index": task.index if task else -1,
            "goal": task.goal if task else None,
            "instruction": self._text,
            "split": self._instruction.split if self._instruction else self.declaration.split_of_mission(self._text),
            "is_success": is_success,
        }


def _onehot_encoder(shape: tuple[int, ...], sizes: np.ndarray) -> tuple[int, Callable[[Any], np.ndarray]]:
    """Each entry of the last axis (a category, e.g. a grid cell's object, colour and state) as a one-hot of its
    size; values past the size count as its last."""
    cells = int(np.prod(shape[:-1]))
    offsets = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    width = int(sizes.sum())

    def encode(value: Any) -> np.ndarray:
        codes = np.clip(np.asarray(value, dtype=np.int64).reshape(cells, sizes.size), 0, sizes - 1)
        out = np.zeros((cells, width), dtype=np.float32)
        out[np.arange(cells)[:, None], offsets + codes] = 1.0
        return out.ravel()

    return cells * width, encode


_STANDARD_INFO = ("instruction", "task_id", "task_index", "split")


def probe(declaration: EnvDeclaration, tasks: Sequence[str] | None = None) -> None:
    """Make the declared env and start one train episode; raises `DeclarationError` with what does not fit
    (before a run writes anything)."""
    try:
        if declaration.samples_split:
            env: gym.Env = make_env(declaration, split="train", tasks=tasks)
            info = env.reset(seed=0)[1]
            missing = [key for key in _STANDARD_INFO if key not in info]
            if missing:
                raise DeclarationError(f"samples_split: the env's reset info lacks {missing}")
        else:
            env = DeclaredEnv(declaration, "train", tasks)
            env.reset(seed=0)
    except DeclarationError:
        raise
    except Exception as exc:  # the env's own constructor or reset failed, or no episode of the split came
        raise DeclarationError(f"{declaration.gym_id}: {type(exc).__name__}: {exc}") from None
    env.close()
