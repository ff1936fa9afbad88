"""A Gymnasium wrapper that gives the policy the episode's task vector beside the env's observation (needs the
`gymnasium` extra)."""

from collections.abc import Callable, Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from inclet.client.http import EncoderClient
from inclet.client.types import EncodeOptions
from inclet.client.vectors import TaskVectors

InstructionOf = Callable[[Any, dict[str, Any]], str]


def instruction_of(obs: Any, info: dict[str, Any]) -> str:
    """The episode's instruction: `info["instruction"]`, else a Dict observation's `mission` (BabyAI's)."""
    if "instruction" in info:
        return info["instruction"]
    if isinstance(obs, dict) and "mission" in obs:
        return obs["mission"]
    raise KeyError("no instruction in the reset info or the observation: pass instruction=lambda obs, info: ...")


class TaskVectorObservation(gym.Wrapper):
    """The observation with the task vector of the episode's instruction: appended to a Box observation (flattened,
    float32), or as the entry `key` of a Dict one. The vector is chosen at each reset and kept for the episode.

    An instruction whose vector is not in hand (a live mission): `live="wait"` waits for it; `"redraw"` has it
    fetched in the background and resets the env again (its next episode, not reseeded), up to `MAX_REDRAWS`
    times, then waits. Never a zero or stale vector: the observation carries the encoder's vector or the reset
    raises the encoder's error.
    """

    MAX_REDRAWS = 8

    def __init__(
        self,
        env: gym.Env,
        vectors: TaskVectors,
        *,
        instruction: InstructionOf = instruction_of,
        key: str = "task_vector",
        live: Literal["wait", "redraw"] = "wait",
    ) -> None:
        super().__init__(env)
        if vectors.dim <= 0:
            raise ValueError("the vectors' length is unknown: fetch some instructions first (instructions=...)")
        if live not in ("wait", "redraw"):
            raise ValueError(f"live must be 'wait' or 'redraw', not {live!r}")
        self.vectors = vectors
        self.instruction = instruction
        self.key = key
        self.live = live
        self.instruction_text: str | None = None  # the current episode's
        vector_space = spaces.Box(-np.inf, np.inf, shape=(vectors.dim,), dtype=np.float32)
        inner = env.observation_space
        if isinstance(inner, spaces.Dict):
            if key in inner.spaces:
                raise ValueError(f"the observation already has an entry {key!r}: pass another key")
            self.observation_space = spaces.Dict({**inner.spaces, key: vector_space})
        elif isinstance(inner, spaces.Box):
            low = np.concatenate((inner.low.ravel(), vector_space.low)).astype(np.float32)
            high = np.concatenate((inner.high.ravel(), vector_space.high)).astype(np.float32)
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            raise TypeError(f"task vectors go beside a Box or Dict observation, not {type(inner).__name__}")
        self._vector: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        text = self.instruction(obs, info)
        if self.live == "redraw":
            for _ in range(self.MAX_REDRAWS):
                if self.vectors.ready(text):
                    break
                self.vectors.defer([text])
                obs, info = self.env.reset(options=options)
                text = self.instruction(obs, info)
        self._vector = self.vectors.vector(text)
        self.instruction_text = text
        return self._observe(obs), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._vector is None:
            raise RuntimeError("step before reset: the episode has no task vector yet")
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs), reward, terminated, truncated, info

    def _observe(self, obs: Any) -> Any:
        if isinstance(self.observation_space, spaces.Dict):
            return {**obs, self.key: self._vector}
        return np.concatenate((np.asarray(obs, dtype=np.float32).ravel(), self._vector))


def with_task_vectors(
    env: gym.Env,
    vectors: TaskVectors | EncoderClient,
    *,
    options: EncodeOptions | None = None,
    instructions: Sequence[str] = (),
    instruction: InstructionOf = instruction_of,
    key: str = "task_vector",
    live: Literal["wait", "redraw"] = "wait",
) -> TaskVectorObservation:
    """`env` with the task vector of each episode's instruction in its observation (`TaskVectorObservation`).

    `vectors`: a `TaskVectors` (e.g. fitted on the train instructions, or loaded beside a trained policy), or an
    `EncoderClient`, whose vectors are then used as the encoder gives them, encoded with `options`.
    `instructions` are fetched now, in one batch (a closed catalogue; for live missions, a sample that sets the
    vectors' length). `instruction(obs, info)` names an episode's instruction (default: `info["instruction"]`,
    else the observation's `mission`).
    """
    table = vectors if isinstance(vectors, TaskVectors) else TaskVectors(vectors, options)
    if options is not None and table.options != options:
        raise ValueError("options given beside TaskVectors that encode with others: give them to the TaskVectors")
    table.prefetch(instructions)
    return TaskVectorObservation(env, table, instruction=instruction, key=key, live=live)
