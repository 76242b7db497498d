"""A Python-trained run in the project's files (docs/design.md "Files"), through the library:
``learner``'s eps schedule, and ``episodes.csv`` plus ``summary.json`` written by its own
writer and metrics (python/src/run.rs), so ``learner report`` aggregates the run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import _arrays, _native

#: The columns a run's episode carries (``episodes.csv``'s, docs/design.md).
EPISODE_FIELDS = ("actor", "episode", "return", "length", "collisions", "pothole_visits",
                  "safety", "explore_steps", "explore_safety", "reached_goal", "eps",
                  "policy_version", "wall_s", "prior_version", "incarnation")


def episode_eps(k: int, total_episodes: int, eps_start: float = 0.6) -> float:
    """eps of the ``k``-th episode (1-based) of a run of ``total_episodes``, as ``learner``
    schedules it: ``eps_start * (1 - (k-1)/(total-1))``, rounded through float32, 0 past the
    last episode (``common::train::episode_eps``)."""
    return _native.episode_eps(int(k), int(total_episodes), float(eps_start))


def write_run(out: str | Path, episodes: Sequence[dict[str, Any]], domain: Any, method: str,
              seed: int, *, arm: str | None = None, updates: int = 0, transitions: int = 0,
              wall_s: float = 0.0, explored_states: Any = None, measure: Any = None
              ) -> dict[str, Any]:
    """Writes ``out/episodes.csv`` (one row per episode, in order: each a dict with the
    :data:`EPISODE_FIELDS`; ``actor``, ``prior_version`` and ``incarnation`` default to 0) and
    ``out/summary.json``; returns the summary. ``method`` is ``cap`` or ``ddpg``, ``arm`` the
    report's group (the method when not given); ``explored_states`` (n, 2) the raw states of
    the exploratory steps and ``measure`` a :class:`mdn_priors.Prior` give the paired
    exploration metric, as ``learner --prior`` does."""
    rows = []
    for i, e in enumerate(episodes):
        row = {"actor": 0, "prior_version": 0, "incarnation": 0, **e}
        missing = [f for f in EPISODE_FIELDS if f not in row]
        if missing:
            raise ValueError(f"episode {i} has no {', '.join(missing)}: give every column of "
                             f"episodes.csv ({', '.join(EPISODE_FIELDS)})")
        rows.append({f: row[f] for f in EPISODE_FIELDS})
    states = (np.zeros((0, 2)) if explored_states is None or len(explored_states) == 0
              else _arrays.pairs("explored_states", explored_states))
    if not isinstance(domain, _native.Domain):
        domain = _native.Domain(str(domain))
    text = _native.write_run(str(out), json.dumps(rows), domain, str(method),
                             str(arm or method), int(seed), int(updates), int(transitions),
                             float(wall_s), states, None if measure is None else measure._p)
    return json.loads(text)
