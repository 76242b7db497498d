"""Priors beyond the method (docs/portable.md) through the package: a portable prior (on
perception features) and a gated prior (`cap-gated`'s w(s)) draw what `prior sample` draws;
a gated prior's log_prob and mixture are its network's, without the gate."""

import numpy as np
import pytest

import mdn_priors
from conftest import TINY, read_csv, run
from test_prior import STATES, states_csv


def trained(bins, cross_data, name, flag):
    """A tiny cross prior trained by `prior train` with `flag` on the shared cross data."""
    model = cross_data.parent / name
    run([bins["prior"], "train", "--data", str(cross_data), "--domain", "cross",
         "--components", "2", flag, "--out", str(model), *TINY])
    return model


@pytest.fixture(scope="module")
def gated_prior(bins, cross_data):
    return trained(bins, cross_data, "cross-gated.bin", "--gate")


@pytest.fixture(scope="module")
def portable_prior(bins, cross_data):
    return trained(bins, cross_data, "cross-portable.bin", "--perception")


@pytest.mark.parametrize("which", ["gated_prior", "portable_prior"])
def test_sample_equals_prior_sample(which, bins, tmp_path, request):
    model = request.getfixturevalue(which)
    prior = mdn_priors.Prior.load(model)
    states = states_csv(tmp_path / "s.csv", STATES)
    for seed in (0, 99):
        cli = read_csv(run([bins["prior"], "sample", "--model", str(model), "--states",
                            str(states), "--seed", str(seed)]))
        ours = prior.sample(STATES, seed=seed)
        assert np.array_equal(ours[:, 0], cli["ax"]) and np.array_equal(ours[:, 1], cli["ay"])
        assert np.all(np.abs(ours) <= 1.0)


def test_the_gate_changes_draws_but_not_the_density(gated_prior, cross_prior):
    gated, plain = mdn_priors.Prior.load(gated_prior), mdn_priors.Prior.load(cross_prior)
    # `--gate` records the training inputs; the network is trained as without it
    actions = np.array([[0.5, -0.5]] * len(STATES))
    assert np.array_equal(gated.log_prob(STATES, actions), plain.log_prob(STATES, actions))
    for a, b in zip(gated.mixture(STATES), plain.mixture(STATES)):
        assert np.array_equal(a, b)
    # with 400 training pairs over the corridors' 832 square units, w(s) = n(s)/10 is small
    # almost everywhere (docs/environments.md, docs/portable.md), so most gated draws are
    # uniform actions, not the network's
    rng = np.random.default_rng(0)
    corridor = np.column_stack([rng.uniform(0.5, 55.5, 200), rng.uniform(24.5, 31.5, 200)])
    same = np.all(gated.sample(corridor, seed=5) == plain.sample(corridor, seed=5), axis=1)
    assert same.mean() < 0.5, f"{same.sum()} of 200 gated draws are the network's"
