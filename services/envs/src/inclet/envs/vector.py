"""Many envs stepped in one process, as a stable-baselines3 ``VecEnv``, their physics spread over threads.

MuJoCo releases the GIL while it steps, so N scenes split into one chunk per thread step in parallel without
processes, pipes or pickled observations. :class:`InProcessVecEnv` holds what every such env shares (the
thread pool, SB3's auto-reset and info conventions, evaluation's run-once mode); :class:`ThreadedVecEnv`
steps any Gymnasium envs that way (FrankaKitchen, a user's MuJoCo env), and
:class:`inclet.envs.clevr_robot_vec.ClevrRobotVecEnv` steps CLEVR-Robot scenes directly, its rewards and
success tests in numpy over all scenes.
"""

from __future__ import annotations

import importlib
from abc import abstractmethod
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn


class InProcessVecEnv(VecEnv):
    """N envs in this process, stepped in ``threads`` contiguous chunks (the caller's thread runs the first).

    ``autoreset=True`` is SB3's convention: a finished env reports ``terminal_observation`` and
    ``TimeLimit.truncated`` in its info and starts its next episode at once (its reset info in
    ``reset_infos``). ``autoreset=False`` runs each env's episode once, for evaluation: a finished env is
    no longer stepped and reports reward 0 and ``done=False`` until the next ``reset()``.

    A subclass steps a set of its envs (``_advance``, called concurrently on disjoint index sets), returns
    the step's outcome for all envs as arrays (``_outcome``), resets one env (``_reset_env``) and says what a
    finished episode's info is (``_final_info``).
    """

    def __init__(
        self,
        num_envs: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        threads: int = 1,
        autoreset: bool = True,
    ) -> None:
        if num_envs < 1 or threads < 1:
            raise ValueError(f"num_envs ({num_envs}) and threads ({threads}) must be at least 1")
        self.autoreset = autoreset
        self.active = np.ones(num_envs, dtype=bool)
        self._pool: ThreadPoolExecutor | None = None
        self._actions: np.ndarray | None = None
        self.render_mode = None
        super().__init__(num_envs, observation_space, action_space)
        self.use_threads(threads)
        self._obs = np.zeros((num_envs, *observation_space.shape), dtype=observation_space.dtype)

    # --- what a subclass provides -------------------------------------------------------------------------

    @abstractmethod
    def _advance(self, indices: np.ndarray, actions: np.ndarray) -> None:
        """Step the envs at ``indices`` (active ones only) with their ``actions``; runs on a pool thread."""

    @abstractmethod
    def _outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Observations, rewards, terminated and truncated of every env after ``_advance``."""

    @abstractmethod
    def _reset_env(self, index: int, seed: int | None, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
        """Start env ``index``'s next episode; its first observation and reset info."""

    @abstractmethod
    def _final_info(self, index: int, terminated: bool) -> dict[str, Any]:
        """The info of env ``index``'s step that ended its episode."""

    # --- SB3's VecEnv --------------------------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        for i in range(self.num_envs):
            self._obs[i], self.reset_infos[i] = self._reset_env(i, self._seeds[i], self._options[i] or {})
        self.active[:] = True
        self._reset_seeds()
        self._reset_options()
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async first"
        actions, self._actions = self._actions, None
        self._parallel(lambda chunk: self._advance(chunk[self.active[chunk]], actions))
        obs, rewards, terminated, truncated = self._outcome()
        self._obs[self.active] = obs[self.active]
        rewards = np.where(self.active, rewards, 0.0).astype(np.float32)
        terminated &= self.active
        truncated &= self.active & ~terminated
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            info = self._final_info(i, bool(terminated[i]))
            info["TimeLimit.truncated"] = bool(truncated[i])
            if self.autoreset:
                info["terminal_observation"] = self._obs[i].copy()
                self._obs[i], self.reset_infos[i] = self._reset_env(i, None, {})
            else:
                self.active[i] = False
            infos[i] = info
        return self._obs.copy(), rewards, dones, infos

    def restart(self, index: int) -> tuple[np.ndarray, dict[str, Any]]:
        """Start env ``index``'s next episode now, dropping the one it has begun (and not yet stepped): a wrapper
        that will not play that episode draws another. Its first observation and reset info."""
        self._obs[index], self.reset_infos[index] = self._reset_env(index, None, {})
        return self._obs[index].copy(), self.reset_infos[index]

    def _parallel(self, work: Callable[[np.ndarray], None]) -> None:
        if self._pool is None:
            work(self._chunks[0])
            return
        pending = [self._pool.submit(work, chunk) for chunk in self._chunks[1:]]
        work(self._chunks[0])
        for future in pending:
            future.result()  # re-raises a worker's exception here

    def use_threads(self, threads: int) -> None:
        """Step the envs on ``threads`` threads from now on (at most one per env)."""
        if self._pool is not None:
            self._pool.shutdown()
        self.threads = min(threads, self.num_envs)
        self._chunks = np.array_split(np.arange(self.num_envs), self.threads)
        self._pool = ThreadPoolExecutor(self.threads - 1, "inclet-env") if self.threads > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    # Pickled, the env is its scenes' whole state (a run resumes their episodes mid-way from it); no thread pool.
    # An unpickled env steps on one thread until `use_threads`.
    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_pool": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.use_threads(1)

    def _indices(self, indices: VecEnvIndices) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any) -> list:
        return [getattr(self, method_name)(*method_args, **kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]


class ThreadedVecEnv(InProcessVecEnv):
    """Gymnasium envs stepped side by side in this process: fast where their step is mostly C that releases the
    GIL (a MuJoCo env's physics), exactly the envs' own trajectories, with no copy of them in other processes."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], *, threads: int = 1, autoreset: bool = True) -> None:
        self.envs = [fn() for fn in env_fns]
        first = self.envs[0]
        n = len(self.envs)
        self._step_obs: list[Any] = [None] * n
        self._rewards = np.zeros(n)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._infos: list[dict[str, Any]] = [{} for _ in range(n)]
        super().__init__(n, first.observation_space, first.action_space, threads=threads, autoreset=autoreset)

    def _advance(self, indices: np.ndarray, actions: np.ndarray) -> None:
        for i in indices:
            step = self.envs[i].step(actions[i])
            self._step_obs[i], self._rewards[i], self._terminated[i], self._truncated[i], self._infos[i] = step

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        obs = self._obs.copy()
        for i in np.flatnonzero(self.active):
            obs[i] = self._step_obs[i]
        return obs, self._rewards.copy(), self._terminated.copy(), self._truncated.copy()

    def _reset_env(self, index: int, seed: int | None, options: dict[str, Any]) -> tuple[np.ndarray, dict]:
        return self.envs[index].reset(seed=seed, options=options or None)

    def _final_info(self, index: int, terminated: bool) -> dict[str, Any]:
        return dict(self._infos[index])

    def close(self) -> None:
        super().close()
        for env in self.envs:
            env.close()


def make_vec(env_id: str, num_envs: int, *, threads: int = 1, autoreset: bool = True, **env_kwargs: Any) -> VecEnv:
    """``num_envs`` scenes of the Gymnasium id ``env_id`` in this process: its native batched VecEnv where
    :data:`inclet.envs.VEC_ENTRY_POINTS` has one, else a :class:`ThreadedVecEnv` of ``gym.make(env_id)``."""
    from inclet.envs import VEC_ENTRY_POINTS

    entry = VEC_ENTRY_POINTS.get(env_id)
    if entry is not None:
        module, name = entry.split(":")
        cls = getattr(importlib.import_module(module), name)
        return cls(num_envs, threads=threads, autoreset=autoreset, **env_kwargs)
    return ThreadedVecEnv([lambda: gym.make(env_id, **env_kwargs)] * num_envs, threads=threads, autoreset=autoreset)
