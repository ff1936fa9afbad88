"""A CleanRL-style PPO in one file (its own torch code, no SB3) on CLEVR-Robot, the policy told its instruction as
an InCLET task vector. The whole training loop is below; the task vectors are the lines marked `# task vectors`.

Needs a running encoder (`INCLET_ENCODER_URL`, default http://127.0.0.1:8000), the client with the `gymnasium`
extra and the project's envs package (CLEVR-Robot on MuJoCo):

    python examples/cleanrl_clevr.py --steps 1000000 --method sentence
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

import inclet.envs  # noqa: F401  (registers inclet/ClevrRobot-v0)
from inclet.client import EncodeOptions, EncoderClient, TaskVectors, with_task_vectors  # task vectors
from inclet.envs.instructions import instructions


def layer(inputs: int, outputs: int, gain: float = np.sqrt(2)) -> nn.Linear:
    linear = nn.Linear(inputs, outputs)
    nn.init.orthogonal_(linear.weight, gain)
    nn.init.zeros_(linear.bias)
    return linear


class Agent(nn.Module):
    def __init__(self, observation: int, actions: int) -> None:
        super().__init__()
        self.critic = nn.Sequential(layer(observation, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, 1, 1.0))
        self.actor = nn.Sequential(
            layer(observation, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, actions, 0.01)
        )

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x).squeeze(-1)

    def act(self, x: torch.Tensor, action: torch.Tensor | None = None):
        dist = Categorical(logits=self.actor(x))
        action = dist.sample() if action is None else action
        return action, dist.log_prob(action), dist.entropy(), self.value(x)


def success_rate(agent: Agent, vectors: TaskVectors, split: str, episodes: int, seed: int) -> float:
    env = with_task_vectors(gym.make("inclet/ClevrRobot-v0", split=split), vectors)  # task vectors
    wins = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed * 100_000 + episode)
        done = False
        while not done:
            with torch.no_grad():
                action, *_ = agent.act(torch.as_tensor(obs).unsqueeze(0))
            obs, _, terminated, truncated, info = env.step(int(action))
            done = terminated or truncated
        wins += bool(info["is_success"])
    return wins / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--method", default="sentence")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--rollout", type=int, default=128, help="steps per env per update")
    parser.add_argument("--eval-episodes", type=int, default=100)
    args = parser.parse_args()
    lr, epochs, minibatches, gamma, lam, clip, ent, vf, max_norm = 1e-3, 10, 8, 0.99, 0.95, 0.2, 0.01, 0.5, 0.5
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    # Task vectors: the train instructions' vectors in one request, standardised and on their 16 main directions.
    train = list(dict.fromkeys(s.text for s in instructions("clevr_robot", "train")))  # task vectors
    options = EncodeOptions(method=args.method)  # task vectors
    vectors = TaskVectors.fit(EncoderClient(), train, options, unit_norm=True, components=16)  # task vectors
    envs = gym.vector.SyncVectorEnv(
        [lambda: with_task_vectors(gym.make("inclet/ClevrRobot-v0", split="train"), vectors)] * args.envs
    )  # task vectors: the observation is [state, vector]
    envs = gym.wrappers.vector.NormalizeReward(envs, gamma=gamma)
    obs_dim, n_actions = envs.single_observation_space.shape[0], envs.single_action_space.n
    agent = Agent(obs_dim, n_actions)
    optimizer = torch.optim.Adam(agent.parameters(), lr=lr, eps=1e-5)

    shape = (args.rollout, args.envs)
    observations = torch.zeros((*shape, obs_dim))
    actions, logprobs, rewards, dones, values = (torch.zeros(shape) for _ in range(5))
    obs, _ = envs.reset(seed=args.seed)
    obs, done = torch.as_tensor(obs), torch.zeros(args.envs)
    updates = args.steps // (args.rollout * args.envs)
    start = time.perf_counter()
    for update in range(updates):
        for param in optimizer.param_groups:
            param["lr"] = lr * (1 - update / updates)
        for t in range(args.rollout):
            observations[t], dones[t] = obs, done
            with torch.no_grad():
                action, logprob, _, value = agent.act(obs)
            actions[t], logprobs[t], values[t] = action, logprob, value
            next_obs, reward, terminated, truncated, _ = envs.step(action.numpy())
            rewards[t] = torch.as_tensor(reward, dtype=torch.float32)
            obs, done = torch.as_tensor(next_obs), torch.as_tensor(terminated | truncated, dtype=torch.float32)

        with torch.no_grad():  # generalised advantage estimation
            advantages, last = torch.zeros(shape), torch.zeros(args.envs)
            next_value, next_done = agent.value(obs), done
            for t in reversed(range(args.rollout)):
                delta = rewards[t] + gamma * next_value * (1 - next_done) - values[t]
                advantages[t] = last = delta + gamma * lam * (1 - next_done) * last
                next_value, next_done = values[t], dones[t]
            returns = advantages + values

        flat = [x.reshape(-1, *x.shape[2:]) for x in (observations, actions, logprobs, advantages, returns)]
        batch = args.rollout * args.envs
        for _ in range(epochs):
            for index in torch.randperm(batch).split(batch // minibatches):
                b_obs, b_act, b_logp, b_adv, b_ret = (x[index] for x in flat)
                _, logprob, entropy, value = agent.act(b_obs, b_act.long())
                ratio = (logprob - b_logp).exp()
                b_adv = (b_adv - b_adv.mean()) / (b_adv.std() + 1e-8)
                policy_loss = torch.max(-b_adv * ratio, -b_adv * ratio.clamp(1 - clip, 1 + clip)).mean()
                loss = policy_loss - ent * entropy.mean() + vf * 0.5 * ((value - b_ret) ** 2).mean()
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), max_norm)
                optimizer.step()
        if (update + 1) % max(1, updates // 10) == 0:
            print(f"{(update + 1) * batch} steps, {(update + 1) * batch / (time.perf_counter() - start):.0f} steps/s")

    scores = {split: success_rate(agent, vectors, split, args.eval_episodes, args.seed) for split in ("train", "test")}
    print(json.dumps({"method": args.method, "steps": updates * args.rollout * args.envs, "success": scores}))


if __name__ == "__main__":
    main()
