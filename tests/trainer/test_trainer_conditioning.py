"""Encoder-backed vectors: real encoder (tiny model, real Redis), batched prefetch, one fetch per instruction."""

import pickle
import threading

import gymnasium as gym
import numpy as np
import pytest

import inclet.envs  # noqa: F401
from inclet.client import EncodeOptions, EncoderClient, EncoderUnavailable, TaskVectorObservation
from inclet.envs.instructions import instructions
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import make_vec_env
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.providers import EncoderVectors
from tests.conftest import free_port, wait_until
from tests.envs.tiny_mission_env import MISSIONS
from tests.envs.tiny_mission_env import declaration as mission_declaration

OPTIONS = EncodeOptions(**{"method": "inclet", "k": 16, "n": 5, "seed": 0, "projection_seed": 0})


def link(url: str, deadline_s: float = 30.0) -> EncoderConnection:
    return EncoderConnection(url=url, deadline_s=deadline_s, timeout_s=60.0)


class CountingClient(EncoderClient):
    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.calls: list[int] = []

    def encode_batch(self, instructions, options=None):  # type: ignore[no-untyped-def]
        self.calls.append(len(instructions))
        return super().encode_batch(instructions, options)


def test_prefetch_is_one_batched_call_and_each_instruction_is_fetched_once(tiny_encoder_url: str) -> None:
    provider = EncoderVectors(link(tiny_encoder_url), OPTIONS)
    client = CountingClient(tiny_encoder_url)
    provider.client = client
    train = [s.text for s in instructions("clevr_robot", "train")]
    provider.prefetch(train)
    assert client.calls == [64, 8] and provider.dim == 16  # the service takes 64 a request
    provider.prefetch(train)  # nothing new: no request
    env = TaskVectorObservation(gym.make("inclet/ClevrRobot-v0", split="train"), provider)
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        np.testing.assert_array_equal(obs[10:], provider.vector(info["instruction"], info["task_index"]))
    assert client.calls == [64, 8]  # the rollout loop never went to the network
    direct = EncoderClient(tiny_encoder_url).encode(train[:3], OPTIONS)
    for text, vector in zip(train[:3], direct, strict=True):
        np.testing.assert_allclose(provider.vector(text, 0), vector, rtol=1e-6)
        assert np.any(vector != 0)

    test_text = instructions("clevr_robot", "test")[0].text
    provider.vector(test_text, 0)  # outside the table: fetched once, then served from it
    provider.vector(test_text, 0)
    assert client.calls == [64, 8, 1]
    traffic = provider.traffic  # what the run's status reports
    assert traffic["requests"] == 2 and traffic["instructions"] == traffic["distinct"] == 73
    assert traffic["computed"] + traffic["encoder_cache_hits"] == 73 and traffic["lookups"] == 20 + 20 + 3 + 2
    assert traffic["seconds"] >= traffic["slowest_s"] > 0


def test_projected_vectors_keep_their_size_when_an_instruction_is_fetched_later(tiny_encoder_url: str) -> None:
    provider = EncoderVectors(link(tiny_encoder_url), OPTIONS)
    train = [s.text for s in instructions("clevr_robot", "train")]
    provider.prefetch(train)
    stats = provider.standardize(train, unit_norm=True, components=4)
    assert provider.dim == 4 and np.array(stats["components"]).shape == (4, 16)
    served = np.stack([provider.vector(t, 0) for t in train])
    assert served.shape == (72, 4) and np.isclose(np.mean(np.sum(served**2, axis=1)), 1.0, atol=1e-5)
    test_vector = provider.vector(instructions("clevr_robot", "test")[0].text, 0)  # fetched now, projected alike
    assert test_vector.shape == (4,) and provider.dim == 4


def test_the_table_travels_to_workers_without_the_client(tiny_encoder_url: str) -> None:
    provider = EncoderVectors(link(tiny_encoder_url), OPTIONS)
    texts = [s.text for s in instructions("clevr_robot", "train")]
    provider.prefetch(texts)
    stats = provider.standardize(texts)
    copy = pickle.loads(pickle.dumps(provider))
    assert copy.client._http is None  # the client's settings travel, its connections do not
    copy.client = EncoderClient(f"http://127.0.0.1:{free_port()}", deadline_s=0.1)  # nobody there: a fetch fails
    stacked = np.stack([copy.vector(t, 0) for t in texts])
    np.testing.assert_allclose(stacked.mean(axis=0), 0, atol=1e-5)
    np.testing.assert_allclose(stacked.std(axis=0), 1, atol=1e-4)
    assert len(stats["mean"]) == 16


def test_unit_norm_scaling_gives_vectors_the_norm_of_a_one_hot(tiny_encoder_url: str) -> None:
    provider = EncoderVectors(link(tiny_encoder_url), OPTIONS)
    texts = [s.text for s in instructions("clevr_robot", "train")]
    provider.prefetch(texts)
    provider.standardize(texts, unit_norm=True)
    stacked = np.stack([provider.vector(t, 0) for t in texts])
    np.testing.assert_allclose(stacked.mean(axis=0), 0, atol=1e-5)
    np.testing.assert_allclose(stacked.std(axis=0), 1 / np.sqrt(16), atol=1e-4)
    assert np.mean(np.sum(stacked**2, axis=1)) == pytest.approx(1.0, abs=1e-3)


def test_encoder_down_raises_after_the_deadline_never_a_placeholder() -> None:
    provider = EncoderVectors(link(f"http://127.0.0.1:{free_port()}", deadline_s=1.5), OPTIONS)
    with pytest.raises(EncoderUnavailable, match="unavailable"):
        provider.prefetch(["Push the red ball behind the blue ball"])
    with pytest.raises(EncoderUnavailable):
        provider.vector("Push the red ball behind the blue ball", 0)
    with pytest.raises(ValueError, match="fetch some instructions first"):
        TaskVectorObservation(gym.make("inclet/ClevrRobot-v0"), provider)


def test_hidden_size_embeddings_get_the_linear_layer_unless_the_run_says_otherwise() -> None:
    def linear_dim(method: str, **fields: object) -> int | None:
        return RunConfig(env="clevr_robot", method=method, total_steps=1, **fields).vector_linear_dim

    for method in ("llm", "sentence", "inclet-norp", "inclet-grounded-norp"):
        assert linear_dim(method) == 16
        assert linear_dim(method, vector_input="direct") is None
    for method in ("inclet", "inclet-grounded", "llm-rp", "onehot", "oracle"):
        assert linear_dim(method) is None
        assert linear_dim(method, vector_input="linear", linear_dim=8) == 8


class HeldClient(EncoderClient):
    """A real client whose requests wait until the test lets them go."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.release = threading.Event()
        self.calls: list[list[str]] = []

    def encode_batch(self, instructions, options=None):  # type: ignore[no-untyped-def]
        self.calls.append(list(instructions))
        assert self.release.wait(60), "the test never released the request"
        return super().encode_batch(instructions, options)


@pytest.mark.parametrize("vec_env", ["batched", "dummy", "subproc"])
def test_an_episode_met_with_a_cold_instruction_is_redrawn_while_its_vector_is_fetched(
    tiny_encoder_url: str, vec_env: str
) -> None:
    config = RunConfig(env=mission_declaration(tasks=[]), method="llm-rp", total_steps=1, vec_env=vec_env)
    provider = EncoderVectors(link(tiny_encoder_url), OPTIONS)
    cold = "head to the right"
    provider.prefetch([text for texts in MISSIONS.values() for text in texts if text != cold])
    held = HeldClient(tiny_encoder_url)
    provider._worker_client = held
    env = make_vec_env(config, provider, "train", 4, live="redraw")
    env.seed(0)
    try:
        obs = env.reset()
        meetings = 0
        for _ in range(60):  # the fetch is held: every env steps on with a mission in hand
            assert cold not in env.instructions
            for row, text in zip(obs, env.instructions, strict=True):
                np.testing.assert_array_equal(row[env.state_dim :], provider.vector(text, -1))
            obs, _, dones, _ = env.step(np.random.default_rng(len(held.calls)).integers(2, size=4))
            meetings += int(dones.sum())
        assert held.calls == [[cold]] and provider.traffic["deferred"] >= 1 and meetings > 0
        held.release.set()
        wait_until(lambda: provider.ready(cold), what="the deferred vector")
        for _ in range(200):  # now it is played like any other
            obs, _, _, _ = env.step(np.ones(4, dtype=int))
            if cold in env.instructions:
                break
        assert cold in env.instructions
        row = obs[env.instructions.index(cold)]
        np.testing.assert_array_equal(row[env.state_dim :], provider.vector(cold, -1))
        traffic = provider.traffic
        assert traffic["instructions"] == traffic["distinct"] == 6 and traffic["requests"] == 2
        assert traffic["background_s"] > 0
    finally:
        env.close()
        provider.close()


def test_a_background_fetch_that_fails_fails_the_rollout(tiny_encoder_url: str) -> None:
    provider = EncoderVectors(link(f"http://127.0.0.1:{free_port()}", deadline_s=0.5), OPTIONS)
    provider.load_table({"go left": [0.5, 0.5]}, "a test")
    provider.defer(["go right"])
    wait_until(lambda: provider._failure is not None, what="the failed fetch")
    with pytest.raises(EncoderUnavailable):
        provider.ready("go left")
    with pytest.raises(EncoderUnavailable):
        provider.prefetch(["go right"])
    provider.close()
