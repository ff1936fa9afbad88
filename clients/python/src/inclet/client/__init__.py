"""Task vectors from an InCLET encoder service, in your own RL code.

- `EncoderClient`, `AsyncEncoderClient`: `POST /encode` over HTTP, batched and retried, errors typed.
- `TaskVectors`: a catalogue's vectors read as the policy reads them (standardisation, principal components),
  saved and loaded with that reading.
- `with_task_vectors`, `TaskVectorObservation`: a Gymnasium wrapper that puts the episode's task vector in the
  observation (the `gymnasium` extra).

```python
from inclet.client import EncodeOptions, EncoderClient, TaskVectors, with_task_vectors

vectors = TaskVectors.fit(EncoderClient(), train_instructions, EncodeOptions(method="sentence"), components=16)
env = with_task_vectors(env, vectors)
```
"""

from typing import Any

from inclet.client.errors import (
    EncoderBusy,
    EncoderError,
    EncoderUnavailable,
    IncompatibleEncoder,
    InvalidRequest,
    RequestRejected,
    Unauthorized,
)
from inclet.client.http import MAX_BATCH, AsyncEncoderClient, EncoderClient
from inclet.client.standardization import Standardization
from inclet.client.types import API_MAJOR, Demo, EncodeOptions, EncodeResponse, EncodeResult, EncoderInfo
from inclet.client.vectors import TaskVectors

__version__ = "1.0.0"

__all__ = [
    "API_MAJOR",
    "MAX_BATCH",
    "AsyncEncoderClient",
    "Demo",
    "EncodeOptions",
    "EncodeResponse",
    "EncodeResult",
    "EncoderBusy",
    "EncoderClient",
    "EncoderError",
    "EncoderInfo",
    "EncoderUnavailable",
    "IncompatibleEncoder",
    "InvalidRequest",
    "RequestRejected",
    "Standardization",
    "TaskVectorObservation",
    "TaskVectors",
    "Unauthorized",
    "with_task_vectors",
]


try:
    from inclet.client.wrappers import TaskVectorObservation, with_task_vectors
except ModuleNotFoundError as missing:  # the wrapper needs gymnasium, the `gymnasium` extra; the rest does not
    if missing.name != "gymnasium":
        raise

    def __getattr__(name: str) -> Any:
        if name in ("with_task_vectors", "TaskVectorObservation"):
            raise ImportError(f"{name} needs gymnasium: pip install 'inclet-client[gymnasium]'")
        raise AttributeError(f"module 'inclet.client' has no attribute {name!r}")
