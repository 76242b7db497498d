"""The prior: the same draws as `prior sample`, log_prob against a numpy evaluation of the
mixture and against `prior logprob`, goals, and `train_prior` against `prior train`."""

import numpy as np
import pytest

import mdn_priors
from conftest import TINY, read_csv, run

STATES = np.array([[10.0, 28.0], [28.0, 28.0], [28.0, 50.0], [2.5, 24.0], [31.9, 3.0]])


def states_csv(path, states):
    path.write_text("sx,sy\n" + "".join(f"{float(x)!r},{float(y)!r}\n" for x, y in states))
    return path


def test_sample_equals_prior_sample_for_the_same_seed(bins, cross_prior, tmp_path):
    prior = mdn_priors.Prior.load(cross_prior)
    for seed in (0, 12345, 2**64 - 1):
        out = run([bins["prior"], "sample", "--model", str(cross_prior), "--states",
                   str(states_csv(tmp_path / "s.csv", STATES)), "--seed", str(seed)])
        cli = read_csv(out)
        ours = prior.sample(STATES, seed=seed)
        assert ours.shape == (len(STATES), 2) and ours.dtype == np.float64
        assert np.array_equal(ours[:, 0], cli["ax"]) and np.array_equal(ours[:, 1], cli["ay"])
    assert not np.array_equal(prior.sample(STATES, seed=1), prior.sample(STATES, seed=2))
    # float32 and integer states are converted (the same states, the same draws)
    assert np.array_equal(prior.sample(STATES.astype(np.float32), seed=3),
                          prior.sample(STATES.astype(np.float32).astype(np.float64), seed=3))
    assert np.all(np.abs(prior.sample(STATES)) <= 1.0)


def numpy_log_prob(w, mu, cov, actions):
    """log sum_k w_k N(a; mu_k, cov_k), evaluated with numpy."""
    d = actions[:, None, :] - mu                      # n x K x 2
    inv = np.linalg.inv(cov)                          # n x K x 2 x 2
    maha = np.einsum("nki,nkij,nkj->nk", d, inv, d)
    log_norm = -np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(cov))
    return np.log(np.sum(w * np.exp(log_norm - 0.5 * maha), axis=1))


def test_log_prob_equals_numpy_on_the_mixture_and_prior_logprob(bins, cross_prior, tmp_path):
    prior = mdn_priors.Prior.load(cross_prior)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (len(STATES), 2))
    w, mu, cov = prior.mixture(STATES)
    k = prior.components
    assert (w.shape, mu.shape, cov.shape) == ((5, k), (5, k, 2), (5, k, 2, 2))
    assert np.allclose(w.sum(axis=1), 1.0)
    assert np.allclose(cov, np.swapaxes(cov, 2, 3))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    lp = prior.log_prob(STATES, actions)
    assert lp.shape == (5,)
    assert np.allclose(lp, numpy_log_prob(w, mu, cov, actions), rtol=1e-5, atol=1e-5)
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("sx,sy,ax,ay\n" + "".join(
        ",".join(repr(float(v)) for v in (*s, *a)) + "\n" for s, a in zip(STATES, actions)))
    cli = read_csv(run([bins["prior"], "logprob", "--model", str(cross_prior),
                        "--pairs", str(pairs)]))
    assert np.array_equal(cli["log_prob"], lp)


def test_properties_save_and_domain_check(cross_prior, tmp_path):
    prior = mdn_priors.Prior.load(cross_prior, domain="cross")
    assert prior.domain.name == "cross" and not prior.goal_conditioned
    assert prior.components == 2 and prior.version == 1
    assert prior.train_info["seed"] == 7
    prior.save(tmp_path / "again.bin")
    assert (tmp_path / "again.bin").read_bytes() == cross_prior.read_bytes() == prior.to_bytes()


def test_a_goal_conditioned_prior_takes_goals(goal_prior):
    prior = mdn_priors.Prior.load(goal_prior)
    assert prior.goal_conditioned
    top, right = (28.0, 54.0), (54.0, 28.0)
    n = len(STATES)
    a = prior.sample(STATES, seed=4, goals=np.tile(top, (n, 1)))
    # without goals: toward the domain's target goal (the top arm end), as `prior sample`
    assert np.array_equal(a, prior.sample(STATES, seed=4))
    b = prior.sample(STATES, seed=4, goals=np.tile(right, (n, 1)))
    assert not np.array_equal(a, b)
    lp_top = prior.log_prob(STATES, a, goals=np.tile(top, (n, 1)))
    lp_right = prior.log_prob(STATES, a, goals=np.tile(right, (n, 1)))
    assert not np.array_equal(lp_top, lp_right)
    w, mu, cov = prior.mixture(STATES, goals=np.tile(right, (n, 1)))
    assert np.allclose(lp_right, numpy_log_prob(w, mu, cov, a), rtol=1e-5, atol=1e-5)


def test_train_prior_equals_prior_train_byte_for_byte(bins, cross_data, cross_prior):
    data = read_csv(cross_data)
    states = np.column_stack([data["sx"], data["sy"]])
    actions = np.column_stack([data["ax"], data["ay"]])
    tasks = data["task"].astype(np.int64)
    opts = dict(zip([f.lstrip("-").replace("-", "_") for f in TINY[::2]],
                    [int(v) for v in TINY[1::2]]))
    ours = mdn_priors.train_prior(states, actions, "cross", 2, tasks=tasks,
                                  name=cross_data.name, **opts)
    cli = mdn_priors.Prior.load(cross_prior)
    # the file records the training's wall time, so two trainings differ in it alone
    same_time = ours.with_wall_time(cli.train_info["wall_s"])
    assert same_time.to_bytes() == cross_prior.read_bytes()
    info = ours.train_info
    assert info["seed"] == 7 and info["epochs_run"] == cli.train_info["epochs_run"]
    other = mdn_priors.train_prior(states, actions, "cross", 2, tasks=tasks,
                                   name=cross_data.name, **{**opts, "seed": 8})
    assert other.with_wall_time(cli.train_info["wall_s"]).to_bytes() != cross_prior.read_bytes()
