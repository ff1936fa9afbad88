"""A run's task vectors fetched through the encoder before it trains, under a progress bar."""

from inclet.trainer.outputs.terminal import progress
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import sample_instructions
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.providers import split_texts

# Instructions per request: the bar moves often, and a cold instruction's decoding costs far more than a request's
# overhead (bench/encoder_latency.md), so chunking costs little.
CHUNK = 12


def fetch_vectors(config: RunConfig, connection: EncoderConnection) -> dict[str, list[float]]:
    """Every instruction of the run (train, then test) through the encoder, in chunks under a progress bar; for an
    env with open instructions, those of the episodes that fit its scaling (`sample_instructions`)."""
    if config.declaration.open:
        texts = sample_instructions(config)
    else:
        texts = split_texts(config, "train") + split_texts(config, "test")
    table: dict[str, list[float]] = {}
    with (
        connection.for_run(config).client() as client,
        progress(
            total=len(texts), desc=f"encoding instructions ({config.method}, train then test)", unit="instr"
        ) as bar,
    ):
        for i in range(0, len(texts), CHUNK):
            chunk = texts[i : i + CHUNK]
            vectors = client.encode(chunk, config.encode_options())
            table.update({t: [float(x) for x in v] for t, v in zip(chunk, vectors, strict=True)})
            bar.update(len(chunk))
    return table
