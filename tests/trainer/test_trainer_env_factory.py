"""The run's VecEnvs: `[state, vector]` per env, the vector following each env's episode, evaluation side by side."""

import numpy as np
import pytest

from inclet.envs.instructions import hard_phrasings, tasks
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import env_threads, make_vec_env, reserved_cpus
from inclet.trainer.run.evaluation import evaluate_split
from inclet.trainer.run.ppo import update_threads
from inclet.trainer.vectors.providers import OneHotVectors, OracleVectors
from inclet.trainer.vectors.wrappers import VecInstructionConditioned


class RecordingOneHot(OneHotVectors):
    def __init__(self) -> None:
        super().__init__("clevr_robot")
        self.prefetched: list[list[str]] = []

    def prefetch(self, texts):  # type: ignore[no-untyped-def]
        self.prefetched.append(list(texts))


class FirstBallPolicy:
    """A deterministic policy of the state alone: push ball (step % 5) in a direction set by the vector's argmax."""

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        direction = np.argmax(observation[:, 10:], axis=1) % 8
        ball = (observation[:, 0] * 100).astype(int) % 5
        return 8 * ball + direction, None


@pytest.mark.parametrize("vec_env", ["batched", "dummy"])
def test_each_env_observes_the_vector_of_its_own_episode(vec_env: str) -> None:
    config = RunConfig(env="clevr_robot", method="onehot", total_steps=1024, n_envs=4, vec_env=vec_env)
    provider = RecordingOneHot()
    env = make_vec_env(config, provider, "train", 4)
    assert isinstance(env, VecInstructionConditioned) and env.observation_space.shape == (10 + provider.dim,)
    env.seed(0)
    obs = env.reset()
    assert provider.prefetched == [[i["instruction"] for i in env.unwrapped.reset_infos]]  # one batch for all four
    rng = np.random.default_rng(0)
    restarts = 0
    for _ in range(120):
        before = obs
        obs, _, dones, infos = env.step(rng.integers(40, size=4))
        for i, info in enumerate(env.unwrapped.reset_infos):
            np.testing.assert_array_equal(obs[i, 10:], provider.vector(info["instruction"], info["task_index"]))
        for i in np.flatnonzero(dones):
            restarts += 1
            terminal = infos[i]["terminal_observation"]
            assert terminal.shape == obs[i].shape
            np.testing.assert_array_equal(terminal[10:], before[i, 10:])  # the finished episode's own vector
    assert restarts >= 4
    env.close()


def test_side_by_side_evaluation_scores_the_same_episodes_as_one_by_one() -> None:
    """A run-once batched VecEnv and an auto-resetting one (first episodes counted) agree episode for episode."""
    task_ids = [t.id for t in tasks("clevr_robot")]
    results = {}
    for vec_env in ("batched", "dummy"):
        config = RunConfig(env="clevr_robot", method="oracle", total_steps=1024, vec_env=vec_env)
        make = lambda split, n, c=config: make_vec_env(c, OracleVectors("clevr_robot"), split, n, autoreset=False)  # noqa: E731
        results[vec_env] = evaluate_split(FirstBallPolicy(), make, "test", task_ids, 16, seed=11)
    assert results["batched"] == results["dummy"]
    assert results["batched"]["episodes"] == 16 and len(results["batched"]["per_task"]) == 8
    assert all(r["episodes"] == 2 for r in results["batched"]["per_task"].values())


def test_physics_threads_follow_the_setting_or_the_reserved_cpus() -> None:
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=1024)
    assert env_threads(config) == reserved_cpus() >= 1
    assert env_threads(config.model_copy(update={"env_threads": 3})) == 3
    env = make_vec_env(config.model_copy(update={"env_threads": 2}), OracleVectors("clevr_robot"), "train", 4)
    assert env.unwrapped.threads == 2
    env.close()


def test_the_update_takes_a_second_thread_only_where_the_run_has_a_second_cpu() -> None:
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=1024)
    threads = {n: update_threads(config.model_copy(update={"env_threads": n})) for n in (1, 2, 4)}
    assert threads == {1: 1, 2: 2, 4: 2}  # one thread per net at most


@pytest.mark.parametrize("vec_env", ["batched", "dummy"])
def test_a_state_history_shows_each_env_its_own_last_states(vec_env: str) -> None:
    """`state_history=3`: [the state two steps back, one step back, now, vector], zeros before an episode began,
    and a finished episode's terminal observation ends at its own last state."""
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=1024, vec_env=vec_env, state_history=3)
    provider = OracleVectors("clevr_robot")
    plain = make_vec_env(config.model_copy(update={"state_history": 1}), provider, "train", 4)
    env = make_vec_env(config, provider, "train", 4)
    assert env.observation_space.shape == (30 + provider.dim,)
    plain.seed(0)
    env.seed(0)
    first, obs = plain.reset(), env.reset()
    np.testing.assert_array_equal(obs[:, :20], 0.0)
    np.testing.assert_array_equal(obs[:, 20:], first)
    states = [np.zeros_like(first[:, :10]), np.zeros_like(first[:, :10]), first[:, :10]]
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(120):
        actions = rng.integers(40, size=4)
        now, _, plain_dones, plain_infos = plain.step(actions)
        obs, _, dones, infos = env.step(actions)
        np.testing.assert_array_equal(dones, plain_dones)
        states = [states[1], states[2], now[:, :10]]
        for i in np.flatnonzero(dones):
            finished += 1
            terminal = plain_infos[i]["terminal_observation"]
            ending = np.concatenate((states[0][i], states[1][i], terminal))  # the vector rides at the end
            np.testing.assert_array_equal(infos[i]["terminal_observation"], ending)
            states[0][i] = states[1][i] = 0.0
        np.testing.assert_array_equal(obs, np.concatenate((*states, now[:, 10:]), axis=1))
    assert finished >= 4
    plain.close()
    env.close()


class RecordingOracle(OracleVectors):
    """The oracle's vectors (by task), with every instruction the wrapper asked a vector for recorded."""

    def __init__(self) -> None:
        super().__init__("clevr_robot")
        self.asked: list[str] = []

    def vector(self, text, task_index):  # type: ignore[no-untyped-def]
        self.asked.append(text)
        return super().vector(text, task_index)


def test_an_evaluation_told_other_phrasings_asks_their_vectors_and_scores_each_on_its_task() -> None:
    phrasings = hard_phrasings("clevr_robot", "selection", "inverse")
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=1024)
    provider = RecordingOracle()
    make = lambda split, n: make_vec_env(config, provider, split, n, autoreset=False)  # noqa: E731
    ids, told = [p.task_id for p in phrasings], [p.text for p in phrasings]
    result = evaluate_split(FirstBallPolicy(), make, "all", ids, 2 * len(ids), seed=11, told=told)
    assert sorted(provider.asked) == sorted(told * 2)  # only the phrasings told, never the env's own draws
    assert len(result["successes"]) == 2 * len(ids) and result["success_rate"] == np.mean(result["successes"])
    assert {t: r["episodes"] for t, r in result["per_task"].items()} == {t: 2 for t in ids}
    # The oracle codes the task, not the words: told the env's own phrasings, the same episodes play out alike.
    own = evaluate_split(FirstBallPolicy(), make, "all", ids, 2 * len(ids), seed=11, told=[None] * len(ids))
    assert own["successes"] == result["successes"] and not set(provider.asked[-len(own["successes"]) :]) & set(told)
    with pytest.raises(ValueError, match="one instruction per task id"):
        evaluate_split(FirstBallPolicy(), make, "all", ids, 4, seed=11, told=told[:1])
