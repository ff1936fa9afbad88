"""A generator on any OpenAI-compatible server (vLLM, llama.cpp's server, Ollama, TGI, `transformers serve`).

The server imagines the demonstrations over `/v1/completions`; the hidden states stay with the local extractor.
The prompt is rendered here with a local chat template (the server's raw completion endpoint applies none), and the
guided two-line format is kept by asking for one line at a time: `stop: ["\\n"]` and `max_tokens` at most the
guide's line budget, the guide then deciding what comes next, exactly as it does token by token in process.

A copy bias is sent as the completions API's `logit_bias`, in the local extractor's token ids. Before the first
such request the server is probed: a one-token greedy completion with one token's bias at the maximum must come
back as that token's text, for a few probe tokens. A server whose vocabulary is another, or that ignores
`logit_bias` on completions, fails the probe, and the method is refused (422) rather than sampled without its bias.
"""

import asyncio
import hashlib
import random
from collections.abc import Callable

import httpx

from inclet.encoder.backends.base import (
    Generation,
    GenerationRequest,
    GeneratorUnavailable,
    Sampling,
    SamplingUnsupported,
    Vocabulary,
)

# Status codes worth another try: the server is busy or restarting.
_TRANSIENT = {408, 425, 429, 500, 502, 503, 504}
# Words whose first tokens (each form a copy bias raises) probe a server's `logit_bias`: unlikely after the probe
# prompt, so that only a bias that is applied, to the token the extractor means, brings each of them out.
_PROBE_WORDS = ("zebra", "quartz", "violin")
_PROBE_PROMPT = "The weather today is"


class OpenAIGenerator:
    """`Generator` over an OpenAI-compatible `/v1/completions` endpoint.

    Row i's requests carry seeds derived from seeds[i] alone, so a server that honours `seed` (llama.cpp's,
    vLLM, `transformers serve` with one request at a time) returns the same demonstrations for the same request;
    what a server guarantees beyond that (batch invariance, its own kernels' rounding) is the server's.
    """

    backend = "openai"

    def __init__(
        self,
        url: str,
        model: str,
        render: Callable[[str, str], str],
        *,
        api_key: str | None = None,
        revision: str = "unversioned",
        timeout_s: float = 60.0,
        retries: int = 2,
        concurrency: int = 8,
        extra_body: dict | None = None,
        vocabulary: Vocabulary | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.url = url.rstrip("/")
        self.name = model
        self.revision = revision
        self.sampler_id = f"openai:{self.url}"
        self._render = render  # (user prompt, response prefix) -> the full prompt text
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._timeout_s = timeout_s
        self._retries = retries
        self._concurrency = concurrency
        self._extra_body = extra_body or {}  # server-specific fields; the protocol's own fields win
        self._vocabulary = vocabulary  # the extractor's token ids, for a copy bias (None: none can be sent)
        self._bias_refusal: str | None = None  # why the server cannot take a copy bias, once probed
        self._bias_probed = False
        self._transport = transport

    def status(self) -> str | None:
        """Whether the server answers `GET <url>/models` within a second (its health, as the API has none)."""
        try:
            response = httpx.get(f"{self.url}/models", headers=self._headers, timeout=1.0)
        except httpx.HTTPError as exc:
            return f"generator server {self.url} unreachable: {type(exc).__name__}: {exc}"
        if response.status_code >= 400:
            return f"generator server {self.url}/models answered {response.status_code}"
        return None

    def generate(self, request: GenerationRequest) -> list[Generation]:
        biases: list[dict[str, float]] = [{}] * len(request.prompts)
        if request.sampling.copy_bias and request.copy_words:
            refusal = self.copy_bias_refusal()
            if refusal:
                raise SamplingUnsupported(
                    f"the generator server {self.url} cannot apply a copy bias ({request.sampling.id}): {refusal}"
                )
            assert self._vocabulary is not None
            # An instruction's n samples share its words: each distinct list is tokenised once.
            bias_of = {
                tuple(words): {str(t): request.sampling.copy_bias for t in self._vocabulary.word_start_ids(words)}
                for words in request.copy_words
            }
            biases = [bias_of[tuple(words)] for words in request.copy_words]
        # Every row runs to its end: rows finish on the server in an order that depends on its load, so stopping
        # some early would make the chosen demos depend on timing (the caller orders them by tokens instead).
        return asyncio.run(self._generate(request, biases))

    def copy_bias_refusal(self) -> str | None:
        """Why the server cannot sample with the extractor's copy bias (None: it can), probed once; a server that
        does not answer is not judged (`GeneratorUnavailable`), so that it is probed again when it is back."""
        if self._vocabulary is None:
            return "no local tokenizer to name the bias's tokens"
        if not self._bias_probed:
            self._bias_refusal = asyncio.run(self._probe_bias(self._vocabulary))
            self._bias_probed = True
        return self._bias_refusal

    async def _probe_bias(self, vocabulary: Vocabulary) -> str | None:
        async with self._client() as client:
            for token in vocabulary.word_start_ids(_PROBE_WORDS):  # every form a copy bias would raise
                body = {
                    **self._extra_body,
                    "model": self.name,
                    "prompt": _PROBE_PROMPT,
                    "max_tokens": 1,
                    "temperature": 0.0,
                    "seed": 0,
                    "logit_bias": {str(token): 100.0},
                }
                choice, _ = await self._complete(client, body)
                wanted, got = vocabulary.token_text(token), choice.get("text", "")
                if got != wanted:
                    return (
                        f"token {token} biased to the maximum gave {got!r}, not {wanted!r}: the server's model has "
                        "another vocabulary than the extractor's, or it ignores `logit_bias` on /completions"
                    )
        return None

    def _client(self) -> httpx.AsyncClient:
        timeout = httpx.Timeout(self._timeout_s, connect=min(self._timeout_s, 5.0))
        return httpx.AsyncClient(base_url=self.url, headers=self._headers, timeout=timeout, transport=self._transport)

    async def _generate(self, request: GenerationRequest, biases: list[dict[str, float]]) -> list[Generation]:
        limit = asyncio.Semaphore(self._concurrency)
        async with self._client() as client:

            async def row(prompt: str, seed: int, prefix: str, bias: dict[str, float]) -> Generation:
                async with limit:
                    rendered = self._render(prompt, "")
                    return await self._row(client, rendered, seed, prefix, bias, request)

            rows = zip(request.prompts, request.seeds, request.prefixes, biases, strict=True)
            return list(await asyncio.gather(*(row(*r) for r in rows)))

    async def _row(
        self,
        client: httpx.AsyncClient,
        prompt: str,
        seed: int,
        prefix: str,
        bias: dict[str, float],
        request: GenerationRequest,
    ) -> Generation:
        """One sample, a line at a time: each request continues the text so far up to its next line break."""
        max_new_tokens, sampling, guide = request.max_new_tokens, request.sampling, request.guide
        text, used, sampled = prefix, 0, 0
        for part in range(max_new_tokens):  # each request decodes at least one token
            budget = min(guide.max_line_tokens - sampled, max_new_tokens - used)
            if budget <= 0:
                break
            body = {
                **self._extra_body,
                "model": self.name,
                "prompt": prompt + text,
                "max_tokens": budget,
                "seed": _request_seed(seed, part),
                "stop": ["\n"],
                **_sampling_fields(sampling),
                **({"logit_bias": bias} if bias else {}),
            }
            choice, tokens = await self._complete(client, body)
            piece, reason = choice.get("text", ""), choice.get("finish_reason")
            line, newline, _ = piece.partition("\n")  # servers differ on whether the stop string is returned
            text += line
            used += max(tokens, 1)
            sampled += max(tokens, 1)
            ended = reason != "length" or bool(newline)
            if ended:
                text += "\n"  # the line is complete (a stop string or the model's end of sequence)
            decision = guide(text, sampled)
            if decision is True:
                break
            if decision:
                text, sampled = text + decision, 0
            elif ended and reason != "stop":
                break  # an end of sequence that the guide does not count as a line: nothing more will come
        return Generation(text, used)

    async def _complete(self, client: httpx.AsyncClient, body: dict) -> tuple[dict, int]:
        """(the first choice, completion tokens) of one request, retried on transient failures."""
        for attempt in range(self._retries + 1):
            try:
                response = await client.post("/completions", json=body)
            except httpx.HTTPError as exc:
                reason = f"the generator at {self.url} did not answer: {type(exc).__name__} {exc}".rstrip()
            else:
                if response.status_code == 200:
                    return _parse(response, self.url)
                reason = f"the generator at {self.url} answered {response.status_code}: {response.text[:300]}"
                if response.status_code not in _TRANSIENT:
                    raise GeneratorUnavailable(reason)
            if attempt < self._retries:
                await asyncio.sleep(0.2 * 2**attempt * (1 + random.random()))
        raise GeneratorUnavailable(reason)


def _parse(response: httpx.Response, url: str) -> tuple[dict, int]:
    try:
        data = response.json()
        choice = data["choices"][0]
        tokens = int((data.get("usage") or {}).get("completion_tokens") or 0)
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise GeneratorUnavailable(f"the generator at {url} sent no completion: {response.text[:300]}") from exc
    return choice, tokens


def _sampling_fields(sampling: Sampling) -> dict:
    """The request fields of `sampling`: the standard ones always, the common extensions only when they cut."""
    fields: dict = {"temperature": sampling.temperature, "top_p": sampling.top_p}
    if sampling.top_k:
        fields["top_k"] = sampling.top_k
    if sampling.min_p:
        fields["min_p"] = sampling.min_p
    if sampling.repetition_penalty != 1.0:
        fields["repetition_penalty"] = sampling.repetition_penalty
    return fields


def _request_seed(seed: int, part: int) -> int:
    """A 31-bit seed per (row seed, request): servers differ in the seed range they accept."""
    digest = hashlib.sha256(f"{seed}\x00{part}".encode()).digest()
    return int.from_bytes(digest[:4], "big") >> 1
