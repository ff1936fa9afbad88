"""What the try page shows: one instruction's demonstrations and vector, and where the vector lands among the
env's train instructions (a 2-D PCA map and its nearest neighbours), read as a policy of the method reads it."""

import statistics
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from inclet.client import EncodeOptions, EncoderClient, EncodeResponse
from inclet.client.standardization import Standardization
from inclet.envs import instructions
from inclet.trainer.run.config import RunConfig
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.policy_input import reading

# A page waits this long for a down encoder (retries included) before saying so; a run's deadline is minutes.
PAGE_DEADLINE_S = 5.0
NEIGHBOURS = 5
# One colour per task (CLEVR-Robot has 8, FrankaKitchen 4); the new instruction is drawn in black.
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")
MAP_W, MAP_H, MAP_PAD = 520, 360, 24


def page_client(connection: EncoderConnection) -> EncoderClient:
    return connection.model_copy(update={"deadline_s": PAGE_DEADLINE_S}).client()


# Round trips of the instructions the encoder computed (not cache hits) for this process's pages: what the try page
# tells a user to expect while the next one is imagined.
_COMPUTED_S: deque[float] = deque(maxlen=20)


def encode_instruction(connection: EncoderConnection, instruction: str, method: str) -> tuple[EncodeResponse, float]:
    """The encoder's answer for one instruction, its demos included, and the round trip in ms."""
    start = time.perf_counter()
    with page_client(connection) as client:
        response = client.encode_batch([instruction], EncodeOptions(method=method, return_demos=True))
    seconds = time.perf_counter() - start
    if not response.results[0].cached:
        _COMPUTED_S.append(seconds)
    return response, seconds * 1000


def expected_seconds() -> int | None:
    """The median round trip of the instructions computed lately, in whole seconds (None before the first)."""
    return round(statistics.median(_COMPUTED_S)) if _COMPUTED_S else None


@dataclass(frozen=True)
class TrainSet:
    """The env's train instructions, their tasks, and their vectors read as a run of the method's policy reads them
    (`policy_input.reading`: standardised, on the train set's principal components where the preset says so)."""

    texts: list[str]
    tasks: list[str]
    read: Standardization
    vectors: np.ndarray  # as the policy reads them, one row per instruction
    components: np.ndarray  # the first two principal axes of `vectors`
    explained: tuple[float, float]


def fit_train_set(env: str, method: str, texts: list[str], tasks: list[str], raw: np.ndarray) -> TrainSet:
    """The train set of a run of `method` on `env` with the default preset, its read fitted on `raw`."""
    config = RunConfig(env=env, method=method, total_steps=1)
    read = Standardization.fit(raw, **(reading(config) or {}))
    vectors = read(raw)
    _, singular, axes = np.linalg.svd(vectors - vectors.mean(axis=0), full_matrices=False)
    variance = singular**2 / max(float(np.sum(singular**2)), 1e-12)
    return TrainSet(texts, tasks, read, vectors, axes[:2], (float(variance[0]), float(variance[1])))


class TrainSets:
    """Train sets by (env, method), fetched from the encoder in batches once per process."""

    def __init__(self) -> None:
        self._sets: dict[tuple[str, str], TrainSet] = {}
        self._locks: dict[tuple[str, str], threading.Lock] = {}
        self._guard = threading.Lock()

    def get(self, connection: EncoderConnection, env: str, method: str) -> TrainSet:
        key = (env, method)
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:  # a second page asking meanwhile waits for the first fetch instead of repeating it
            if key not in self._sets:
                train = instructions.instructions(env, "train")
                texts = list(dict.fromkeys(i.text for i in train))
                task_of = {i.text: i.task_id for i in train}
                with page_client(connection) as client:
                    raw = np.stack(client.encode(texts, EncodeOptions(method=method)))
                self._sets[key] = fit_train_set(env, method, texts, [task_of[t] for t in texts], raw)
            return self._sets[key]


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def neighbours(train: TrainSet, vector: np.ndarray, k: int = NEIGHBOURS) -> dict[str, Any]:
    """The `k` most cosine-similar train instructions and the task most of them ask for (ties: the nearest's)."""
    similarity = _unit(train.vectors) @ _unit(train.read(vector))
    order = np.argsort(-similarity)[:k]
    rows = [{"text": train.texts[i], "task": train.tasks[i], "cosine": float(similarity[i])} for i in order]
    counts = Counter(r["task"] for r in rows)
    top = max(counts.values())
    vote = next(r["task"] for r in rows if counts[r["task"]] == top)
    return {"rows": rows, "vote": vote, "votes": top}


def map_view(train: TrainSet, vector: np.ndarray, instruction: str, env: str) -> dict[str, Any]:
    """The SVG map's points: the train instructions by task and the new one, in the train set's PCA plane."""
    centre = train.vectors.mean(axis=0)
    points = (train.vectors - centre) @ train.components.T
    new = (train.read(vector) - centre) @ train.components.T
    every = np.vstack([points, new])
    low, high = every.min(axis=0), every.max(axis=0)
    span = np.maximum(high - low, 1e-9)

    def place(p: np.ndarray) -> tuple[float, float]:
        x = MAP_PAD + (p[0] - low[0]) / span[0] * (MAP_W - 2 * MAP_PAD)
        y = MAP_H - MAP_PAD - (p[1] - low[1]) / span[1] * (MAP_H - 2 * MAP_PAD)
        return round(float(x), 1), round(float(y), 1)

    colour = {t.id: PALETTE[t.index % len(PALETTE)] for t in instructions.tasks(env)}
    return {
        "width": MAP_W,
        "height": MAP_H,
        "points": [
            {"xy": place(p), "text": text, "task": task, "colour": colour[task]}
            for p, text, task in zip(points, train.texts, train.tasks, strict=True)
        ],
        "new": {"xy": place(new), "text": instruction},
        "legend": list(colour.items()),
        "explained": train.explained,
    }
