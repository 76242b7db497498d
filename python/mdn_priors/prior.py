"""The mixture density network action prior (common/core/src/prior_model.rs, through
python/src/prior.rs) as numpy calls, and its trainer (common/src/prior_train.rs)."""

import json

import numpy as np

from . import _arrays, _native


def _native_attribute(name):
    """A read-only property: the native model's attribute ``name``."""
    return property(lambda self: getattr(self._p, name))


class Prior:
    """A trained prior: ``Prior.load(path)``.

    ``sample(states, seed=None, goals=None)`` draws one action per state (n x 2 -> n x 2, in
    ``[-1, 1]^2``), the same draws as ``prior sample --seed S`` on the same states;
    ``log_prob(states, actions)``; ``mixture(states)`` gives the weights (n x K), means
    (n x K x 2) and covariances (n x K x 2 x 2). ``goals`` (n x 2) only for a goal-conditioned
    prior; without them it is asked toward its domain's target goal, as ``prior sample`` does.
    A portable prior (``prior train --perception``) takes positions too and computes their
    perception features itself. A gated prior (``prior train --gate``, docs/portable.md)
    samples through its gate w(s), as ``prior sample`` and the fleet do; its ``log_prob`` and
    ``mixture`` are its network's, without the gate.
    """

    def __init__(self, native):
        self._p = native

    @classmethod
    def load(cls, path, domain=None):
        """Reads a model file; with ``domain`` refuses a prior of another environment."""
        if domain is not None and not isinstance(domain, _native.Domain):
            domain = _native.Domain(str(domain))
        return cls(_native.Prior.load(str(path), domain))

    def save(self, path):
        self._p.save(str(path))

    def to_bytes(self):
        """The model file's bytes (what ``save`` writes)."""
        return self._p.to_bytes()

    domain = _native_attribute("domain")
    goal_conditioned = _native_attribute("goal_conditioned")
    components = _native_attribute("components")
    version = _native_attribute("version")

    @property
    def train_info(self):
        """How it was trained (seed, split sizes, epochs, NLLs, ``wall_s``...)."""
        return json.loads(self._p.train_info_json)

    def with_wall_time(self, seconds):
        """This model with its recorded training wall time set to ``seconds``: the one field
        in which two trainings on the same data and seed differ."""
        return Prior(self._p.with_wall_time(float(seconds)))

    def _goals(self, goals, n):
        return None if goals is None else _arrays.pairs("goals", goals, n)

    def sample(self, states, seed=None, goals=None):
        s = _arrays.pairs("states", states)
        if seed is not None:
            seed = int(seed)
            if not 0 <= seed < 2**64:
                raise ValueError(f"seed {seed} must be in 0 .. 2**64 - 1")
        return self._p.sample(s, seed, self._goals(goals, len(s)))

    def log_prob(self, states, actions, goals=None):
        s = _arrays.pairs("states", states)
        a = _arrays.pairs("actions", actions, len(s))
        return self._p.log_prob(s, a, self._goals(goals, len(s)))

    def mixture(self, states, goals=None):
        s = _arrays.pairs("states", states)
        return self._p.mixture(s, self._goals(goals, len(s)))

    def __repr__(self):
        return repr(self._p)


def train_prior(states, actions, domain, components, *, tasks=None, goals=None,
                name="arrays", **options):
    """Trains a prior with ``prior train``'s trainer and options (``epochs``, ``seed``,
    ``restarts``, ``layers``, ``width``, ``lr``, ... as its flags, ``-`` written ``_``).

    ``tasks`` (n,) gives each pair's task (trajectory) id, 0 when not given (the split puts
    whole tasks on one side); ``goals`` (n x 2) each pair's goal, for ``goal_conditioned=True``;
    ``name`` is recorded as the data's file name. The same numbers, name, options and seed give
    the same model file as ``prior train --data NAME`` but for the recorded wall time
    (:meth:`Prior.with_wall_time`).
    """
    s = _arrays.pairs("states", states)
    n = len(s)
    a = _arrays.pairs("actions", actions, n)
    t = None if tasks is None else _arrays.ids("tasks", tasks, n)
    g = None if goals is None else _arrays.pairs("goals", goals, n)
    if isinstance(components, bool) or not isinstance(components, (int, np.integer)):
        raise TypeError(f"components must be an integer, got {components!r}")
    options["components"] = int(components)
    if not isinstance(domain, _native.Domain):
        domain = _native.Domain(str(domain))
    return Prior(_native.train_prior(s, a, domain, json.dumps(options), t, g, str(name)))
