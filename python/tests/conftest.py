"""Shared fixtures: the workspace's `prior` and `learner` binaries, and tiny priors trained
with them (`prior collect` / `prior train` on tiny budgets)."""

import os
import pathlib
import subprocess

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _bin_dir():
    if os.environ.get("MDN_PRIORS_BIN_DIR"):
        return pathlib.Path(os.environ["MDN_PRIORS_BIN_DIR"])
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "debug"


@pytest.fixture(scope="session")
def bins():
    """The workspace's binaries (scripts/test.sh builds them first; built here otherwise)."""
    d = _bin_dir()
    if not all((d / b).exists() for b in ("prior", "learner")):
        subprocess.run(["cargo", "build", "--locked", "-p", "prior", "-p", "learner"],
                       cwd=ROOT, check=True)
    return {b: str(d / b) for b in ("prior", "learner")}


def run(cmd, **kw):
    """Runs a command; its stdout, or a failure showing its stderr."""
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{cmd} exited {r.returncode}: {r.stderr}"
    return r.stdout


@pytest.fixture(scope="session")
def cross_data(bins, tmp_path_factory):
    """400 pairs of the scripted cross expert."""
    d = tmp_path_factory.mktemp("cross")
    csv = d / "pairs.csv"
    run([bins["prior"], "collect", "--domain", "cross", "--pairs", "400", "--seed", "3",
         "--out", str(csv)])
    return csv


TINY = ["--epochs", "3", "--restarts", "2", "--screen-epochs", "1", "--layers", "2",
        "--width", "16", "--seed", "7"]


@pytest.fixture(scope="session")
def cross_prior(bins, cross_data):
    """A tiny task-agnostic cross prior (K = 2) trained by `prior train`."""
    model = cross_data.parent / "cross.bin"
    run([bins["prior"], "train", "--data", str(cross_data), "--domain", "cross",
         "--components", "2", "--out", str(model), *TINY])
    return model


@pytest.fixture(scope="session")
def goal_prior(bins, tmp_path_factory):
    """A tiny goal-conditioned cross prior."""
    d = tmp_path_factory.mktemp("goal")
    csv, model = d / "goal.csv", d / "goal.bin"
    run([bins["prior"], "collect", "--domain", "cross", "--source", "scripted-goal",
         "--pairs", "400", "--out", str(csv)])
    run([bins["prior"], "train", "--data", str(csv), "--domain", "cross", "--components", "2",
         "--goal-conditioned", "--out", str(model), *TINY])
    return model


def read_csv(path_or_text):
    """A CSV (path or text) as a dict of column name -> numpy array (numbers) or list."""
    import csv
    import io
    text = path_or_text if isinstance(path_or_text, str) else path_or_text.read_text()
    rows = list(csv.DictReader(io.StringIO(text)))
    out = {}
    for k in rows[0]:
        vals = [r[k] for r in rows]
        try:
            out[k] = np.array([float(v) for v in vals])
        except ValueError:
            out[k] = vals
    return out
