"""The PPO a run trains: SB3's PPO on `[state, vector]` observations, read through `InstructionFeatures`, with a
leaner rollout loop and an update that trains the policy and value nets side by side (`RunPPO`)."""

import math
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import RolloutBufferSamples
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv

from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import env_threads
from inclet.trainer.run.policy import InstructionFeatures


def configure_torch() -> None:
    """Torch set for nets this small, before anything is built (bench/trainer_speed.md)."""
    # One thread: these nets gain nothing from more, and idle OpenMP threads spinning beside the env's physics
    # threads slow both down.
    torch.set_num_threads(1)
    # SB3 builds a torch distribution per forward; checking its arguments each time costs more than sampling.
    torch.distributions.Distribution.set_default_validate_args(False)


def update_threads(config: RunConfig) -> int:
    """Threads of the run's PPO update: two (the policy net's, the value net's) where the run reserved two CPUs."""
    return min(2, env_threads(config))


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
        # Adam's fused kernel: the same update in one call over all parameters, where the multi-tensor one still
        # loops over them on a CPU (bench/trainer_speed.md).
        "optimizer_kwargs": {"fused": True},
    }
    model = RunPPO(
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
        update_threads=update_threads(config),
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


class RunPPO(PPO):
    """SB3's PPO with its rollout loop and its update written out for discrete actions and separate nets.

    The rollout loop takes the same steps as SB3's `collect_rollouts`, the same samples, buffer and callbacks,
    with less work around the env: the policy's step is written out as the few tensor ops it is (SB3 goes through
    a distribution object and its wrappers every step), and the truncated episodes' values are bootstrapped in one
    forward over all of them (SB3: one per episode).

    The update is SB3's `train` term by term, split along the nets: the policy and value nets share no parameter,
    so each minibatch's loss is the policy's terms plus the value's, each differentiated on its own net, and the
    gradients are the ones SB3's single backward gives, bit for bit. With `update_threads=2` the value net's half
    runs on a second thread (torch releases the GIL inside its ops), beside the policy's.

    Other action spaces, a shared features extractor, `target_kl` or `clip_range_vf` take SB3's code.
    """

    def __init__(self, *args: Any, update_threads: int = 1, **kwargs: Any) -> None:
        self.update_threads = update_threads
        super().__init__(*args, **kwargs)

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        if not isinstance(self.action_space, spaces.Discrete) or self.use_sde:
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        for _ in range(n_rollout_steps):
            actions, values, log_probs = self._act(self._last_obs)
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            self._bootstrap_truncated(rewards, dones, infos)
            rollout_buffer.add(
                self._last_obs, actions.reshape(-1, 1), rewards, self._last_episode_starts, values, log_probs
            )
            self._last_obs = new_obs
            self._last_episode_starts = dones
        with torch.no_grad():
            values = self.policy.predict_values(torch.as_tensor(self._last_obs))
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=self._last_episode_starts)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    @torch.no_grad()
    def _act(self, obs: np.ndarray) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """Sampled actions, values and the actions' log-probabilities for a batch of observations."""
        policy = self.policy
        features = policy.extract_features(torch.as_tensor(obs))
        pi_features, vf_features = features if isinstance(features, tuple) else (features, features)
        log_p = self._log_policy(policy.mlp_extractor.forward_actor(pi_features))
        # The very ops of torch's Categorical(logits=...).sample(): SB3's samples, bit for bit.
        actions = torch.multinomial(torch.softmax(log_p, dim=1), 1, True)
        values = policy.value_net(policy.mlp_extractor.forward_critic(vf_features))
        return actions.squeeze(1).numpy(), values, log_p.gather(1, actions).squeeze(1)

    def _log_policy(self, latent_pi: torch.Tensor) -> torch.Tensor:
        """Log-probabilities of every action, as torch's `Categorical(logits=...)` normalises them."""
        logits = self.policy.action_net(latent_pi)
        return logits - logits.logsumexp(dim=1, keepdim=True)

    def _bootstrap_truncated(self, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]) -> None:
        """Add gamma x V(final observation) to the reward of each episode cut by its time limit (SB3 issue #633)."""
        cut = [
            i
            for i in np.flatnonzero(dones)
            if infos[i].get("TimeLimit.truncated", False) and infos[i].get("terminal_observation") is not None
        ]
        if cut:
            final = torch.as_tensor(np.stack([infos[i]["terminal_observation"] for i in cut]))
            with torch.no_grad():
                rewards[cut] += self.gamma * self.policy.predict_values(final).flatten().numpy()

    def train(self) -> None:
        policy = self.policy
        if (
            not isinstance(self.action_space, spaces.Discrete)
            or policy.share_features_extractor
            or self.target_kl is not None
            or self.clip_range_vf is not None
        ):
            return super().train()
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        logs: dict[str, list[float]] = {"entropy": [], "policy": [], "value": [], "kl": [], "clipped": []}
        pool = ThreadPoolExecutor(1, "inclet-update") if self.update_threads > 1 else None
        try:
            for _ in range(self.n_epochs):
                logs["kl"] = []  # SB3 logs the last epoch's
                for batch in self.rollout_buffer.get(self.batch_size):
                    policy.optimizer.zero_grad()
                    value_half: Future[float] | None = pool.submit(self._value_step, batch) if pool else None
                    self._policy_step(batch, clip_range, logs)
                    logs["value"].append(value_half.result() if value_half else self._value_step(batch))
                    torch.nn.utils.clip_grad_norm_(policy.parameters(), self.max_grad_norm)
                    policy.optimizer.step()
                self._n_updates += 1
        finally:
            if pool is not None:
                pool.shutdown()
        buffer = self.rollout_buffer
        last_loss = logs["policy"][-1] + self.ent_coef * logs["entropy"][-1] + self.vf_coef * logs["value"][-1]
        for key, name in (
            ("entropy", "entropy_loss"),
            ("policy", "policy_gradient_loss"),
            ("value", "value_loss"),
            ("kl", "approx_kl"),
            ("clipped", "clip_fraction"),
        ):
            self.logger.record(f"train/{name}", np.mean(logs[key]))
        self.logger.record("train/loss", last_loss)
        self.logger.record(
            "train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        )
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)

    def _policy_step(self, batch: RolloutBufferSamples, clip_range: float, logs: dict[str, list[float]]) -> None:
        """Gradients of the minibatch's clipped surrogate and entropy terms on the policy net (SB3's arithmetic)."""
        policy = self.policy
        latent_pi = policy.mlp_extractor.forward_actor(policy.pi_features_extractor(batch.observations))
        log_p = self._log_policy(latent_pi)
        log_prob = log_p.gather(1, batch.actions.long()).squeeze(1)
        # torch's Categorical.entropy(), op for op
        entropy = -(torch.clamp(log_p, min=torch.finfo(log_p.dtype).min) * F.softmax(log_p, dim=-1)).sum(-1)
        advantages = batch.advantages
        if self.normalize_advantage and len(advantages) > 1:  # SB3 GH #325: not for minibatches of one
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = torch.exp(log_prob - batch.old_log_prob)
        policy_loss = -torch.min(
            advantages * ratio, advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)
        ).mean()
        entropy_loss = -torch.mean(entropy)
        (policy_loss + self.ent_coef * entropy_loss).backward()
        with torch.no_grad():
            log_ratio = log_prob - batch.old_log_prob
            logs["kl"].append(float(torch.mean((torch.exp(log_ratio) - 1) - log_ratio)))
            logs["clipped"].append(float(torch.mean((torch.abs(ratio - 1) > clip_range).float())))
        logs["policy"].append(policy_loss.item())
        logs["entropy"].append(entropy_loss.item())

    def _value_step(self, batch: RolloutBufferSamples) -> float:
        """Gradients of the minibatch's value term on the value net; the value loss."""
        policy = self.policy
        latent_vf = policy.mlp_extractor.forward_critic(policy.vf_features_extractor(batch.observations))
        value_loss = F.mse_loss(batch.returns, policy.value_net(latent_vf).flatten())
        (self.vf_coef * value_loss).backward()
        return value_loss.item()
