"""The lean Llama decoder computes what transformers computes: same logits over padded batches, cache growth,
row selection and the shared-prefix copy; it is chosen for Llamas only."""

import copy
import re
import zlib

import pytest
import torch

from inclet.encoder.backends import llama_decoder
from inclet.encoder.backends.base import GenerationRequest
from inclet.encoder.backends.hf import TransformersLM
from inclet.encoder.backends.llama_decoder import LlamaDecoder
from inclet.encoder.backends.sources import load_model


@pytest.fixture(scope="module", params=["tiny-random", "smollm2"])
def llama(request) -> torch.nn.Module:
    return load_model(request.param).model.eval()


def _steps(forward, ids: torch.Tensor, mask: torch.Tensor, tokens: list[torch.Tensor], cache=None) -> list:
    """Logits after a left-padded prefill, then after each of `tokens` ([rows, width] each, fed with full masks)."""
    positions = (mask.cumsum(1) - 1).clamp(min=0)
    out = forward(input_ids=ids, attention_mask=mask, position_ids=positions, cache=cache, use_cache=True)
    logits, cache, last = [out.logits[:, -1]], out.cache, positions[:, -1:]
    for step in tokens:
        mask = torch.cat([mask, torch.ones_like(step)], 1)
        positions = last + torch.arange(1, step.shape[1] + 1)
        out = forward(input_ids=step, attention_mask=mask, position_ids=positions, cache=cache, use_cache=True)
        logits.append(out.logits[:, -1])
        cache, last = out.cache, positions[:, -1:]
    return logits


@torch.inference_mode()
def test_float32_logits_match_transformers_over_padded_rows(llama):
    generator = torch.Generator().manual_seed(0)
    ids = torch.randint(3, 200, (3, 12), generator=generator)
    mask = torch.ones_like(ids)
    mask[1, :4] = 0  # left padding of different lengths
    mask[2, :7] = 0
    # single tokens, then a two-token step (text the guide writes goes in at once), past the first allocation
    tokens = [torch.randint(3, 200, (3, 1), generator=generator) for _ in range(70)]
    tokens.insert(2, torch.randint(3, 200, (3, 2), generator=generator))
    ours = _steps(LlamaDecoder(llama, torch.float32), ids, mask, tokens)
    theirs = _steps(llama, ids, mask, tokens)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@torch.inference_mode()
def test_selected_repeated_and_copied_caches_continue_as_fresh_rows(llama):
    decoder = LlamaDecoder(llama, torch.float32)
    ids = torch.randint(3, 200, (2, 9), generator=torch.Generator().manual_seed(1))
    out = decoder(input_ids=ids)
    prefix = copy.deepcopy(out.cache)
    out.cache.batch_repeat_interleave(2)  # rows 0, 0, 1, 1
    out.cache.batch_select_indices(torch.tensor([2, 1]))  # rows 1, 0
    nxt = torch.tensor([[5], [6]])
    mask = torch.ones(2, 10, dtype=torch.long)
    positions = torch.full((2, 1), 9)
    moved = decoder(input_ids=nxt, attention_mask=mask, position_ids=positions, cache=out.cache).logits
    direct = decoder(input_ids=nxt.flip(0), attention_mask=mask, position_ids=positions, cache=prefix).logits
    torch.testing.assert_close(moved, direct.flip(0), rtol=1e-5, atol=1e-5)
    assert prefix.length == 10 and out.cache.length == 10


def test_auto_takes_the_llama_decoder_for_llamas_on_a_cpu():
    loaded = load_model("tiny-random")  # float32
    bf16 = torch.bfloat16
    assert TransformersLM(loaded, generation_dtype=bf16).decoder == "llama"
    assert TransformersLM(loaded, generation_dtype=bf16, decoder="transformers").decoder == "transformers"
    # on a CPU also with one dtype for both roles (on a GPU its fused copy of the weights would cost memory)
    assert TransformersLM(loaded).decoder == "llama"
    # the decoder's rounding is part of the demos' cache key
    assert TransformersLM(loaded, decoder="transformers").sampler_id != TransformersLM(loaded).sampler_id
    loaded.model.config.hidden_act = "gelu"  # a part the decoder does not implement
    assert not llama_decoder.supports(loaded.model)
    assert TransformersLM(loaded, generation_dtype=bf16).decoder == "transformers"
    with pytest.raises(ValueError, match="not a Llama this decoder implements"):
        TransformersLM(loaded, decoder="llama")


@pytest.fixture(scope="module")
def smollm2_loaded():
    return load_model("smollm2")


@pytest.fixture(scope="module", params=[torch.float32, torch.bfloat16], ids=["float32", "bfloat16"])
def smollm2_lm(smollm2_loaded, request) -> TransformersLM:
    """The service's two defaults: float32 on a CPU without bfloat16 instructions, bfloat16 on one with them."""
    return TransformersLM(smollm2_loaded, generation_dtype=request.param)


@pytest.mark.parametrize("wide_rows", [16, 2], ids=["written-at-once", "both-ways"])
def test_instructions_decoded_together_come_out_as_alone(smollm2_lm, monkeypatch, wide_rows):
    """The decoder shares its matrix products between instructions' batches, yet each batch gets the bits it gets
    alone: a vector never depends on what else was being encoded."""
    from inclet.encoder.backends import hf
    from inclet.encoder.backends.base import Sampling
    from inclet.encoder.core import prompts

    monkeypatch.setattr(hf, "WIDE_WRITE_ROWS", wide_rows)  # 2: rows go from a token a step to written at once
    # Forwards are merged exactly where this machine's kernels give a row the same bits in any block of rows (as
    # MKL's float32 and oneDNN's native bfloat16 do; emulated bfloat16 does not), and run apart elsewhere: the
    # outcome below must hold either way.
    assert smollm2_lm._merge_forwards == smollm2_lm.sampler.rows_independent

    def generate(instructions: list[str], per: int = 4) -> list:
        return smollm2_lm.generate(
            GenerationRequest(
                [prompts.generation_prompt(t) for t in instructions for _ in range(per)],
                [zlib.crc32(f"{t}{j}".encode()) for t in instructions for j in range(per)],
                max_new_tokens=40,
                sampling=Sampling(),
                guide=prompts.DemoGuide(),
                response_prefix=[prompts.response_prefix(t) for t in instructions for _ in range(per)],
                prompt_head=prompts.generation_head(),
            )
        )

    instructions = ["Push the red ball behind the blue ball", "Turn on the lights", "Open the microwave door"]
    together = generate(instructions)
    alone = [g for text in instructions for g in generate([text])]
    assert [(g.text, g.n_tokens) for g in together] == [(g.text, g.n_tokens) for g in alone]
    assert all(g.text.count("Terminal state:") == 1 for g in together)


def test_batches_are_merged_only_where_the_result_cannot_change(smollm2_loaded):
    prompts = [[1, 2, 3], [1, 2, 3], [1, 2, 4]]
    assert TransformersLM(smollm2_loaded, decoder="transformers")._groups(prompts) == [[0, 1], [2]]
    shared = TransformersLM(smollm2_loaded, decoder="transformers", share_batches=True)
    assert shared._groups(prompts) == [[0, 1, 2]] and shared.sampler_id.endswith("-shared")
    for dtype in (torch.float32, torch.bfloat16):
        llama = TransformersLM(smollm2_loaded, share_batches=True, generation_dtype=dtype)
        if llama.sampler.rows_independent:  # merged forwards share the products anyway: batches stay apart
            assert llama._merge_forwards and not llama.share_batches and llama._groups(prompts) == [[0, 1], [2]]
        else:  # this machine's kernels round by block size: sharing is the only way to batch them
            assert not llama._merge_forwards and llama.share_batches and llama._groups(prompts) == [[0, 1, 2]]


def test_where_kernels_round_by_block_size_batches_run_apart(monkeypatch):
    """On a machine whose products give a row other bits in a bigger block, batches are not merged."""
    linear = torch.nn.functional.linear
    monkeypatch.setattr(torch.nn.functional, "linear", lambda x, weight: linear(x, weight) * (1 + len(x) * 1e-2))
    lm = TransformersLM(load_model("tiny-random"), generation_dtype=torch.bfloat16)
    assert lm.decoder == "llama" and not lm._merge_forwards


def test_sampling_runs_in_bfloat16_only_where_the_hardware_multiplies_in_it(monkeypatch):
    """Emulated bfloat16 products decode a wide batch 3-4x slower than float32: `auto` takes float32 there."""
    from inclet.encoder.backends import registry

    monkeypatch.setattr(registry, "_cpu_has_bfloat16", lambda: False)
    assert registry.generation_dtype("auto", "cpu") == torch.float32
    assert registry.generation_dtype("auto", "cuda") == torch.bfloat16
    assert registry.generation_dtype("bfloat16", "cpu") == torch.bfloat16
    monkeypatch.setattr(registry, "_cpu_has_bfloat16", lambda: True)
    assert registry.generation_dtype("auto", "cpu") == torch.bfloat16


def test_states_kept_while_sampling_are_the_models_own_at_those_tokens(smollm2_lm):
    """With `keep_states`, each token fed while sampling comes back with its final-layer state, as a forward of
    the model over the prompt and the completion's tokens gives it; and, as the samples, whatever was decoded
    beside it."""
    import numpy as np

    from inclet.encoder.backends.base import Sampling
    from inclet.encoder.core import prompts

    def generate(instructions: list[str]) -> list:
        return smollm2_lm.generate(
            GenerationRequest(
                [prompts.generation_prompt(t) for t in instructions for _ in range(3)],
                [zlib.crc32(f"{t}{j}".encode()) for t in instructions for j in range(3)],
                max_new_tokens=40,
                sampling=Sampling(temperature=0.7, top_p=0.9),
                guide=prompts.DemoGuide(),
                response_prefix=[prompts.response_prefix(t) for t in instructions for _ in range(3)],
                prompt_head=prompts.generation_head(),
                keep_states=True,
            )
        )

    text = "Push the red ball behind the blue ball"
    alone = generate([text])
    prompt_ids = smollm2_lm._prompt_ids(prompts.generation_prompt(text), prompts.response_prefix(text))
    for g in alone:
        assert len(g.tokens) == len(g.token_ends) == len(g.states)
        assert smollm2_lm.tokenizer.decode(list(g.tokens)) == g.text.removeprefix(prompts.response_prefix(text))
        fed = ~np.isnan(g.states[:, 0])
        # every sampled token but the last (written text goes in at once, its last token's state kept); the span
        # after the terminal label whether or not the sample parses, which depends on the host's kernels
        labels = list(re.finditer(r"terminal\s+state[*_\s]*:", g.text, re.IGNORECASE))
        assert labels, g.text  # the guide writes it where the model does not
        start = labels[-1].end()
        line_end = g.text.find("\n", start)
        span = prompts.terminal_span(g.text) or (start, len(g.text) if line_end < 0 else line_end)
        assert all(fed[k] for k, end in enumerate(g.token_ends[:-1]) if span[0] < end <= span[1])
        with torch.inference_mode():
            ids = torch.tensor([prompt_ids + list(g.tokens)])
            forward = smollm2_lm.model.base_model(input_ids=ids).last_hidden_state[0, len(prompt_ids) :].numpy()
        kept, model = g.states[fed], forward[fed]
        cosine = (kept * model).sum(1) / np.linalg.norm(kept, axis=1) / np.linalg.norm(model, axis=1)
        assert cosine.min() > (0.9999 if smollm2_lm.sampler.dtype == torch.float32 else 0.98), cosine.min()
        assert g.text[: g.token_ends[-1]] == g.text
    if smollm2_lm._merge_forwards:
        together = generate(["Turn on the lights", text])[3:]
        assert all(np.array_equal(a.states, b.states, equal_nan=True) for a, b in zip(alone, together, strict=True))


def test_only_the_llama_decoder_keeps_the_sampling_states():
    from inclet.encoder.backends.base import Sampling, SamplingUnsupported
    from inclet.encoder.core import prompts

    lm = TransformersLM(load_model("tiny-random"), decoder="transformers")
    request = GenerationRequest(["Turn on the lights"], [0], 4, Sampling(), prompts.DemoGuide(), keep_states=True)
    with pytest.raises(SamplingUnsupported, match="llama decoder"):
        lm.generate(request)
