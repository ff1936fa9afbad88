"""The run's PPO: its own rollout loop fills the buffer as SB3's does."""

from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

import inclet.envs  # noqa: F401
from inclet.trainer.conditioning import build_provider, split_texts
from inclet.trainer.config import RunConfig
from inclet.trainer.env_factory import make_train_env
from inclet.trainer.ppo import RunPPO, build_ppo, configure_torch
from inclet.trainer.settings import TrainerSettings

BUFFER_FIELDS = ("observations", "actions", "values", "log_probs", "episode_starts", "rewards", "advantages", "returns")


class CountTruncations(BaseCallback):
    """Counts the episodes cut by their time limit, from the locals the rollout loop hands its callbacks."""

    truncated = 0

    def _on_step(self) -> bool:
        self.truncated += sum(bool(info.get("TimeLimit.truncated")) for info in self.locals["infos"])
        return True


def one_rollout(tmp_path: Path, loop: str) -> tuple[dict[str, np.ndarray], int]:
    configure_torch()
    config = RunConfig(env="clevr_robot", method="oracle", total_steps=4096, seed=3, n_envs=4)
    provider = build_provider(config, TrainerSettings().encoder())
    provider.prefetch(split_texts(config, "train"))
    env = make_train_env(config, provider)
    torch.manual_seed(0)
    model = build_ppo(config, env, int(env.observation_space.shape[0]) - provider.dim, tmp_path)
    assert isinstance(model, RunPPO)
    callback = CountTruncations()
    model._setup_learn(config.ppo.rollout_size, callback)
    callback.init_callback(model)
    collect = model.collect_rollouts if loop == "ours" else lambda *args: PPO.collect_rollouts(model, *args)
    assert collect(model.env, callback, model.rollout_buffer, model.n_steps)
    env.close()
    buffer = model.rollout_buffer
    return {name: getattr(buffer, name).copy() for name in BUFFER_FIELDS}, callback.truncated


def test_the_rollout_loop_collects_what_sb3s_loop_collects(tmp_path: Path) -> None:
    ours, truncated = one_rollout(tmp_path, "ours")
    sb3, sb3_truncated = one_rollout(tmp_path, "sb3")
    assert truncated == sb3_truncated > 0  # the same episodes, some cut by the time limit (bootstrapped)
    for name in ("observations", "actions", "values", "log_probs", "episode_starts"):
        np.testing.assert_array_equal(ours[name], sb3[name], err_msg=name)  # the same samples, bit for bit
    for name in ("rewards", "advantages", "returns"):
        # the truncated episodes' values come from one batched forward, not one each: equal to float rounding
        np.testing.assert_allclose(ours[name], sb3[name], rtol=0, atol=1e-5, err_msg=name)
