"""Policy input: `[state, vector]`, with a trainable linear layer on raw high-dimensional embeddings (paper §5.1)."""

from collections.abc import Sequence

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


class InstructionFeatures(BaseFeaturesExtractor):
    """Splits the observation into state and task vector and maps the vector before the policy's layers.

    `linear_dim` set: a fully connected layer trained with the policy (the BERT/LLM baselines' raw embeddings,
    paper §5.1). `vector_layers`: tanh layers on the (linearly mapped) vector, so the nets get a learned task code
    rather than the vector's raw coordinates. Neither: the vector passes through unchanged (the paper feeds Z to
    the nets as is). `gain` multiplies the vector first (see `RunConfig.task_input_gain`).
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        state_dim: int,
        linear_dim: int | None = None,
        vector_layers: Sequence[int] = (),
        gain: float = 1.0,
    ) -> None:
        vector_dim = int(observation_space.shape[0]) - state_dim
        width = linear_dim or vector_dim
        layers: list[torch.nn.Module] = []
        for size in vector_layers:
            layers += [torch.nn.Linear(width, size), torch.nn.Tanh()]
            width = size
        super().__init__(observation_space, features_dim=state_dim + width)
        self.state_dim = state_dim
        self.linear = torch.nn.Linear(vector_dim, linear_dim) if linear_dim else None
        self.vector_mlp = torch.nn.Sequential(*layers) if layers else None
        self.gain = gain

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        if self.linear is None and self.vector_mlp is None and self.gain == 1.0:
            return observations
        state, vector = observations[:, : self.state_dim], observations[:, self.state_dim :]
        if self.gain != 1.0:
            vector = vector * self.gain
        if self.linear is not None:
            vector = self.linear(vector)
        if self.vector_mlp is not None:
            vector = self.vector_mlp(vector)
        return torch.cat((state, vector), dim=1)
