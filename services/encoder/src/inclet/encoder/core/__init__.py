"""Model-agnostic core of the encoder: prompts, demo parsing, fusion, projection, caching."""
