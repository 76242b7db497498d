//! A Python-trained run's files in the project's format (docs/design.md): `episodes.csv`
//! through the learner's own writer (common::train::EpisodesWriter) and `summary.json` through
//! its own metrics (common::train::Summary), so `learner report` aggregates an SB3 run (python/
//! mdn_priors/sb3.py) beside `learner --solo`'s and no metric is computed twice.

use crate::arrays::{points, value_error};
use crate::env::domain_arg;
use crate::prior::Prior;
use common::explore::Method;
use common::train::{paired_exploration, Episode, EpisodesWriter, Summary, TrainConfig};
use numpy::PyReadonlyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::path::PathBuf;

/// eps of episode `k` (1-based) of `total`, as every actor uses it.
#[pyfunction]
fn episode_eps(k: u64, total: u64, eps_start: f64) -> f64 {
    common::train::episode_eps(k, total, eps_start)
}

/// Writes `dir/episodes.csv` from `episodes_json` (a list of objects with the Episode fields;
/// as the columns of episodes.csv) and `dir/summary.json`; returns the summary as JSON text.
/// `explored_states` (n, 2): the raw states of the exploratory steps, for the paired
/// exploration metric with `measure`.
#[pyfunction]
#[pyo3(signature = (dir, episodes_json, domain, method, arm, seed, updates, transitions, wall_s, explored_states, measure=None))]
#[allow(clippy::too_many_arguments)]
fn write_run(
    dir: PathBuf,
    episodes_json: &str,
    domain: &Bound<'_, PyAny>,
    method: &str,
    arm: &str,
    seed: u64,
    updates: u64,
    transitions: u64,
    wall_s: f64,
    explored_states: PyReadonlyArray2<'_, f64>,
    measure: Option<PyRef<'_, Prior>>,
) -> PyResult<String> {
    let domain = domain_arg(domain)?;
    let method: Method = method.parse().map_err(PyValueError::new_err)?;
    let episodes: Vec<Episode> = serde_json::from_str(episodes_json)
        .map_err(|e| PyValueError::new_err(format!("episodes are not episode rows: {e}")))?;
    if episodes.is_empty() {
        return Err(PyValueError::new_err(
            "no episode finished: train for at least one episode before writing the run",
        ));
    }
    let states: Vec<[f32; 2]> = points(&explored_states, "explored_states")?
        .iter()
        .map(|s| [s[0] as f32, s[1] as f32])
        .collect();
    std::fs::create_dir_all(&dir)
        .map_err(|e| PyValueError::new_err(format!("creating {}: {e}", dir.display())))?;
    let mut out = EpisodesWriter::create(&dir.join("episodes.csv")).map_err(value_error)?;
    for e in &episodes {
        out.write(e).map_err(value_error)?;
    }
    let mut config = TrainConfig::new(domain, method, episodes.len() as u64, seed);
    config.arm = Some(arm.to_string());
    let mut summary = Summary::from_records(&config, &episodes);
    let (prior, uniform) = paired_exploration(
        &config.domain,
        &states,
        measure.as_ref().map(|p| &p.model),
        seed,
    )
    .map_err(value_error)?;
    summary.explore_unsafe_prior = prior;
    summary.explore_unsafe_uniform = uniform;
    summary.updates = updates;
    summary.transitions = transitions;
    summary.wall_s = wall_s;
    summary
        .write(&dir.join("summary.json"))
        .map_err(value_error)?;
    serde_json::to_string(&summary).map_err(|e| value_error(e.into()))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(episode_eps, m)?)?;
    m.add_function(wrap_pyfunction!(write_run, m)?)?;
    Ok(())
}
