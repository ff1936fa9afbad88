"""The HTTP contract, against a real uvicorn server (tiny random Llama) and the real Redis."""

import re

import httpx
import numpy as np
import pytest

from inclet.client import EncodeOptions, EncoderClient, RequestRejected
from tests.conftest import TINY_ENCODER_ENV, running_service

CLEVR = "Push the red ball behind the blue ball"


def post(url, body, **kw):
    return httpx.post(url + "/encode", json=body, timeout=120, **kw)


def test_health_ready_info(tiny_encoder_url):
    assert httpx.get(tiny_encoder_url + "/healthz").json() == {"status": "ok"}
    ready = httpx.get(tiny_encoder_url + "/readyz").json()
    assert ready["ready"] and ready["model_loaded"] and ready["cache"] == "redis" and ready["cache_status"] == "ok"
    assert ready["generator_status"] == "ok" and ready["detail"] is None
    info = httpx.get(tiny_encoder_url + "/info").json()
    assert info["model"] == "tiny-random-llama" and info["hidden_size"] == 64 and info["k"] == 16
    assert info["prompt_version"] and "inclet-norp" in info["methods"] and info["max_batch"] == 64
    assert info["n"] == 5 and info["n_of_method"] == {
        "inclet-grounded": 10,
        "inclet-grounded-norp": 10,
        "inclet-grounded-task": 10,
        "inclet-grounded-inner": 10,
        "inclet-grounded-copy": 10,
        "inclet-grounded-onepass": 10,
        "inclet-sentence": 10,
        "inclet-restate-sentence": 10,
    }


@pytest.mark.parametrize(
    ("method", "dim"),
    [
        ("inclet-grounded", 16),
        ("inclet-grounded-norp", 64),
        ("inclet-grounded-task", 64),
        ("inclet-grounded-inner", 64),
        ("inclet-grounded-copy", 64),
    ],
)
def test_grounded_methods_over_http(tiny_encoder_url, method, dim):
    body = {"instruction": CLEVR + " (grounded)", "method": method, "n": 2, "return_demos": True}
    response = post(tiny_encoder_url, body).json()
    assert response["method"] == method and response["dim"] == dim and len(response["results"][0]["vector"]) == dim
    assert len(response["results"][0]["demos"]) == 2
    paper = post(tiny_encoder_url, {**body, "method": "inclet"}).json()
    assert paper["results"][0]["vector"] != response["results"][0]["vector"]


@pytest.mark.parametrize(("method", "n"), [("inclet", 5), ("inclet-grounded-norp", 10)])
def test_n_defaults_to_the_papers_five_and_to_ten_for_the_grounded_methods(tiny_encoder_url, method, n):
    body = {"instruction": CLEVR + " (default n)", "method": method, "return_demos": True}
    (result,) = post(tiny_encoder_url, body).json()["results"]
    assert len(result["demos"]) == n
    assert post(tiny_encoder_url, {**body, "n": n}).json()["results"][0]["vector"] == result["vector"]  # same key


def test_encode_one_then_cached(tiny_encoder_url):
    body = {"instruction": CLEVR + " (api)", "return_demos": True, "n": 2}
    first = post(tiny_encoder_url, body).json()
    assert first["dim"] == 16 and first["method"] == "inclet" and first["model"] == "tiny-random-llama"
    (result,) = first["results"]
    assert len(result["vector"]) == 16 and not result["cached"]
    assert len(result["demos"]) == 2 and result["demos_parsed"] + result["demos_fallback"] == 2
    assert set(first["timings"]) == {"cache_ms", "generate_ms", "extract_ms", "project_ms", "total_ms"}
    assert first["timings"]["generate_ms"] > 0
    second = post(tiny_encoder_url, {**body, "return_demos": False}).json()
    assert second["results"][0]["cached"] and second["results"][0]["demos"] is None
    assert second["results"][0]["vector"] == result["vector"]
    assert second["timings"]["generate_ms"] == 0


def test_batch_matches_single_calls_and_keeps_order(tiny_encoder_url):
    texts = [f"Push the red ball behind the blue ball, batch {i}" for i in range(3)]
    batch = post(tiny_encoder_url, {"instructions": texts, "n": 2, "seed": 11}).json()["results"]
    assert [r["instruction"] for r in batch] == texts
    singles = [post(tiny_encoder_url, {"instruction": t, "n": 2, "seed": 11}).json()["results"][0] for t in texts]
    assert all(s["cached"] for s in singles)  # the batch filled the cache
    fresh = [post(tiny_encoder_url, {"instruction": t, "n": 2, "seed": 11, "k": 15}).json() for t in texts]
    batch_k15 = post(tiny_encoder_url, {"instructions": texts, "n": 2, "seed": 11, "k": 15}).json()["results"]
    np.testing.assert_allclose([r["vector"] for r in batch_k15], [f["results"][0]["vector"] for f in fresh], atol=1e-5)


def test_whitespace_variants_share_a_vector(tiny_encoder_url):
    a = post(tiny_encoder_url, {"instruction": "  Please turn   on the lights ", "n": 1}).json()["results"][0]
    b = post(tiny_encoder_url, {"instruction": "Please turn on the lights", "n": 1}).json()["results"][0]
    assert a["instruction"] == b["instruction"] == "Please turn on the lights"
    assert a["vector"] == b["vector"]


@pytest.mark.parametrize(
    "body, field",
    [
        ({"instruction": ""}, "instruction"),
        ({"instruction": " \n\t "}, "instruction"),
        ({"instruction": "x" * 2001}, "instruction"),
        ({"instruction": "go", "n": 0}, "n"),
        ({"instruction": "go", "n": 17}, "n"),
        ({"instruction": "go", "k": 0}, "k"),
        ({"instruction": "go", "k": 65}, "k"),
        ({"instruction": "go", "method": "bert"}, "method"),
        ({"instructions": ["go"] * 65}, "instructions"),
        ({"instructions": []}, "instructions"),
        ({"instructions": ["ok", " "]}, "instructions"),
        ({"instruction": "go", "colour": "red"}, "colour"),
        ({"instruction": "go", "seed": -1}, "seed"),
    ],
)
def test_bad_input_is_422_naming_the_field(tiny_encoder_url, body, field):
    response = post(tiny_encoder_url, body)
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert any(field in [str(p) for p in error["loc"]] for error in detail), detail


def test_neither_or_both_inputs_is_422(tiny_encoder_url):
    for body in ({}, {"instruction": "a", "instructions": ["b"]}):
        response = post(tiny_encoder_url, body)
        assert response.status_code == 422
        assert "exactly one of `instruction` or `instructions`" in str(response.json()["detail"])


def test_malformed_json_is_422(tiny_encoder_url):
    response = httpx.post(
        tiny_encoder_url + "/encode", content=b'{"instruction": ', headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "json_invalid"


def test_require_parsed_fails_clearly_when_demos_never_parse(tiny_encoder_url):
    response = post(tiny_encoder_url, {"instruction": "Open the door", "n": 1, "require_parsed": True})
    assert response.status_code == 422
    assert "never parsed" in response.json()["detail"]


def test_metrics_count_requests_cache_and_parsing(tiny_encoder_url):
    post(tiny_encoder_url, {"instruction": "Metrics please", "n": 1})
    post(tiny_encoder_url, {"instruction": "Metrics please", "n": 1})
    text = httpx.get(tiny_encoder_url + "/metrics").text
    for name in (
        'inclet_encoder_requests_total{method="inclet",status="200"}',
        "inclet_encoder_cache_hits_total",
        "inclet_encoder_cache_misses_total",
        "inclet_encoder_generated_tokens_total",
        "inclet_encoder_demo_parse_failures_total",
        'inclet_encoder_stage_seconds_bucket{le="0.005",stage="cache"}',
        'inclet_encoder_stage_seconds_count{stage="generate"}',
        "inclet_encoder_cache_degraded 0.0",
    ):
        assert name in text, name
    hits = float(re.search(r"^inclet_encoder_cache_hits_total (\S+)$", text, re.MULTILINE).group(1))
    assert hits >= 1


def test_openapi_describes_every_field(tiny_encoder_url):
    components = httpx.get(tiny_encoder_url + "/openapi.json").json()["components"]["schemas"]
    request = components["EncodeRequest"]["properties"]
    assert set(request) >= {"instruction", "instructions", "method", "n", "k", "seed", "projection_seed"}
    for name in (
        "EncodeRequest",
        "EncodeResponse",
        "EncodeResult",
        "Demo",
        "StageTimings",
        "InfoResponse",
        "ReadyResponse",
    ):
        for field, spec in components[name]["properties"].items():
            assert spec.get("description"), f"{name}.{field} has no description"


def test_typed_client(tiny_encoder_url):
    with EncoderClient(tiny_encoder_url, deadline_s=5) as client:
        assert client.info().hidden_size == 64
        vectors = client.encode(["Turn the lights on, please"] * 2, EncodeOptions(n=1))
        assert len(vectors) == 2 and vectors[0].shape == (16,) and vectors[0].dtype == np.float32
        with pytest.raises(RequestRejected) as error:
            client.encode(["x"], EncodeOptions(k=1000))
        assert error.value.status_code == 422


def test_a_generator_of_its_own_by_configuration(other_tiny_dir):
    env = {**TINY_ENCODER_ENV, "INCLET_ENCODER_GENERATOR_MODEL": other_tiny_dir}
    with running_service("inclet-encoder", env) as url:
        info = httpx.get(url + "/info").json()
        assert (info["model"], info["generator"]) == ("tiny-random-llama", "tiny-other")
        body = {"instruction": CLEVR, "n": 2, "return_demos": True}
        split = post(url, body).json()["results"][0]
    with running_service("inclet-encoder", {**TINY_ENCODER_ENV, "INCLET_ENCODER_MODEL": other_tiny_dir}) as url:
        alone = post(url, body).json()["results"][0]
    assert split["demos"] == alone["demos"], "the configured generator imagined the demos"
    assert len(split["vector"]) == 16 and split["vector"] != alone["vector"]
