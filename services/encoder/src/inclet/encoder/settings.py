"""Encoder service configuration, read from INCLET_ENCODER_* environment variables."""

import os
from typing import Any, Literal

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from inclet.shared.settings import ServiceSettings


def _available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class EncoderSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="INCLET_ENCODER_", extra="ignore")

    model: str = Field(
        "smollm2",
        description="LLM: `smollm2`, `gemma3-270m`, `tiny-random`, a .gguf file, a model directory or a HF id. "
        "It computes the vectors (the extractor) and, unless `generator_model` is set, imagines the demos.",
    )
    generator_backend: Literal["transformers", "openai"] = Field(
        "transformers",
        description="What imagines the demonstrations: `transformers` (in process) or `openai` (any "
        "OpenAI-compatible server at `generator_url`: vLLM, llama.cpp, Ollama, TGI, `transformers serve`).",
    )
    generator_model: str | None = Field(
        None,
        description="transformers: another LLM (same forms as `model`) to imagine the demonstrations; unset: "
        "`model` does. openai: the server's model name (required).",
    )
    generator_url: str | None = Field(
        None,
        pattern=r"^https?://",
        description="openai: base URL of the API, e.g. http://gpu-box:8080/v1 (its /completions is used).",
    )
    generator_api_key: str | None = Field(None, description="openai: bearer token for the server, if it needs one.")
    generator_timeout_s: float = Field(60.0, gt=0, le=3600, description="openai: longest wait for one request.")
    generator_retries: int = Field(
        2, ge=0, le=10, description="openai: further tries of a request that failed to connect or got 429/5xx."
    )
    generator_concurrency: int = Field(8, ge=1, le=256, description="openai: requests in flight at once.")
    generator_extra_body: dict[str, Any] = Field(
        default_factory=dict,
        description="openai: server-specific fields added to every request, as JSON; e.g. for `transformers "
        'serve`: {"generation_config": "{\\"do_sample\\": true, \\"top_k\\": 0}"} (it samples greedily otherwise).',
    )
    converted_model_dir: str = Field(
        "~/.cache/inclet/models",
        description="Where a GGUF model, once dequantised, is kept as a transformers directory (keyed by the "
        "file's hash), so that later starts skip the slow GGUF parse (`bench/encoder_latency.md`).",
    )
    backend: Literal["transformers"] = Field("transformers", description="Backend that runs the LLM.")
    device: str = Field(
        "cpu", pattern=r"^(cpu|cuda(:\d+)?|mps)$", description="Torch device of the LLM: `cpu`, `cuda`, `cuda:N`."
    )
    dtype: Literal["float32", "bfloat16", "float16"] = Field(
        "float32", description="Dtype of the model that computes the hidden states (the vectors)."
    )
    generation_dtype: Literal["auto", "float32", "bfloat16", "float16"] = Field(
        "auto",
        description="Dtype of the weights that sample demonstrations. `auto`: bfloat16 where the hardware multiplies "
        "in it (a GPU, a CPU with AVX512-BF16 or AMX), as decoding one row is memory-bound; float32 elsewhere, "
        "where bfloat16 products are emulated and a wide batch decodes several times slower than in float32 "
        "(`bench/encoder_profile.md`).",
    )
    decoder: Literal["auto", "llama", "llamacpp", "transformers"] = Field(
        "auto",
        description="Forward that samples the demonstrations in process: `llama` (the project's lean decoder for "
        "Llama-architecture models such as SmolLM2: faster per decode step), `llamacpp` (llama.cpp over the "
        "model's GGUF file, any architecture it knows: fastest for one or a few rows, slowest for wide batches; "
        "needs the `llamacpp` extra), `transformers` (any model), `auto` (`llama` where it applies, on a CPU or "
        "where sampling has a copy of its own, i.e. `generation_dtype` differs from `dtype`). The decoders "
        "compared: `bench/encoder_latency.md`.",
    )
    torch_threads: int = Field(
        default_factory=_available_cores, ge=1, description="Intra-op threads for torch (default: all cores)."
    )
    adaptive_threads: bool = Field(
        True,
        description="Run each batch on the cores other processes leave free (measured every 0.5 s), at least 1 "
        "and at most TORCH_THREADS: on a host shared with busy PPO workers a full-width thread pool is many times "
        "slower (`bench/encoder_busy_host.md`). The vectors keep their bits (MKL runs in its strict reproducible "
        "mode).",
    )
    redis_url: str | None = Field(
        None, description="Redis URL for the shared cache, e.g. redis://localhost:6379/0; unset: in-process."
    )
    cache_ttl_s: int | None = Field(None, ge=1, description="Expiry of Redis cache entries; unset: never.")
    memory_cache_items: int = Field(
        100_000, ge=1, description="Capacity of the in-process cache (in front of Redis, or the only one)."
    )
    redis_connect_timeout_s: float = Field(
        0.1, gt=0, le=10, description="Longest wait to connect to Redis; past it Redis counts as down."
    )
    redis_timeout_s: float = Field(0.5, gt=0, le=30, description="Longest wait for one Redis command.")
    redis_probe_s: float = Field(
        1.0, gt=0, le=60, description="Redis health probe period: the back-off while down, then resume."
    )
    claim_ttl_s: float = Field(
        30.0, ge=1, le=3600, description="Life of a replica's unrefreshed claim on a miss: a dead one's lapses."
    )
    max_queued_samples: int = Field(
        1024,
        ge=1,
        description="Bound on admitted model work, in demonstration samples (instructions x n x samples_per_demo); "
        "past it new misses get 429 with Retry-After, estimated from the decoding rate measured as the service "
        "runs.",
    )
    request_deadline_s: float = Field(
        900.0, gt=0, le=86_400, description="Longest a request waits for its vectors before a 503."
    )
    max_new_tokens: int = Field(64, ge=8, le=2048, description="Token budget of one imagined demonstration.")
    max_state_tokens: int = Field(
        24, ge=4, le=512, description="Longest imagined state (each is one line), in tokens: a longer one is cut."
    )
    temperature: float | None = Field(
        None, gt=0, le=10, description="Sampling temperature for every method; unset: each method's own."
    )
    top_k: int | None = Field(None, ge=0, description="Keep the k likeliest tokens (0: all); unset: the method's.")
    top_p: float | None = Field(None, gt=0, le=1, description="Nucleus sampling mass; unset: the method's own.")
    min_p: float | None = Field(
        None, ge=0, lt=1, description="Drop tokens below min_p x the top token's probability; unset: the method's."
    )
    repetition_penalty: float | None = Field(
        None, gt=0, le=10, description="Penalty on a sample's own earlier tokens (1: none); unset: the method's."
    )
    samples_per_demo: int = Field(
        3, ge=1, le=20, description="Bound on samples drawn per demonstration slot before falling back."
    )
    oversample: float = Field(
        0.1,
        ge=0,
        le=4,
        description="Extra samples drawn per missing demo: the first n to finish are the demos, so more samples "
        "favour shorter ones and end sooner, but each is a batch row decoded until the n-th counts. A round after "
        "the first also divides by the share of the instruction's samples that counted so far.",
    )
    share_batches: bool = Field(
        False,
        description="transformers decoder: decode different instructions' samples in one batch, faster but a "
        "vector may then depend (slightly) on its batch-mates. The llama decoder always shares its matrix "
        "products between instructions, bit-exactly (checked at start), so this changes nothing there.",
    )
    batch_rows: int = Field(64, ge=1, le=1024, description="Most sequences decoded together.")
    host: str = Field("127.0.0.1", description="Bind address of `inclet-encoder serve`.")
    port: int = Field(8000, ge=1, le=65535, description="Port of `inclet-encoder serve`.")

    @model_validator(mode="after")
    def _generator_complete(self) -> "EncoderSettings":
        if self.generator_backend == "openai" and not (self.generator_url and self.generator_model):
            raise ValueError(
                "generator_backend=openai needs INCLET_ENCODER_GENERATOR_URL and INCLET_ENCODER_GENERATOR_MODEL "
                "(the server's model name)"
            )
        return self

    def sampling_overrides(self) -> tuple[tuple[str, float], ...]:
        """The sampling fields set here, which win over every method's own sampling preset."""
        names = ("temperature", "top_k", "top_p", "min_p", "repetition_penalty")
        return tuple((name, getattr(self, name)) for name in names if getattr(self, name) is not None)
