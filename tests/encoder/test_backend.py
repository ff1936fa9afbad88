"""The transformers backend: seeded per-row sampling, prefix sharing, stop rule, hidden states at an offset."""

import numpy as np
import pytest

from inclet.encoder.backends import hf
from inclet.encoder.backends.base import GenerationRequest, Sampling, TokenBoundaryError
from inclet.encoder.backends.hf import TransformersLM, _token_ending_at
from inclet.encoder.backends.sources import load_model

PROMPTS = ["Push the red ball behind the blue ball", "Please turn on the lights", "Open the sliding cabinet door"]


@pytest.fixture(scope="module", params=["llama", "transformers"])
def tiny_lm(request) -> TransformersLM:
    """Every sampling property holds for both decoders."""
    return TransformersLM(load_model("tiny-random"), decoder=request.param)


def _generate(lm, prompts, seeds, **kw):
    options = dict(max_new_tokens=16, sampling=Sampling(), guide=lambda text, sampled: False)
    return lm.generate(GenerationRequest(prompts, seeds, **{**options, **kw}))


def test_a_row_depends_only_on_its_prompt_and_seed(tiny_lm):
    batch = _generate(tiny_lm, PROMPTS * 2, [1, 2, 3, 4, 5, 6])
    alone = [_generate(tiny_lm, [p], [s])[0] for p, s in zip(PROMPTS * 2, [1, 2, 3, 4, 5, 6], strict=True)]
    assert [g.text for g in batch] == [g.text for g in alone]
    reordered = _generate(tiny_lm, [PROMPTS[2], PROMPTS[0]], [6, 1])
    assert [g.text for g in reordered] == [batch[5].text, batch[0].text]


def test_different_seeds_give_different_samples(tiny_lm):
    texts = {g.text for g in _generate(tiny_lm, [PROMPTS[0]] * 4, [0, 1, 2, 3])}
    assert len(texts) == 4


def test_rows_stop_on_their_own_and_keep_the_response_prefix(tiny_lm):
    generations = _generate(
        tiny_lm, PROMPTS, [7, 8, 9], guide=lambda text, sampled: len(text) >= 6, response_prefix="Ab"
    )
    for g in generations:
        assert g.text.startswith("Ab")
        assert g.n_tokens <= 4  # the byte tokenizer: the prefix's 2 chars + at most 4 more bytes
    full = _generate(tiny_lm, PROMPTS, [7, 8, 9], response_prefix="Ab")
    for short, long in zip(generations, full, strict=True):
        assert long.text.startswith(short.text)


def test_the_guide_can_write_text_for_the_model(tiny_lm):
    def guide(text: str, sampled: int) -> bool | str:
        if "XYZ" in text:
            return text.endswith("XYZ") or len(text) > 12
        return "XYZ" if len(text) >= 3 else False

    generations = _generate(tiny_lm, PROMPTS, [1, 2, 3], guide=guide)
    for g in generations:
        head, written, _ = g.text.partition("XYZ")
        assert written and len(head) >= 3, g.text  # written by the guide once 3 characters were sampled
    # Rows written to still sample from their own seeds only.
    alone = _generate(tiny_lm, PROMPTS[1:2], [2], guide=guide)[0]
    assert alone.text == generations[1].text


def test_the_guide_is_told_the_tokens_sampled_since_it_last_wrote(tiny_lm):
    def guide(text: str, sampled: int) -> bool | str:
        if "XYZ" in text:
            return sampled >= 2
        return "XYZ" if sampled >= 3 else False

    for g in _generate(tiny_lm, PROMPTS, [4, 5, 6], guide=guide):
        assert "XYZ" in g.text
        assert g.n_tokens == 3 + 3 + 2  # sampled, written (a byte a token), sampled


@pytest.mark.parametrize("wide_rows", [16, 0], ids=["written-at-once", "written-a-token-a-step"])
def test_rows_written_to_at_different_times_do_not_disturb_each_other(tiny_lm, monkeypatch, wide_rows):
    """Written text goes in with the row's next token in one forward (few rows), the other rows left-padded, or a
    token a step (many rows): each row still comes out as it does alone, however the writes interleave."""
    monkeypatch.setattr(hf, "WIDE_WRITE_ROWS", wide_rows)

    def write_then_stop(text: str, sampled: int) -> bool | str:
        if "XYZW" in text:
            return sampled >= 4
        return "XYZW" if sampled >= 2 + len(text) % 3 else False  # rows write after 2 to 4 tokens

    options = dict(guide=write_then_stop, sampling=Sampling(top_k=1), max_new_tokens=24)
    batch = _generate(tiny_lm, PROMPTS * 2, [1, 2, 3, 4, 5, 6], **options)
    alone = [_generate(tiny_lm, [p], [s], **options)[0] for p, s in zip(PROMPTS * 2, [1, 2, 3, 4, 5, 6], strict=True)]
    assert [g.text for g in batch] == [g.text for g in alone]
    assert all("XYZW" in g.text and not g.text.endswith("XYZW") for g in batch)


def test_micro_batches_give_the_same_rows(tiny_lm):
    tiny_lm.max_batch_rows, saved = 2, tiny_lm.max_batch_rows
    try:
        chunked = _generate(tiny_lm, PROMPTS, [1, 2, 3])
    finally:
        tiny_lm.max_batch_rows = saved
    assert [g.text for g in chunked] == [g.text for g in _generate(tiny_lm, PROMPTS, [1, 2, 3])]


def test_hidden_states_at_offsets_are_the_final_layer_states(tiny_lm):
    text = "abc->def"
    states = tiny_lm.hidden_states_at(text, [5, len(text)])
    assert states.shape == (2, tiny_lm.hidden_size) and states.dtype == np.float32
    # Causal: the state at the arrow ignores what follows it.
    np.testing.assert_allclose(tiny_lm.hidden_states_at("abc->xyz!", [5])[0], states[0], atol=1e-5)
    assert not np.allclose(states[0], states[1])


def test_token_boundary_is_checked():
    offsets = [(0, 0), (0, 5), (5, 7), (7, 8), (8, 11)]  # BOS, 'state', '.-', '>', 'The'
    text = "state.->The"
    assert _token_ending_at(offsets, 8, text) == 3
    with pytest.raises(TokenBoundaryError, match="inside token"):
        _token_ending_at(offsets, 6, text)
    with pytest.raises(TokenBoundaryError):
        _token_ending_at(offsets, 20, text)


def test_each_prompt_head_is_computed_once_and_history_never_matters(tiny_lm):
    from inclet.encoder.core import prompts

    def sample(lm, instruction, style="a3"):
        prefix = prompts.response_prefix(instruction, style)
        kw = dict(prompt_head=prompts.generation_head(style), response_prefix=prefix)
        return _generate(lm, [prompts.generation_prompt(instruction, style)] * 2, [4, 5], **kw)

    fresh = TransformersLM(load_model("tiny-random"), decoder=tiny_lm.decoder)
    expected = sample(fresh, PROMPTS[0])
    [(head, cache)] = fresh._prefixes.items()
    sample(fresh, PROMPTS[1])
    assert fresh._prefixes == {head: cache}  # another instruction reused the head's cache
    grounded = sample(fresh, PROMPTS[0], "a3-example-restate")  # another method's prompt: a head of its own
    assert len(fresh._prefixes) == 2 and fresh._prefixes[head] is cache
    assert sample(fresh, PROMPTS[0]) == expected and fresh._prefixes[head] is cache
    assert sample(fresh, PROMPTS[0], "a3-example-restate") == grounded
    assert len(head) >= len(prompts.generation_head("a3")) - 5  # byte tokens: nearly the whole head is shared


def test_abandoned_rows_stop_early_and_are_marked(tiny_lm):
    def abandon(finished):
        return {1, 2} if finished[0] is not None else set()

    rows = _generate(tiny_lm, PROMPTS, [1, 2, 3], guide=lambda text, sampled: len(text) >= 3, abandon=abandon)
    assert rows[0].complete
    full = _generate(tiny_lm, PROMPTS, [1, 2, 3], guide=lambda text, sampled: len(text) >= 3)
    for row, whole in zip(rows[1:], full[1:], strict=True):
        assert row.complete or whole.text.startswith(row.text)  # cut short, or had already finished
    assert rows[0].text == full[0].text


def test_sampling_cuts_follow_their_definitions():
    import torch

    from inclet.encoder.backends.hf import next_token_probs

    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    np.testing.assert_allclose(next_token_probs(logits, [[]], Sampling()), [[0.5, 0.3, 0.15, 0.05]], atol=1e-6)
    np.testing.assert_allclose(next_token_probs(logits, [[]], Sampling(top_k=2)), [[0.625, 0.375, 0, 0]], atol=1e-6)
    # top-p 0.7: the smallest head whose mass reaches 0.7 is {0.5, 0.3}.
    np.testing.assert_allclose(next_token_probs(logits, [[]], Sampling(top_p=0.7)), [[0.625, 0.375, 0, 0]], atol=1e-6)
    # A nucleus found among the likeliest candidates is the one a full sort finds, also where it is wider.
    assert torch.equal(hf.nucleus(torch.softmax(logits, -1), 0.7, candidates=2), torch.tensor([[0.5, 0.3, 0, 0]]))
    wide = torch.softmax(torch.randn(8, 5000, generator=torch.Generator().manual_seed(0)) * 3, -1)
    for top_p in (0.5, 0.9):
        assert torch.equal(hf.nucleus(wide, top_p, candidates=64), hf.nucleus(wide, top_p, candidates=5000))
    # min-p 0.2: tokens below 0.2 x 0.5 = 0.1 go.
    kept = next_token_probs(logits, [[]], Sampling(min_p=0.2))
    np.testing.assert_allclose(kept, [[0.5, 0.3, 0.15, 0] / np.float32(0.95)], atol=1e-6)
    cold = next_token_probs(logits, [[]], Sampling(temperature=0.5))
    assert cold[0, 0] > 0.5 and cold[0, 3] < 0.05
    # The repetition penalty lowers a row's own earlier tokens only.
    penalised = next_token_probs(torch.cat([logits, logits]), [[0], []], Sampling(repetition_penalty=2.0))
    assert penalised[0, 0] < 0.5 and penalised[1, 0] == pytest.approx(0.5, abs=1e-6)


def test_the_copy_bias_raises_a_rows_own_words_only(tiny_lm):
    import torch

    from inclet.encoder.backends.hf import next_token_probs

    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]] * 2))
    biased = next_token_probs(logits, [[], []], Sampling(copy_bias=1.0), [[3], []])
    assert biased[0, 3] / biased[0, 0] == pytest.approx(0.1 * np.e, rel=1e-5)  # e^1 times likelier than before
    np.testing.assert_allclose(biased[1], [0.5, 0.3, 0.15, 0.05], atol=1e-6)
    assert Sampling().id == "T1-k0-p1-m0-r1" and Sampling(copy_bias=2.0).id == "T1-k0-p1-m0-r1-c2"

    # Through generation: with a bias no other token can match, every sampled token starts one of the row's words.
    words = ["sliding", "cabinet"]
    allowed = set(tiny_lm.word_start_ids(words))
    assert len(allowed) >= 2
    rows = _generate(tiny_lm, PROMPTS[2:] * 2, [1, 2], sampling=Sampling(copy_bias=1e4), copy_words=[words, []])
    sampled = tiny_lm.tokenizer(rows[0].text, add_special_tokens=False).input_ids
    assert sampled and set(sampled) <= allowed
    plain = _generate(tiny_lm, PROMPTS[2:], [2])[0]
    assert rows[1].text == plain.text  # a row without words samples as with no bias


def test_a_cold_sampler_draws_from_the_head(tiny_lm):
    hot = {g.text for g in _generate(tiny_lm, [PROMPTS[0]] * 6, list(range(6)))}
    cold = {g.text for g in _generate(tiny_lm, [PROMPTS[0]] * 6, list(range(6)), sampling=Sampling(top_k=1))}
    assert len(cold) == 1 and len(hot) > 1  # top-k 1 is greedy: every seed gives the same text


def test_inner_layers_are_read_by_index(tiny_lm):
    text = "abc->def"
    final = tiny_lm.hidden_states_at(text, [5])
    np.testing.assert_array_equal(tiny_lm.hidden_states_at(text, [5], tiny_lm.num_layers), final)
    inner = tiny_lm.hidden_states_at(text, [5], 1)
    assert inner.shape == final.shape and not np.allclose(inner, final)
    with pytest.raises(ValueError, match="outside"):
        tiny_lm.hidden_states_at(text, [5], tiny_lm.num_layers + 1)
    assert tiny_lm.token_ends(text)[-1] == len(text) and 5 in tiny_lm.token_ends(text)


def test_the_thread_hook_runs_before_every_decode_step():
    """The service re-fits its thread count there: a long batch that starts on a busy host speeds up once the
    host is idle again, instead of keeping the thread count it started with."""
    calls = []
    lm = TransformersLM(load_model("tiny-random"), before_step=lambda: calls.append(1))
    (generation,) = _generate(lm, [PROMPTS[0]], [1], max_new_tokens=12)
    assert generation.n_tokens == 12 and len(calls) == 12  # the prefill and 11 steps, each one forward
