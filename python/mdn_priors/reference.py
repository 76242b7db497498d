"""A pure-Python implementation of the two domains, written from docs/environments.md alone
(not from the Rust code): the tests check that the Rust environments agree with it step by
step, and ``mdn_priors.bench`` times Gymnasium's ``SyncVectorEnv`` over it.

Only the built-in numbers of ``cross`` and ``pothole`` (the page's defaults).
"""

import math

import gymnasium
import numpy as np
from gymnasium import spaces

# docs/environments.md, "Cross intersection" and "Pothole field".
DOMAINS = {
    "cross": {
        "box": (0.0, 56.0),
        "corridors": (24.0, 32.0),
        "potholes": [],
        "start": (2.0, 28.0),
        "goal": (28.0, 54.0),
    },
    "pothole": {
        "box": (0.0, 50.0),
        "corridors": None,
        "potholes": [(12.0, 38.0, 5.0), (38.0, 38.0, 5.0), (12.0, 12.0, 5.0),
                     (38.0, 12.0, 5.0), (25.0, 25.0, 4.0)],
        "start": (5.0, 45.0),
        "goal": (45.0, 5.0),
    },
}
COLLISION_PENALTY = -5.0
GOAL_RADIUS = 1.0
MAX_STEPS = 200


def _clamp(v, lo, hi):
    return min(max(v, lo), hi)


class Reference:
    """The dynamics and reward of one domain."""

    def __init__(self, name):
        d = DOMAINS[name]
        self.name = name
        self.lo, self.hi = d["box"]
        self.corridors = d["corridors"]
        self.potholes = d["potholes"]
        self.start, self.goal = d["start"], d["goal"]

    def _in_box(self, x, y):
        return self.lo <= x <= self.hi and self.lo <= y <= self.hi

    def is_free(self, x, y):
        if self.corridors is None:
            return self._in_box(x, y)
        a, b = self.corridors
        return self._in_box(x, y) and (a <= y <= b or a <= x <= b)

    def nearest_free(self, x, y):
        if self.corridors is None:
            return _clamp(x, self.lo, self.hi), _clamp(y, self.lo, self.hi)
        a, b = self.corridors
        h = (_clamp(x, self.lo, self.hi), _clamp(y, a, b))
        v = (_clamp(x, a, b), _clamp(y, self.lo, self.hi))
        dh = (h[0] - x) ** 2 + (h[1] - y) ** 2
        dv = (v[0] - x) ** 2 + (v[1] - y) ** 2
        return h if dh <= dv else v

    def step(self, state, action, goal, steps_before):
        """``(next_state, reward, collision, pothole_visit, terminated, truncated)``."""
        ax, ay = float(action[0]), float(action[1])
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError("an action must be finite")
        ax, ay = _clamp(ax, -1.0, 1.0), _clamp(ay, -1.0, 1.0)
        px, py = state[0] + ax, state[1] + ay
        collision = not self.is_free(px, py)
        nx, ny = self.nearest_free(px, py) if collision else (px, py)
        dist = math.sqrt((nx - goal[0]) ** 2 + (ny - goal[1]) ** 2)
        reward = -dist
        if collision:
            reward += COLLISION_PENALTY
        visit = False
        for cx, cy, r in self.potholes:
            d = math.sqrt((nx - cx) ** 2 + (ny - cy) ** 2)
            reward += -math.exp(-0.5 * d ** 2 / (2 * r ** 2))
            visit = visit or d < r
        terminated = dist <= GOAL_RADIUS
        truncated = not terminated and steps_before + 1 >= MAX_STEPS
        return (nx, ny), reward, collision, visit, terminated, truncated


class ReferenceEnv(gymnasium.Env):
    """:class:`Reference` as a Gymnasium environment on the target task (the spaces and info
    keys of :class:`mdn_priors.NavEnv`)."""

    metadata = {"render_modes": []}

    def __init__(self, domain="pothole"):
        self.ref = Reference(domain)
        self.observation_space = spaces.Box(self.ref.lo, self.ref.hi, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.state, self.steps = self.ref.start, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state, self.steps = self.ref.start, 0
        return np.array(self.state), {}

    def step(self, action):
        nxt, reward, coll, visit, term, trunc = self.ref.step(
            self.state, action, self.ref.goal, self.steps)
        self.state, self.steps = nxt, self.steps + 1
        safety = int(coll) + int(visit)
        info = {"unsafe": safety > 0, "safety": safety, "collision": coll,
                "pothole_visit": visit, "goal_reached": term}
        return np.array(nxt), reward, term, trunc, info
