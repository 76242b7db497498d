"""``python -m mdn_priors.bench``: one JSON line of speeds, measured in this one process.

- ``VectorEnv`` steps per second at 1, 64 and 256 copies beside Gymnasium's ``SyncVectorEnv``
  over the pure-Python implementation (:mod:`mdn_priors.reference`), on uniform random actions;
- ``Prior.sample`` samples per second at 1, 64 and 1024 states per call beside the Rust rate
  of ``prior bench``'s in-process timing loop (common::bench::time_inprocess_batched) on the
  same model and the same state pool, in alternating rounds (medians reported).

Without ``--prior`` the prior is one of the default architecture (6 x 64 ReLU, K = 4 for
pothole) trained for one epoch on random pairs: the cost of a sample depends on the
architecture, not on the weights.
"""

import argparse
import json
import statistics
import sys
import tempfile
import time

import gymnasium
import numpy as np

from . import _native
from .envs import VectorEnv
from .prior import Prior, train_prior
from .reference import ReferenceEnv


def _rate(call, units, budget):
    """Units per second of ``call`` repeated for at least ``budget`` seconds."""
    calls, t0 = 0, time.perf_counter()
    while True:
        call()
        calls += 1
        dt = time.perf_counter() - t0
        if dt >= budget:
            return calls * units / dt


def _env_rates(domain, n, rounds, budget, rng):
    actions = rng.uniform(-1, 1, size=(64, n, 2))
    fast = VectorEnv(domain, n)
    slow = gymnasium.vector.SyncVectorEnv([lambda: ReferenceEnv(domain)] * n)
    fast.reset(seed=0)
    slow.reset(seed=0)
    it = {"fast": 0, "slow": 0}

    def step(env, key):
        def go():
            env.step(actions[it[key] % 64])
            it[key] += 1
        return go

    vec, sync = [], []
    for _ in range(rounds):
        vec.append(_rate(step(fast, "fast"), n, budget))
        sync.append(_rate(step(slow, "slow"), n, budget))
    return statistics.median(vec), statistics.median(sync)


def _prior_rates(prior, b, rounds, budget):
    pool = _native.state_pool(prior.domain, 4096)
    pool = pool[[prior.domain.is_free(x, y) for x, y in pool]]
    span = len(pool) - b
    it = [0]

    def sample():
        k = (it[0] * b) % span
        prior.sample(pool[k:k + b], seed=it[0])
        it[0] += 1

    py, rust = [], []
    for r in range(rounds):
        py.append(_rate(sample, b, budget))
        # as many samples as the Python timing took, at least one call
        reps = max(1, int(py[-1] * budget / b))
        rust.append(_native.inprocess_sample_rate(prior._p, b, reps, r))
    return statistics.median(py), statistics.median(rust)


def _default_prior(domain):
    rng = np.random.default_rng(0)
    d = _native.Domain(domain)
    lo, hi = d.bounds
    states = rng.uniform(lo, hi, size=(4000, 2))
    states = states[[d.is_free(x, y) for x, y in states]][:512]
    actions = rng.uniform(-1, 1, size=(len(states), 2))
    k = 4 if domain == "pothole" else 2
    return train_prior(states, actions, d, k, epochs=1, restarts=1, name="bench-random.csv")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m mdn_priors.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", default="pothole", choices=["cross", "pothole"])
    ap.add_argument("--prior", help="a trained prior file (default: see above)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds per figure")
    ap.add_argument("--prior-bin", help="the `prior` binary: also time PriorClient's round trip "
                    "beside the Rust client's on a `prior serve` it starts (mdn_priors.client_bench)")
    ap.add_argument("--budget", type=float, default=0.3,
                    help="seconds of each timing (one round of one side)")
    a = ap.parse_args(argv)
    if a.rounds < 1 or not a.budget > 0:
        ap.error("--rounds must be at least 1 and --budget positive")
    rng = np.random.default_rng(1)
    out = {"domain": a.domain, "rounds": a.rounds, "budget_s": a.budget}
    vec, sync = {}, {}
    for n in (1, 64, 256):
        vec[str(n)], sync[str(n)] = _env_rates(a.domain, n, a.rounds, a.budget, rng)
    out["vector_env_steps_per_s"] = vec
    out["sync_reference_steps_per_s"] = sync
    out["vector_over_sync_at_256"] = vec["256"] / sync["256"]
    out["vector_over_sync_goal"] = 100.0
    out["vector_over_sync_meets_goal"] = out["vector_over_sync_at_256"] >= 100.0
    prior = Prior.load(a.prior) if a.prior else _default_prior(a.domain)
    out["prior"] = a.prior or "default architecture, 1 epoch on random pairs"
    out["components"] = prior.components
    py, rust = {}, {}
    for b in (1, 64, 1024):
        py[str(b)], rust[str(b)] = _prior_rates(prior, b, a.rounds, a.budget)
    out["prior_sample_per_s"] = py
    out["rust_inprocess_sample_per_s"] = rust
    out["sample_over_rust_at_1024"] = py["1024"] / rust["1024"]
    out["sample_over_rust_goal"] = 0.8
    out["sample_over_rust_meets_goal"] = out["sample_over_rust_at_1024"] >= 0.8
    if a.prior_bin:
        from . import client_bench
        with tempfile.TemporaryDirectory() as d:
            path = a.prior or prior.save(f"{d}/bench.bin") or f"{d}/bench.bin"
            out.update(client_bench.figures(a.prior_bin, path, prior.domain, rounds=a.rounds))
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
