"""TorchRL PPO on CLEVR-Robot, the policy told its instruction as an InCLET task vector: the Gymnasium env with
`with_task_vectors` goes into TorchRL's `GymWrapper`, and the rest is TorchRL's own PPO recipe.

Needs a running encoder (`INCLET_ENCODER_URL`, default http://127.0.0.1:8000), the client with the `gymnasium`
extra, torchrl, and the project's envs package (CLEVR-Robot on MuJoCo):

    python examples/torchrl_clevr.py --steps 500000 --method sentence
"""

import argparse
import json

import gymnasium as gym
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import GymWrapper, SerialEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import inclet.envs  # noqa: F401  (registers inclet/ClevrRobot-v0)
from inclet.client import EncodeOptions, EncoderClient, TaskVectors, with_task_vectors
from inclet.envs.instructions import instructions


def make_env(vectors: TaskVectors, split: str = "train") -> gym.Env:
    return with_task_vectors(gym.make("inclet/ClevrRobot-v0", split=split), vectors)  # observation: [state, vector]


def mlp(inputs: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, outputs))


def success_rate(logits: nn.Module, vectors: TaskVectors, split: str, episodes: int, seed: int) -> float:
    env, wins = make_env(vectors, split), 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed * 100_000 + episode)
        done = False
        while not done:
            with torch.no_grad():
                action = torch.distributions.Categorical(logits=logits(torch.as_tensor(obs))).sample()
            obs, _, terminated, truncated, info = env.step(int(action))
            done = terminated or truncated
        wins += bool(info["is_success"])
    return wins / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--method", default="sentence")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--eval-episodes", type=int, default=50)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    train = list(dict.fromkeys(s.text for s in instructions("clevr_robot", "train")))
    vectors = TaskVectors.fit(EncoderClient(), train, EncodeOptions(method=args.method), unit_norm=True, components=16)
    env = SerialEnv(args.envs, lambda: GymWrapper(make_env(vectors)))  # TorchRL sees a plain Box env
    env.set_seed(args.seed)
    observation = env.observation_spec["observation"].shape[-1]
    actions = env.action_spec.shape[-1]

    policy = mlp(observation, actions)
    actor = ProbabilisticActor(
        TensorDictModule(policy, in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        spec=env.action_spec,
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )
    critic = ValueOperator(mlp(observation, 1), in_keys=["observation"])
    frames = 128 * args.envs
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=args.steps)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames), sampler=SamplerWithoutReplacement(), batch_size=256)
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, critic_coeff=0.5)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)

    for batch in collector:
        with torch.no_grad():
            advantage(batch)
        buffer.extend(batch.reshape(-1))
        for _ in range(10 * frames // 256):
            parts = loss(buffer.sample())
            total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
            optimizer.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
            optimizer.step()
        collector.update_policy_weights_()

    # The policy network, played on the Gymnasium env directly.
    scores = {split: success_rate(policy, vectors, split, args.eval_episodes, args.seed) for split in ("train", "test")}
    print(json.dumps({"method": args.method, "steps": collector.total_frames, "success": scores}))


if __name__ == "__main__":
    main()
