"""Wire schemas of the encoder service, used by the service itself and by every client."""

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic.json_schema import SkipJsonSchema

from inclet.client.http import MAX_BATCH as MAX_BATCH  # one limit for the service and its clients

# From the registry (`inclet.shared.methods`). Clients import these from here too: `X as X` re-exports the two
# this module does not use itself.
from inclet.shared.methods import DEFAULT_N, DEFAULT_N_OF_METHOD, ENCODER_METHODS, default_n
from inclet.shared.methods import DEMO_METHODS as DEMO_METHODS
from inclet.shared.methods import PROJECTED_METHODS as PROJECTED_METHODS
from inclet.shared.text import MAX_INSTRUCTION_CHARS, normalise_instruction

# The encoder's methods, as the registry (`inclet.shared.methods`) lists them.
Method = Literal[ENCODER_METHODS]  # type: ignore[valid-type]

# The HTTP API's version in `/info`: the major changes when a change breaks clients (inclet.client checks it).
API_VERSION = "1.0"
MAX_DEMOS = 16
DEFAULT_K = 16
DEFAULT_SEED = 0
DEFAULT_PROJECTION_SEED = 0


class EncodeOptions(BaseModel):
    """How to encode: the method and its settings, every field of a request but the instructions. A client sends
    one with each batch (`EncoderClient.encode(texts, options)`)."""

    model_config = ConfigDict(extra="forbid")

    method: Method = Field(
        "inclet",
        description=(
            "Representation: `inclet` (mean of arrow states, projected), `inclet-last` (last arrow state, "
            "projected), `inclet-norp` (mean, unprojected, hidden-size dims), `inclet-grounded` (not the paper's: "
            "demos kept on the instruction's objects, mean over each terminal state's tokens, projected; the "
            "best with small models), `inclet-grounded-norp` (the same, unprojected), `inclet-grounded-task` (not the "
            "paper's: the same with the instruction's own state mixed in at a quarter weight), `inclet-grounded-inner` "
            "(not the paper's: the same with the instruction's state from a third of the model's depth, both parts "
            "at unit length), `inclet-grounded-copy` (not the paper's: that read over demos sampled with the "
            "instruction's own words made likelier; on a generator server, where it applies `logit_bias`), "
            "`inclet-grounded-onepass` (not the paper's: that read from the states of the forwards that sampled "
            "the demos, without a second pass; in-process llama decoder only; the recommended one), `inclet-sentence` "
            "(not the paper's: the copy demos' terminal states read by the sentence embedder, with the "
            "instruction's own sentence embedding; 384 dims), `inclet-restate-sentence` (not the paper's: that, "
            "averaged over the instruction and two plain restatements of it by the LLM), `llm` "
            "(final-layer state of the instruction alone), `llm-rp` (`llm` projected), `sentence` (MiniLM sentence "
            "embedding), `sentence-rp` (not the paper's: `sentence` projected)."
        ),
    )
    n: Annotated[int, Field(ge=1, le=MAX_DEMOS)] | SkipJsonSchema[None] = Field(
        None,
        description=f"Imagined demonstrations per instruction (demo methods); unset: {DEFAULT_N}, the paper's n, or "
        + ", ".join(f"{n} for `{m}`" for m, n in DEFAULT_N_OF_METHOD.items())
        + ".",
    )
    k: int = Field(
        DEFAULT_K,
        ge=1,
        description="Projected dimension, 1..the model's hidden size (projected methods; see GET /info).",
    )
    seed: int = Field(
        DEFAULT_SEED,
        ge=0,
        le=2**63 - 1,
        description="Generation seed: the same instruction and seed always give the same demonstrations.",
    )
    projection_seed: int = Field(
        DEFAULT_PROJECTION_SEED,
        ge=0,
        le=2**32 - 1,
        description="Seed of the fixed Gaussian projection matrix, shared by every instruction and caller.",
    )
    return_demos: bool = Field(False, description="Include the demonstrations used in each result.")
    require_parsed: bool = Field(
        False,
        description=(
            "Fail with 422 when a demonstration still does not parse after the re-sampling bound, "
            "instead of falling back to its raw text."
        ),
    )


class EncodeRequest(EncodeOptions):
    """One instruction (`instruction`) or a batch (`instructions`) to turn into task vectors, and how (the
    `EncodeOptions` fields)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"oneOf": [{"required": ["instruction"]}, {"required": ["instructions"]}]},
    )

    instruction: str | SkipJsonSchema[None] = Field(
        None, description="A single natural-language instruction. Give this or `instructions`, not both."
    )
    instructions: Annotated[list[str], Field(min_length=1, max_length=MAX_BATCH)] | SkipJsonSchema[None] = Field(
        None, description=f"A batch of 1..{MAX_BATCH} instructions; results come back in the same order."
    )

    @field_validator("instruction")
    @classmethod
    def _check_instruction(cls, value: str | None) -> str | None:
        return None if value is None else _check_text(value)

    @field_validator("instructions")
    @classmethod
    def _check_instructions(cls, value: list[str] | None) -> list[str] | None:
        return None if value is None else [_check_text(v) for v in value]

    @model_validator(mode="after")
    def _exactly_one_input(self) -> "EncodeRequest":
        if (self.instruction is None) == (self.instructions is None):
            raise ValueError("give exactly one of `instruction` or `instructions`")
        if self.n is None:
            self.n = default_n(self.method)
        return self

    @property
    def texts(self) -> list[str]:
        """The normalised instructions, in request order."""
        raw = [self.instruction] if self.instruction is not None else self.instructions
        return [normalise_instruction(t) for t in raw or []]


def _check_text(value: str) -> str:
    if not value.strip():
        raise ValueError("instruction is empty or whitespace only")
    if len(value) > MAX_INSTRUCTION_CHARS:
        raise ValueError(f"instruction is {len(value)} characters long; the limit is {MAX_INSTRUCTION_CHARS}")
    return value


class Demo(BaseModel):
    """One imagined demonstration, written `initial->terminal` in the extraction prompt."""

    initial: str = Field(description="Imagined initial state (T_init).")
    terminal: str = Field(description="Imagined terminal state (T_terminal).")
    parsed: bool = Field(description="False when the text is the raw-completion fallback, not a parsed demo.")


class EncodeResult(BaseModel):
    instruction: str = Field(description="The instruction as normalised and encoded.")
    vector: list[float] = Field(description="The task representation.")
    cached: bool = Field(description="Served from the cache rather than computed for this request.")
    demos_parsed: int = Field(0, description="Demonstrations that parsed (of n); 0 for methods without demos.")
    demos_resampled: int = Field(0, description="Extra samples drawn because a demonstration did not parse.")
    demos_fallback: int = Field(0, description="Demonstrations that never parsed and used their raw text.")
    demos: list[Demo] | None = Field(None, description="The demonstrations, when `return_demos` was set.")


class StageTimings(BaseModel):
    cache_ms: float = Field(description="Cache look-up and store.")
    generate_ms: float = Field(description="Demonstration generation (0 when nothing was generated).")
    extract_ms: float = Field(description="Hidden-state extraction forward passes.")
    project_ms: float = Field(description="Fusion and random projection.")
    total_ms: float = Field(description="Whole request inside the service.")


class EncodeResponse(BaseModel):
    model: str = Field(description="The model that produced the vectors.")
    revision: str = Field(description="Revision (content hash) of that model.")
    method: Method = Field(description="The representation method used.")
    dim: int = Field(description="Length of each vector.")
    results: list[EncodeResult] = Field(description="One result per instruction, in request order.")
    timings: StageTimings = Field(description="Time spent per stage, for the whole request.")


class InfoResponse(BaseModel):
    api_version: str = Field(API_VERSION, description="This HTTP API's version (major.minor); clients check the major.")
    model: str = Field(description="The model that produces the vectors (the extractor).")
    revision: str = Field(description="Revision (content hash) of that model; part of every cache key.")
    generator: str = Field(description="The model that imagines the demonstrations (by default the same).")
    generator_revision: str = Field(description="Revision of the generator; part of the demonstrations' cache key.")
    backend: str = Field(description="Backend that runs the model, e.g. `transformers`.")
    hidden_size: int = Field(description="Hidden size d of the model: the upper bound of k.")
    k: int = Field(description="Default projected dimension.")
    n: int = Field(description="Default number of demonstrations (the paper's).")
    n_of_method: dict[str, int] = Field(
        default_factory=lambda: dict(DEFAULT_N_OF_METHOD), description="Methods whose default `n` is another."
    )
    seed: int = Field(description="Default generation seed.")
    projection_seed: int = Field(description="Default projection seed.")
    prompt_version: str = Field(description="Version of the generation and extraction prompt templates.")
    methods: list[str] = Field(description="Representation methods this service computes.")
    max_batch: int = Field(description="Most instructions in one request.")


class ReadyResponse(BaseModel):
    ready: bool = Field(description="The model is loaded and requests will be served.")
    model_loaded: bool = Field(description="The LLM is loaded in this process.")
    cache: Literal["redis", "memory"] = Field(description="Which cache is configured.")
    cache_status: Literal["ok", "degraded"] = Field(
        description="`degraded`: Redis is configured but unreachable; requests are served uncached."
    )
    generator_status: Literal["ok", "down"] = Field(
        "ok",
        description="`down`: the server that imagines demonstrations does not answer; requests that need new "
        "demonstrations get 503, cached vectors and the methods that imagine nothing are still served.",
    )
    detail: str | None = Field(None, description="Why the cache is degraded or the generator down, when either is.")


class ErrorResponse(BaseModel):
    detail: str | list[dict] = Field(description="What is wrong; for validation errors, one entry per field.")
