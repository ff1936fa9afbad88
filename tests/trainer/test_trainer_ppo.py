"""The run's PPO: its own rollout loop fills the buffer as SB3's does, and its update moves the nets as SB3's does."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

import inclet.envs  # noqa: F401
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import make_train_env
from inclet.trainer.run.ppo import RunPPO, build_ppo, configure_torch
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.vectors.providers import build_provider, split_texts

BUFFER_FIELDS = ("observations", "actions", "values", "log_probs", "episode_starts", "rewards", "advantages", "returns")


class CountTruncations(BaseCallback):
    """Counts the episodes cut by their time limit, from the locals the rollout loop hands its callbacks."""

    truncated = 0

    def _on_step(self) -> bool:
        self.truncated += sum(bool(info.get("TimeLimit.truncated")) for info in self.locals["infos"])
        return True


def one_rollout(tmp_path: Path, loop: str, method: str = "oracle") -> tuple[RunPPO, CountTruncations]:
    """A new run's PPO after its first rollout, collected by `loop` (ours or SB3's)."""
    configure_torch()
    config = RunConfig(env="clevr_robot", method=method, total_steps=4096, seed=3, n_envs=4)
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
    return model, callback


def buffer_fields(model: PPO) -> dict[str, np.ndarray]:
    return {name: getattr(model.rollout_buffer, name).copy() for name in BUFFER_FIELDS}


def test_the_rollout_loop_collects_what_sb3s_loop_collects(tmp_path: Path) -> None:
    ours_model, ours_callback = one_rollout(tmp_path, "ours")
    sb3_model, sb3_callback = one_rollout(tmp_path, "sb3")
    ours, sb3 = buffer_fields(ours_model), buffer_fields(sb3_model)
    assert (
        ours_callback.truncated == sb3_callback.truncated > 0
    )  # the same episodes, some cut by the time limit (bootstrapped)
    for name in ("observations", "actions", "values", "log_probs", "episode_starts"):
        np.testing.assert_array_equal(ours[name], sb3[name], err_msg=name)  # the same samples, bit for bit
    for name in ("rewards", "advantages", "returns"):
        # the truncated episodes' values come from one batched forward, not one each: equal to float rounding
        np.testing.assert_allclose(ours[name], sb3[name], rtol=0, atol=1e-5, err_msg=name)


# `onehot` reads its vector through a trained linear layer in each net's features extractor.
@pytest.mark.parametrize(("method", "threads"), [("oracle", 1), ("oracle", 2), ("onehot", 2)])
def test_the_update_moves_the_nets_as_sb3s_update_does(tmp_path: Path, method: str, threads: int) -> None:
    model, _ = one_rollout(tmp_path, "ours", method)
    model.update_threads = threads
    policy = model.policy
    start = copy.deepcopy((policy.state_dict(), policy.optimizer.state_dict(), np.random.get_state()))

    def update(train: object) -> dict[str, torch.Tensor]:
        policy.load_state_dict(start[0])
        policy.optimizer.load_state_dict(start[1])
        np.random.set_state(start[2])  # the minibatches' shuffle
        train()
        return {name: value.clone() for name, value in policy.state_dict().items()}

    sb3 = update(lambda: PPO.train(model))
    sb3_logs = dict(model.logger.name_to_value)
    ours = update(model.train)
    assert any(not torch.equal(sb3[name], start[0][name]) for name in sb3)  # the update moved the nets
    for name in sb3:
        torch.testing.assert_close(ours[name], sb3[name], rtol=0, atol=0, msg=name)  # bit for bit
    ours_logs = model.logger.name_to_value
    for key in ("train/entropy_loss", "train/policy_gradient_loss", "train/value_loss", "train/approx_kl"):
        assert ours_logs[key] == pytest.approx(sb3_logs[key], rel=1e-6), key
