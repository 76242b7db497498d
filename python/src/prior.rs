//! The prior (common/core/src/prior_model.rs): a trained mixture density network with its domain.
//! `sample` draws as `prior sample` does (state `i` of a call with seed `s` gets
//! `derive_seed(s, i, 0)`: prior/src/cmd/sample.rs with one sample per state).

use crate::arrays::{array, goal_rows, points, states_in, value_error};
use crate::env::{domain_arg, Domain};
use common::domain::Point;
use common::prior_model::{derive_seed, PriorModel};
use numpy::ndarray::{Ix1, Ix2, Ix3, Ix4};
use numpy::{PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::PathBuf;

#[pyclass(module = "mdn_priors._native")]
pub struct Prior {
    pub model: PriorModel,
}

/// The mixture's parameters at `n` states: weights `(n, K)`, means `(n, K, 2)`, covariances
/// `(n, K, 2, 2)`.
type Mixture<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray3<f64>>,
    Bound<'py, PyArray4<f64>>,
);

impl Prior {
    /// One goal per state (`None`: the model's own, its domain's target goal): refused for a
    /// prior without goals, or when the rows do not match the states.
    fn goals(
        &self,
        goals: Option<&PyReadonlyArray2<'_, f64>>,
        n: usize,
    ) -> PyResult<Vec<Option<Point>>> {
        let Some(g) = goals else {
            return Ok(vec![self.model.goal; n]);
        };
        if !self.model.goal_conditioned() {
            return Err(PyValueError::new_err(
                "goals given to a task-agnostic prior (trained without goal_conditioned): it takes states only; call it without goals",
            ));
        }
        let rows = goal_rows(g, n, &self.model.domain)?;
        Ok(rows.iter().map(|g| Some(*g)).collect())
    }
}

#[pymethods]
impl Prior {
    /// Reads a model file; with `domain`, refuses a prior trained for another environment.
    #[staticmethod]
    #[pyo3(signature = (path, domain=None))]
    fn load(path: PathBuf, domain: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        let model = match domain {
            Some(d) => PriorModel::load_for(&path, &domain_arg(d)?, false),
            None => PriorModel::load(&path),
        }
        .map_err(value_error)?;
        Ok(Prior { model })
    }
    fn save(&self, path: PathBuf) -> PyResult<()> {
        self.model.save(&path).map_err(value_error)
    }
    /// The model file's bytes (what `save` writes).
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = self.model.to_bytes().map_err(value_error)?;
        Ok(PyBytes::new(py, &bytes))
    }
    #[getter]
    fn domain(&self) -> Domain {
        Domain::from(&self.model.domain)
    }
    #[getter]
    fn goal_conditioned(&self) -> bool {
        self.model.goal_conditioned()
    }
    /// K, the number of mixture components.
    #[getter]
    fn components(&self) -> usize {
        self.model.mdn.components
    }
    #[getter]
    fn version(&self) -> u64 {
        self.model.version
    }
    /// How it was trained (`TrainInfo` of common/core/src/prior_model.rs) as JSON text.
    #[getter]
    fn train_info_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.model.train).map_err(|e| value_error(e.into()))
    }
    /// The same model with the training's recorded wall time set to `seconds` (the one field
    /// in which two trainings of the same data and seed differ).
    fn with_wall_time(&self, seconds: f64) -> Prior {
        let mut model = self.model.clone();
        model.train.wall_s = seconds;
        Prior { model }
    }
    /// One action per state `(n, 2)`, clipped to `[-1, 1]^2`.
    #[pyo3(signature = (states, seed=None, goals=None))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        states: PyReadonlyArray2<'py, f64>,
        seed: Option<u64>,
        goals: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let states = states_in(&states, "states", &self.model.domain)?;
        let goals = self.goals(goals.as_ref(), states.len())?;
        let seed = seed.unwrap_or_else(rand::random);
        let seeds: Vec<u64> = (0..states.len())
            .map(|i| derive_seed(seed, i as u64, 0))
            .collect();
        let mut xs = Vec::with_capacity(self.model.mdn.input_dim * states.len());
        for (s, g) in states.iter().zip(&goals) {
            self.model.input_into(*s, *g, &mut xs);
        }
        let out = self.model.sample_inputs(&xs, &seeds);
        Ok(array(py, Ix2(out.len(), 2), out.into_flattened()))
    }
    /// `log p(action | state)` of the (unclipped) mixture, one per row `(n,)`.
    #[pyo3(signature = (states, actions, goals=None))]
    fn log_prob<'py>(
        &self,
        py: Python<'py>,
        states: PyReadonlyArray2<'py, f64>,
        actions: PyReadonlyArray2<'py, f64>,
        goals: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let states = states_in(&states, "states", &self.model.domain)?;
        let actions = points(&actions, "actions")?;
        if actions.len() != states.len() {
            return Err(PyValueError::new_err(format!(
                "actions has {} rows for {} states: give one action per state",
                actions.len(),
                states.len()
            )));
        }
        let goals = self.goals(goals.as_ref(), states.len())?;
        let lp: Vec<f64> = (0..states.len())
            .map(|i| {
                self.model
                    .log_density_toward(states[i], goals[i], actions[i])
            })
            .collect();
        Ok(array(py, Ix1(lp.len()), lp))
    }
    /// The mixture at each state: weights `(n, K)`, means `(n, K, 2)`, covariances
    /// `(n, K, 2, 2)`.
    #[pyo3(signature = (states, goals=None))]
    fn mixture<'py>(
        &self,
        py: Python<'py>,
        states: PyReadonlyArray2<'py, f64>,
        goals: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<Mixture<'py>> {
        let states = states_in(&states, "states", &self.model.domain)?;
        let goals = self.goals(goals.as_ref(), states.len())?;
        let (n, k) = (states.len(), self.model.mdn.components);
        let (mut w, mut mu, mut cov) = (
            Vec::with_capacity(n * k),
            Vec::with_capacity(n * k * 2),
            Vec::with_capacity(n * k * 4),
        );
        for (s, g) in states.iter().zip(&goals) {
            let (wk, muk, covk) = self.model.mixture_toward(*s, *g);
            w.extend(wk);
            for m in muk {
                mu.extend(m);
            }
            for c in covk {
                // row-major 2 x 2
                cov.extend([c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]]);
            }
        }
        Ok((
            array(py, Ix2(n, k), w),
            array(py, Ix3(n, k, 2), mu),
            array(py, Ix4(n, k, 2, 2), cov),
        ))
    }
    fn __repr__(&self) -> String {
        format!(
            "Prior(domain={:?}, K={}, goal_conditioned={}, version={})",
            self.model.domain.name(),
            self.model.mdn.components,
            self.model.goal_conditioned(),
            self.model.version
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Prior>()?;
    Ok(())
}
