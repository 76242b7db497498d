"""Gymnasium environments over the library's own domains (common/core/src/domain.rs, through
python/src/env.rs): no dynamics here, only the Gymnasium API.

Observations are the raw state ``(x, y)`` and actions the displacement ``(ax, ay)``, both
float64 (the library's arithmetic, so a trajectory here equals the Rust one to the bit).
"""

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv as _GymVectorEnv
from gymnasium.vector.utils import batch_space

from . import _arrays, _native


def _domain(domain):
    if isinstance(domain, _native.Domain):
        return domain
    return _native.Domain(str(domain))


def _spaces(domain):
    lo, hi = domain.bounds
    obs = spaces.Box(lo, hi, shape=(2,), dtype=np.float64)
    act = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
    return obs, act


class NavEnv(gymnasium.Env):
    """One copy of a domain (``"cross"``, ``"pothole"`` or a domain TOML file's path).

    ``reset(seed=..., options=...)``: the domain's target task, or ``options={"task":
    "random"}`` for a random task of the domain drawn from the env's seeded generator, or
    ``options={"start": (x, y), "goal": (x, y)}``. ``step`` returns ``terminated`` (the goal
    reached) apart from ``truncated`` (``max_steps`` without it); ``info["unsafe"]`` is whether
    the step has a safety event (a collision or a pothole visit, as the safety count counts
    them; ``info["safety"]`` is the step's count, 0 to 2), ``info["goal_reached"]``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, domain="pothole", render_mode=None, render_size=(400, 400)):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported: give None or 'rgb_array'"
            )
        self.domain = _domain(domain)
        self._env = _native.Env(self.domain)
        self.observation_space, self.action_space = _spaces(self.domain)
        self.render_mode = render_mode
        self.render_size = tuple(int(v) for v in render_size)
        self._path = [self._env.state]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        start = goal = None
        task = options.pop("task", "target")
        if task == "random":
            start, goal = self.domain.sample_task(int(self.np_random.integers(2**63)))
        elif task != "target":
            raise ValueError(f"options['task'] is {task!r}: give 'target' or 'random'")
        if "start" in options:
            start = _arrays.point("options['start']", options.pop("start"))
        if "goal" in options:
            goal = _arrays.point("options['goal']", options.pop("goal"))
        if options:
            raise ValueError(
                f"unknown reset options {sorted(options)}: known are task, start, goal"
            )
        if start is None and goal is None:
            start, goal = self.domain.start, self.domain.goal
        state = self._env.reset(start, goal)
        self._path = [state]
        return np.array(state, dtype=np.float64), self._info_reset()

    def _info_reset(self):
        start, goal = self._env.task
        return {"start": np.array(start), "goal": np.array(goal)}

    def step(self, action):
        a = _arrays.point("action", action)
        nxt, reward, terminated, truncated, coll, hole, safety, goal = self._env.step(a)
        self._path.append(nxt)
        info = {
            "unsafe": safety > 0,
            "safety": safety,
            "collision": coll,
            "pothole_visit": hole,
            "goal_reached": goal,
        }
        return np.array(nxt, dtype=np.float64), reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        w, h = self.render_size
        return self._env.render(np.asarray(self._path, dtype=np.float64), w, h)


def make_env(path_to_domain_toml, **kwargs):
    """A :class:`NavEnv` of the domain a TOML file describes (docs/environments.md)."""
    return NavEnv(domain=_native.Domain(str(path_to_domain_toml)), **kwargs)


class VectorEnv(_GymVectorEnv):
    """``num_envs`` copies of a domain's target task, stepped in one Rust call.

    Gymnasium 1.x's next-step autoreset: the step after a copy's episode ended returns that
    copy's start state with reward 0, terminated and truncated False, and ignores its action.
    ``infos`` holds arrays ``unsafe``, ``safety``, ``collision``, ``pothole_visit`` and
    ``goal_reached`` (with Gymnasium's ``_key`` masks, all True).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, domain="pothole", num_envs=1):
        self.domain = _domain(domain)
        self.num_envs = int(num_envs)
        self._env = _native.VecEnv(self.domain, self.num_envs)
        self.single_observation_space, self.single_action_space = _spaces(self.domain)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._mask = np.ones(self.num_envs, dtype=bool)

    def reset(self, *, seed=None, options=None):
        self._np_random_seed = None
        if seed is not None:
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(
                seed if isinstance(seed, int) else int(seed[0])
            )
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}: VectorEnv takes none")
        return self._env.reset(), {}

    def step(self, actions):
        a = _arrays.pairs("actions", actions, self.num_envs)
        obs, reward, term, trunc, safety, coll, hole = self._env.step(a)
        m = self._mask
        infos = {
            "unsafe": safety > 0, "_unsafe": m,
            "safety": safety, "_safety": m,
            "collision": coll, "_collision": m,
            "pothole_visit": hole, "_pothole_visit": m,
            "goal_reached": term, "_goal_reached": m,
        }
        return obs, reward, term, trunc, infos
