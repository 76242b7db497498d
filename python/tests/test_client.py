"""PriorClient against a real fleet: `prior serve` started here on a unique fleet name answers
exactly what the same model gives in-process, and an unknown fleet, a fleet of another
domain, a stopped prior and a killed prior each raise a Python exception, never a hang."""

import os
import pathlib
import signal
import subprocess
import tempfile
import threading
import time
import uuid

import numpy as np
import pytest

import mdn_priors
from mdn_priors import _native


def fleet_name(tag):
    return f"py{tag}-{uuid.uuid4().hex[:12]}"


class Serve:
    """`prior serve --model MODEL --fleet FLEET` until the test ends (killed on exit)."""

    def __init__(self, bins, model, fleet):
        self.fleet = fleet
        ready = pathlib.Path(tempfile.gettempdir()) / f"{fleet}.prior.ready"
        ready.unlink(missing_ok=True)
        self.proc = subprocess.Popen(
            [bins["prior"], "serve", "--model", str(model), "--fleet", fleet,
             "--ready-file", str(ready)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        # `prior serve` writes the ready file once its ports exist (common/src/bench.rs
        # PriorServeChild waits the same way).
        while not ready.exists():
            if self.proc.poll() is not None:
                raise AssertionError(f"prior serve exited {self.proc.returncode}: "
                                     f"{self.proc.stderr.read().decode()}")
            time.sleep(0.005)
        ready.unlink()

    def signal(self, sig):
        os.kill(self.proc.pid, sig)

    def close(self):
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.kill()
        self.proc.wait()


@pytest.fixture
def serve(bins):
    started = []

    def start(model, tag="s"):
        s = Serve(bins, model, fleet_name(tag))
        started.append(s)
        return s

    yield start
    for s in started:
        s.close()


def raised(call):
    """The exception ``call()`` raises (failing when it returns)."""
    try:
        call()
    except Exception as e:  # noqa: BLE001 - handed to the test
        return e
    raise AssertionError(f"{call} raised nothing")


def free_states(domain, n):
    pool = _native.state_pool(domain, 4096)
    return np.ascontiguousarray(pool[[domain.is_free(x, y) for x, y in pool]][:n])


def test_served_samples_equal_prior_sample(serve, cross_prior):
    s = serve(cross_prior)
    prior = mdn_priors.Prior.load(cross_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=5.0)
    assert not client.goal_conditioned
    assert client.version == prior.version
    # 600 states: more than one request's 256, so the split is exercised.
    states = free_states(prior.domain, 600)
    assert len(states) == 600
    for seed in (0, 7, 2**64 - 1):
        got = client.sample(states, seed=seed)
        want = prior.sample(states, seed=seed)
        assert got.shape == (600, 2)
        np.testing.assert_array_equal(got, want)
    # not only clipped corners
    assert (np.abs(got) < 1).sum() > 300
    # one state as a pair, like Prior.sample
    np.testing.assert_array_equal(client.sample(states[3], seed=1), prior.sample(states[3], seed=1))


def test_goal_conditioned_prior_served(serve, goal_prior):
    s = serve(goal_prior, "g")
    prior = mdn_priors.Prior.load(goal_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=5.0)
    assert client.goal_conditioned and client.fleet == s.fleet
    states = free_states(prior.domain, 40)
    goals = np.repeat(states[[5, 9]], 20, axis=0)[np.r_[0:10, 20:30, 10:20, 30:40]]
    np.testing.assert_array_equal(client.sample(states, seed=3, goals=goals),
                                  prior.sample(states, seed=3, goals=goals))
    # one goal per state: the native classes refuse other counts alike (python/src/arrays.rs
    # goal_rows), also when called without the Python wrappers' own check
    for native in (client._c, prior._p):
        with pytest.raises(ValueError, match=r"goals has 2 rows for 40 states: give one goal"):
            native.sample(states, 3, np.ascontiguousarray(goals[:2]))
    # without goals: toward the domain's target goal, as Prior.sample
    np.testing.assert_array_equal(client.sample(states, seed=4), prior.sample(states, seed=4))


def test_goals_for_a_task_agnostic_fleet_raise(serve, cross_prior):
    s = serve(cross_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=5.0)
    states = free_states(client.domain, 3)
    with pytest.raises(ValueError, match="task-agnostic"):
        client.sample(states, goals=states)
    with pytest.raises(ValueError, match="outside|free"):
        client.sample(np.array([[-100.0, -100.0]]))


def test_unknown_fleet_raises_within_the_timeout():
    exc = raised(lambda: mdn_priors.PriorClient(fleet_name("none"), "cross",
                                                  connect_timeout_s=0.3))
    assert isinstance(exc, TimeoutError), exc
    assert "no prior answered" in str(exc)


def test_fleet_of_another_domain_raises(serve, cross_prior):
    s = serve(cross_prior)
    exc = raised(lambda: mdn_priors.PriorClient(s.fleet, "pothole", connect_timeout_s=5.0))
    assert isinstance(exc, RuntimeError), exc
    assert "another domain" in str(exc)


def test_a_stopped_prior_raises_and_a_resumed_one_answers(serve, cross_prior):
    s = serve(cross_prior)
    prior = mdn_priors.Prior.load(cross_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=0.3)
    states = free_states(prior.domain, 8)
    s.signal(signal.SIGSTOP)
    exc = raised(lambda: client.sample(states, seed=1))
    assert isinstance(exc, TimeoutError), exc
    s.signal(signal.SIGCONT)
    # the same client goes on once the prior answers again (its first requests after the
    # resume may still find the prior catching up: a few tries within the hang limit)
    for _ in range(100):
        try:
            got = client.sample(states, seed=2)
            break
        except TimeoutError:
            continue
    np.testing.assert_array_equal(got, prior.sample(states, seed=2))


def test_a_killed_prior_raises(serve, cross_prior):
    s = serve(cross_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=0.3)
    states = free_states(client.domain, 4)
    client.sample(states, seed=1)
    s.signal(signal.SIGKILL)
    s.proc.wait()
    exc = raised(lambda: client.sample(states, seed=1))
    assert isinstance(exc, TimeoutError), exc


def test_a_client_refuses_another_thread(serve, cross_prior):
    s = serve(cross_prior)
    client = mdn_priors.PriorClient(s.fleet, "cross", timeout_s=5.0)
    states = free_states(client.domain, 2)
    out = {}
    t = threading.Thread(target=lambda: out.update(e=raised(lambda: client.sample(states))))
    t.start()
    t.join()
    assert isinstance(out["e"], RuntimeError) and "another thread" in str(out["e"])
    client.sample(states, seed=1)  # its own thread still works


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="timeout_s"):
        mdn_priors.PriorClient(fleet_name("x"), "cross", timeout_s=0)
    with pytest.raises(ValueError, match="client_id"):
        mdn_priors.PriorClient(fleet_name("x"), "cross", client_id=5000)
    # the bench's own connection checks the id as PriorClient's does, before it waits for a prior
    with pytest.raises(RuntimeError, match="client_id 5000 must be below"):
        _native.rust_client_roundtrips_us(fleet_name("x"), "cross", 1, 5000)
    with pytest.raises(ValueError, match="fleet name"):
        mdn_priors.PriorClient("no spaces allowed", "cross", connect_timeout_s=0.1)
