"""What goes to the encoder and what comes back, as plain dataclasses (the service's own schemas are pydantic
models in `inclet.shared.schemas`; a test keeps the two field lists equal)."""

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

# The HTTP API this client speaks: a service whose `/info` says another major version is refused.
API_MAJOR = 1


@dataclass(frozen=True)
class EncodeOptions:
    """How to encode: every field of `POST /encode` but the instructions. A field left None takes the service's
    default (`EncoderClient.info()` lists them).

    method: `inclet-grounded-onepass` (recommended), `sentence`, `inclet`, `llm`, ... (`info().methods`).
    n: imagined demonstrations per instruction. k: projected dimension. seed: generation seed (the same
    instruction and seed give the same vector). projection_seed: seed of the shared projection matrix.
    return_demos: have each result carry its demonstrations. require_parsed: refuse (422) rather than fall back
    to a demonstration's raw text.
    """

    method: str | None = None
    n: int | None = None
    k: int | None = None
    seed: int | None = None
    projection_seed: int | None = None
    return_demos: bool = False
    require_parsed: bool = False

    def to_json(self) -> dict[str, Any]:
        """The request fields this sets (None and False left out, so the service's defaults apply)."""
        return {name: value for name, value in asdict(self).items() if value is not None and value is not False}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "EncodeOptions":
        return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})


@dataclass(frozen=True)
class Demo:
    """One imagined demonstration; `parsed` False: the raw completion stood in for it."""

    initial: str
    terminal: str
    parsed: bool


@dataclass(frozen=True)
class EncodeResult:
    """One instruction's answer: its vector (float32), whether the service's cache served it, and how its
    demonstrations went."""

    instruction: str
    vector: np.ndarray
    cached: bool
    demos_parsed: int = 0
    demos_resampled: int = 0
    demos_fallback: int = 0
    demos: list[Demo] | None = None

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "EncodeResult":
        demos = data.get("demos")
        return cls(
            instruction=data["instruction"],
            vector=np.asarray(data["vector"], dtype=np.float32),
            cached=bool(data["cached"]),
            demos_parsed=int(data.get("demos_parsed", 0)),
            demos_resampled=int(data.get("demos_resampled", 0)),
            demos_fallback=int(data.get("demos_fallback", 0)),
            demos=None if demos is None else [Demo(d["initial"], d["terminal"], bool(d["parsed"])) for d in demos],
        )


@dataclass(frozen=True)
class EncodeResponse:
    """One `POST /encode`: the model that made the vectors, the method, the vectors' length, one result per
    instruction in request order, and milliseconds per stage (`cache_ms`, `generate_ms`, ..., `total_ms`)."""

    model: str
    revision: str
    method: str
    dim: int
    results: list[EncodeResult]
    timings: dict[str, float]

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "EncodeResponse":
        return cls(
            model=data["model"],
            revision=data["revision"],
            method=data["method"],
            dim=int(data["dim"]),
            results=[EncodeResult.from_json(r) for r in data["results"]],
            timings={key: float(value) for key, value in data.get("timings", {}).items()},
        )


@dataclass(frozen=True)
class EncoderInfo:
    """`GET /info`: the HTTP API's version, the models, the backend, the defaults and the limits."""

    api_version: str
    model: str
    revision: str
    generator: str
    generator_revision: str
    backend: str
    hidden_size: int
    k: int
    n: int
    seed: int
    projection_seed: int
    prompt_version: str
    methods: list[str]
    max_batch: int
    n_of_method: dict[str, int] = field(default_factory=dict)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "EncoderInfo":
        """Fields this client knows; a newer minor version's extra fields are ignored."""
        return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})

    @property
    def api_major(self) -> int:
        return int(self.api_version.split(".", 1)[0])
