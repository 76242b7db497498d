"""The Stable-Baselines3 peer of `learner bench` (scripts/bench.sh runs it in a venv).

SB3's DDPG with this project's networks and hyper-parameters (common/src/ddpg.rs's DdpgConfig
defaults: [64, 64] ReLU actor and critic, actor lr 1e-4, critic lr 1e-3, gamma 0.99, tau 0.01,
batch 64), torch on one thread, its replay buffer filled with random transitions of a 2-d
state and action; timed: `model.train(gradient_steps=N)`, SB3's own update loop (sampling,
critic and actor steps, Polyak averaging). Prints one JSON line: updates per second, best of
--trials.
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DDPG


class Box2(gym.Env):
    """Only the spaces matter: the buffer is filled directly."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--replay", type=int, default=100_000)
    p.add_argument("--trials", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    model = DDPG(
        "MlpPolicy",
        Box2(),
        learning_rate=1e-3,
        buffer_size=args.replay,
        batch_size=64,
        gamma=0.99,
        tau=0.01,
        policy_kwargs={"net_arch": [64, 64]},
        device="cpu",
        seed=0,
    )
    # the actor's own rate (SB3 has one learning_rate for both)
    for g in model.actor.optimizer.param_groups:
        g["lr"] = 1e-4
    rng = np.random.default_rng(0)
    for _ in range(args.replay):
        s = rng.uniform(-1, 1, (1, 2)).astype(np.float32)
        model.replay_buffer.add(
            s,
            s,
            rng.uniform(-1, 1, (1, 2)).astype(np.float32),
            -rng.uniform(0, 50, 1).astype(np.float32),
            np.array([rng.uniform() < 0.01]),
            [{}],
        )
    model._setup_learn(total_timesteps=1)
    model.train(gradient_steps=10, batch_size=64)
    best = 0.0
    for _ in range(args.trials):
        t = time.perf_counter()
        model.train(gradient_steps=args.updates, batch_size=64)
        best = max(best, args.updates / (time.perf_counter() - t))
    print(
        json.dumps(
            {
                "updates_per_s": best,
                "batch": 64,
                "sb3": __import__("stable_baselines3").__version__,
                "torch": torch.__version__,
                "threads": 1,
                "how": "SB3 DDPG model.train(gradient_steps=N): a Python loop over the "
                "updates, torch eager (no jit), torch.set_num_threads(1); best of "
                f"{args.trials} trial(s)",
            }
        )
    )


if __name__ == "__main__":
    main()
