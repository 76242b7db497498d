"""PriorClient's round trip beside the library client's, in one process
(``python -m mdn_priors.bench --prior-bin PATH``; docs/python.md, "PriorClient").

A ``prior serve`` is started on a fleet of its own; each round times ``n`` one-state requests
of the Rust client (``prior bench``'s loop, python/src/client.rs) and then ``n`` one-state
``PriorClient.sample`` calls from Python (numpy in and out, the GIL released while waiting),
alternating, so both see the machine's load of that moment; the p50 and p99 are over all
rounds' round trips.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import tempfile
import time
import uuid

import numpy as np

from . import _native
from .client import PriorClient

#: The goal of issue 32: PriorClient's p50 within this many microseconds of the Rust client's.
GAP_GOAL_US = 5.0


def figures(prior_bin: str, model_path: str, domain, n: int = 2000, rounds: int = 3) -> dict:
    fleet = f"pybench-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    ready = pathlib.Path(tempfile.gettempdir()) / f"{fleet}.prior.ready"
    server = subprocess.Popen([prior_bin, "serve", "--model", str(model_path), "--fleet", fleet,
                               "--ready-file", str(ready)], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while not ready.exists():
            if server.poll() is not None:
                raise RuntimeError(f"{prior_bin} serve exited {server.returncode} before it was ready")
            time.sleep(0.005)
        client = PriorClient(fleet, domain, timeout_s=2.0, connect_timeout_s=10.0)
        pool = _native.state_pool(client.domain, 4096)
        pool = np.ascontiguousarray(pool[[client.domain.is_free(x, y) for x, y in pool]])
        rust, py = [], []
        for _ in range(rounds):
            rust += _native.rust_client_roundtrips_us(fleet, client.domain, n, 1022)
            for i in range(n):
                s = pool[i % len(pool)][None]
                t = time.perf_counter_ns()
                client.sample(s, seed=i)
                py.append((time.perf_counter_ns() - t) / 1e3)
    finally:
        server.kill()
        server.wait()
        ready.unlink(missing_ok=True)
    p = lambda v, q: float(np.quantile(v, q))  # noqa: E731
    out = {
        "prior_client_roundtrip_us_p50": p(py, 0.5),
        "prior_client_roundtrip_us_p99": p(py, 0.99),
        "rust_client_roundtrip_us_p50": p(rust, 0.5),
        "rust_client_roundtrip_us_p99": p(rust, 0.99),
        "roundtrips_per_client": len(py),
    }
    out["prior_client_minus_rust_p50_us"] = out["prior_client_roundtrip_us_p50"] - out["rust_client_roundtrip_us_p50"]
    out["prior_client_gap_goal_us"] = GAP_GOAL_US
    out["prior_client_meets_goal"] = out["prior_client_minus_rust_p50_us"] <= GAP_GOAL_US
    return out
