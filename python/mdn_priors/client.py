"""A running fleet's prior from Python (python/src/client.rs; docs/python.md, "PriorClient")."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _arrays, _native

#: The actor id a client's wake-ups are routed by when none is given: the last of the fleet's
#: id range (common/ipc/src/fleet.rs MAX_ACTORS), which no actor of a smaller fleet has.
DEFAULT_CLIENT_ID = 1023


class PriorClient:
    """Asks fleet ``fleet``'s ``prior serve`` for samples over the fleet's iceoryx2 channels,
    as its actors do (the library's own client, common/ipc/src/prior.rs).

    ``domain`` is the environment the caller acts in (``"cross"``, ``"pothole"``, a domain
    file or a :class:`mdn_priors.Domain`): a fleet whose prior serves a model trained for
    another environment is refused, as an actor refuses it. The constructor asks once and
    raises ``TimeoutError`` when no prior answers within ``connect_timeout_s`` (an unknown
    fleet, or one without a running ``prior serve``) and ``RuntimeError`` for a prior of
    another domain. Every later request that gets no answer within ``timeout_s`` (the prior
    stopped, stalled or went) raises ``TimeoutError``; the wait releases the GIL.

    ``sample(states, seed=None, goals=None)`` is :meth:`mdn_priors.Prior.sample`'s: the same
    model and seed give the same actions. Use a client from the thread that made it.
    """

    def __init__(self, fleet: str, domain: Any, *, timeout_s: float = 0.2,
                 connect_timeout_s: float = 5.0, client_id: int = DEFAULT_CLIENT_ID) -> None:
        if not isinstance(domain, _native.Domain):
            domain = _native.Domain(str(domain))
        self._c = _native.PriorClient(str(fleet), domain, float(timeout_s),
                                      float(connect_timeout_s), int(client_id))

    def sample(self, states: Any, seed: int | None = None, goals: Any = None) -> np.ndarray:
        s = _arrays.pairs("states", states)
        if seed is not None:
            seed = int(seed)
            if not 0 <= seed < 2**64:
                raise ValueError(f"seed {seed} must be in 0 .. 2**64 - 1")
        g = None if goals is None else _arrays.pairs("goals", goals, len(s))
        return self._c.sample(s, seed, g)

    @property
    def fleet(self) -> str:
        return self._c.fleet

    @property
    def domain(self) -> Any:
        return self._c.domain

    @property
    def timeout_s(self) -> float:
        return self._c.timeout_s

    @property
    def goal_conditioned(self) -> bool:
        """Whether the served model is goal-conditioned (then ``goals=None`` asks toward the
        domain's target goal, as :meth:`Prior.sample` does)."""
        return self._c.goal_conditioned

    @property
    def version(self) -> int:
        """The served model's version (``PriorModel::version``) of the last answer."""
        return self._c.version

    def __repr__(self) -> str:
        return repr(self._c)
