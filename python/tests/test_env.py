"""The environments: Gymnasium's checker, seeding, termination vs truncation, the recorded
trajectories of `learner --solo --record`, the pure-Python reference, VectorEnv's autoreset
against Gymnasium's own SyncVectorEnv, and rendering."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mdn_priors
from mdn_priors.reference import Reference
from conftest import read_csv, run


@pytest.mark.parametrize("env_id", ["mdn_priors/Cross-v0", "mdn_priors/Pothole-v0"])
def test_gymnasium_env_checker_passes(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.observation_space.dtype == np.float64
    assert env.action_space.dtype == np.float64


def test_reset_seed_reproduces_random_tasks_and_trajectories():
    def episode(seed):
        env = gymnasium.make("mdn_priors/Pothole-v0")
        obs, info = env.reset(seed=seed, options={"task": "random"})
        rng = np.random.default_rng(0)
        states = [obs]
        for _ in range(20):
            states.append(env.step(rng.uniform(-1, 1, 2))[0])
        return info["goal"], np.array(states)

    g1, s1 = episode(5)
    g2, s2 = episode(5)
    g3, _ = episode(6)
    assert np.array_equal(g1, g2) and np.array_equal(s1, s2)
    assert not np.array_equal(g1, g3)
    # The target task without options.
    env = mdn_priors.NavEnv("cross")
    obs, info = env.reset(seed=1)
    assert tuple(obs) == (2.0, 28.0) and tuple(info["goal"]) == (28.0, 54.0)


def test_terminated_and_truncated_are_kept_apart():
    env = gymnasium.make("mdn_priors/Pothole-v0")
    env.reset(seed=0)
    for t in range(200):
        _, _, term, trunc, info = env.step(np.zeros(2))
        assert not term and not info["goal_reached"]
        assert trunc == (t == 199)
    env = mdn_priors.NavEnv("cross")
    env.reset(options={"start": (28.0, 51.5)})
    _, _, term, trunc, info = env.step([0.0, 1.0])
    assert not term
    _, _, term, trunc, info = env.step([0.0, 1.0])
    assert term and not trunc and info["goal_reached"]


def test_unsafe_counts_collisions_and_pothole_visits():
    env = mdn_priors.NavEnv("pothole")
    env.reset(options={"start": (0.5, 20.0)})
    _, _, _, _, info = env.step([-1.0, 0.0])
    assert info["unsafe"] and info["collision"] and info["safety"] == 1
    env.reset(options={"start": (29.5, 25.0)})
    _, _, _, _, info = env.step([-1.0, 0.0])
    assert info["unsafe"] and info["pothole_visit"] and not info["collision"]
    _, _, _, _, info = env.step([1.0, 1.0])
    assert not info["unsafe"] and info["safety"] == 0


def test_a_trajectory_equals_learner_solo_record(bins, tmp_path):
    toml = tmp_path / "short.toml"
    toml.write_text('base = "pothole"\nmax_steps = 40\n')
    rec = tmp_path / "traj.csv"
    run([bins["learner"], "--solo", "--domain", str(toml), "--episodes", "3", "--seed", "4",
         "--warmup", "32", "--record", str(rec), "--out", str(tmp_path / "run")])
    t = read_csv(rec)
    env = mdn_priors.make_env(toml)
    n = len(t["step"])
    assert n >= 3 * 1
    obs = None
    for i in range(n):
        if t["step"][i] == 0:
            obs, _ = env.reset()
        assert (obs[0], obs[1]) == (t["sx"][i], t["sy"][i]), f"row {i}"
        obs, reward, term, trunc, info = env.step([t["ax"][i], t["ay"][i]])
        assert (obs[0], obs[1]) == (t["nsx"][i], t["nsy"][i]), f"row {i}"
        assert reward == t["reward"][i], f"row {i}"
        assert info["collision"] == bool(t["collision"][i])
        assert info["pothole_visit"] == bool(t["pothole"][i])
        assert (term, trunc) == (bool(t["terminated"][i]), bool(t["truncated"][i])), f"row {i}"
    assert sum(t["truncated"]) + sum(t["terminated"]) == 3


@pytest.mark.parametrize("name", ["cross", "pothole"])
def test_the_pure_python_reference_agrees_step_by_step(name):
    ref = Reference(name)
    env = mdn_priors.NavEnv(name)
    rng = np.random.default_rng(11)
    for episode in range(12):
        # Random tasks too, so that episodes reach goals, walls and potholes.
        obs, info = env.reset(seed=episode, options={"task": "random"} if episode % 2 else None)
        state, goal, steps = tuple(obs), tuple(info["goal"]), 0
        done = False
        while not done:
            if rng.random() < 0.3:
                # toward the goal, sometimes past the action box (clipped by both)
                d = np.subtract(goal, state)
                a = 1.5 * d / max(np.abs(d).max(), 1e-9)
            else:
                a = rng.uniform(-1.3, 1.3, 2)
            nxt, r, coll, visit, term, trunc = ref.step(state, a, goal, steps)
            obs, reward, t2, tr2, info = env.step(a)
            assert tuple(obs) == nxt
            assert reward == pytest.approx(r, rel=1e-12, abs=1e-12)
            assert (info["collision"], info["pothole_visit"], t2, tr2) == (coll, visit, term,
                                                                           trunc)
            state, steps, done = nxt, steps + 1, term or trunc


def test_vector_env_autoresets_as_gymnasiums_sync_vector_env():
    n = 5
    toml_free = "cross"
    fast = mdn_priors.VectorEnv(toml_free, n)
    sync = gymnasium.vector.SyncVectorEnv([lambda: mdn_priors.NavEnv(toml_free)] * n)
    assert sync.metadata["autoreset_mode"] == fast.metadata["autoreset_mode"]
    o1, _ = fast.reset(seed=0)
    o2, _ = sync.reset(seed=0)
    assert np.array_equal(o1, o2)
    rng = np.random.default_rng(2)
    ends = goals = 0
    obs, goal = o1, np.array(fast.domain.goal)
    scale = np.array([0.3, 0.6, 1.0, 3.0, 8.0])[:, None]  # the last copies wander: truncated
    for t in range(450):
        # toward the goal with noise: episodes end by reaching it, at different steps
        a = np.clip(goal - obs, -1, 1) + rng.normal(0, 1, (n, 2)) * scale
        r1 = fast.step(a)
        obs = r1[0]
        r2 = sync.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            assert np.array_equal(x, y), t
        # (Gymnasium's infos leave out the copies it reset: its mask `_unsafe`)
        if "unsafe" in r2[4]:
            m = r2[4]["_unsafe"]
            assert np.array_equal(r1[4]["unsafe"][m], r2[4]["unsafe"][m])
        ends += int(r1[3].sum())
        goals += int(r1[2].sum())
    assert ends >= 1 and goals >= n  # episodes ended both ways: autoreset was exercised
    with pytest.raises(ValueError, match="actions"):
        fast.step(np.zeros((n + 1, 2)))


def test_render_draws_the_layout_and_the_path():
    env = gymnasium.make("mdn_priors/Cross-v0", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (400, 400, 3) and first.dtype == np.uint8
    for _ in range(10):
        env.step([1.0, 0.0])
    later = env.render()
    assert not np.array_equal(first, later)
    assert len(np.unique(later.reshape(-1, 3), axis=0)) >= 4
    assert mdn_priors.NavEnv("cross").render() is None


def test_make_env_reads_a_domain_file(tmp_path):
    toml = tmp_path / "d.toml"
    toml.write_text('base = "cross"\nmax_steps = 7\n')
    env = mdn_priors.make_env(toml)
    env.reset()
    truncs = [env.step([0.0, 0.0])[3] for _ in range(7)]
    assert truncs == [False] * 6 + [True]


def test_make_vec_builds_the_vector_env():
    v = gymnasium.make_vec("mdn_priors/Pothole-v0", num_envs=8,
                           vectorization_mode="vector_entry_point")
    assert isinstance(v.unwrapped, mdn_priors.VectorEnv) and v.num_envs == 8
    obs, _ = v.reset(seed=0)
    assert obs.shape == (8, 2) and v.observation_space.contains(obs)
    assert v.action_space.shape == (8, 2)
