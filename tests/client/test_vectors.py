"""TaskVectors against the real encoder (tiny model, real Redis): one batched fetch, the reading fitted on the
train instructions, saved and loaded so that a policy is fed exactly what its training fed it."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from inclet.client import EncodeOptions, EncoderClient, IncompatibleEncoder, Standardization, TaskVectors
from inclet.envs.instructions import instructions
from tests.conftest import free_port

OPTIONS = EncodeOptions(method="llm-rp", k=16)
TRAIN = [s.text for s in instructions("clevr_robot", "train")]
TEST = [s.text for s in instructions("clevr_robot", "test")]


class Counting(EncoderClient):
    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.batches: list[int] = []

    def encode_batch(self, instructions, options=None):  # type: ignore[no-untyped-def]
        self.batches.append(len(instructions))
        return super().encode_batch(instructions, options)


def test_fit_fetches_the_catalogue_in_batches_and_reads_it_as_fitted(tiny_encoder_url: str) -> None:
    client = Counting(tiny_encoder_url)
    vectors = TaskVectors.fit(client, TRAIN, OPTIONS, unit_norm=True, components=4)
    assert client.batches == [64, 8] and vectors.dim == 4
    raw = np.stack([vectors.table[t] for t in TRAIN])
    expected = Standardization.fit(raw, unit_norm=True, components=4)(raw)
    np.testing.assert_allclose(vectors.vectors(TRAIN), expected, rtol=1e-5, atol=1e-6)
    assert client.batches == [64, 8]  # read from the table, no request
    held_out = vectors.vector(TEST[0])  # fetched now, read by the train statistics
    assert held_out.shape == (4,) and client.batches == [64, 8, 1]
    np.testing.assert_allclose(held_out, expected_row(vectors, TEST[0]), rtol=1e-5, atol=1e-6)
    traffic = vectors.traffic
    assert traffic["requests"] == 2 and traffic["distinct"] == 73 and traffic["instructions"] == 73


def expected_row(vectors: TaskVectors, text: str) -> np.ndarray:
    assert vectors.reading is not None
    return vectors.reading(vectors.table[text]).astype(np.float32)


def test_saved_vectors_load_to_the_same_reading_offline(tiny_encoder_url: str, tmp_path: Path) -> None:
    vectors = TaskVectors.fit(EncoderClient(tiny_encoder_url), TRAIN, OPTIONS, components=8)
    path = tmp_path / "task_vectors.json"
    vectors.save(path)
    loaded = TaskVectors.load(path)  # no client: the table alone
    assert loaded.options == OPTIONS and loaded.encoder == vectors.encoder and loaded.dim == 8
    np.testing.assert_array_equal(loaded.vectors(TRAIN), vectors.vectors(TRAIN))
    with pytest.raises(KeyError, match="no encoder client"):
        loaded.vector(TEST[0])
    online = TaskVectors.load(path, EncoderClient(tiny_encoder_url))
    np.testing.assert_allclose(online.vector(TEST[0]), vectors.vector(TEST[0]), rtol=1e-6)


def test_a_table_is_not_extended_by_another_model(tiny_encoder_url: str, tmp_path: Path) -> None:
    path = tmp_path / "task_vectors.json"
    TaskVectors.fit(EncoderClient(tiny_encoder_url), TRAIN[:8], OPTIONS).save(path)
    saved = json.loads(path.read_text())
    saved["encoder"]["revision"] = "another-revision"
    path.write_text(json.dumps(saved))
    loaded = TaskVectors.load(path, EncoderClient(tiny_encoder_url))
    with pytest.raises(IncompatibleEncoder, match="another-revision"):
        loaded.vector(TEST[0])
    assert TEST[0] not in loaded.table  # never served from the wrong space


def test_a_file_that_is_not_a_table_says_so(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text('{"mean": [1]}')
    with pytest.raises(ValueError, match="not a task-vector file"):
        TaskVectors.load(tmp_path / "a.json")
    with pytest.raises(ValueError, match="cannot read"):
        TaskVectors.load(tmp_path / "missing.json")


def test_a_pickled_table_travels_without_its_connections(tiny_encoder_url: str) -> None:
    vectors = TaskVectors.fit(EncoderClient(tiny_encoder_url), TRAIN, OPTIONS)
    copy = pickle.loads(pickle.dumps(vectors))
    assert copy.client is not None and copy.client._http is None
    copy.client = EncoderClient(f"http://127.0.0.1:{free_port()}", deadline_s=0.1)  # nobody there
    np.testing.assert_array_equal(copy.vectors(TRAIN), vectors.vectors(TRAIN))
