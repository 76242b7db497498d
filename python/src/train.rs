//! `train_prior`: the trainer of `prior train` (common::prior_train) on arrays. The same
//! numbers, options and seed give the same model as `prior train` on a CSV of them, but for
//! the training's recorded wall time.

use crate::arrays::{points, value_error};
use crate::env::domain_arg;
use crate::prior::Prior;
use common::prior_model::{DataSource, ExpertData};
use common::prior_train::{train_prior as train, TrainOptions};
use numpy::{PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Trains a prior on `(states, actions)` (`tasks`: each pair's task id, 0 when not given;
/// `goals`: each pair's goal, for `goal_conditioned`), recording `name` as its data file;
/// `options_json`: `TrainOptions` as JSON (unknown keys refused).
#[pyfunction]
#[pyo3(signature = (states, actions, domain, options_json, tasks=None, goals=None, name="arrays".to_string()))]
#[allow(clippy::too_many_arguments)]
fn train_prior(
    py: Python<'_>,
    states: PyReadonlyArray2<'_, f64>,
    actions: PyReadonlyArray2<'_, f64>,
    domain: &Bound<'_, PyAny>,
    options_json: &str,
    tasks: Option<PyReadonlyArray1<'_, i64>>,
    goals: Option<PyReadonlyArray2<'_, f64>>,
    name: String,
) -> PyResult<Prior> {
    let domain = domain_arg(domain)?;
    let options: TrainOptions = serde_json::from_str(options_json)
        .map_err(|e| PyValueError::new_err(format!("train_prior options: {e}")))?;
    let s = points(&states, "states")?;
    let a = points(&actions, "actions")?;
    let n = s.len();
    let rows = |what: &str, len: usize| -> PyResult<()> {
        if len != n {
            return Err(PyValueError::new_err(format!(
                "{what} has {len} rows for {n} states: give one per state"
            )));
        }
        Ok(())
    };
    rows("actions", a.len())?;
    if let Some(i) = a
        .iter()
        .position(|a| a.iter().any(|v| !(-1.0..=1.0).contains(v)))
    {
        return Err(PyValueError::new_err(format!(
            "actions[{i}] = ({}, {}) is outside the action box [-1, 1]^2",
            a[i][0], a[i][1]
        )));
    }
    let task: Vec<u32> = match &tasks {
        None => vec![0; n],
        Some(t) => {
            let t = t
                .as_slice()
                .map_err(|_| PyValueError::new_err("tasks must be a C-contiguous int64 array"))?;
            rows("tasks", t.len())?;
            t.iter()
                .enumerate()
                .map(|(i, &v)| {
                    u32::try_from(v).map_err(|_| {
                        PyValueError::new_err(format!(
                            "tasks[{i}] = {v} is not a task id (0 to 4294967295)"
                        ))
                    })
                })
                .collect::<PyResult<_>>()?
        }
    };
    let mut data = ExpertData::default();
    match &goals {
        None => (0..n).for_each(|i| data.push(task[i], s[i], a[i])),
        Some(g) => {
            let g = points(g, "goals")?;
            rows("goals", g.len())?;
            (0..n).for_each(|i| data.push_toward(task[i], s[i], a[i], g[i]));
        }
    }
    let sources = vec![DataSource {
        name: name.clone(),
        pairs: data.len(),
        hash: data.hash(),
    }];
    let trained = py
        .detach(|| {
            train(
                &data,
                sources,
                &domain,
                &options,
                None,
                &name,
                &mut |_, _, _, _, _| {},
            )
        })
        .map_err(value_error)?;
    Ok(Prior {
        model: trained.model,
    })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(train_prior, m)?)?;
    Ok(())
}
