"""The PPO a run trains: SB3's PPO on `[state, vector]` observations, read through `InstructionFeatures`."""

from pathlib import Path

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from inclet.trainer.config import RunConfig
from inclet.trainer.policy import InstructionFeatures


def configure_torch() -> None:
    """Torch set for nets this small, before anything is built (bench/trainer_speed.md measures both)."""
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
        },
        "share_features_extractor": False,  # policy and value nets fully separate (Table 2)
        "net_arch": {"pi": list(p.pi_layers), "vf": list(p.vf_layers)},
        "activation_fn": torch.nn.Tanh,
        # One multi-tensor Adam step instead of a Python loop over the parameters: the same update, and cheaper
        # for nets this small (bench/trainer_speed.md says by how much).
        "optimizer_kwargs": {"foreach": True},
    }
    return PPO(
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
