"""Gemma-3-270M loads by configuration alone (INCLET_ENCODER_MODEL=gemma3-270m) and runs both stages."""

import numpy as np

from inclet.encoder.backends.base import GenerationRequest, Sampling
from inclet.encoder.backends.registry import load_language_model
from inclet.encoder.core import prompts
from inclet.encoder.settings import EncoderSettings


def test_gemma3_loads_from_settings_and_encodes(monkeypatch):
    monkeypatch.setenv("INCLET_ENCODER_MODEL", "gemma3-270m")
    lm = load_language_model(EncoderSettings())
    assert lm.name == "gemma-3-270m" and lm.hidden_size == 640
    assert lm.decoder == "transformers"  # not a Llama: `auto` samples with transformers' own forward
    (generation,) = lm.generate(
        GenerationRequest(
            [prompts.generation_prompt("Please turn on the lights")],
            [3],
            max_new_tokens=12,
            sampling=Sampling(),
            guide=prompts.DemoGuide(),
            response_prefix=prompts.RESPONSE_PREFIX,
        )
    )
    assert generation.text.startswith(prompts.RESPONSE_PREFIX) and 0 < generation.n_tokens <= 12
    demo = prompts.parse_demo(generation.text) or prompts.fallback_demo(generation.text)
    quoted = prompts.DemoText('The switch is "off".', '"On", and the room is bright.', True)  # `->"` is one token
    extraction = prompts.extraction_text("Please turn on the lights", [demo, quoted])
    states = lm.hidden_states_at(extraction.text, extraction.arrow_ends)
    assert states.shape == (2, 640) and np.isfinite(states).all()
