"""The InCLET algorithm as four stages, with no caching: imagine (the generator samples n demonstrations) ->
extract (the extractor's hidden states over `[instruction prefix, init-> terminal ...]`) -> fuse (one vector per
instruction) -> project (random projection to k dims).

`InstructionEncoder` (core/encoder.py) wraps this with the cache, request coalescing and the model thread.
"""

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from inclet.encoder.backends.base import (
    Generation,
    GenerationRequest,
    Generator,
    GeneratorUnavailable,
    LanguageModel,
    Sampling,
    SamplingUnsupported,
    TextEmbedder,
)
from inclet.encoder.core import prompts
from inclet.encoder.core.cache import cache_key
from inclet.encoder.core.methods import (
    METHODS,
    PAPER,
    SAMPLING_PRESETS,
    Imagination,
    MethodSpec,
    layer_index,
    task_layer_index,
)
from inclet.encoder.core.metrics import EncoderMetrics
from inclet.encoder.core.projection import project
from inclet.shared.methods import PROJECTED_METHODS, SENTENCE_METHODS

log = logging.getLogger(__name__)

SENTENCE_EMBEDDER = "all-MiniLM-L6-v2"  # in the sentence methods' cache key (the service loads no other)


@dataclass(frozen=True)
class EncodeOptions:
    method: str
    n: int
    k: int
    seed: int
    projection_seed: int


@dataclass(frozen=True)
class GenerationConfig:
    """Everything about sampling that changes the demonstrations (so it is part of the cache key)."""

    max_new_tokens: int = 64
    max_state_tokens: int = prompts.MAX_STATE_TOKENS  # each state is one line of at most this many tokens
    # Sampling fields set for every method (e.g. ("temperature", 0.5)); unset fields keep each method's own.
    sampling_overrides: tuple[tuple[str, float], ...] = ()
    samples_per_demo: int = 3  # bound: at most samples_per_demo * n samples are drawn per instruction
    # Extra samples drawn per missing demo, beyond those expected to fail. A text's demos are the first n samples
    # that count in the order they finish (fewest decoded tokens, then sample index): extra samples let the
    # shortest win sooner, but each is a row decoded until the n-th counts (`bench/encoder_profile.md`: at 1.0,
    # half the decoded rows were abandoned). A later round sizes itself by the share of the text's own samples
    # that counted so far. Part of the demos' definition (and of their cache key).
    oversample: float = 0.1


@dataclass
class Encoded:
    vector: np.ndarray
    demos: list[prompts.DemoText] = field(default_factory=list)
    demos_parsed: int = 0
    demos_resampled: int = 0
    demos_fallback: int = 0

    def to_bytes(self) -> bytes:
        return json.dumps(
            {
                "vector": self.vector.tolist(),
                "demos": [[d.initial, d.terminal, d.parsed] for d in self.demos],
                "stats": [self.demos_parsed, self.demos_resampled, self.demos_fallback],
            }
        ).encode()

    @classmethod
    def from_bytes(cls, blob: bytes) -> "Encoded":
        data = json.loads(blob)
        return cls(
            np.asarray(data["vector"], dtype=np.float32),
            [prompts.DemoText(*d) for d in data["demos"]],
            *data["stats"],
        )

    def without_vector(self) -> "Encoded":
        """Its demos and counts alone: what methods that imagine alike share."""
        return dataclasses.replace(self, vector=np.zeros(0, dtype=np.float32))

    def imagined(self) -> "Imagined":
        return self.demos, (self.demos_parsed, self.demos_resampled, self.demos_fallback)


@dataclass(frozen=True)
class ModelInfo:
    name: str  # the extractor: the model whose hidden states the vectors are
    revision: str
    backend: str
    hidden_size: int
    generator: str  # the model that imagines the demonstrations
    generator_revision: str


@dataclass
class Timings:
    cache_s: float = 0.0
    generate_s: float = 0.0
    extract_s: float = 0.0
    project_s: float = 0.0


class EncodingPipeline:
    """One batch of instructions to vectors: imagine -> extract -> fuse -> project. Not thread-safe: the models
    run on one thread (the encoder's model thread)."""

    def __init__(
        self,
        extractor: LanguageModel,
        generator: Generator | None = None,
        *,
        embedder_factory: Callable[[], TextEmbedder],
        generation: GenerationConfig | None = None,
        metrics: EncoderMetrics | None = None,
    ) -> None:
        self.extractor = extractor  # one forward pass: the hidden states that become the vector
        self.generator = generator or extractor  # samples the imagined demonstrations (by default the same model)
        self.generation = generation or GenerationConfig()
        self.metrics = metrics or EncoderMetrics()
        self._embedder_factory = embedder_factory
        self._embedder: TextEmbedder | None = None

    def warm_up(self) -> None:
        """Run both stages once (nothing cached): each method's prompt head KV cache and the kernels' first-call
        set-up are then paid at start-up rather than by the first request. A generator server that does not
        answer yet is logged, not fatal: requests that need it get 503 until it does. A method whose sampling the
        generator cannot apply is skipped: its requests get 422."""
        text = "Turn on the lights"
        try:
            for imagination in dict.fromkeys(spec.imagination for spec in METHODS.values() if spec.imagination):
                try:
                    self._sample([text], [0], imagination, max_new_tokens=2)
                except SamplingUnsupported as exc:
                    log.info("warm-up skips the %s sampling: %s", imagination.sampling, exc)
        except GeneratorUnavailable as exc:
            log.warning("warm-up without the generator: %s", exc)
        extraction = prompts.extraction_text(text, [prompts.DemoText("dark", "bright", True)])
        self.extractor.hidden_states_at(extraction.text, extraction.arrow_ends)

    @functools.cached_property
    def info(self) -> ModelInfo:
        """What the routes may tell about the models (fixed for the pipeline's life)."""
        e, g = self.extractor, self.generator
        return ModelInfo(e.name, e.revision, e.backend, e.hidden_size, g.name, g.revision)

    def sampling(self, imagination: Imagination) -> Sampling:
        """A method's sampling with the service's overrides applied."""
        return dataclasses.replace(SAMPLING_PRESETS[imagination.sampling], **dict(self.generation.sampling_overrides))

    def key(self, text: str, options: EncodeOptions) -> str:
        """The cache key of one instruction's result: everything that determines it."""
        if options.method in SENTENCE_METHODS:
            projection = {"k": options.k, "projection_seed": options.projection_seed}
            return cache_key(
                text=text,
                method=options.method,
                embedder=SENTENCE_EMBEDDER,
                **(projection if options.method in PROJECTED_METHODS else {}),
            )
        spec = METHODS[options.method]
        return cache_key(
            text=text,
            method=options.method,
            spec=dataclasses.asdict(spec),
            model=[self.extractor.name, self.extractor.revision],
            **({"embedder": SENTENCE_EMBEDDER} if spec.read == "sentence" else {}),
            demos=self.demos_key(text, options.n, options.seed, spec.imagination) if spec.imagination else None,
            k=options.k if spec.projection else None,
            projection_seed=options.projection_seed if spec.projection else None,
        )

    def demos_key(self, text: str, n: int, seed: int, imagination: Imagination) -> str:
        """Key of a text's imagined demos: methods that imagine alike share them."""
        g = self.generation
        return cache_key(
            kind="demos",
            text=text,
            model=[self.generator.name, self.generator.revision, self.generator.sampler_id],
            prompt=[prompts.PROMPT_VERSION, imagination.prompt, imagination.on_topic],
            sampling=self.sampling(imagination).id,
            n=n,
            seed=seed,
            generation=[g.max_new_tokens, g.max_state_tokens, g.samples_per_demo, g.oversample],
        )

    def run(
        self, texts: list[str], options: EncodeOptions, timings: Timings, known: dict[str, "Imagined"]
    ) -> list[Encoded]:
        """Vectors of `texts` through the stages; `known` holds demos already imagined (cached) for some of them.
        Each stage's time is added to `timings` (fusion counts with the projection)."""
        if options.method in SENTENCE_METHODS:
            with _timed(timings, "extract_s"):
                vectors = self._sentence_embedder().embed(texts)
            if options.method in PROJECTED_METHODS:
                with _timed(timings, "project_s"):
                    vectors = project(vectors, options.k, options.projection_seed).astype(np.float32)
            return [Encoded(v) for v in vectors]

        spec = METHODS[options.method]
        if spec.restatements:
            return self._run_restated(texts, spec, options, timings, known)
        return self._run_spec(texts, spec, options, timings, known)

    def _run_restated(
        self, texts: list[str], spec: MethodSpec, options: EncodeOptions, timings: Timings, known: dict[str, "Imagined"]
    ) -> list[Encoded]:
        """`restatements`: each text and its restatements through the spec without them, in one batch; a text's
        vector is the mean of theirs, its demos its own."""
        with _timed(timings, "generate_s"):
            restated = self.restate(texts, spec.restatements, options.seed)
        flat = [r for rs in restated for r in rs]
        inner = dataclasses.replace(spec, restatements=0)
        encoded = self._run_spec([*texts, *flat], inner, options, timings, known)
        out, start = [], len(texts)
        for i, rs in enumerate(restated):
            vectors = [encoded[i].vector] + [e.vector for e in encoded[start : start + len(rs)]]
            start += len(rs)
            out.append(dataclasses.replace(encoded[i], vector=np.mean(vectors, axis=0).astype(np.float32)))
        return out

    def restate(self, texts: list[str], r: int, seed: int) -> list[list[str]]:
        """Per text: its distinct plain restatements by the generator, of r sampled (the text itself and those that
        do not parse left out). Sample j of a text is seeded from (seed, text, j) alone, apart from its demos'."""
        generations = self.generator.generate(
            GenerationRequest(
                [prompts.restatement_prompt(t) for t in texts for _ in range(r)],
                [_sample_seed(seed, f"restate:{t}", j) for t in texts for j in range(r)],
                max_new_tokens=self.generation.max_state_tokens + 4,
                sampling=self.sampling(Imagination(sampling="focused")),
                guide=prompts.RestatementGuide(self.generation.max_state_tokens),
                response_prefix=prompts.RESTATEMENT_PREFIX,
                prompt_head=prompts.restatement_head(),
            )
        )
        self.metrics.generated_tokens.inc(sum(g.n_tokens for g in generations))
        out = []
        for i, text in enumerate(texts):
            parsed = (prompts.parse_restatement(g.text) for g in generations[i * r : (i + 1) * r])
            out.append([p for p in dict.fromkeys(parsed) if p is not None and p != text])
        return out

    def _run_spec(
        self, texts: list[str], spec: MethodSpec, options: EncodeOptions, timings: Timings, known: dict[str, "Imagined"]
    ) -> list[Encoded]:
        """`run` for an LLM method's spec (without restatements)."""
        layer = layer_index(spec, self.extractor.num_layers)
        imagined: list[Imagined] = [([], (0, 0, 0))] * len(texts)
        sampled_states: list[np.ndarray | None] = [None] * len(texts)
        if spec.read == "generation":  # the states come from sampling alone: every text's demos are drawn again
            if self.generator is not self.extractor:
                raise SamplingUnsupported(
                    f"{options.method} reads its vectors from the generator's own forwards, so the generator must be "
                    f"the extractor ({self.extractor.name} in process), not {self.generator.name}"
                )
            with _timed(timings, "generate_s"):
                imagined, sampled_states = self._imagine(texts, options.n, options.seed, spec.imagination, spec)
        elif spec.imagination is not None:
            with _timed(timings, "generate_s"):
                new = [t for t in texts if t not in known]
                fresh, _ = self._imagine(new, options.n, options.seed, spec.imagination)
                known = {**known, **dict(zip(new, fresh, strict=True))}
                imagined = [known[t] for t in texts]
        if spec.read == "sentence":
            with _timed(timings, "extract_s"):
                theta = self._sentence_reads(texts, [demos for demos, _ in imagined], spec)
            return [Encoded(v, demos, *stats) for v, (demos, stats) in zip(theta, imagined, strict=True)]
        with _timed(timings, "extract_s"):
            states = [
                self.extract(t, demos, spec, layer, read)
                for t, (demos, _), read in zip(texts, imagined, sampled_states, strict=True)
            ]
        with _timed(timings, "project_s"):
            theta = np.stack([fuse(per_demo, spec) for per_demo in states])
            if spec.projection is not None:
                theta = project(theta, options.k, options.projection_seed, spec.projection)
        return [Encoded(v.astype(np.float32), demos, *stats) for v, (demos, stats) in zip(theta, imagined, strict=True)]

    def extract(
        self,
        text: str,
        demos: list[prompts.DemoText],
        spec: MethodSpec,
        layer: int,
        sampled: np.ndarray | None = None,
    ) -> np.ndarray:
        """The extractor's states of one instruction, one row per demo read (without demos, the instruction's last
        token: `llm`, `llm-rp`; with `read="generation"`, the demos' rows are `sampled`, the sampling forwards'
        own). With a `task_weight` the instruction's state in the task prefix is mixed in: into every row (`raw`,
        so a mean over the rows mixes it into the demos' mean by the same weight), or into the fused rows, both at
        unit length (`unit`: one row)."""
        if spec.imagination is None:
            return self.extractor.hidden_states_at(text, [len(text)], layer)
        if sampled is not None:
            return self._mixed(sampled, self._task_state(text, spec) if spec.task_weight else None, spec)
        if not spec.read_fallbacks:
            demos = prompts.counted_demos(demos)
        extraction = prompts.extraction_text(text, demos)
        # Token ends only where a read needs them: the paper's arrow read alone does not tokenise twice.
        ends = self.extractor.token_ends(extraction.text) if spec.read == "terminal" or spec.task_weight else []
        if spec.read == "arrow":
            spans = [[a] for a in extraction.arrow_ends]
        else:  # the mean state over each terminal state's tokens
            spans = [[e for e in ends if start < e <= stop] for start, stop in extraction.terminal_spans]
            spans = [span or [start] for span, (start, _) in zip(spans, extraction.terminal_spans, strict=True)]
        wanted = {e for span in spans for e in span}
        task_layer = task_layer_index(spec, self.extractor.num_layers)
        if spec.task_weight:
            # The token holding the instruction's last character (with "?" it may merge with the prefix's ".").
            task_end = next(e for e in ends if e >= extraction.instruction_end)
            if task_layer == layer:
                wanted.add(task_end)
        positions = sorted(wanted)
        states = dict(zip(positions, self.extractor.hidden_states_at(extraction.text, positions, layer), strict=True))
        per_demo = np.stack([np.mean([states[e] for e in span], axis=0) for span in spans])
        if not spec.task_weight:
            return per_demo
        # the task prefix comes before the demos, so a forward over it alone gives its states at another layer
        own = states[task_end] if task_layer == layer else self._task_state(text, spec)
        return self._mixed(per_demo, own, spec)

    def _sentence_reads(self, texts: list[str], demos: list[list[prompts.DemoText]], spec: MethodSpec) -> np.ndarray:
        """`read="sentence"`: per text, the unit mean of the sentence embeddings of its demos' terminal states plus
        `task_weight` x its own embedding at unit length; every sentence in one embedder call."""
        read = [d if spec.read_fallbacks else prompts.counted_demos(d) for d in demos]
        terminals = [demo.terminal for text_demos in read for demo in text_demos]
        embedded = self._sentence_embedder().embed([*texts, *terminals]).astype(np.float64)
        own, rows = embedded[: len(texts)], embedded[len(texts) :]
        out, start = [], 0
        for i, text_demos in enumerate(read):
            mine = rows[start : start + len(text_demos)]
            start += len(text_demos)
            mean = mine.mean(axis=0) if len(mine) else np.zeros(embedded.shape[1])
            out.append(_unit(mean) + spec.task_weight * _unit(own[i]))
        return np.stack(out).astype(np.float32)

    def _task_state(self, text: str, spec: MethodSpec) -> np.ndarray:
        """The instruction's state at its last token in the task prefix, at the spec's task layer: a forward over
        the prefix up to there alone."""
        prefix = prompts.extraction_text(text, [])
        task_end = next(e for e in self.extractor.token_ends(prefix.text) if e >= prefix.instruction_end)
        layer = task_layer_index(spec, self.extractor.num_layers)
        return self.extractor.hidden_states_at(prefix.text[:task_end], [task_end], layer)[0]

    @staticmethod
    def _mixed(per_demo: np.ndarray, own: np.ndarray | None, spec: MethodSpec) -> np.ndarray:
        """The demos' rows with the instruction's own state mixed in as the spec says (none: the rows alone)."""
        if own is None:
            return per_demo
        if spec.task_mix == "unit":
            return (_unit(fuse(per_demo, spec)) + spec.task_weight * _unit(own))[None]
        return (per_demo + spec.task_weight * own) / (1 + spec.task_weight)

    def imagine(self, texts: list[str], n: int, seed: int, imagination: Imagination = PAPER) -> list["Imagined"]:
        """Per text: its n demos (the first n samples that count, in the order they finish) and (parsed, resampled,
        fallback) counts. Sample j of a text is seeded from (seed, text, j) alone. Runs on the model thread."""
        return self._imagine(texts, n, seed, imagination)[0]

    def _imagine(
        self, texts: list[str], n: int, seed: int, imagination: Imagination, reading: MethodSpec | None = None
    ) -> tuple[list["Imagined"], list[np.ndarray | None]]:
        """`imagine`, and with `reading` (a `read="generation"` spec) each text's demo rows as that spec reads them
        from the sampling forwards' states (else None per text)."""
        unique = list(dict.fromkeys(texts))
        if len(unique) < len(texts):  # a text's samples are decoded as one batch, once
            imagined, read = self._imagine(unique, n, seed, imagination, reading)
            index = {t: i for i, t in enumerate(unique)}
            return [imagined[index[t]] for t in texts], [read[index[t]] for t in texts]
        limit = self.generation.samples_per_demo * n
        finished: list[list[tuple[int, str]]] = [[] for _ in texts]  # per text: (sample index, completion)
        counted: list[list[tuple[int, prompts.DemoText]]] = [[] for _ in texts]  # per text: the demos that count
        sampled: list[dict[int, Generation]] = [{} for _ in texts]  # per text: sample index -> its generation
        drawn = [0] * len(texts)
        while rows := _next_round(n, limit, self.generation.oversample, counted, drawn, finished):
            generations = self._sample_round(texts, rows, seed, imagination, n, counted, reading is not None)
            _take_finished(texts, n, imagination, rows, generations, finished, counted)
            if reading is not None:
                for (i, j), generation in zip(rows, generations, strict=True):
                    sampled[i][j] = generation
        chosen = [self._chosen(n, limit, counted[i], finished[i]) for i in range(len(texts))]
        imagined = [(demos, stats) for _, demos, stats in chosen]
        if reading is None:
            return imagined, [None] * len(texts)
        read = [
            _sampled_rows([sampled[i][j] for j in samples], demos, reading)
            for i, (samples, demos, _) in enumerate(chosen)
        ]
        return imagined, read

    def _sample_round(
        self,
        texts: list[str],
        rows: list[tuple[int, int]],
        seed: int,
        imagination: Imagination,
        n: int,
        counted: list[list[tuple[int, prompts.DemoText]]],
        keep_states: bool = False,
    ) -> list[Generation]:
        """One round's samples, (text index, sample index) each: all instructions' in one call (the generator
        decides what to decode together), a text's running rows abandoned once its demos are settled."""

        def counts(i: int, completion: str) -> bool:
            return _accept(completion, texts[i], imagination) is not None

        generations = self._sample(
            [texts[i] for i, _ in rows],
            [_sample_seed(seed, texts[i], j) for i, j in rows],
            imagination,
            max_new_tokens=self.generation.max_new_tokens,
            abandon=_RowsToAbandon(rows, counted, n, counts),
            keep_states=keep_states,
        )
        self.metrics.demo_samples.inc(len(rows))
        self.metrics.generated_tokens.inc(sum(g.n_tokens for g in generations))
        return generations

    def _chosen(
        self, n: int, limit: int, counted: list[tuple[int, prompts.DemoText]], finished: list[tuple[int, str]]
    ) -> tuple[list[int], list[prompts.DemoText], tuple[int, int, int]]:
        """A text's n demos (the sample index of each, the demos) and (parsed, resampled, fallback) counts: the
        first n that counted; when fewer did within the bound of `limit` samples, the rest are the raw text of its
        other finished samples, in order."""
        chosen = counted
        if len(chosen) == n:
            considered = len(finished)  # the samples that finished, up to the n-th that counted
        else:
            considered = limit
            used = {j for j, _ in chosen}
            spare = [(j, prompts.fallback_demo(s)) for j, s in sorted(finished) if j not in used]
            chosen = chosen + spare[: n - len(chosen)]
        n_parsed = sum(d.parsed for _, d in chosen)
        self.metrics.parse_failures.inc(considered - n_parsed)
        self.metrics.demo_fallbacks.inc(n - n_parsed)
        return [j for j, _ in chosen], [d for _, d in chosen], (n_parsed, considered - n, n - n_parsed)

    def _sample(
        self,
        texts: list[str],
        seeds: list[int],
        imagination: Imagination,
        *,
        max_new_tokens: int,
        abandon: Callable | None = None,
        keep_states: bool = False,
    ) -> list[Generation]:
        """One demonstration sample per (instruction, seed), kept to the format by the guide."""
        style = imagination.prompt
        sampling = self.sampling(imagination)
        request = GenerationRequest(
            [prompts.generation_prompt(t, style) for t in texts],
            seeds,
            max_new_tokens=max_new_tokens,
            sampling=sampling,
            guide=prompts.DemoGuide(self.generation.max_state_tokens),
            response_prefix=[prompts.response_prefix(t, style) for t in texts],
            prompt_head=prompts.generation_head(style),
            abandon=abandon,
            copy_words=[prompts.content_words(t) for t in texts] if sampling.copy_bias else (),
            keep_states=keep_states,
        )
        return self.generator.generate(request)

    def _sentence_embedder(self) -> TextEmbedder:
        if self._embedder is None:
            self._embedder = self._embedder_factory()
        return self._embedder


Imagined = tuple[list[prompts.DemoText], tuple[int, int, int]]  # demos, (parsed, resampled, fallback)


def _sampled_rows(generations: list[Generation], demos: list[prompts.DemoText], spec: MethodSpec) -> np.ndarray:
    """A text's demo rows from the states its sampling forwards computed: per demo read, the mean state over the
    tokens of its terminal state (for a fallback that did not parse, over all its sampled tokens)."""
    if not spec.read_fallbacks:  # the demos `extract` would read, by the same rule
        counted = prompts.counted_demos(demos)
        generations = [g for g, d in zip(generations, demos, strict=True) if d in counted]
    rows = []
    for g in generations:
        start, stop = prompts.terminal_span(g.text) or (0, len(g.text))
        picked = [k for k, end in enumerate(g.token_ends) if start < end <= stop and not np.isnan(g.states[k, 0])]
        rows.append(g.states[picked].mean(axis=0) if picked else np.nanmean(g.states, axis=0))
    return np.stack(rows)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / max(float(np.linalg.norm(x)), 1e-12)


def fuse(per_demo: np.ndarray, spec: MethodSpec) -> np.ndarray:
    """One vector from the per-demo states: their mean (the paper), or the last demo's."""
    return per_demo[-1] if spec.fusion == "last" else per_demo.mean(axis=0)


@contextlib.contextmanager
def _timed(timings: Timings, stage: str) -> Iterator[None]:
    start = time.perf_counter()
    try:
        yield
    finally:
        setattr(timings, stage, getattr(timings, stage) + time.perf_counter() - start)


def _next_round(
    n: int,
    limit: int,
    oversample: float,
    counted: list[list[tuple[int, prompts.DemoText]]],
    drawn: list[int],
    finished: list[list[tuple[int, str]]],
) -> list[tuple[int, int]]:
    """The next round's samples, (text index, sample index): for each text short of n demos that count, the
    missing ones and `oversample` times as many again, divided by the share of the text's samples that counted so
    far (none drawn yet: all expected to), within `limit` samples per text (`drawn` counts them). A text short of
    n never abandoned a row, so that share is its own, whatever was decoded beside it."""
    rows: list[tuple[int, int]] = []
    for i in range(len(counted)):
        missing = n - len(counted[i])
        if missing > 0 and drawn[i] < limit:
            kept = len(counted[i]) / len(finished[i]) if finished[i] else 1.0
            wanted = (missing + missing * oversample) / max(kept, 1 / limit)
            count = min(math.ceil(wanted - 1e-9), limit - drawn[i])  # 10 x 1.1 is 11.000000000000002
            rows += [(i, j) for j in range(drawn[i], drawn[i] + count)]
            drawn[i] += count
    return rows


def _take_finished(
    texts: list[str],
    n: int,
    imagination: Imagination,
    rows: list[tuple[int, int]],
    generations: list[Generation],
    finished: list[list[tuple[int, str]]],
    counted: list[list[tuple[int, prompts.DemoText]]],
) -> None:
    """A round's samples added to each text's `finished`, and those that count to its `counted`, in the order
    they finished (fewest tokens, then sample index): a text's demos are the first n that count."""
    finishing = sorted(zip(rows, generations, strict=True), key=lambda r: (r[0][0], r[1].n_tokens, r[0][1]))
    for (i, j), generation in finishing:
        if not generation.complete:  # abandoned: after this text's n-th counted sample finished
            continue
        if len(counted[i]) == n:  # finished after the n-th counted one (a backend that does not abandon)
            continue
        finished[i].append((j, generation.text))
        demo = _accept(generation.text, texts[i], imagination)
        if demo is not None:
            counted[i].append((j, demo))


def _accept(completion: str, instruction: str, imagination: Imagination) -> prompts.DemoText | None:
    """The demo a sample gives, or None when it does not count (unparsable, or off-topic when asked)."""
    demo = prompts.parse_demo(completion)
    if demo is not None and imagination.on_topic and not prompts.mentions_task(demo, instruction):
        return None
    return demo


class _RowsToAbandon:
    """The `abandon` callback of one sampling round: the running rows no longer needed. A text's demos are the
    first n samples that count (`counts(text index, completion)`) in the order they finish, so once n have (with
    `counted` from earlier rounds), the text is settled and its running rows cannot change them. Each finished row
    is judged once, when it is first seen finished."""

    def __init__(
        self,
        rows: list[tuple[int, int]],
        counted: list[list],
        n: int,
        counts: Callable[[int, str], bool] = lambda i, completion: prompts.parse_demo(completion) is not None,
    ) -> None:
        self._text_of = [i for i, _ in rows]
        self._positions: dict[int, list[int]] = {}
        for k, i in enumerate(self._text_of):
            self._positions.setdefault(i, []).append(k)
        self._have = {i: len(counted[i]) for i in self._positions}
        self._n, self._counts = n, counts
        self._judged: set[int] = set()
        self._done = {i for i, have in self._have.items() if have >= n}

    def __call__(self, finished: list[str | None]) -> set[int]:
        for k, completion in enumerate(finished):
            if completion is None or k in self._judged:
                continue
            self._judged.add(k)
            i = self._text_of[k]
            if i not in self._done:
                self._have[i] += self._counts(i, completion)
                if self._have[i] >= self._n:
                    self._done.add(i)
        # every settled text's running rows, each time: a text's rows may run in several batches
        return {k for i in self._done for k in self._positions[i] if finished[k] is None}


def _sample_seed(seed: int, text: str, index: int) -> int:
    digest = hashlib.sha256(f"{seed}\x00{text}\x00{index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 1
