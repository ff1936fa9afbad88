"""The Gymnasium wrapper on real envs (CLEVR-Robot on MuJoCo, BabyAI on minigrid) with the real encoder."""

import threading

import gymnasium as gym
import minigrid  # noqa: F401  (registers the BabyAI levels)
import numpy as np
import pytest

import inclet.envs  # noqa: F401  (registers inclet/ClevrRobot-v0)
from inclet.client import EncodeOptions, EncoderClient, TaskVectorObservation, TaskVectors, with_task_vectors
from inclet.envs.instructions import instructions
from tests.conftest import wait_until

OPTIONS = EncodeOptions(method="llm-rp", k=8)
TRAIN = [s.text for s in instructions("clevr_robot", "train")]


def test_a_box_observation_gets_the_vector_appended(tiny_encoder_url: str) -> None:
    vectors = TaskVectors.fit(EncoderClient(tiny_encoder_url), TRAIN, OPTIONS, components=4)
    env = with_task_vectors(gym.make("inclet/ClevrRobot-v0", split="train"), vectors)
    assert env.observation_space.shape == (10 + 4,) and env.observation_space.dtype == np.float32
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(obs[10:], vectors.vector(info["instruction"]))
        np.testing.assert_allclose(obs[:10], env.unwrapped.ball_positions().ravel(), atol=1e-6)
        for _ in range(3):
            obs, *_ = env.step(env.action_space.sample())
            np.testing.assert_array_equal(obs[10:], vectors.vector(info["instruction"]))  # the episode's, kept
    assert vectors.traffic["requests"] == 1


def test_a_dict_observation_gets_a_key_and_a_live_mission_is_fetched_when_met(tiny_encoder_url: str) -> None:
    client = EncoderClient(tiny_encoder_url)
    env = with_task_vectors(gym.make("BabyAI-GoToLocal-v0"), client, options=OPTIONS, instructions=["go to a ball"])
    assert isinstance(env.observation_space, gym.spaces.Dict) and env.observation_space["task_vector"].shape == (8,)
    missions = set()
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        missions.add(obs["mission"])
        assert set(obs) == {"image", "direction", "mission", "task_vector"}
        expected = client.encode([obs["mission"]], OPTIONS)[0]
        np.testing.assert_array_equal(obs["task_vector"], expected)  # the mission's own vector, never a zero
    assert env.vectors.traffic["distinct"] == len(missions) + 1


class HeldClient(EncoderClient):
    """A real client whose requests wait until the test lets them go."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.release = threading.Event()

    def encode_batch(self, instructions, options=None):  # type: ignore[no-untyped-def]
        assert self.release.wait(60), "the test never released the request"
        return super().encode_batch(instructions, options)


def test_redraw_plays_a_mission_in_hand_while_a_cold_one_is_fetched(tiny_encoder_url: str) -> None:
    vectors = TaskVectors(EncoderClient(tiny_encoder_url), OPTIONS)
    vectors.prefetch(["go to the red ball"])
    held = HeldClient(tiny_encoder_url)
    vectors._worker_client = held  # the background fetches wait for the test

    def instruction(obs, info):  # type: ignore[no-untyped-def]
        return "go to the red ball" if info["episode"] % 3 else "a mission nobody fetched"

    inner = Counted(gym.make("inclet/ClevrRobot-v0"))
    env = TaskVectorObservation(inner, vectors, instruction=instruction, live="redraw")
    obs, _ = env.reset(seed=0)  # episode 0 is cold: redrawn, episode 1 is in hand
    assert env.instruction_text == "go to the red ball" and inner.episodes == 2
    np.testing.assert_array_equal(obs[10:], vectors.vector("go to the red ball"))
    held.release.set()
    wait_until(lambda: vectors.ready("a mission nobody fetched"), what="the deferred vector")
    env.reset()
    env.reset()  # episode 3: cold no more, played
    assert env.instruction_text == "a mission nobody fetched" and vectors.traffic["deferred"] == 1


class Counted(gym.Wrapper):
    """Numbers the episodes in the reset info."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes = 0

    def reset(self, **kwargs):  # type: ignore[no-untyped-def]
        obs, info = self.env.reset(**kwargs)
        self.episodes += 1
        return obs, {**info, "episode": self.episodes - 1}


def test_what_the_wrapper_cannot_take_is_said(tiny_encoder_url: str) -> None:
    client = EncoderClient(tiny_encoder_url)
    with pytest.raises(ValueError, match="fetch some instructions first"):
        with_task_vectors(gym.make("inclet/ClevrRobot-v0"), client, options=OPTIONS)
    with pytest.raises(TypeError, match="Discrete"):
        with_task_vectors(gym.make("FrozenLake-v1"), client, options=OPTIONS, instructions=["go"])
    with pytest.raises(ValueError, match="already has an entry 'mission'"):
        with_task_vectors(gym.make("BabyAI-GoToLocal-v0"), client, options=OPTIONS, instructions=["go"], key="mission")
    with pytest.raises(RuntimeError, match="step before reset"):
        with_task_vectors(gym.make("inclet/ClevrRobot-v0"), client, options=OPTIONS, instructions=["go"]).step(0)
