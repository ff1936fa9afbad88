"""Routes of the encoder service. They translate HTTP to the core and back; no model code here."""

import time

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from inclet.encoder.api.deps import EncoderDep, SettingsDep
from inclet.encoder.backends.base import GeneratorUnavailable, SamplingUnsupported
from inclet.encoder.core.admission import DeadlineExceeded, Overloaded
from inclet.encoder.core.encoder import ClientGone, InstructionEncoder, UnparsableDemos
from inclet.encoder.core.metrics import EncoderMetrics
from inclet.encoder.core.pipeline import Encoded, EncodeOptions, ModelInfo, Timings
from inclet.encoder.core.prompts import PROMPT_VERSION
from inclet.encoder.settings import EncoderSettings
from inclet.shared import schemas
from inclet.shared.schemas import Demo, EncodeRequest, EncodeResponse, EncodeResult, StageTimings

health = APIRouter(tags=["health"])
api = APIRouter()

_ERRORS = {
    422: {"model": schemas.ErrorResponse, "description": "Invalid request; `detail` says why."},
    429: {
        "model": schemas.ErrorResponse,
        "description": "The model's queue is full (cache hits are never refused); retry after `Retry-After` s.",
    },
    503: {
        "model": schemas.ErrorResponse,
        "description": "The vectors were not ready within the request deadline, or the generator server is down.",
    },
}
GENERATOR_RETRY_AFTER_S = 5


@api.post("/encode", response_model=EncodeResponse, responses=_ERRORS, tags=["encode"])
async def encode(
    request: EncodeRequest, encoder: EncoderDep, settings: SettingsDep, http: Request
) -> EncodeResponse | Response:
    """Turn one instruction or a batch into task vectors (cached)."""
    start = time.perf_counter()
    model = encoder.info
    if request.k > model.hidden_size:
        encoder.metrics.requests.labels(request.method, "422").inc()
        raise _field_error("k", f"k must be at most the model's hidden size {model.hidden_size}", request.k)
    options = EncodeOptions(request.method, request.n, request.k, request.seed, request.projection_seed)
    texts = request.texts
    encoded = await _encoded_or_refusal(request, texts, options, encoder, settings, http)
    if isinstance(encoded, Response):
        return encoded
    results, timings = encoded
    total = time.perf_counter() - start
    _observe_stages(encoder.metrics, timings, total)
    encoder.metrics.requests.labels(request.method, "200").inc()
    response = _encode_response(request, model, texts, results, timings, total)
    # Serialised here: returning the model would have FastAPI validate it a second time (the hot path's cost).
    return Response(response.model_dump_json(), media_type="application/json")


async def _encoded_or_refusal(
    request: EncodeRequest,
    texts: list[str],
    options: EncodeOptions,
    encoder: InstructionEncoder,
    settings: EncoderSettings,
    http: Request,
) -> tuple[list[tuple[Encoded, bool]], Timings] | Response:
    """The encoder's results for `texts` (the request's), or the response that refuses the request (a 422 is
    raised instead). A refusal is counted under its status here; a success is the caller's to count."""
    metrics = encoder.metrics
    try:
        return await encoder.encode(
            texts,
            options,
            require_parsed=request.require_parsed,
            deadline_s=settings.request_deadline_s,
            disconnected=http.is_disconnected,
        )
    except (UnparsableDemos, SamplingUnsupported) as exc:
        metrics.requests.labels(request.method, "422").inc()
        raise HTTPException(422, str(exc)) from None
    except Overloaded as exc:
        metrics.requests.labels(request.method, "429").inc()
        return _retry_later(429, str(exc), exc.retry_after_s)
    except DeadlineExceeded as exc:
        metrics.requests.labels(request.method, "503").inc()
        return _retry_later(503, str(exc), encoder.admission.retry_after_s())
    except GeneratorUnavailable as exc:
        metrics.requests.labels(request.method, "503").inc()
        return _retry_later(503, str(exc), GENERATOR_RETRY_AFTER_S)
    except ClientGone:
        metrics.requests.labels(request.method, "499").inc()
        return Response(status_code=499)  # nobody reads it: the connection is gone
    except Exception:
        metrics.requests.labels(request.method, "500").inc()
        raise


def _observe_stages(metrics: EncoderMetrics, timings: Timings, total_s: float) -> None:
    for stage, seconds in (
        ("cache", timings.cache_s),
        ("generate", timings.generate_s),
        ("extract", timings.extract_s),
        ("project", timings.project_s),
        ("total", total_s),
    ):
        metrics.stage_seconds.labels(stage).observe(seconds)


def _encode_response(
    request: EncodeRequest,
    model: ModelInfo,
    texts: list[str],
    results: list[tuple[Encoded, bool]],
    timings: Timings,
    total_s: float,
) -> EncodeResponse:
    return EncodeResponse(
        model=model.name,
        revision=model.revision,
        method=request.method,
        dim=len(results[0][0].vector),
        results=[
            _encode_result(text, encoded, cached, request.return_demos)
            for text, (encoded, cached) in zip(texts, results, strict=True)
        ],
        timings=StageTimings(
            cache_ms=timings.cache_s * 1e3,
            generate_ms=timings.generate_s * 1e3,
            extract_ms=timings.extract_s * 1e3,
            project_ms=timings.project_s * 1e3,
            total_ms=total_s * 1e3,
        ),
    )


def _encode_result(text: str, encoded: Encoded, cached: bool, return_demos: bool) -> EncodeResult:
    return EncodeResult(
        instruction=text,
        vector=encoded.vector.tolist(),
        cached=cached,
        demos_parsed=encoded.demos_parsed,
        demos_resampled=encoded.demos_resampled,
        demos_fallback=encoded.demos_fallback,
        demos=[Demo(initial=d.initial, terminal=d.terminal, parsed=d.parsed) for d in encoded.demos]
        if return_demos
        else None,
    )


@api.get("/info", response_model=schemas.InfoResponse, tags=["info"])
def info(encoder: EncoderDep) -> schemas.InfoResponse:
    """The model, its hidden size, the defaults and the prompt-template version."""
    model = encoder.info
    return schemas.InfoResponse(
        model=model.name,
        revision=model.revision,
        generator=model.generator,
        generator_revision=model.generator_revision,
        backend=model.backend,
        hidden_size=model.hidden_size,
        k=schemas.DEFAULT_K,
        n=schemas.DEFAULT_N,
        seed=schemas.DEFAULT_SEED,
        projection_seed=schemas.DEFAULT_PROJECTION_SEED,
        prompt_version=PROMPT_VERSION,
        methods=list(schemas.ENCODER_METHODS),
        max_batch=schemas.MAX_BATCH,
    )


@api.get("/metrics", response_class=Response, tags=["info"])
def metrics(encoder: EncoderDep) -> Response:
    """Prometheus metrics: requests, per-stage latency, cache hits/misses, tokens, parse failures."""
    healthy, _ = encoder.cache.status()
    encoder.metrics.cache_degraded.set(0 if healthy else 1)
    encoder.metrics.queued_samples.set(encoder.admission.queued)
    return Response(generate_latest(encoder.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@health.get("/healthz", tags=["health"])
def healthz() -> dict[str, str]:
    """Liveness: the process answers."""
    return {"status": "ok"}


@health.get("/readyz", response_model=schemas.ReadyResponse, tags=["health"])
def readyz(encoder: EncoderDep) -> schemas.ReadyResponse:
    """Readiness: the model is loaded; the cache is reachable or the service runs degraded (uncached); the
    generator answers, or only what needs no new demonstrations is served."""
    healthy, reason = encoder.cache.status()
    encoder.metrics.cache_degraded.set(0 if healthy else 1)
    generator_down = encoder.generator_status()
    return schemas.ReadyResponse(
        ready=True,
        model_loaded=True,
        cache=encoder.cache.kind,
        cache_status="ok" if healthy else "degraded",
        generator_status="down" if generator_down else "ok",
        detail="; ".join(r for r in (reason, generator_down) if r) or None,
    )


def _retry_later(status: int, reason: str, retry_after_s: int) -> JSONResponse:
    return JSONResponse({"detail": reason}, status, headers={"Retry-After": str(retry_after_s)})


def _field_error(field: str, message: str, value: object) -> HTTPException:
    return HTTPException(422, [{"type": "value_error", "loc": ["body", field], "msg": message, "input": value}])
