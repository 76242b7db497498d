"""DDPG-CAP on mdn_priors/Pothole-v0 in one file, CleanRL style (docs/python.md).

DDPG whose exploration is the method's: at every step, with probability eps a sample of the
prior (a mixture density network trained on earlier agents' actions) at the current state,
otherwise the policy's action; eps decays linearly from 0.6 to 0 over the run's episodes. The
hyper-parameters are the method's (common/core/src/ddpg.rs, common/core/src/train/mod.rs). The run's
episodes.csv and summary.json are written in the project's format, so `learner report` takes it:

    python python/examples/ddpg_cap.py --prior pothole.bin --seed 1 --out runs/cleanrl-cap-s1
    python python/examples/ddpg_cap.py --method ddpg --seed 1 --out runs/cleanrl-ddpg-s1

Needs torch besides mdn_priors (pip install torch).
"""

import argparse
import random
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import mdn_priors
from mdn_priors.runs import episode_eps, write_run


@dataclass
class Args:
    seed: int = 1
    method: str = "cap"  # "cap": explore with the prior; "ddpg": uniform exploration
    prior: str = ""  # the prior's model file (prior train --out), needed for cap
    out: str = "runs/ddpg-cap"
    episodes: int = 200  # eps decays over these
    eps_start: float = 0.6
    hidden: int = 64  # two hidden layers of this width, actor and critic
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.01  # Polyak rate of the targets
    batch_size: int = 64
    buffer_size: int = 1_000_000
    warmup: int = 256  # transitions stored before the first update
    final_init: float = 3e-3  # bound of both final layers' uniform initialisation


def parse_args() -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for name, value in vars(Args()).items():
        p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    a = Args(**vars(p.parse_args()))
    if a.method not in ("cap", "ddpg"):
        p.error(f"--method {a.method}: give cap or ddpg")
    if a.method == "cap" and not a.prior:
        p.error("--method cap needs --prior FILE (a model of `prior train`)")
    return a


def mlp(inputs: int, hidden: int, outputs: int, final_init: float) -> nn.Sequential:
    """ReLU hidden layers with PyTorch's U(+-1/sqrt(fan_in)), the final one U(+-final_init)."""
    net = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                        nn.ReLU(), nn.Linear(hidden, outputs))
    nn.init.uniform_(net[-1].weight, -final_init, final_init)
    nn.init.uniform_(net[-1].bias, -final_init, final_init)
    return net


class Actor(nn.Module):
    def __init__(self, a: Args):
        super().__init__()
        self.net = mlp(2, a.hidden, 2, a.final_init)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(s))  # the action box is [-1, 1]^2


class Critic(nn.Module):
    def __init__(self, a: Args):
        super().__init__()
        self.net = mlp(4, a.hidden, 1, a.final_init)

    def forward(self, s: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, act], 1))


class Replay:
    """A ring of transitions (scaled state, action, reward, scaled next state, terminated)."""

    def __init__(self, capacity: int):
        self.s = np.zeros((capacity, 2), np.float32)
        self.a = np.zeros((capacity, 2), np.float32)
        self.r = np.zeros((capacity, 1), np.float32)
        self.s2 = np.zeros((capacity, 2), np.float32)
        self.d = np.zeros((capacity, 1), np.float32)
        self.n, self.i, self.capacity = 0, 0, capacity

    def add(self, s, a, r, s2, terminated):
        self.s[self.i], self.a[self.i], self.r[self.i] = s, a, r
        self.s2[self.i], self.d[self.i] = s2, float(terminated)
        self.i = (self.i + 1) % self.capacity
        self.n = min(self.n + 1, self.capacity)

    def sample(self, k: int, rng: np.random.Generator):
        idx = rng.integers(0, self.n, k)
        return [torch.from_numpy(x[idx]) for x in (self.s, self.a, self.r, self.s2, self.d)]


def main():
    a = parse_args()
    random.seed(a.seed)
    np.random.seed(a.seed)
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(a.seed)

    env = gym.make("mdn_priors/Pothole-v0")
    domain = env.unwrapped.domain
    lo, hi = domain.bounds
    mid, half = (hi + lo) / 2, (hi - lo) / 2

    def scale(state):  # what the networks see: the state scaled by the box to [-1, 1]^2
        return ((np.asarray(state) - mid) / half).astype(np.float32)

    prior = mdn_priors.Prior.load(a.prior, domain=domain) if a.prior else None

    actor, critic = Actor(a), Critic(a)
    actor_target, critic_target = Actor(a), Critic(a)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    actor_opt = torch.optim.Adam(actor.parameters(), lr=a.actor_lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=a.critic_lr)
    replay = Replay(a.buffer_size)

    episodes, explored_states = [], []
    updates, transitions, start = 0, 0, time.perf_counter()
    for k in range(1, a.episodes + 1):
        eps = episode_eps(k, a.episodes, a.eps_start)
        e = dict(episode=k, length=0, collisions=0, pothole_visits=0, safety=0,
                 explore_steps=0, explore_safety=0, eps=eps, policy_version=updates,
                 prior_version=prior.version if (prior and a.method == "cap") else 0)
        ret = 0.0
        state, _ = env.reset(seed=a.seed if k == 1 else None)
        done = False
        while not done:
            # Act: with probability eps explore (the prior's sample, or uniform), else mu(s).
            explored = rng.random() < eps
            if explored and a.method == "cap":
                action = prior.sample(state[None], seed=int(rng.integers(2**63)))[0]
            elif explored:
                action = rng.uniform(-1.0, 1.0, 2)
            else:
                with torch.no_grad():
                    action = actor(torch.from_numpy(scale(state))[None])[0].numpy()
            action = np.clip(action, -1.0, 1.0)
            if explored:
                explored_states.append(state)

            # Step, and keep the episode's counts.
            next_state, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            ret += reward
            e["length"] += 1
            e["collisions"] += int(info["collision"])
            e["pothole_visits"] += int(info["pothole_visit"])
            e["safety"] += info["safety"]
            e["explore_steps"] += int(explored)
            e["explore_safety"] += info["safety"] if explored else 0

            # Store; bootstrap through a truncation, not through the goal (terminated).
            replay.add(scale(state), action, reward, scale(next_state), terminated)
            transitions += 1
            state = next_state

            # Train: one update per step once warmup transitions are stored.
            if transitions < a.warmup:
                continue
            s, act, r, s2, d = replay.sample(a.batch_size, rng)
            with torch.no_grad():
                target = r + a.gamma * (1 - d) * critic_target(s2, actor_target(s2))
            critic_loss = F.mse_loss(critic(s, act), target)
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
            actor_loss = -critic(s, actor(s)).mean()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            with torch.no_grad():
                for net, tgt in ((actor, actor_target), (critic, critic_target)):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.mul_(1 - a.tau).add_(a.tau * p)
            updates += 1

        e.update({"return": ret, "reached_goal": int(info["goal_reached"]),
                  "wall_s": time.perf_counter() - start})
        episodes.append(e)
        if k % 20 == 0 or k == a.episodes:
            last = episodes[-20:]
            print(f"episode {k}: eps {eps:.3f}, return {ret:.1f}, goal in "
                  f"{sum(x['reached_goal'] for x in last)}/{len(last)} of the last episodes")

    summary = write_run(a.out, episodes, domain, a.method, a.seed, updates=updates,
                        transitions=transitions, wall_s=time.perf_counter() - start,
                        explored_states=np.array(explored_states), measure=prior)
    print(f"{a.out}/episodes.csv: asymptotic return {summary['asymptotic']:.1f}, goal in "
          f"{summary['goal_frac_last20']:.2f} of the last 20 episodes, "
          f"safety count {summary['total_safety']}")


if __name__ == "__main__":
    main()
