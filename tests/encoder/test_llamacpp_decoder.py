"""The llama.cpp decoder samples the same model from its GGUF file: logits close to transformers' over the
dequantised weights, caches that copy and select rows, samples that repeat and do not depend on their batch."""

import copy
from pathlib import Path

import pytest
import torch

from inclet.encoder.backends.base import GenerationRequest, Sampling
from inclet.encoder.backends.hf import TransformersLM
from inclet.encoder.backends.llamacpp_decoder import LlamaCppDecoder, LlamaCppError
from inclet.encoder.backends.sources import ModelSourceError, load_model
from inclet.encoder.core import prompts
from inclet.encoder.settings import EncoderSettings

INSTRUCTIONS = ["Push the red ball behind the blue ball", "Move the green ball to the left of the cyan ball"]


@pytest.fixture(scope="module")
def loaded():
    return load_model("smollm2", converted_dir=Path(EncoderSettings().converted_model_dir).expanduser())


@pytest.fixture(scope="module")
def lm(loaded) -> TransformersLM:
    return TransformersLM(loaded, decoder="llamacpp", max_batch_rows=16)


@torch.inference_mode()
def test_its_logits_are_the_models_within_quantisation(loaded, lm):
    ids = loaded.tokenizer("Initial state: the red ball is left of the blue ball", return_tensors="pt").input_ids
    ours = lm.sampler(input_ids=ids).logits[0, -1]
    theirs = loaded.model(input_ids=ids).logits[0, -1]
    # Q4_1 weights with 8-bit activations against the same weights dequantised to float32
    assert torch.nn.functional.cosine_similarity(ours, theirs, dim=0) > 0.99
    assert set(ours.topk(5).indices.tolist()) & set(theirs.topk(5).indices.tolist())


@torch.inference_mode()
def test_selected_repeated_and_copied_caches_continue_as_fresh_rows(lm):
    decoder = lm.sampler
    ids = torch.randint(3, 200, (2, 9), generator=torch.Generator().manual_seed(1))
    out = decoder(input_ids=ids)
    prefix = copy.deepcopy(out.cache)
    out.cache.batch_repeat_interleave(2)  # rows 0, 0, 1, 1
    out.cache.batch_select_indices(torch.tensor([2, 1, 1]))  # rows 1, 0, 0
    nxt = torch.tensor([[5], [6], [6]])
    positions = torch.full((3, 1), 9)
    stepped = decoder(input_ids=nxt, position_ids=positions, cache=out.cache).logits[:, -1]
    fresh = decoder(input_ids=torch.cat([ids[[1, 0, 0]], nxt], 1)).logits[:, -1]
    torch.testing.assert_close(stepped, fresh, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(stepped[1], stepped[2], rtol=0, atol=0)  # a copied row is the row
    # the copy taken before still holds rows 0 and 1
    continued = decoder(input_ids=torch.tensor([[6], [5]]), position_ids=positions[:2], cache=prefix).logits[:, -1]
    torch.testing.assert_close(continued, fresh[[1, 0]], rtol=1e-3, atol=1e-3)


def _generate(lm: TransformersLM, texts: list[str], seeds: list[int]) -> list[str]:
    rows = lm.generate(
        GenerationRequest(
            [prompts.generation_prompt(t) for t in texts],
            seeds,
            max_new_tokens=40,
            sampling=Sampling(),
            guide=prompts.DemoGuide(12),
            response_prefix=prompts.RESPONSE_PREFIX,
            prompt_head=prompts.generation_head(),
        )
    )
    return [r.text for r in rows]


def test_samples_repeat_keep_the_format_and_do_not_depend_on_their_batch(lm):
    texts = [t for t in INSTRUCTIONS for _ in range(4)]
    seeds = list(range(len(texts)))
    together = _generate(lm, texts, seeds)
    assert _generate(lm, texts, seeds) == together
    alone = _generate(lm, texts[:4], seeds[:4]) + _generate(lm, texts[4:], seeds[4:])
    assert alone == together
    assert len(set(together)) > 4  # seeded per row, not one sample repeated
    assert all(t.startswith(prompts.RESPONSE_PREFIX) for t in together)
    assert sum(prompts.parse_demo(t) is not None for t in together) >= 4


def test_every_sequence_is_handed_back(lm):
    free = len(lm.sampler._sequences._free)
    _generate(lm, INSTRUCTIONS * 8, list(range(16)))  # 16 rows at once, the most this decoder takes
    assert len(lm.sampler._sequences._free) == free


def test_its_cache_key_names_llama_cpp(lm, loaded):
    assert lm.sampler_id == "llamacpp-0.3.36" and isinstance(lm.sampler, LlamaCppDecoder)
    assert lm.sampler_id != TransformersLM(loaded).sampler_id


def test_a_model_without_a_gguf_file_is_refused():
    with pytest.raises(ModelSourceError, match="llamacpp reads the model's GGUF file"):
        TransformersLM(load_model("tiny-random"), decoder="llamacpp")


@torch.inference_mode()
def test_the_thread_count_follows_torch_and_changes_no_bits(lm):
    ids = torch.randint(3, 200, (3, 20), generator=torch.Generator().manual_seed(2))
    before = torch.get_num_threads()
    try:
        runs = []
        for threads in (1, 2, 1):
            torch.set_num_threads(threads)
            runs.append(lm.sampler(input_ids=ids).logits)
            assert lm.sampler._threads == threads
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)
    torch.testing.assert_close(runs[0], runs[2], rtol=0, atol=0)


@torch.inference_mode()
def test_a_row_longer_than_its_kv_stream_is_refused_with_the_reason(lm):
    too_long = torch.randint(3, 200, (1, 600))  # the stream holds 384 prompt cells + 64 new, rounded up: 512
    with pytest.raises(LlamaCppError, match="a row longer than 512 tokens"):
        lm.sampler(input_ids=too_long)
    assert lm.sampler(input_ids=too_long[:, :100]).logits.shape == (1, 1, lm.sampler.vocab_size)  # still usable
