"""Bad input: a Python exception naming what is wrong, never a crash or a panic."""

import numpy as np
import pytest

import mdn_priors


def raises(exc, *needles):
    """A context asserting `exc` whose message names every needle and is not a panic."""
    class Check:
        def __enter__(self):
            self.ctx = pytest.raises(exc)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *a):
            done = self.ctx.__exit__(*a)
            msg = str(self.info.value)
            assert "panick" not in msg.lower(), msg
            for n in needles:
                assert n in msg, f"{msg!r} does not name {n!r}"
            return done
    return Check()


@pytest.fixture(scope="module")
def prior(cross_prior):
    return mdn_priors.Prior.load(cross_prior)


def test_wrong_shapes_and_dtypes(prior):
    with raises(ValueError, "states", "(n, 2)", "(4, 3)"):
        prior.sample(np.zeros((4, 3)))
    with raises(ValueError, "states", "(n, 2)"):
        prior.sample(np.zeros((2, 2, 2)))
    with raises(TypeError, "states", "complex"):
        prior.sample(np.zeros((2, 2), dtype=complex))
    with raises(TypeError, "states", "dtype"):
        prior.sample([["a", "b"]])
    with raises(ValueError, "actions", "rows"):
        prior.log_prob([[10.0, 28.0]] * 3, np.zeros((2, 2)))
    env = mdn_priors.VectorEnv("cross", 3)
    env.reset()
    with raises(ValueError, "actions", "rows"):
        env.step(np.zeros((2, 2)))
    with raises(ValueError, "action", "pair"):
        mdn_priors.NavEnv("cross").step([1.0, 2.0, 3.0])


def test_nan_states_actions_and_goals(prior):
    with raises(ValueError, "states[1, 0]", "NaN", "finite"):
        prior.sample([[10.0, 28.0], [np.nan, 28.0]])
    with raises(ValueError, "actions[0, 1]", "inf"):
        prior.log_prob([[10.0, 28.0]], [[0.0, np.inf]])
    env = mdn_priors.NavEnv("pothole")
    env.reset()
    with raises(ValueError, "not finite"):
        env.step([np.nan, 0.0])
    assert env._env.steps == 0  # the refused step did not move the env
    vec = mdn_priors.VectorEnv("pothole", 3)
    before = vec.reset()[0]
    with raises(ValueError, "actions[2, 0]"):
        vec.step(np.array([[0.0, 0.0], [1.0, 1.0], [np.nan, 0.0]]))
    # no copy moved: the next step starts from the reset states
    obs = vec.step(np.zeros((3, 2)))[0]
    assert np.array_equal(obs, before)


def test_a_state_outside_the_domain(prior):
    with raises(ValueError, "(5, 5)", "outside", "cross"):
        prior.sample([[10.0, 28.0], [5.0, 5.0]])
    with raises(ValueError, "outside"):
        prior.mixture([[100.0, 28.0]])
    with raises(ValueError, "start", "outside"):
        mdn_priors.NavEnv("cross").reset(options={"start": (5.0, 5.0)})


def test_a_prior_of_another_domain(cross_prior):
    with raises(ValueError, "another domain", "cross", "pothole"):
        mdn_priors.Prior.load(cross_prior, domain="pothole")


def test_a_goal_for_a_task_agnostic_prior(prior):
    with raises(ValueError, "task-agnostic", "without goals"):
        prior.sample([[10.0, 28.0]], goals=[[28.0, 54.0]])


def test_goals_of_a_goal_conditioned_prior_are_checked(goal_prior):
    p = mdn_priors.Prior.load(goal_prior)
    with raises(ValueError, "goals", "rows"):
        p.sample([[10.0, 28.0]] * 2, goals=[[28.0, 54.0]] * 3)
    with raises(ValueError, "goals", "outside"):
        p.sample([[10.0, 28.0]], goals=[[1.0, 1.0]])


def test_bad_files_domains_and_options(tmp_path, cross_data):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"not a model")
    with raises(ValueError, "junk.bin"):
        mdn_priors.Prior.load(junk)
    with raises(ValueError, "missing.bin"):
        mdn_priors.Prior.load(tmp_path / "missing.bin")
    with raises(ValueError, "lake"):
        mdn_priors.NavEnv("lake")
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "cross"\nmax_steps = 0\n')
    with raises(ValueError, "max_steps"):
        mdn_priors.make_env(bad)
    with raises(ValueError, "render_mode"):
        mdn_priors.NavEnv("cross", render_mode="human")
    s, a = np.full((10, 2), 28.0), np.zeros((10, 2))
    with raises(ValueError, "epoch"):
        mdn_priors.train_prior(s, a, "cross", 2, epoch=3)
    with raises(ValueError, "--components"):
        mdn_priors.train_prior(s, a, "cross", 0)
    with raises(ValueError, "actions[0]", "action box"):
        mdn_priors.train_prior(s, a + 2.0, "cross", 2)
    with raises(ValueError, "outside", "pothole"):
        mdn_priors.train_prior(np.full((10, 2), 60.0), a, "pothole", 2, epochs=1)
    with raises(ValueError, "tasks[0]"):
        mdn_priors.train_prior(s, a, "cross", 2, tasks=np.full(10, -1))
    with raises(ValueError, "seed"):
        mdn_priors.Prior.load(cross_data.parent / "cross.bin").sample([[10.0, 28.0]], seed=-1)


def test_prior_logprob_refuses_bad_pairs_with_one_line(bins, cross_prior, tmp_path):
    import subprocess
    cases = [
        ("sx,sy,ax\n10,28,0\n", ["missing column `ay`"]),
        ("sx,sy,ax,ay\n10,28,0,0\n10,NaN,0,0\n", ["line 3", "`sy`", "finite"]),
        ("sx,sy,ax,ay\n5,5,0,0\n", ["(5, 5)", "outside"]),
        ("sx,sy,ax,ay\n", ["no pairs"]),
    ]
    for i, (text, needles) in enumerate(cases):
        p = tmp_path / f"p{i}.csv"
        p.write_text(text)
        r = subprocess.run([bins["prior"], "logprob", "--model", str(cross_prior), "--pairs",
                            str(p)], capture_output=True, text=True)
        assert r.returncode == 1 and r.stdout == "", text
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        for n in needles:
            assert n in lines[0], (text, lines[0])
