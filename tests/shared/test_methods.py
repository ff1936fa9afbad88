"""The method registry: one list, and the sets both services read agree with it and with the wire schemas."""

import typing

from inclet.shared import methods, schemas
from inclet.shared.methods import (
    DEFAULT_N,
    DEMO_METHODS,
    EMBEDDING_METHODS,
    ENCODER_METHODS,
    LLM_METHODS,
    LOCAL_METHODS,
    METHOD_NAMES,
    PROJECTED_METHODS,
    SENTENCE_METHODS,
    TRAITS,
    default_n,
)


def test_every_method_is_the_encoders_or_local_to_the_trainer():
    assert tuple(TRAITS) == METHOD_NAMES and len(set(METHOD_NAMES)) == len(METHOD_NAMES)
    assert set(ENCODER_METHODS) | LOCAL_METHODS == set(METHOD_NAMES)
    assert not set(ENCODER_METHODS) & LOCAL_METHODS
    assert set(ENCODER_METHODS) == LLM_METHODS | SENTENCE_METHODS and not LLM_METHODS & SENTENCE_METHODS
    assert {"sentence", "sentence-rp"} == SENTENCE_METHODS and {"onehot", "oracle"} == LOCAL_METHODS


def test_demos_projection_and_embeddings_are_encoder_traits():
    assert DEMO_METHODS <= LLM_METHODS and set(ENCODER_METHODS) >= PROJECTED_METHODS
    # a hidden-size embedding is exactly an encoder vector that is not projected
    assert {m for m in ENCODER_METHODS if m not in PROJECTED_METHODS} == EMBEDDING_METHODS
    assert all(TRAITS[m].default_n == DEFAULT_N for m in METHOD_NAMES if m not in DEMO_METHODS)


def test_default_n_is_the_papers_five_and_ten_for_the_grounded_methods():
    assert {m: default_n(m) for m in DEMO_METHODS} == {
        "inclet": 5,
        "inclet-last": 5,
        "inclet-norp": 5,
        "inclet-grounded": 10,
        "inclet-grounded-norp": 10,
        "inclet-grounded-task": 10,
        "inclet-grounded-inner": 10,
        "inclet-grounded-copy": 10,
        "inclet-grounded-onepass": 10,
        "inclet-sentence": 10,
        "inclet-restate-sentence": 10,
    }
    assert default_n("llm") == DEFAULT_N == 5


def test_the_wire_schemas_take_the_registrys_names():
    assert typing.get_args(schemas.Method) == ENCODER_METHODS
    assert schemas.EncodeRequest.model_fields["method"].annotation == schemas.Method
    for name in ("DEFAULT_N", "DEFAULT_N_OF_METHOD", "DEMO_METHODS", "ENCODER_METHODS", "PROJECTED_METHODS"):
        assert getattr(schemas, name) is getattr(methods, name), name
    assert schemas.default_n is methods.default_n
