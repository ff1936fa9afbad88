"""The PPO a run trains: SB3's PPO on `[state, vector]` observations, read through `InstructionFeatures`."""

import math
from pathlib import Path

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecEnv

from inclet.trainer.config import RunConfig
from inclet.trainer.policy import InstructionFeatures


def configure_torch() -> None:
    """Torch set for nets this small, before anything is built (bench/trainer_speed.md)."""
    # One thread: these nets gain nothing from more, and idle OpenMP threads spinning beside the env's physics
    # threads slow both down.
    torch.set_num_threads(1)
    # SB3 builds a torch distribution per forward; checking its arguments each time costs more than sampling.
    torch.distributions.Distribution.set_default_validate_args(False)


def build_ppo(config: RunConfig, env: VecEnv, state_dim: int, tb_dir: Path) -> PPO:
    """A new PPO on `env` with the run's settings (`config.ppo`, the task vector's input layers, the seed)."""
    p = config.ppo
    policy_kwargs = {
        "features_extractor_class": InstructionFeatures,
        "features_extractor_kwargs": {
            "state_dim": state_dim,
            "linear_dim": config.vector_linear_dim,
            "vector_layers": list(config.vector_layers),
            "gain": config.task_input_gain,
        },
        "share_features_extractor": False,  # policy and value nets fully separate (Table 2)
        "net_arch": {"pi": list(p.pi_layers), "vf": list(p.vf_layers)},
        "activation_fn": torch.nn.Tanh,
        # One multi-tensor Adam step instead of a Python loop over the parameters: the same update, and cheaper
        # for nets this small (bench/trainer_speed.md).
        "optimizer_kwargs": {"foreach": True},
    }
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=p.learning_rate,
        n_steps=config.n_steps,
        batch_size=p.batch_size,
        n_epochs=p.n_epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        clip_range=p.clip_range,
        ent_coef=p.ent_coef,
        vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs=policy_kwargs,
        tensorboard_log=str(tb_dir),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    if config.task_columns_init == "zero":
        start_task_columns_at_zero(model.policy, state_dim)
    return model


def start_task_columns_at_zero(policy: ActorCriticPolicy, state_dim: int) -> None:
    """The policy and value nets' first layers: the state's columns orthogonal as in a state-only net, the task
    vector's columns zero.

    SB3 spreads its orthogonal init over every input, so with a wide task vector (144 one-hot columns) the state
    gets a small share of each unit and every instruction starts from its own random offset of the hidden units.
    """
    for net in (policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net):
        first = net[0]
        state_columns = torch.empty(first.out_features, state_dim)
        torch.nn.init.orthogonal_(state_columns, gain=math.sqrt(2))  # SB3's gain for these layers
        with torch.no_grad():
            first.weight[:, :state_dim] = state_columns
            first.weight[:, state_dim:] = 0.0
