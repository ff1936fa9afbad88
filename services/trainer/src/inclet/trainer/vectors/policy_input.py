"""The vector a run's policy reads for an instruction: one definition for training, evaluation, rendered episodes,
the watch page and the try page.

A run's vectors come from its method's provider (`providers`); encoder vectors are then read as the run's
`vector_scaling` and `vector_components` say, with statistics fitted on the train instructions' vectors once, at
the start of training, and saved in the run folder (`vector_scaling.json`) for everything that plays the policy
later.
"""

from collections.abc import Mapping
from typing import Any

from numpy.typing import ArrayLike

from inclet.client.standardization import Standardization
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import sample_instructions
from inclet.trainer.runs.folder import RunPaths, read_json, write_json
from inclet.trainer.vectors.connection import EncoderConnection
from inclet.trainer.vectors.providers import EncoderVectors, VectorProvider, build_provider, split_texts


def reading(config: RunConfig) -> dict[str, Any] | None:
    """How the run's policy reads encoder vectors, as `Standardization.fit`'s options; None: as they are."""
    if config.vector_scaling == "none":
        return None
    return {"unit_norm": config.vector_scaling == "unit-norm", "components": config.vector_components}


def policy_vectors(
    config: RunConfig,
    connection: EncoderConnection,
    paths: RunPaths,
    vectors: Mapping[str, ArrayLike] | None = None,
    *,
    fit: bool,
) -> VectorProvider:
    """The provider of the vectors the run's policy reads, every instruction's vector scaled as its training
    scaled it. `vectors` (else the table `config.vector_table` names) holds vectors fetched earlier; the encoder,
    through `connection`, is asked for the others.

    `fit`: a run starting or resuming training. Every train instruction's vector is fetched now, and the scaling is
    fitted on them and saved in the run folder. For an env without declared tasks, "every train instruction" is
    those of `open_sample_episodes` episodes drawn with the run's seed; an instruction met later is fetched when
    met (`VecInstructionConditioned`), scaled by the same statistics. Otherwise (playing a trained policy) the
    scaling saved by its training is read back.
    """
    provider = build_provider(config, connection)
    if not isinstance(provider, EncoderVectors):
        if fit:
            provider.prefetch(_train_texts(config))
        return provider
    if vectors is not None:
        provider.load_table(vectors, "the vectors shipped with the run")
    elif config.vector_table:
        provider.load_table(read_json(paths.vector_table(config.vector_table)), config.vector_table)
    options = reading(config)
    if fit:
        train_texts = _train_texts(config)
        provider.prefetch(train_texts)
        if options is not None:
            write_json(paths.vector_scaling, provider.standardize(train_texts, **options))
    elif options is not None:
        saved = read_json(paths.vector_scaling)
        if saved is None:
            raise ValueError(f"run {paths.root.name} has no {paths.vector_scaling.name} to scale its vectors with")
        provider.read_with(Standardization.from_json(saved))
    return provider


def _train_texts(config: RunConfig) -> list[str]:
    # An open env's instructions cannot be listed: those of its first episodes stand for them.
    return sample_instructions(config) if config.declaration.open else split_texts(config, "train")
