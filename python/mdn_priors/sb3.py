"""DDPG-CAP for Stable-Baselines3 (docs/python.md, "Stable-Baselines3").

:class:`CapDDPG` and :class:`CapTD3` are SB3's ``DDPG`` and ``TD3`` whose exploration is the
method's (common/core/src/explore.rs): at every step, with probability eps a sample of the prior at
the current state, otherwise the policy's action; eps decays linearly from ``eps_start`` (0.6)
to 0 over the run's ``total_episodes`` as ``learner`` schedules it
(``common::train::episode_eps``: episode ``k`` of ``n`` gets ``eps_start * (1 - (k-1)/(n-1))``,
rounded through float32). The warm-up steps (``learning_starts``) explore the same way: the
method has no separate uniform warm-up. :class:`EpsUniformDDPG` and :class:`EpsUniformTD3` are
the method's baseline: the same schedule with actions uniform in the action box.

:class:`EpisodesCsv` is a callback that writes the run's ``episodes.csv`` and ``summary.json``
in the project's format (docs/design.md), so ``learner report`` aggregates SB3 runs beside
``learner --solo``'s.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.utils import update_learning_rate

from . import _native
from .prior import Prior
from .runs import episode_eps, write_run

__all__ = [
    "CapDDPG",
    "CapTD3",
    "EpsUniformDDPG",
    "EpsUniformTD3",
    "EpisodesCsv",
    "episode_eps",
    "ScaledObservation",
]

StatesFn = Callable[[np.ndarray], np.ndarray]


class _EpsExploration:
    """The method's eps-greedy exploration as SB3's ``_sample_action``; mixed into an
    off-policy algorithm before it (``class CapDDPG(_EpsExploration, DDPG)``)."""

    _explore_with_prior: bool

    def _init_exploration(
        self,
        prior: Prior | None,
        eps_start: float,
        total_episodes: int,
        prior_states: StatesFn | None,
        critic_learning_rate: float | None,
    ) -> None:
        if self._explore_with_prior and not callable(getattr(prior, "sample", None)):
            raise TypeError(
                f"{type(self).__name__} needs prior=mdn_priors.Prior (Prior.load(path)) or a "
                f"mdn_priors.PriorClient, got {prior!r}"
            )
        if not self._explore_with_prior and prior is not None:
            raise ValueError(
                f"{type(self).__name__} explores uniformly and takes no prior: use CapDDPG / CapTD3"
            )
        if not 0.0 <= float(eps_start) <= 1.0:
            raise ValueError(f"eps_start {eps_start} must be in [0, 1]")
        if int(total_episodes) < 1:
            raise ValueError(f"total_episodes {total_episodes} must be at least 1")
        self.prior = prior
        self.eps_start = float(eps_start)
        self.total_episodes = int(total_episodes)
        self.prior_states = prior_states
        self.critic_learning_rate = critic_learning_rate
        self._eps_rng: np.random.Generator | None = None
        #: Which environments' last action was exploratory (a prior sample or uniform).
        self.last_explored = np.zeros(0, dtype=bool)

    def current_eps(self) -> float:
        """eps of the episode under way: the run's ``_episode_num + 1``-th (exact for one
        environment; with several, all copies use the next episode's number)."""
        return episode_eps(self._episode_num + 1, self.total_episodes, self.eps_start)

    def _exploratory_actions(self, obs: np.ndarray) -> np.ndarray:
        """Exploratory actions in the action space's units, one per row of ``obs``."""
        assert self._eps_rng is not None
        n = len(obs)
        if not self._explore_with_prior:
            return self.policy.unscale_action(self._eps_rng.uniform(-1.0, 1.0, (n, 2)))
        states = obs if self.prior_states is None else self.prior_states(obs)
        seed = int(self._eps_rng.integers(2**63))
        actions = np.asarray(self.prior.sample(states, seed=seed), dtype=np.float64)
        return np.clip(actions, self.action_space.low, self.action_space.high)

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """With probability eps the explorer's action, else the policy's (with
        ``action_noise`` when given; the method uses none). ``learning_starts`` is ignored:
        the warm-up steps explore as every other step."""
        if self._eps_rng is None:
            self._eps_rng = np.random.default_rng(self.seed)
        assert self._last_obs is not None, "self._last_obs was not set"
        greedy, _ = self.predict(self._last_obs, deterministic=True)
        scaled = self.policy.scale_action(np.asarray(greedy, dtype=np.float64).reshape(n_envs, -1))
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        explored = self._eps_rng.random(n_envs) < self.current_eps()
        if explored.any():
            obs = np.asarray(self._last_obs, dtype=np.float64).reshape(n_envs, -1)
            scaled[explored] = self.policy.scale_action(self._exploratory_actions(obs[explored]))
        self.last_explored = explored
        return self.policy.unscale_action(scaled), scaled

    def _update_learning_rate(self, optimizers: Any) -> None:
        # SB3 sets one rate on both optimisers; the method's critic learns 10x faster.
        if self.critic_learning_rate is None:
            return super()._update_learning_rate(optimizers)  # type: ignore[misc]
        super()._update_learning_rate(self.actor.optimizer)  # type: ignore[misc]
        update_learning_rate(self.critic.optimizer, self.critic_learning_rate)


def _make(name: str, base: type, with_prior: bool, doc: str) -> type:
    def __init__(
        self,
        policy: Any,
        env: Any,
        prior: Prior | None = None,
        eps_start: float = 0.6,
        total_episodes: int = 200,
        prior_states: StatesFn | None = None,
        critic_learning_rate: float | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        base.__init__(self, policy, env, _init_setup_model=False, **kwargs)
        self._init_exploration(prior, eps_start, total_episodes, prior_states,
                               critic_learning_rate)
        if _init_setup_model:
            self._setup_model()

    cls = type(name, (_EpsExploration, base),
               {"__init__": __init__, "__doc__": doc, "_explore_with_prior": with_prior})
    cls.__module__ = __name__
    return cls


_ARGS = """
    ``policy, env`` and every other keyword as SB3's {base} (``learning_rate`` is the actor's,
    and the critic's too unless ``critic_learning_rate`` is given). ``eps_start`` (0.6) decays to 0
    over ``total_episodes`` (200): stop ``learn`` after that many episodes
    (``StopTrainingOnMaxEpisodes``). ``prior_states`` maps a batch of observations to the
    prior's raw states when the observations are transformed (:class:`ScaledObservation`'s
    ``states``); identity when not given.
"""

CapDDPG = _make("CapDDPG", DDPG, True, """SB3 DDPG exploring with DDPG-CAP: with probability
    eps a sample of ``prior`` (an :class:`mdn_priors.Prior` or :class:`mdn_priors.PriorClient`)
    at the current state, else the policy's action.
""" + _ARGS.format(base="DDPG"))
CapTD3 = _make("CapTD3", TD3, True, """SB3 TD3 exploring with DDPG-CAP (as :class:`CapDDPG`).
""" + _ARGS.format(base="TD3"))
EpsUniformDDPG = _make("EpsUniformDDPG", DDPG, False, """SB3 DDPG with the method's baseline
    exploration: with probability eps an action uniform in the action box, else the policy's.
""" + _ARGS.format(base="DDPG"))
EpsUniformTD3 = _make("EpsUniformTD3", TD3, False, """SB3 TD3 with the method's baseline
    exploration (as :class:`EpsUniformDDPG`).
""" + _ARGS.format(base="TD3"))


class ScaledObservation:
    """What ``learner``'s networks see: the state scaled by the domain's box to ``[-1, 1]^2``
    (``Domain::scale_state``). ``wrap(env)`` gives the Gymnasium wrapper; ``states(obs)``
    maps scaled observations back to the raw states the prior takes."""

    def __init__(self, domain: Any) -> None:
        if not isinstance(domain, _native.Domain):
            domain = _native.Domain(str(domain))
        lo, hi = domain.bounds
        self.mid = (np.asarray(hi, dtype=np.float64) + np.asarray(lo, dtype=np.float64)) / 2
        self.half = (np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)) / 2

    def wrap(self, env: Any) -> Any:
        import gymnasium
        from gymnasium import spaces

        space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        return gymnasium.wrappers.TransformObservation(
            env, lambda s: ((np.asarray(s) - self.mid) / self.half).astype(np.float32), space
        )

    def states(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float64) * self.half + self.mid


class EpisodesCsv(BaseCallback):
    """Writes ``out/episodes.csv`` (a row per finished episode, the columns of docs/design.md)
    and, when training ends, ``out/summary.json`` computed by the library
    (``common::train::Summary``), so ``learner report --runs out`` takes the run.

    For a model of this module on a :class:`mdn_priors.NavEnv` (its ``info`` gives the safety
    counts); ``domain``, ``method`` (``cap`` or ``ddpg``), ``arm`` and ``seed`` label the run;
    ``measure`` (a :class:`Prior`) gives the paired exploration metric at the explored states.
    """

    def __init__(self, out: str | Path, domain: Any, method: str, seed: int,
                 arm: str | None = None, measure: Prior | None = None,
                 prior_states: StatesFn | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        if method not in ("cap", "ddpg"):
            raise ValueError(f"method {method!r}: give 'cap' or 'ddpg'")
        self.out = Path(out)
        self.domain = domain if isinstance(domain, _native.Domain) else _native.Domain(str(domain))
        self.method, self.arm, self.seed = method, arm or method, int(seed)
        self.measure, self.prior_states = measure, prior_states
        self.episodes: list[dict[str, Any]] = []
        self.explored_states: list[np.ndarray] = []

    def _blank(self) -> dict[str, Any]:
        return {"actor": 0, "return": 0.0, "length": 0, "collisions": 0, "pothole_visits": 0, "safety": 0,
                "explore_steps": 0, "explore_safety": 0,
                "prior_version": int(getattr(self.model.prior, "version", 0) or 0)}

    def _on_training_start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self._t0 = time.perf_counter()
        self._open = [self._blank() for _ in range(self.training_env.num_envs)]

    def _on_step(self) -> bool:
        explored = self.model.last_explored
        obs = np.asarray(self.model._last_obs, dtype=np.float64)
        if explored.any():
            states = obs[explored] if self.prior_states is None else self.prior_states(obs[explored])
            self.explored_states.append(states)
        for i, (info, r, done) in enumerate(zip(self.locals["infos"], self.locals["rewards"],
                                                self.locals["dones"])):
            e = self._open[i]
            if e["length"] == 0:
                # what this first step was chosen with (SB3 counts the episode once it ends)
                e["eps"] = float(self.model.current_eps())
                e["policy_version"] = int(self.model._n_updates)
            e["return"] += float(r)
            e["length"] += 1
            e["collisions"] += int(info["collision"])
            e["pothole_visits"] += int(info["pothole_visit"])
            e["safety"] += int(info["safety"])
            if explored[i]:
                e["explore_steps"] += 1
                e["explore_safety"] += int(info["safety"])
            if done:
                e["reached_goal"] = int(info["goal_reached"])
                e["episode"] = len(self.episodes) + 1
                e["wall_s"] = time.perf_counter() - self._t0
                self.episodes.append(e)
                self._open[i] = self._blank()
                if self.verbose and len(self.episodes) % 20 == 0:
                    last = self.episodes[-20:]
                    print(f"episode {len(self.episodes)}: eps {e['eps']:.3f}, goal in "
                          f"{sum(x['reached_goal'] for x in last)}/20 of the last 20", flush=True)
        return True

    def _on_training_end(self) -> None:
        self.summary = write_run(
            self.out, self.episodes, self.domain, self.method, self.seed, arm=self.arm,
            updates=self.model._n_updates, transitions=self.model.num_timesteps,
            wall_s=time.perf_counter() - self._t0,
            explored_states=np.concatenate(self.explored_states) if self.explored_states else None,
            measure=self.measure,
        )


# ---------------------------------------------------------------------------------------------
# The method's hyper-parameters in SB3, and one run (scripts/sb3_cap.sh)
# ---------------------------------------------------------------------------------------------

#: ``learner``'s DDPG (common/core/src/ddpg.rs ``DdpgConfig::default`` and ``TrainConfig::new``) as SB3
#: keywords; what SB3 cannot express is listed in docs/python.md ("Differences").
METHOD_KWARGS: dict[str, Any] = {
    "learning_rate": 1e-4,          # actor_lr
    "critic_learning_rate": 1e-3,   # critic_lr
    "gamma": 0.99,
    "tau": 0.01,
    "batch_size": 64,
    "buffer_size": 1_000_000,
    # the learner updates once 256 transitions are stored; SB3 trains once num_timesteps
    # exceeds learning_starts
    "learning_starts": 255,
    "train_freq": 1,
    "gradient_steps": 1,
    "action_noise": None,
    "policy_kwargs": {"net_arch": [64, 64]},  # ReLU hidden, tanh output: SB3's defaults
}


def init_like_the_method(model: Any, final_bound: float = 3e-3) -> None:
    """The method's initialisation (common/nn/src/lib.rs ``Mlp::init_ddpg``): both final layers
    ``U(+-final_bound)``; the hidden layers' ``U(+-1/sqrt(fan_in))`` is PyTorch's default.
    The targets are copied from the networks again."""
    import torch as th

    with th.no_grad():
        for net in (model.actor.mu, model.critic.qf0):
            last = [m for m in net if isinstance(m, th.nn.Linear)][-1]
            last.weight.uniform_(-final_bound, final_bound)
            last.bias.uniform_(-final_bound, final_bound)
    model.actor_target.load_state_dict(model.actor.state_dict())
    model.critic_target.load_state_dict(model.critic.state_dict())


def run(out: str | Path, method: str, seed: int, episodes: int = 200, domain: str = "pothole",
        prior_path: str | Path | None = None, algo: str = "ddpg") -> dict[str, Any]:
    """One SB3 run of the method's protocol: ``CapDDPG`` (method ``cap``) or ``EpsUniformDDPG``
    (``ddpg``) on ``domain``'s target task for ``episodes`` episodes with the method's
    hyper-parameters, single-threaded; writes ``out/episodes.csv`` and ``out/summary.json``
    and returns the summary. ``prior_path`` is the prior (``cap``) and, for both, the one the
    paired exploration metric measures, as ``learner --solo --prior`` does."""
    import torch as th
    from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

    from .envs import NavEnv

    th.set_num_threads(1)
    prior = None if prior_path is None else Prior.load(prior_path, domain=domain)
    if method == "cap" and prior is None:
        raise ValueError("method cap needs a prior: give --prior prior.bin")
    env_domain = _native.Domain(str(domain))
    scale = ScaledObservation(env_domain)
    env = scale.wrap(NavEnv(env_domain))
    classes = {("ddpg", "cap"): CapDDPG, ("ddpg", "ddpg"): EpsUniformDDPG,
               ("td3", "cap"): CapTD3, ("td3", "ddpg"): EpsUniformTD3}
    if (algo, method) not in classes:
        raise ValueError(f"algo {algo!r} / method {method!r}: give ddpg or td3, and cap or ddpg")
    kwargs = dict(METHOD_KWARGS)
    if method == "cap":
        kwargs["prior"] = prior
    model = classes[(algo, method)]("MlpPolicy", env, total_episodes=episodes, seed=seed,
                                    prior_states=scale.states, device="cpu", **kwargs)
    init_like_the_method(model)
    log = EpisodesCsv(out, env_domain, method, seed, arm=method, measure=prior,
                      prior_states=scale.states, verbose=1)
    model.learn(total_timesteps=episodes * env_domain.max_steps,
                callback=CallbackList([log, StopTrainingOnMaxEpisodes(episodes)]))
    return log.summary


def main(argv: list[str] | None = None) -> None:
    """``python -m mdn_priors.sb3 --method cap --prior P --seed S --out DIR``: one run."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m mdn_priors.sb3", description=run.__doc__)
    p.add_argument("--method", choices=["cap", "ddpg"], required=True)
    p.add_argument("--algo", choices=["ddpg", "td3"], default="ddpg")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--domain", default="pothole")
    p.add_argument("--prior", default=None)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    s = run(a.out, a.method, a.seed, a.episodes, a.domain, a.prior, a.algo)
    print(json.dumps({k: s[k] for k in ("method", "seed", "episodes", "asymptotic",
                                        "goal_frac_last20", "total_safety", "wall_s")}))


if __name__ == "__main__":
    main()
