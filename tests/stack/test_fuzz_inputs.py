"""Hypothesis over what the OpenAPI fuzz cannot reach: every page route of the trainer (`/ui/`) and its form
fields, and the encoder's request parsing, with control characters, unicode, path tricks, huge and empty values
in path parameters, queries, form fields and JSON bodies. No answer may be a 5xx or carry a traceback.

Both services run for real (`tests/stack/conftest.py`: the token set, the tiny model). Each test sends at least
`MIN_REQUESTS` requests; the seed is fixed, so a failure reproduces.
"""

import json
from collections.abc import Callable
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from inclet.trainer.web.auth import COOKIE, session_value
from tests.conftest import wait_until
from tests.stack.conftest import TOKEN

MIN_REQUESTS = 2_000
EXAMPLES = MIN_REQUESTS + 100
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {"content-type": "application/json"}
# What a server's error page must never show.
LEAKS = ("Traceback (most recent call last)", 'File "/', "errors.pydantic.dev")

TRICKY = st.sampled_from(
    ["", " ", "\x00", "a\x00b", "\n", "\r\n", "\x1b[31m", "\x7f", "\u0085", "\u202e", "../../etc/passwd", "..",
     "/", "%00", "%2e%2e%2f", "<script>alert(1)</script>", "{{ 7*7 }}", "'; DROP TABLE runs; --", "😀" * 8,
     "ｐｕｓｈ", "\ud7ff", "-1", "0", "1e400", "NaN", "null", "[]", "{}"]
)  # fmt: skip
CONTROL = st.text(st.characters(min_codepoint=0, max_codepoint=0x9F), max_size=12)
# Lone surrogates: JSON can spell them (`"\\udafd"`), UTF-8 cannot encode them; only in JSON bodies.
SURROGATES = st.text(st.characters(categories=["Cs"]), min_size=1, max_size=6)
HUGE = st.integers(2_000, 120_000).map(lambda n: "x" * n)  # past the body limit (413) in bodies
TEXT = st.one_of(TRICKY, CONTROL, st.text(max_size=60), HUGE)
# In a URL: long, but within what an HTTP client sends at all (httpx refuses URLs over 64 KiB).
URL_TEXT = st.one_of(TRICKY, CONTROL, st.text(max_size=60), st.integers(2_000, 12_000).map(lambda n: "x" * n))


def check(response: httpx.Response) -> None:
    request = response.request
    assert response.status_code < 500, (request.method, request.url, request.content[:300], response.text[:500])
    leaked = [leak for leak in LEAKS if leak in response.text]
    assert not leaked, (response.request.url, leaked, response.text[:500])


class Sender:
    """Sends the fuzz's requests and counts them."""

    def __init__(self, client: httpx.Client) -> None:
        self.client = client
        self.sent = 0

    def __call__(self, method: str, path: str, **kwargs: Any) -> None:
        self.sent += 1
        check(self.client.request(method, path, **kwargs))


# --- the pages ---------------------------------------------------------------------------------------------------

ENVS = st.one_of(st.sampled_from(["clevr_robot", "franka_kitchen", "babyai_gotolocal"]), TEXT)
# Valid methods that answer fast with the tiny model (`llm` imagines nothing), now and then one that imagines.
METHODS = st.one_of(st.sampled_from(["llm", "llm", "sentence", "inclet"]), TEXT)
URL_ENVS = st.one_of(st.sampled_from(["clevr_robot", "franka_kitchen"]), URL_TEXT)
# A JSON field's text (overrides, a declaration): anything, or JSON of any shape, lone surrogates escaped.
JSON_TEXT = st.one_of(TEXT, st.deferred(lambda: JSON_VALUES.map(json.dumps)))
URL_METHODS = st.one_of(st.sampled_from(["llm", "sentence"]), URL_TEXT)


def page_requests(run_id: str) -> st.SearchStrategy[Callable[[Sender], None]]:
    """One request to a page route, its fields drawn from the strategies above (`run_id` names a real run)."""
    ids = st.one_of(st.just(run_id), URL_TEXT)
    p = st.builds

    def get(path: str, **params: Any) -> Callable[[Sender], None]:
        return lambda send: send("GET", path, params=params)

    def post(path: str, **form: Any) -> Callable[[Sender], None]:
        return lambda send: send("POST", path, data=form)

    def q(text: str) -> str:
        return quote(text, safe="")

    return st.one_of(
        p(lambda s: get(f"/ui/{q(s)}"), URL_TEXT),
        p(lambda i, e, m: get("/ui/encode", instruction=i, env=e, method=m), URL_TEXT, URL_ENVS, URL_METHODS),
        p(lambda i, e, m: post("/ui/encode", instruction=i, env=e, method=m), TEXT, ENVS, METHODS),
        p(lambda i, e, m: get("/ui/encode/map", instruction=i, env=e, method=m), URL_TEXT, URL_ENVS, URL_METHODS),
        p(lambda r: get(f"/ui/runs/{q(r)}"), ids),
        p(lambda r: get(f"/ui/runs/{q(r)}/live"), ids),
        p(lambda r: get(f"/ui/runs/{q(r)}/watch"), ids),
        p(lambda r, i, c, t, s: post(f"/ui/runs/{q(r)}/watch", instruction=i, custom=c, task=t, seed=s),
          ids, TEXT, TEXT, TEXT, st.one_of(TEXT, st.integers(-5, 10**20).map(str))),
        p(lambda r: post(f"/ui/runs/{q(r)}/stop"), URL_TEXT),  # never the real run: it stays to be watched
        p(lambda r: post(f"/ui/runs/{q(r)}/resume"), URL_TEXT),
        p(lambda e, m, b, s, o, d: post("/ui/runs", env=e, method=m, budget=b, seeds=s, overrides=o, declaration=d),
          TEXT, METHODS, TEXT, TEXT, JSON_TEXT, JSON_TEXT),  # no valid env drawn: the fuzz starts no runs
        p(lambda n: get("/ui/experiments", name=n), URL_TEXT),
        p(lambda n: get("/ui/experiments/figure3.png", name=n), URL_TEXT),
        p(lambda t, n: post("/ui/login", token=t, next=n), TEXT, TEXT),
        p(lambda n: get("/ui/login", next=n), URL_TEXT),
        p(lambda: get("/ui/runs/table")),
    )  # fmt: skip


@pytest.fixture(scope="module")
def trained_run(trainer_url: str) -> str:
    """A finished oracle run, for the routes that need one (watching plays its policy)."""
    body = {"env": "clevr_robot", "method": "oracle", "budget": 2048, "overrides": {"eval_every": 0}}
    with httpx.Client(base_url=trainer_url, headers=AUTH, timeout=60) as client:
        # The runs the OpenAPI fuzz left queued or training would hold this one back: stop them first.
        for state in client.get("/runs").json():
            if state["status"] in ("PENDING", "RUNNING"):
                client.post(f"/runs/{state['id']}/stop")
        (run,) = client.post("/runs", json=body).json()
        wait_until(
            lambda: client.get(f"/runs/{run['id']}").json()["status"] in ("SUCCEEDED", "FAILED"),
            timeout_s=600,
            what="the fuzz's oracle run finishing",
        )
        state = client.get(f"/runs/{run['id']}").json()
    assert state["status"] == "SUCCEEDED", state
    return run["id"]


def test_the_pages_answer_every_fuzzed_request_without_a_server_error(trainer_url: str, trained_run: str) -> None:
    headers = {"Origin": trainer_url}  # the pages' own origin: a POST from elsewhere is refused before its fields
    cookies = {COOKIE: session_value(TOKEN)}
    with httpx.Client(base_url=trainer_url, headers=headers, cookies=cookies, timeout=120) as client:
        send = Sender(client)

        @seed(20261224)
        @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(page_requests(trained_run))
        def fuzz(request: Callable[[Sender], None]) -> None:
            request(send)

        fuzz()
    assert send.sent >= MIN_REQUESTS, send.sent


# --- the encoder -------------------------------------------------------------------------------------------------

JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=False, allow_infinity=False),
        TEXT,
        SURROGATES,
    ),
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(TEXT, children, max_size=4)),
    max_leaves=12,
)
FIELDS = ["instruction", "instructions", "method", "n", "k", "seed", "projection_seed", "return_demos",
          "require_parsed"]  # fmt: skip
ENCODE_BODIES = st.one_of(
    st.dictionaries(st.one_of(st.sampled_from(FIELDS), TEXT), JSON_VALUES, max_size=5),
    # near-valid requests: a real field set with one value drawn anywhere (cheap methods, so the fuzz stays fast)
    st.builds(
        lambda instruction, key, value: {"instruction": instruction, "method": "llm", key: value},
        TEXT,
        st.sampled_from(FIELDS),
        JSON_VALUES,
    ),
    JSON_VALUES,
)


def encoder_requests() -> st.SearchStrategy[Callable[[Sender], None]]:
    def q(text: str) -> str:
        return quote(text, safe="")

    return st.one_of(
        # as JSON text, which escapes what UTF-8 cannot hold (lone surrogates) as the fuzzed clients would
        st.builds(
            lambda body: lambda send: send("POST", "/encode", content=json.dumps(body), headers=JSON), ENCODE_BODIES
        ),
        st.builds(
            lambda raw: lambda send: send("POST", "/encode", content=raw, headers={"content-type": "application/json"}),
            st.one_of(TEXT.map(str.encode), st.binary(max_size=200)),
        ),  # fmt: skip
        st.builds(lambda path: lambda send: send("GET", f"/{q(path)}"), URL_TEXT),
        st.builds(lambda path: lambda send: send("GET", f"/info?{q(path)}={q(path)}"), URL_TEXT),
        st.builds(
            lambda body: lambda send: send("POST", "/encode", data={"instruction": json.dumps(body)}), JSON_VALUES
        ),
    )


def test_the_encoder_answers_every_fuzzed_request_without_a_server_error(encoder_url: str) -> None:
    with httpx.Client(base_url=encoder_url, headers=AUTH, timeout=120) as client:
        send = Sender(client)

        @seed(20261224)
        @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(encoder_requests())
        def fuzz(request: Callable[[Sender], None]) -> None:
            request(send)

        fuzz()
    assert send.sent >= MIN_REQUESTS, send.sent
