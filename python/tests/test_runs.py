"""A Python-trained run in the project's files: episodes.csv and summary.json written through
the library (mdn_priors.runs.write_run), taken by `learner report` like learner --solo's."""

import json
import subprocess

import numpy as np
import pytest

from conftest import read_csv
from mdn_priors.runs import EPISODE_FIELDS, episode_eps, write_run

# docs/design.md, "Episodes CSV"
DESIGN_COLUMNS = ("actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,"
                  "explore_safety,reached_goal,eps,policy_version,wall_s,prior_version,incarnation")


def test_eps_is_the_learners_schedule():
    assert episode_eps(1, 200) == np.float32(0.6)
    assert episode_eps(200, 200) == 0.0
    assert episode_eps(250, 200) == 0.0
    assert episode_eps(100, 200) == np.float32(0.6 * (1 - 99 / 199))
    assert episode_eps(1, 1) == np.float32(0.6)


def episodes(n, goal_from):
    rng = np.random.default_rng(0)
    out = []
    for k in range(1, n + 1):
        safety = int(rng.integers(0, 5))
        out.append({"episode": k, "return": float(-100 * rng.random()), "length": 50,
                    "collisions": safety, "pothole_visits": 0, "safety": safety,
                    "explore_steps": 10, "explore_safety": min(safety, 2),
                    "reached_goal": int(k >= goal_from), "eps": episode_eps(k, n),
                    "policy_version": 7 * k, "wall_s": 0.1 * k})
    return out


def test_write_run_is_read_by_learner_report(bins, tmp_path):
    rows = episodes(30, goal_from=15)
    for method in ("cap", "ddpg"):
        s = write_run(tmp_path / "runs" / method, rows, "pothole", method, seed=3, updates=11,
                      transitions=1500, wall_s=2.5, explored_states=[[5.0, 45.0], [20.0, 30.0]])
        assert (s["method"], s["arm"], s["seed"], s["episodes"]) == (method, method, 3, 30)
        assert s["goal_frac_last20"] == 0.8  # episodes 15..30 of the last 20 (11..30)
        assert s["time_to_threshold"] == 22  # 8 of 10 reached first at episodes 13..22
        assert s["total_safety"] == sum(r["safety"] for r in rows)
        assert s["jumpstart"] == pytest.approx(np.mean([r["return"] for r in rows[:10]]))
        assert s["explore_unsafe_uniform"] is not None and s["explore_unsafe_prior"] is None
    text = (tmp_path / "runs" / "cap" / "episodes.csv").read_text()
    assert text.splitlines()[0] == DESIGN_COLUMNS == ",".join(EPISODE_FIELDS)
    csv = read_csv(text)
    np.testing.assert_array_equal(csv["reached_goal"], [r["reached_goal"] for r in rows])
    subprocess.run([bins["learner"], "report", "--runs", str(tmp_path / "runs"), "--out",
                    str(tmp_path / "report")], check=True, capture_output=True)
    report = json.loads((tmp_path / "report" / "summary.json").read_text())
    cap = report["pothole"]["cap"]["goal_frac_last20"]
    assert (cap["n"], cap["mean"]) == (1, 0.8)
    assert "cap_vs_ddpg" in report["pothole"]


def test_write_run_refuses_bad_rows(tmp_path):
    rows = episodes(3, goal_from=1)
    del rows[1]["safety"]
    with pytest.raises(ValueError, match="episode 1 has no safety"):
        write_run(tmp_path / "a", rows, "pothole", "cap", seed=1)
    with pytest.raises(ValueError, match="no episode"):
        write_run(tmp_path / "b", [], "pothole", "cap", seed=1)
    with pytest.raises(ValueError, match="method"):
        write_run(tmp_path / "c", episodes(2, 1), "pothole", "sac", seed=1)
    bad = episodes(2, 1)
    bad[0]["return"] = float("nan")
    with pytest.raises(ValueError):
        write_run(tmp_path / "d", bad, "pothole", "cap", seed=1)
