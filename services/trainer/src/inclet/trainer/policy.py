"""Policy input: `[state, vector]`, with a trainable linear layer on raw high-dimensional embeddings (paper §5.1)."""

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


class InstructionFeatures(BaseFeaturesExtractor):
    """Splits the observation into state and task vector; maps the vector linearly when `linear_dim` is set.

    Projected and one-hot vectors pass through unchanged (the paper feeds Z to the nets as is); the BERT/LLM
    baselines' embeddings go through a fully connected layer trained with the policy.
    """

    def __init__(self, observation_space: spaces.Box, state_dim: int, linear_dim: int | None = None) -> None:
        vector_dim = int(observation_space.shape[0]) - state_dim
        super().__init__(observation_space, features_dim=state_dim + (linear_dim or vector_dim))
        self.state_dim = state_dim
        self.linear = torch.nn.Linear(vector_dim, linear_dim) if linear_dim else None

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        if self.linear is None:
            return observations
        state, vector = observations[:, : self.state_dim], observations[:, self.state_dim :]
        return torch.cat((state, self.linear(vector)), dim=1)
