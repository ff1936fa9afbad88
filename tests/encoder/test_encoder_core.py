"""The encoding pipeline on the tiny random Llama: determinism, batching, de-duplication, unparsable demos."""

import asyncio
import collections
import dataclasses

import numpy as np
import pytest

from inclet.encoder.backends.base import Generation, Sampling
from inclet.encoder.backends.hf import TransformersLM
from inclet.encoder.backends.sources import load_model
from inclet.encoder.core import prompts
from inclet.encoder.core.cache import MemoryCache, TieredCache
from inclet.encoder.core.encoder import InstructionEncoder, UnparsableDemos
from inclet.encoder.core.methods import METHODS, PAPER, layer_index, task_layer_index
from inclet.encoder.core.pipeline import EncodeOptions, EncodingPipeline, GenerationConfig, Timings
from inclet.encoder.core.projection import project
from inclet.shared.methods import DEMO_METHODS, ENCODER_METHODS, LLM_METHODS, PROJECTED_METHODS

INSTRUCTIONS = [
    "Push the red ball behind the blue ball",
    "Can you move the blue ball to the left of the green ball",
    "Please turn on the lights",
    "Could you slide the cabinet door open?",
]
INCLET = EncodeOptions("inclet", n=3, k=16, seed=0, projection_seed=0)


class CountingLM:
    """The real tiny model, with its generate calls counted, and optionally scripted: a call's k-th row gets
    scripted[k % len] as its (completion, tokens decoded). `abandons=False` finishes every row (as a backend that
    cannot stop rows early)."""

    def __init__(self, lm, scripted: list[tuple[str, int]] | None = None, abandons: bool = True, guide=None):
        self.lm, self.scripted, self.calls, self.rows = lm, scripted, 0, 0
        self.abandons, self.guide, self.stopped_early = abandons, guide, 0
        self.name, self.revision, self.hidden_size, self.backend = lm.name, lm.revision, lm.hidden_size, lm.backend
        self.sampler_id, self.num_layers = lm.sampler_id, lm.num_layers

    def generate(self, request):
        self.calls += 1
        self.rows += len(request.prompts)
        if self.scripted is not None:
            return [Generation(*self.scripted[k % len(self.scripted)]) for k in range(len(request.seeds))]
        if not self.abandons:
            request = dataclasses.replace(request, abandon=None)
        if self.guide is not None:
            request = dataclasses.replace(request, guide=self.guide)
        generations = self.lm.generate(request)
        self.stopped_early += sum(not g.complete for g in generations)
        return generations

    def hidden_states_at(self, text, char_ends, layer=-1):
        return self.lm.hidden_states_at(text, char_ends, layer)

    def token_ends(self, text):
        return self.lm.token_ends(text)


def make_encoder(lm, **generation) -> InstructionEncoder:
    config = GenerationConfig(**{"max_new_tokens": 12, **generation})
    pipeline = EncodingPipeline(lm, embedder_factory=lambda: None, generation=config)
    return InstructionEncoder(pipeline, TieredCache(MemoryCache()))


def encode(encoder, texts, options=INCLET, **kw):
    return asyncio.run(encoder.encode(texts, options, **kw))


def vectors(results):
    return np.stack([e.vector for e, _ in results])


def test_same_request_same_vector_and_second_time_cached(tiny_lm):
    encoder = make_encoder(tiny_lm)
    first, _ = encode(encoder, INSTRUCTIONS[:1])
    again, _ = encode(encoder, INSTRUCTIONS[:1])
    assert not first[0][1] and again[0][1]
    np.testing.assert_array_equal(vectors(first), vectors(again))
    fresh, _ = encode(make_encoder(tiny_lm), INSTRUCTIONS[:1])  # a new process state, no cache
    np.testing.assert_array_equal(vectors(first), vectors(fresh))


def test_a_batch_gives_the_same_vectors_as_single_calls(tiny_lm):
    batch, _ = encode(make_encoder(tiny_lm), INSTRUCTIONS)
    singles = [encode(make_encoder(tiny_lm), [t])[0][0] for t in INSTRUCTIONS]
    np.testing.assert_allclose(vectors(batch), vectors(singles), atol=1e-5)


def test_seed_and_projection_seed_change_the_vector(tiny_lm):
    encoder = make_encoder(tiny_lm)
    base = vectors(encode(encoder, INSTRUCTIONS[:1])[0])
    other_seed = EncodeOptions("inclet", n=3, k=16, seed=1, projection_seed=0)
    other_projection = EncodeOptions("inclet", n=3, k=16, seed=0, projection_seed=1)
    assert not np.allclose(base, vectors(encode(encoder, INSTRUCTIONS[:1], other_seed)[0]))
    assert not np.allclose(base, vectors(encode(encoder, INSTRUCTIONS[:1], other_projection)[0]))


def test_methods_fuse_and_project_as_specified(tiny_lm):
    encoder = make_encoder(tiny_lm)
    text = INSTRUCTIONS[:1]
    norp = vectors(encode(encoder, text, EncodeOptions("inclet-norp", 3, 16, 0, 0))[0])
    inclet = vectors(encode(encoder, text, INCLET)[0])
    last = vectors(encode(encoder, text, EncodeOptions("inclet-last", 3, 16, 0, 0))[0])
    assert norp.shape == (1, tiny_lm.hidden_size) and inclet.shape == last.shape == (1, 16)
    np.testing.assert_allclose(inclet, project(norp, 16, 0), atol=1e-5)  # same demos, mean, then projection
    assert not np.allclose(inclet, last)
    llm = vectors(encode(encoder, text, EncodeOptions("llm", 3, 16, 0, 0))[0])
    llm_rp = vectors(encode(encoder, text, EncodeOptions("llm-rp", 3, 8, 0, 0))[0])
    np.testing.assert_allclose(llm[0], tiny_lm.hidden_states_at(text[0], [len(text[0])])[0], atol=1e-6)
    np.testing.assert_allclose(llm_rp, project(llm, 8, 0), atol=1e-5)


class TextLengthEmbedder:
    """A stand-in sentence embedder for the pipeline's own logic (the real MiniLM is tested end to end)."""

    def embed(self, texts):
        return np.stack([np.random.default_rng(len(t)).standard_normal(24) for t in texts]).astype(np.float32)


def test_sentence_rp_is_the_sentence_vector_projected_and_keyed_by_its_projection(tiny_lm):
    pipeline = EncodingPipeline(tiny_lm, embedder_factory=TextLengthEmbedder, generation=GenerationConfig())
    encoder = InstructionEncoder(pipeline, TieredCache(MemoryCache()))
    sentence, rp, rp_seed1 = (
        EncodeOptions(m, 3, 8, 0, p) for m, p in [("sentence", 0), ("sentence-rp", 0), ("sentence-rp", 1)]
    )
    plain = vectors(encode(encoder, INSTRUCTIONS[:2], sentence)[0])
    np.testing.assert_allclose(vectors(encode(encoder, INSTRUCTIONS[:2], rp)[0]), project(plain, 8, 0), atol=1e-6)
    text = INSTRUCTIONS[0]
    assert pipeline.key(text, rp) != pipeline.key(text, rp_seed1)
    # The plain sentence vector has no projection, so neither k nor the projection seed is in its key.
    assert pipeline.key(text, sentence) == pipeline.key(text, EncodeOptions("sentence", 3, 16, 0, 1))


def test_duplicates_and_concurrent_identical_misses_are_computed_once(tiny_lm):
    counting = CountingLM(tiny_lm)
    encoder = make_encoder(counting)

    async def both():
        return await asyncio.gather(
            encoder.encode([INSTRUCTIONS[0], INSTRUCTIONS[0]], INCLET), encoder.encode([INSTRUCTIONS[0]], INCLET)
        )

    (first, _), (second, _) = asyncio.run(both())
    rows_for_one = counting.rows
    np.testing.assert_array_equal(vectors(first)[0], vectors(first)[1])
    np.testing.assert_array_equal(vectors(first)[0], vectors(second)[0])
    single = CountingLM(tiny_lm)
    encode(make_encoder(single), INSTRUCTIONS[:1])
    assert rows_for_one == single.rows  # the second request waited for the first, nothing recomputed


def test_never_parsing_demos_fall_back_after_the_bound(tiny_lm):
    counting = CountingLM(tiny_lm)  # random weights: nothing ever parses
    encoder = make_encoder(counting, samples_per_demo=2, oversample=0.0)
    ((result, _),) = encode(encoder, INSTRUCTIONS[:1])[0]
    assert (result.demos_parsed, result.demos_resampled, result.demos_fallback) == (0, 3, 3)
    assert counting.rows == 6  # the bound: samples_per_demo * n samples, no more
    assert len(result.demos) == 3 and not any(d.parsed for d in result.demos)
    with pytest.raises(UnparsableDemos, match="never parsed within 6 samples"):
        encode(encoder, INSTRUCTIONS[:1], require_parsed=True)


def test_demos_are_the_first_that_parse_in_the_order_they_finish(tiny_lm):
    long = ("Initial state: the lights are off in the room\nTerminal state: the lights are on\n", 30)
    short = ("Initial state: dark\nTerminal state: bright\n", 9)
    counting = CountingLM(tiny_lm, scripted=[long, ("rambling without format", 4), short, short, long])
    encoder = make_encoder(counting, samples_per_demo=3, oversample=0.6)
    ((result, _),) = encode(encoder, INSTRUCTIONS[2:3], EncodeOptions("inclet", 3, 16, 0, 0))[0]
    # One round of 3 + 2 samples: the two short ones finish first, then the first long one (by sample index).
    assert [d.initial for d in result.demos] == ["dark", "dark", "the lights are off in the room"]
    assert (result.demos_parsed, result.demos_resampled, result.demos_fallback) == (3, 1, 0)
    assert counting.calls == 1


def _random_length_lines(text: str, sampled: int) -> bool | str:
    """The two-line format over random bytes: a line ends after a random number of them (the tiny model
    writes no format of its own), so that samples parse and finish at different lengths."""
    line_ends = sampled >= 2 and (ord(text[-1]) % 5 == 0 or sampled >= 12)
    if prompts.TERMINAL_LABEL in text:
        return line_ends
    return "\n" + prompts.TERMINAL_LABEL if line_ends else False


def test_stopping_rows_early_never_changes_the_demos(tiny_lm):
    """The real backend stops a text's rows once n have counted; one that finishes every row (a remote server)
    must pick the same demos: those are the first to finish either way."""
    options = EncodeOptions("inclet", 3, 16, 0, 0)
    early = CountingLM(tiny_lm, guide=_random_length_lines)
    every = CountingLM(tiny_lm, abandons=False, guide=_random_length_lines)
    for text in INSTRUCTIONS:
        ((a, _),) = encode(make_encoder(early, max_new_tokens=40), [text], options)[0]
        ((b, _),) = encode(make_encoder(every, max_new_tokens=40), [text], options)[0]
        assert a.demos_parsed == 3 and a.demos == b.demos
        np.testing.assert_array_equal(a.vector, b.vector)
    assert early.rows == every.rows and early.stopped_early > 0 == every.stopped_early  # same samples drawn


def test_rows_after_the_nth_counted_sample_are_settled():
    from inclet.encoder.core.pipeline import _RowsToAbandon

    good, bad = "Initial state: off\nTerminal state: on\n", "no format"
    rows = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1)]
    # Text 0 needs 2: samples 0 and 1 parsed -> 2 and 3 settled. Text 1 needs 2 but sample 1 still runs.
    assert _RowsToAbandon(rows, [[], []], 2)([good, good, None, None, good, None]) == {2, 3}
    # Whichever finish first count, whatever their sample index.
    assert _RowsToAbandon(rows, [[], []], 2)([None, good, good, None, good, None]) == {0, 3}
    # Parsed demos from an earlier round count; unparsed samples do not.
    assert _RowsToAbandon(rows, [[(9, None)], []], 2)([bad, good, None, None, None, None]) == {2, 3}
    assert _RowsToAbandon(rows, [[(9, None)], []], 2)([bad, None, None, None, None, None]) == set()


def test_settled_rows_judge_each_finished_row_once_as_rows_finish():
    from inclet.encoder.core.pipeline import _RowsToAbandon

    good, bad = "Initial state: off\nTerminal state: on\n", "no format"
    judged = []

    def counts(i: int, completion: str) -> bool:
        judged.append(i)
        return completion == good

    rows = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]
    settled = _RowsToAbandon(rows, [[], []], 2, counts)
    finished: list[str | None] = [None] * 5
    for k, text, expected in [(0, good, set()), (3, bad, set()), (2, good, {1}), (4, good, {1})]:
        finished[k] = text
        assert settled(finished) == expected
    assert sorted(judged) == [0, 0, 1, 1]  # four rows finished, each parsed once
    # text 1 still lacks one (its bad sample does not count), so nothing of it is settled


def test_methods_that_imagine_alike_share_their_demos(tiny_lm):
    counting = CountingLM(tiny_lm)
    encoder = make_encoder(counting)
    ((inclet, _),) = encode(encoder, INSTRUCTIONS[:1])[0]
    rows = counting.rows
    ((norp, cached),) = encode(encoder, INSTRUCTIONS[:1], EncodeOptions("inclet-norp", 3, 16, 0, 0))[0]
    assert counting.rows == rows and not cached  # a new vector from the cached demos: nothing sampled
    assert norp.demos == inclet.demos
    np.testing.assert_allclose(project(norp.vector[None], 16, 0)[0], inclet.vector, atol=1e-5)


def test_sampling_overrides_change_the_demos_and_the_key(tiny_lm):
    plain, colder = make_encoder(tiny_lm), make_encoder(tiny_lm, sampling_overrides=(("top_k", 1),))
    assert plain.key(INSTRUCTIONS[0], INCLET) != colder.key(INSTRUCTIONS[0], INCLET)
    assert colder.pipeline.sampling(PAPER) == Sampling(top_k=1)
    ((greedy, _),) = encode(colder, INSTRUCTIONS[:1], EncodeOptions("inclet", 4, 16, 0, 0))[0]
    assert len({(d.initial, d.terminal) for d in greedy.demos}) == 1  # top-k 1: every seed samples the same


def test_grounded_demos_name_the_task_and_are_read_over_the_terminal_state(tiny_lm):
    on = ("Initial state: the lights are off\nTerminal state: the lights are on\n", 12)
    off = ("Initial state: a cat sleeps\nTerminal state: a dog barks\n", 12)
    counting = CountingLM(tiny_lm, scripted=[off, on, off])
    encoder = make_encoder(counting, samples_per_demo=3)
    grounded = EncodeOptions("inclet-grounded", 3, 16, 0, 0)
    ((result, _),) = encode(encoder, INSTRUCTIONS[2:3], grounded)[0]
    assert result.vector.shape == (16,)
    assert all("lights" in d.initial for d in result.demos if d.parsed) and result.demos_resampled > 0
    # The terminal-token read differs from the paper's arrow read over the same demos.
    demos = result.demos
    extraction = prompts.extraction_text(INSTRUCTIONS[2], demos)
    arrows = tiny_lm.hidden_states_at(extraction.text, extraction.arrow_ends).mean(axis=0)
    assert not np.allclose(result.vector, project(arrows[None], 16, 0)[0])
    assert encoder.key(INSTRUCTIONS[2], grounded) != encoder.key(INSTRUCTIONS[2], INCLET)


def test_the_grounded_read_leaves_out_the_fallbacks_unless_nothing_counted(tiny_lm):
    on = ("Initial state: the lights are off\nTerminal state: the lights are on\n", 12)
    example = (f"Initial state: {prompts.EXAMPLE[1]}\nTerminal state: {prompts.EXAMPLE[2]}\n", 12)
    text = INSTRUCTIONS[2]
    spec = METHODS["inclet-grounded-norp"]
    layer = layer_index(spec, tiny_lm.num_layers)
    options = EncodeOptions("inclet-grounded-norp", 3, 16, 0, 0)
    # One sample per demo: the one on topic counts, the two copies of the worked example fill in as fallbacks.
    encoder = make_encoder(CountingLM(tiny_lm, scripted=[example, on, example]), samples_per_demo=1)
    ((result, _),) = encode(encoder, [text], options)[0]
    assert [d.parsed for d in result.demos].count(True) == 1 and result.demos_fallback == 2
    counted = [d for d in result.demos if d.parsed]
    pipeline = encoder.pipeline
    read_all = dataclasses.replace(spec, read_fallbacks=True)
    np.testing.assert_allclose(result.vector, pipeline.extract(text, counted, read_all, layer).mean(axis=0), atol=1e-6)
    assert not np.allclose(result.vector, pipeline.extract(text, result.demos, read_all, layer).mean(axis=0), atol=1e-3)
    # Nothing counted: the fallbacks are all there is to read.
    encoder = make_encoder(CountingLM(tiny_lm, scripted=[example]), samples_per_demo=1)
    ((result, _),) = encode(encoder, [text], options)[0]
    assert result.demos_fallback == 3
    np.testing.assert_allclose(
        result.vector, pipeline.extract(text, result.demos, read_all, layer).mean(axis=0), atol=1e-6
    )
    assert all(
        not METHODS[m].read_fallbacks for m in ("inclet-grounded", "inclet-grounded-norp", "inclet-grounded-task")
    )
    assert METHODS["inclet"].read_fallbacks, "the paper's methods read every demo"


def test_the_task_read_mixes_the_instructions_own_state_into_the_grounded_read(tiny_lm):
    counting = CountingLM(tiny_lm)
    encoder = make_encoder(counting)
    text = "Can you open the door?"
    ((norp, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-norp", 3, 16, 0, 0))[0]
    rows = counting.rows
    ((task, cached),) = encode(encoder, [text], EncodeOptions("inclet-grounded-task", 3, 16, 0, 0))[0]
    assert counting.rows == rows and not cached and task.demos == norp.demos  # the same demos, read again
    assert task.vector.shape == (tiny_lm.hidden_size,)
    extraction = prompts.extraction_text(text, task.demos)
    assert extraction.text[: extraction.instruction_end].endswith(": " + text)
    # The token read is the one holding the instruction's last character (SmolLM2 merges "?" with the prefix's ".").
    ends = tiny_lm.token_ends(extraction.text)
    end = next(e for e in ends if e >= extraction.instruction_end)
    assert max(e for e in ends if e < end) < extraction.instruction_end
    own = tiny_lm.hidden_states_at(extraction.text, [end])[0]
    w = METHODS["inclet-grounded-task"].task_weight
    assert w > 0
    np.testing.assert_allclose(task.vector, (norp.vector + w * own) / (1 + w), atol=1e-5)
    assert not np.allclose(task.vector, norp.vector, atol=1e-3)
    assert encoder.key(text, EncodeOptions("inclet-grounded-task", 3, 16, 0, 0)) != encoder.key(
        text, EncodeOptions("inclet-grounded-norp", 3, 16, 0, 0)
    )


def test_the_inner_read_mixes_the_instructions_inner_state_at_unit_length(tiny_lm):
    encoder = make_encoder(tiny_lm)
    text = "Can you open the door?"
    ((norp, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-norp", 3, 16, 0, 0))[0]
    ((inner, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-inner", 3, 16, 0, 0))[0]
    spec = METHODS["inclet-grounded-inner"]
    layer = task_layer_index(spec, tiny_lm.num_layers)
    assert 1 <= layer < tiny_lm.num_layers and inner.demos == norp.demos
    extraction = prompts.extraction_text(text, inner.demos)
    end = next(e for e in tiny_lm.token_ends(extraction.text) if e >= extraction.instruction_end)
    own = tiny_lm.hidden_states_at(extraction.text, [end], layer)[0]  # the whole prompt: the same state, causally
    unit = lambda x: x / np.linalg.norm(x)  # noqa: E731
    np.testing.assert_allclose(inner.vector, unit(norp.vector) + spec.task_weight * unit(own), atol=1e-5)
    assert not np.allclose(own, tiny_lm.hidden_states_at(extraction.text, [end])[0], atol=1e-3)  # not the final's


def test_the_copy_method_samples_with_the_instructions_own_words_made_likelier(tiny_lm):
    seen = []

    class Recording(CountingLM):
        def generate(self, request):
            seen.append((request.sampling, request.copy_words))
            return super().generate(request)

    encoder = make_encoder(Recording(tiny_lm))
    text = "Can you open the sliding door?"
    ((inner, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-inner", 3, 16, 0, 0))[0]
    assert all(not sampling.copy_bias and not words for sampling, words in seen)
    seen.clear()
    ((copied, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-copy", 3, 16, 0, 0))[0]
    assert seen and all(sampling.copy_bias == 2.0 for sampling, _ in seen)
    assert all(list(words) == [["open", "sliding", "door"]] * len(words) for _, words in seen)
    assert copied.demos != inner.demos  # other demos (their own cache key), the same read
    assert encoder.pipeline.demos_key(text, 3, 0, METHODS["inclet-grounded-copy"].imagination) != (
        encoder.pipeline.demos_key(text, 3, 0, METHODS["inclet-grounded-inner"].imagination)
    )


def test_the_encoder_defines_the_registrys_llm_methods_as_the_registry_says():
    assert set(METHODS) == LLM_METHODS and LLM_METHODS | {"sentence", "sentence-rp"} == set(ENCODER_METHODS)
    assert {m for m, s in METHODS.items() if s.imagination} == DEMO_METHODS
    assert {m for m, s in METHODS.items() if s.projection} | {"sentence-rp"} == PROJECTED_METHODS
    assert layer_index(METHODS["inclet"], 30) == 30


def test_a_generator_imagines_and_the_extractor_reads(tiny_lm, other_tiny_dir):
    other = TransformersLM(load_model(other_tiny_dir), max_batch_rows=64)
    config = GenerationConfig(max_new_tokens=12)
    split = InstructionEncoder(EncodingPipeline(tiny_lm, other, embedder_factory=lambda: None, generation=config))
    alone = make_encoder(other)  # the generator on its own: same demos, its own vectors
    text = INSTRUCTIONS[:1]
    norp = EncodeOptions("inclet-norp", n=3, k=16, seed=0, projection_seed=0)
    [(mine, _)], _ = encode(split, text, norp)
    [(theirs, _)], _ = encode(alone, text, norp)
    assert mine.demos == theirs.demos, "the generator imagined them"
    extraction = prompts.extraction_text(text[0], mine.demos)
    read = tiny_lm.hidden_states_at(extraction.text, extraction.arrow_ends).mean(axis=0)
    np.testing.assert_allclose(mine.vector, read, rtol=1e-5, atol=1e-6)  # the extractor read them
    assert not np.allclose(mine.vector, theirs.vector)
    assert split.info.generator == "tiny-other" and split.info.name == tiny_lm.name
    assert split.key(text[0], INCLET) != make_encoder(tiny_lm).key(text[0], INCLET), "the key names the generator"


def test_warm_up_caches_the_prompt_head_of_every_method():
    """No first request pays for its method's prompt head: start-up computes each generation prompt's once."""
    lm = TransformersLM(load_model("tiny-random"))
    EncodingPipeline(lm, embedder_factory=lambda: None).warm_up()
    styles = {spec.imagination.prompt for spec in METHODS.values() if spec.imagination}
    assert len(styles) == 2 and len(lm._prefixes) == len(styles)


def _door_demo(text: str, sampled: int) -> bool | str:
    """A guide that writes an on-topic demo after the model's first token (fed a token a step, as it is read)."""
    if "Terminal state:" in text:
        return text.endswith("\n")
    return " the sliding door is shut\nTerminal state: the sliding door is open\n"


def test_the_onepass_read_takes_the_terminal_states_from_the_forwards_that_sampled_them(tiny_lm, monkeypatch):
    from inclet.encoder.backends import hf

    monkeypatch.setattr(hf, "WIDE_WRITE_ROWS", 0)  # written text fed a token a step: each token's state is kept
    recorded = []

    class Recording(CountingLM):
        def generate(self, request):
            generations = super().generate(request)
            recorded.append((request, generations))
            return generations

    encoder = make_encoder(Recording(tiny_lm, guide=_door_demo), max_new_tokens=120)
    text = "Can you open the sliding door?"
    ((onepass, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-onepass", 3, 16, 0, 0))[0]
    ((copy, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-copy", 3, 16, 0, 0))[0]
    assert len(recorded) >= 1 and all(request.keep_states for request, _ in recorded)  # copy reused the demos
    assert onepass.demos == copy.demos and not np.allclose(onepass.vector, copy.vector, atol=1e-3)
    assert onepass.demos_parsed == 3 and all(d.terminal == "the sliding door is open" for d in onepass.demos)
    # The expected vector, from the recorded samples: the mean state over each counted demo's terminal-state tokens
    # (those after its label, to the end of its line), their mean at unit length, plus the instruction's own.
    sampled = {prompts.parse_demo(g.text): g for _, generations in recorded for g in generations if g.complete}
    rows = []
    for demo in prompts.counted_demos(onepass.demos):
        g = sampled[dataclasses.replace(demo, parsed=True)]
        start, stop = prompts.terminal_span(g.text)
        picked = [k for k, end in enumerate(g.token_ends) if start < end <= stop]
        assert picked and not np.isnan(g.states[picked]).any()
        rows.append(g.states[picked].mean(axis=0))
    spec = METHODS["inclet-grounded-onepass"]
    prefix = prompts.extraction_text(text, [])
    end = next(e for e in tiny_lm.token_ends(prefix.text) if e >= prefix.instruction_end)
    own = tiny_lm.hidden_states_at(prefix.text, [end], task_layer_index(spec, tiny_lm.num_layers))[0]
    unit = lambda x: x / np.linalg.norm(x)  # noqa: E731
    expected = unit(np.mean(rows, axis=0)) + spec.task_weight * unit(own)
    np.testing.assert_allclose(onepass.vector, expected, atol=1e-5)
    # Its vector is its own to compute: demos cached by another method do not spare the sampling.
    other = make_encoder(Recording(tiny_lm, guide=_door_demo), max_new_tokens=120)
    encode(other, [text], EncodeOptions("inclet-grounded-copy", 3, 16, 0, 0))
    recorded.clear()
    ((again, _),) = encode(other, [text], EncodeOptions("inclet-grounded-onepass", 3, 16, 0, 0))[0]
    assert recorded and np.array_equal(again.vector, onepass.vector)


def test_the_sentence_read_embeds_the_demos_terminal_states_and_the_instruction(tiny_lm):
    """`inclet-sentence`: the LLM imagines (the copy method's demos, shared through the demos cache), MiniLM reads:
    unit mean of the counted demos' terminal-state embeddings plus the instruction's own at unit length."""
    from inclet.encoder.backends.registry import load_sentence_embedder

    minilm = load_sentence_embedder()
    config = GenerationConfig(max_new_tokens=120)
    pipeline = EncodingPipeline(CountingLM(tiny_lm, guide=_door_demo), embedder_factory=lambda: minilm,
                                generation=config)  # fmt: skip
    encoder = InstructionEncoder(pipeline, TieredCache(MemoryCache()))
    text = "Can you open the sliding door?"
    ((read, _),) = encode(encoder, [text], EncodeOptions("inclet-sentence", 3, 16, 0, 0))[0]
    ((copy, _),) = encode(encoder, [text], EncodeOptions("inclet-grounded-copy", 3, 16, 0, 0))[0]
    assert read.demos == copy.demos and read.demos_parsed == 3 and read.vector.shape == (minilm.dim,)
    unit = lambda x: x / np.linalg.norm(x)  # noqa: E731
    terminals = minilm.embed([d.terminal for d in prompts.counted_demos(read.demos)]).astype(np.float64)
    expected = unit(terminals.mean(axis=0)) + unit(minilm.embed([text])[0].astype(np.float64))
    np.testing.assert_allclose(read.vector, expected, atol=1e-5)
    # The instruction's own embedding is half of it: the demos change the vector away from `sentence`'s direction.
    sentence = minilm.embed([text])[0]
    assert 0.5 < float(unit(read.vector) @ unit(sentence)) < 0.99
    assert pipeline.key(text, EncodeOptions("inclet-sentence", 3, 16, 0, 0)) != pipeline.key(
        text, EncodeOptions("inclet-grounded-copy", 3, 16, 0, 0)
    )


def _door_restated(text: str, sampled: int) -> bool | str:
    """`_door_demo`, and for a restatement one line naming the door, after the model's first token."""
    if text.startswith(prompts.RESTATEMENT_PREFIX):
        return text.endswith("\n") or " open the sliding door all the way\n"
    return _door_demo(text, sampled)


def test_the_restated_read_averages_the_instruction_and_its_restatements(tiny_lm):
    """`inclet-restate-sentence`: the LLM restates the instruction twice; each distinct restatement is imagined and
    read as `inclet-sentence` reads the instruction, and the vector is the mean of the instruction's and theirs."""
    from inclet.encoder.backends.registry import load_sentence_embedder

    minilm = load_sentence_embedder()

    def encoder() -> InstructionEncoder:
        pipeline = EncodingPipeline(CountingLM(tiny_lm, guide=_door_restated), embedder_factory=lambda: minilm,
                                    generation=GenerationConfig(max_new_tokens=120))  # fmt: skip
        return InstructionEncoder(pipeline, TieredCache(MemoryCache()))

    text = "Can you open the sliding door?"
    restating = encoder()
    ((restated, _),) = encode(restating, [text], EncodeOptions("inclet-restate-sentence", 3, 16, 0, 0))[0]
    restatements = restating.pipeline.restate([text], 2, 0)[0]
    assert restatements and all(r.endswith("open the sliding door all the way") for r in restatements)
    # the same vectors through `inclet-sentence`, in one batch as the restated read imagines them
    plain = [e for e, _ in encode(encoder(), [text, *restatements], EncodeOptions("inclet-sentence", 3, 16, 0, 0))[0]]
    np.testing.assert_allclose(restated.vector, np.mean([e.vector for e in plain], axis=0), atol=1e-5)
    assert restated.demos == plain[0].demos and not np.allclose(restated.vector, plain[0].vector, atol=1e-3)
    # another seed restates anew
    assert restating.pipeline.restate([text], 2, 1)[0] != restatements or len(restatements) == 1


def test_restatements_that_say_nothing_or_echo_the_instruction_are_left_out(tiny_lm):
    written = ["Plainly: Open the door.\nmore", "Plainly: \n", "Plainly: the instruction is to open it",
               "Plainly: Open the door.", "Plainly: Shut the door"]  # fmt: skip
    lm = CountingLM(tiny_lm, scripted=[(w, 4) for w in written])  # each text's 5 rows get these 5 completions
    pipeline = EncodingPipeline(lm, embedder_factory=lambda: None)
    restated = pipeline.restate(["Open the door.", "Shut it"], 5, 0)
    assert restated == [["Shut the door"], ["Open the door.", "Shut the door"]]


def test_the_onepass_read_needs_the_generator_to_be_the_extractor(tiny_lm, other_tiny_dir):
    from inclet.encoder.backends.base import SamplingUnsupported

    other = TransformersLM(load_model(other_tiny_dir), max_batch_rows=64)
    pipeline = EncodingPipeline(tiny_lm, other, embedder_factory=lambda: None)
    with pytest.raises(SamplingUnsupported, match="generator must be the extractor"):
        pipeline.run(["Turn on the lights"], EncodeOptions("inclet-grounded-onepass", 2, 16, 0, 0), Timings(), {})


def test_a_round_draws_the_missing_demos_by_the_share_that_counted():
    from inclet.encoder.core.pipeline import _next_round

    counted = [[], [(0, None)] * 9, [(0, None)] * 4, [(0, None)] * 10]
    finished = [[], [(0, "")] * 11, [(0, "")] * 11, [(0, "")] * 10]
    drawn = [0, 11, 11, 10]
    rows = _next_round(10, 30, 0.1, counted, drawn, finished)
    per_text = collections.Counter(i for i, _ in rows)
    # none drawn yet: 10 x 1.1; 9 of 11 counted: 1.1 / (9 / 11) -> 2; 4 of 11: 6.6 / (4 / 11) -> 19, within 30
    assert per_text == {0: 11, 1: 2, 2: 19} and drawn == [11, 13, 30, 10]
    assert [j for i, j in rows if i == 1] == [11, 12]
