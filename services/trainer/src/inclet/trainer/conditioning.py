"""Instruction conditioning: a vector per instruction, and the wrappers that append it to the state.

Vector tables are filled in the run's process (one batched encoder call per split), so the rollout loop never
waits on the network; the VecEnv wrapper, in that same process whatever steps the envs, asks for the instructions
it meets outside the table in one batch per step. Never a zero or stale vector: a provider returns the encoder's
answer or raises.
"""

import logging
import os
import time
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from inclet.envs.declaration import EnvDeclaration, resolve
from inclet.envs.instructions import Split
from inclet.shared.client import EncoderClient
from inclet.trainer.config import RunConfig
from inclet.trainer.connection import EncoderConnection
from inclet.trainer.standardization import Standardization

log = logging.getLogger("inclet.trainer")


class VectorProvider(Protocol):
    """Maps an episode's instruction to its task vector; `traffic` counts an encoder's requests (None for the
    vectors computed here)."""

    dim: int
    traffic: dict[str, Any] | None

    def prefetch(self, texts: Sequence[str]) -> None: ...

    def vector(self, text: str, task_index: int) -> np.ndarray: ...


class OracleVectors:
    """The ground-truth goal, no language involved: the upper bound. A one-hot of the task; where the tasks name
    their goals' parts (BabyAI's colour and object), a one-hot of each part instead, so that a task held out of
    training is coded by parts training saw. An open env with `mission_parts` (no tasks): each part of the
    mission, parsed, as a one-hot of its words and one slot for "names none"."""

    def __init__(self, env: str | EnvDeclaration) -> None:
        declaration = resolve(env)
        self._declaration = declaration
        self._codes: np.ndarray | None = None
        if declaration.mission_parts:
            self._words = list(declaration.mission_parts.values())
            self.dim = sum(len(words) + 1 for words in self._words)
        else:
            env_tasks = declaration.task_list()
            if not declaration.goal_parts:
                self._codes = np.eye(len(env_tasks), dtype=np.float32)
            else:
                values = [list(dict.fromkeys(t.goal[i] for t in env_tasks)) for i in range(len(env_tasks[0].goal))]
                offsets = np.cumsum([0] + [len(v) for v in values])
                self._codes = np.zeros((len(env_tasks), offsets[-1]), dtype=np.float32)
                for t in env_tasks:
                    for i, part in enumerate(t.goal):
                        self._codes[t.index, offsets[i] + values[i].index(part)] = 1.0
            self.dim = self._codes.shape[1]
        self.traffic = None

    def prefetch(self, texts: Sequence[str]) -> None:
        pass

    def vector(self, text: str, task_index: int) -> np.ndarray:
        if self._codes is not None:
            return self._codes[task_index].copy()
        vector = np.zeros(self.dim, dtype=np.float32)
        offset = 0
        for words, word in zip(self._words, self._declaration.mission_goal(text), strict=True):
            vector[offset + (words.index(word) if word is not None else len(words))] = 1.0
            offset += len(words) + 1
        return vector


class OneHotVectors:
    """One-hot of the instruction among the env's distinct instruction strings: every train and test string
    (`columns="all"`), or the train strings only, an instruction outside them coded as zeros (`"train"`)."""

    def __init__(self, env: str | EnvDeclaration, columns: Literal["all", "train"] = "all") -> None:
        declaration = resolve(env)
        known = declaration.instruction_texts()
        texts = known if columns == "all" else [s.text for s in declaration.instructions("train")]
        self._index = {text: i for i, text in enumerate(dict.fromkeys(texts))}
        self._known = set(known)  # any other text is an error, never a zero vector
        self.dim = len(self._index)
        self.traffic = None

    def prefetch(self, texts: Sequence[str]) -> None:
        pass

    def vector(self, text: str, task_index: int) -> np.ndarray:
        if text not in self._known:
            raise KeyError(f"{text!r} is not one of the env's instructions")
        code = np.zeros(self.dim, dtype=np.float32)
        if text in self._index:
            code[self._index[text]] = 1.0
        return code


class EncoderVectors:
    """Vectors from the encoder service over HTTP, each distinct instruction fetched once per process."""

    def __init__(self, connection: EncoderConnection, options: dict[str, Any]) -> None:
        self.connection = connection
        self.options = options
        self.dim = 0  # known after the first fetch
        self._table: dict[str, np.ndarray] = {}
        self._standardization: Standardization | None = None
        self._client: EncoderClient | None = None
        self._client_pid = 0
        self._traffic: dict[str, Any] = dict.fromkeys(
            ("requests", "instructions", "computed", "encoder_cache_hits", "lookups"), 0
        ) | {"seconds": 0.0, "slowest_s": 0.0}

    def __getstate__(self) -> dict[str, Any]:
        # The HTTP client (sockets) stays behind; a worker that needs one makes its own.
        return {**self.__dict__, "_client": None, "_client_pid": 0}

    def _http(self) -> EncoderClient:
        if self._client is None or self._client_pid != os.getpid():  # a forked worker must not share sockets
            self._client = self.connection.client()
            self._client_pid = os.getpid()
        return self._client

    def prefetch(self, texts: Sequence[str]) -> None:
        """Fetch every instruction not yet in the table, batched (raises `EncoderError` after the deadline)."""
        missing = [t for t in dict.fromkeys(texts) if t not in self._table]
        if not missing:
            return
        start = time.perf_counter()
        results = self._http().encode_results(missing, **self.options)
        for text, result in zip(missing, results, strict=True):
            vector = np.asarray(result.vector, dtype=np.float32)
            if not np.all(np.isfinite(vector)):
                raise ValueError(f"encoder returned a non-finite vector for {text!r}")
            self._table[text] = vector
        self.dim = len(results[0].vector)
        seconds = time.perf_counter() - start
        hits = sum(r.cached for r in results)
        self._traffic["requests"] += 1
        self._traffic["instructions"] += len(missing)
        self._traffic["encoder_cache_hits"] += hits
        self._traffic["computed"] += len(missing) - hits
        self._traffic["seconds"] += seconds
        self._traffic["slowest_s"] = max(self._traffic["slowest_s"], seconds)
        log.info(
            "fetched %d vectors (dim %d, %d from the encoder's cache) in %.1fs", len(missing), self.dim, hits, seconds
        )

    @property
    def traffic(self) -> dict[str, Any]:
        """What this process asked of the encoder: `requests` (each one batch of instructions it lacked),
        `instructions` sent, `computed` by the encoder and `encoder_cache_hits`, `seconds` waited, the `slowest_s`
        request; `lookups` of a vector, `distinct` instructions in hand (loaded from a table or fetched)."""
        rounded = {key: round(self._traffic[key], 3) for key in ("seconds", "slowest_s")}
        return {**self._traffic, **rounded, "distinct": len(self._table)}

    def load_table(self, table: dict[str, list[float]], source: str) -> None:
        """Take vectors fetched earlier (`{instruction: vector}`, e.g. an experiment's, shared by its runs)."""
        for text, vector in table.items():
            array = np.asarray(vector, dtype=np.float32)
            if array.ndim != 1 or not np.all(np.isfinite(array)):
                raise ValueError(f"{source}: the vector of {text!r} is not a finite 1-d vector")
            self._table[text] = array
        if self._table:
            self.dim = len(next(iter(self._table.values())))
        log.info("loaded %d vectors (dim %d) from %s", len(table), self.dim, source)

    @property
    def table(self) -> Mapping[str, np.ndarray]:
        """Every vector fetched or loaded so far, as the encoder gave it (before standardisation)."""
        return MappingProxyType(self._table)

    def standardize(self, texts: Sequence[str], *, unit_norm: bool = False) -> dict[str, list[float]]:
        """From now on, serve vectors standardised per dimension with the mean and std over `texts`; returns
        the statistics (`vector_scaling.json`).

        LLM hidden states share a large common component and their projections run large per dimension, which
        saturates the tanh nets; the task information is in the differences. Fit on the train instructions only,
        so test instructions are scaled by what training saw. `unit_norm` also divides by sqrt(dim): a vector of
        any size then does not drown the state at the start of training, when its coordinates are noise to the
        policy (`bench/ppo_study.md` measures it).
        """
        self._standardization = Standardization.fit(np.stack([self._table[t] for t in texts]), unit_norm=unit_norm)
        return self._standardization.to_json()

    def vector(self, text: str, task_index: int) -> np.ndarray:
        self._traffic["lookups"] += 1
        if text not in self._table:
            self.prefetch([text])
        vector = self._table[text]
        if self._standardization is not None:
            return self._standardization(vector).astype(np.float32)
        return vector


def build_provider(config: RunConfig, connection: EncoderConnection) -> VectorProvider:
    """The provider of `config.method`; encoder methods reach the encoder through `connection` (the run's own URL
    and deadline, where it names them, win)."""
    if config.method == "oracle":
        return OracleVectors(config.declaration)
    if config.method == "onehot":
        return OneHotVectors(config.declaration, config.onehot_columns)
    return EncoderVectors(connection.for_run(config), config.encoder_request_options())


def split_texts(config: RunConfig, split: Split) -> list[str]:
    """Instructions of the run's tasks in `split`, in catalogue order."""
    declaration = config.declaration
    task_ids = {t.id for t in declaration.select_tasks(config.tasks)}
    return [s.text for s in declaration.instructions(split) if s.task_id in task_ids]


class InstructionConditioned(gym.Wrapper):
    """Observation `[state, vector(instruction)]`, the vector chosen at each reset from the sampled instruction."""

    def __init__(self, env: gym.Env, provider: VectorProvider) -> None:
        super().__init__(env)
        if provider.dim <= 0:
            raise ValueError("the provider's dimension is unknown: prefetch its instructions first")
        self.provider = provider
        self.state_dim = int(np.prod(env.observation_space.shape))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(self.state_dim + provider.dim,), dtype=np.float32)
        self._vector = np.zeros(provider.dim, dtype=np.float32)  # replaced at every reset, never observed as is

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._vector = np.asarray(self.provider.vector(info["instruction"], info["task_index"]), dtype=np.float32)
        return self._observe(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs), reward, terminated, truncated, info

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate((np.asarray(obs, dtype=np.float32).ravel(), self._vector))


class VecInstructionConditioned(VecEnvWrapper):
    """The same for a VecEnv: each env's vector is chosen from its reset info (SB3's `reset_infos`), the vectors of
    envs starting an episode together fetched in one batched request, and a finished episode's
    `terminal_observation` keeps the vector it was played with."""

    def __init__(self, venv: VecEnv, provider: VectorProvider) -> None:
        if provider.dim <= 0:
            raise ValueError("the provider's dimension is unknown: prefetch its instructions first")
        self.provider = provider
        self.state_dim = int(np.prod(venv.observation_space.shape))
        space = spaces.Box(-np.inf, np.inf, shape=(self.state_dim + provider.dim,), dtype=np.float32)
        super().__init__(venv, observation_space=space)
        self._vectors = np.zeros((venv.num_envs, provider.dim), dtype=np.float32)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._choose(range(self.num_envs))
        return self._observe(obs)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        restarted = []
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:  # the env has started its next episode
                infos[i]["terminal_observation"] = np.concatenate(
                    (np.asarray(terminal, dtype=np.float32).ravel(), self._vectors[i])
                )
                restarted.append(int(i))
        self._choose(restarted)
        return self._observe(obs), rewards, dones, infos

    def _choose(self, indices: Sequence[int]) -> None:
        reset_infos = self.unwrapped.reset_infos
        episodes = [(i, reset_infos[i]["instruction"], reset_infos[i]["task_index"]) for i in indices]
        if episodes:
            self.provider.prefetch([text for _, text, _ in episodes])
        for i, text, task_index in episodes:
            self._vectors[i] = self.provider.vector(text, task_index)

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        states = np.asarray(obs, dtype=np.float32).reshape(self.num_envs, self.state_dim)
        return np.concatenate((states, self._vectors), axis=1)
