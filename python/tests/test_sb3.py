"""mdn_priors.sb3: SB3 DDPG/TD3 exploring as the method (skipped where stable-baselines3 is
not installed: scripts/sb3_cap.sh makes an environment with it)."""

import numpy as np
import pytest

sb3 = pytest.importorskip("mdn_priors.sb3", exc_type=ImportError)

from conftest import read_csv  # noqa: E402
from mdn_priors import NavEnv  # noqa: E402
from mdn_priors.runs import episode_eps  # noqa: E402
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes  # noqa: E402


class ConstantPrior:
    """A prior that always proposes one action, and counts the states it was asked at."""

    version = 5

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float64)
        self.asked = 0

    def sample(self, states, seed=None, goals=None):
        self.asked += len(states)
        return np.tile(self.action, (len(states), 1))


def train(cls, tmp_path, episodes, method, **kw):
    env = NavEnv("pothole")
    model = cls("MlpPolicy", env, total_episodes=episodes, seed=1, learning_starts=50,
                batch_size=16, policy_kwargs={"net_arch": [8]}, device="cpu", **kw)
    log = sb3.EpisodesCsv(tmp_path, "pothole", method, seed=1)
    model.learn(total_timesteps=episodes * 200,
                callback=CallbackList([log, StopTrainingOnMaxEpisodes(episodes)]))
    return model, log, read_csv(tmp_path / "episodes.csv")


@pytest.mark.parametrize("cls", [sb3.CapDDPG, sb3.CapTD3])
def test_cap_explores_with_the_prior_on_the_learners_schedule(cls, tmp_path):
    prior = ConstantPrior([0.25, -0.5])
    model, log, csv = train(cls, tmp_path, 3, "cap", prior=prior, eps_start=1.0)
    # eps 1, 0.5, 0: the first episode (warm-up included) is the prior's alone, the last the
    # policy's alone
    np.testing.assert_array_equal(csv["eps"], [episode_eps(k, 3, 1.0) for k in (1, 2, 3)])
    assert csv["explore_steps"][0] == csv["length"][0]
    assert csv["explore_steps"][2] == 0
    assert 0 < csv["explore_steps"][1] < csv["length"][1]
    assert prior.asked == csv["explore_steps"].sum()
    n0 = int(csv["length"][0])
    np.testing.assert_array_equal(model.replay_buffer.actions[:n0, 0],
                                  np.tile([0.25, -0.5], (n0, 1)))
    assert log.summary["method"] == "cap" and log.summary["episodes"] == 3
    assert (csv["prior_version"] == 5).all()


def test_eps_uniform_explores_uniformly(tmp_path):
    model, _, csv = train(sb3.EpsUniformDDPG, tmp_path, 2, "ddpg", eps_start=1.0)
    n0 = int(csv["length"][0])
    a = model.replay_buffer.actions[:n0, 0]
    assert csv["explore_steps"][0] == n0 and csv["explore_steps"][1] == 0
    assert (np.abs(a) <= 1).all() and a.std(axis=0).min() > 0.4  # uniform on [-1, 1]: 0.58


def test_constructor_refusals():
    env = NavEnv("pothole")
    with pytest.raises(TypeError, match="needs prior"):
        sb3.CapDDPG("MlpPolicy", env)
    with pytest.raises(ValueError, match="takes no prior"):
        sb3.EpsUniformTD3("MlpPolicy", env, prior=ConstantPrior([0, 0]))
    with pytest.raises(ValueError, match="eps_start"):
        sb3.EpsUniformDDPG("MlpPolicy", env, eps_start=1.5)


def test_scaled_observation_round_trips():
    scale = sb3.ScaledObservation("pothole")
    env = scale.wrap(NavEnv("pothole"))
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, [-0.8, 0.8], rtol=1e-6)  # (5, 45) in the 50 x 50 box
    np.testing.assert_allclose(scale.states(obs[None]), [[5.0, 45.0]], rtol=1e-6)
