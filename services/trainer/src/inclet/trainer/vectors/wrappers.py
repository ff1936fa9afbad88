"""The VecEnv wrapper that appends each episode's task vector to its state (for one Gymnasium env, and for any
RL code outside this trainer: `inclet.client.with_task_vectors`).

The VecEnv wrapper, in the process that steps the envs, meets the instructions outside the provider's table
(an open env's missions) in one of two ways: it redraws those episodes while their vectors are fetched in the
background (`live="redraw"`), or waits for them, one batch per step (`"wait"`).
"""

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from inclet.envs.vector import InProcessVecEnv
from inclet.trainer.vectors.providers import VectorProvider


class StateHistory:
    """The last `length` states of each of `n` envs, oldest first; the slots before an episode's first state
    are zeros."""

    def __init__(self, n: int, length: int, state_dim: int) -> None:
        self._states = np.zeros((n, length, state_dim), dtype=np.float32)

    def start(self, indices: Sequence[int], states: np.ndarray) -> None:
        """Episodes begin at `indices`, with `states[indices]` their first states."""
        self._states[indices] = 0.0
        self._states[indices, -1] = states[indices]

    def push(self, states: np.ndarray) -> None:
        """Every env has stepped to `states` (`(n, state_dim)`)."""
        self._states[:, :-1] = self._states[:, 1:]
        self._states[:, -1] = states

    def stacked(self) -> np.ndarray:
        return self._states.reshape(len(self._states), -1).copy()

    def ending_at(self, index: int, state: np.ndarray) -> np.ndarray:
        """Env `index`'s history had it stepped to `state` (a finished episode's last state)."""
        return np.concatenate((self._states[index, 1:].ravel(), state))


class VecInstructionConditioned(VecEnvWrapper):
    """The same for a VecEnv: each env's vector is chosen from its reset info (SB3's `reset_infos`), the vectors of
    envs starting an episode together fetched in one batched request, and a finished episode's
    `terminal_observation` keeps the vector it was played with. `history` > 1: the observation's state part is
    the env's last `history` states (`StateHistory`).

    An episode whose instruction's vector is not in hand: `live="wait"` waits for it (the rollout stops for the
    request); `"redraw"` has the provider fetch it in the background and starts that env's episode afresh, up to
    `MAX_REDRAWS` times a step (then it waits), so the other envs and the redrawn one step on at once. A redrawn
    episode has taken no step: nothing of it reaches the learner.
    """

    MAX_REDRAWS = 8

    def __init__(
        self,
        venv: VecEnv,
        provider: VectorProvider,
        *,
        live: Literal["wait", "redraw"] = "wait",
        history: int = 1,
    ) -> None:
        if provider.dim <= 0:
            raise ValueError("the provider's dimension is unknown: prefetch its instructions first")
        self.provider = provider
        self.live = live
        self.state_dim = int(np.prod(venv.observation_space.shape))  # one state; the observation holds `history`
        space = spaces.Box(-np.inf, np.inf, shape=(self.state_dim * history + provider.dim,), dtype=np.float32)
        super().__init__(venv, observation_space=space)
        self._history = StateHistory(venv.num_envs, history, self.state_dim)
        self._vectors = np.zeros((venv.num_envs, provider.dim), dtype=np.float32)
        self.instructions: list[str | None] = [None] * venv.num_envs  # what each env's episode follows
        # What each env's policy is told in place of its episode's own instruction (None: its own): an evaluation
        # on phrasings outside the env's catalogue, its episodes' tasks fixed by their reset options.
        self.told: list[str | None] = [None] * venv.num_envs

    def episode_state(self) -> dict[str, Any]:
        """What this wrapper holds of its envs' current episodes: their vectors, instructions and state histories."""
        return {"vectors": self._vectors.copy(), "instructions": list(self.instructions), "history": self._history}

    def restore_episodes(self, venv: VecEnv, state: dict[str, Any]) -> None:
        """Go on with the episodes of `venv` (the wrapped envs as a checkpoint saved them) and `state`
        (`episode_state()` then), in place of the envs wrapped now, which are closed."""
        self.venv.close()
        self.venv = venv
        self._vectors = state["vectors"]
        self.instructions = state["instructions"]
        self._history = state["history"]

    def reset(self) -> np.ndarray:
        states = self._states(self.venv.reset())
        everyone = list(range(self.num_envs))
        self._choose(everyone, states)
        self._history.start(everyone, states)
        return self._observe()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        states = self._states(obs)
        restarted = []
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:  # the env has started its next episode
                last = np.asarray(terminal, dtype=np.float32).ravel()
                infos[i]["terminal_observation"] = np.concatenate((self._history.ending_at(i, last), self._vectors[i]))
                restarted.append(int(i))
        self._choose(restarted, states)
        self._history.push(states)
        self._history.start(restarted, states)
        return self._observe(), rewards, dones, infos

    def _choose(self, indices: Sequence[int], states: np.ndarray) -> None:
        if self.live == "redraw":
            for _ in range(self.MAX_REDRAWS):
                cold = [i for i in indices if not self.provider.ready(self._reset_info(i)["instruction"])]
                if not cold:
                    break
                self.provider.defer([self._reset_info(i)["instruction"] for i in cold])
                for i in cold:
                    states[i] = self._restart(i)
        episodes = [(i, self.told[i] or self._reset_info(i)["instruction"], self._reset_info(i)["task_index"])
                    for i in indices]  # fmt: skip
        if episodes:
            self.provider.prefetch([text for _, text, _ in episodes])
        for i, text, task_index in episodes:
            self._vectors[i] = self.provider.vector(text, task_index)
            self.instructions[i] = text

    def _reset_info(self, index: int) -> dict[str, Any]:
        return self.venv.reset_infos[index]  # current for an env that has just reset (a SubprocVecEnv's others lag)

    def _restart(self, index: int) -> np.ndarray:
        """Env `index`'s next episode, in place of the one it has just begun; its state."""
        if isinstance(self.venv, InProcessVecEnv):
            obs, _ = self.venv.restart(index)
        else:
            ((obs, info),) = self.venv.env_method("reset", indices=[index])
            reset_infos = list(self.venv.reset_infos)  # a SubprocVecEnv's is a tuple
            reset_infos[index] = info
            self.venv.reset_infos = reset_infos
        return np.asarray(obs, dtype=np.float32).ravel()

    def _states(self, obs: VecEnvObs) -> np.ndarray:
        return np.array(obs, dtype=np.float32).reshape(self.num_envs, self.state_dim)

    def _observe(self) -> np.ndarray:
        return np.concatenate((self._history.stacked(), self._vectors), axis=1)
