//! numpy arrays in and out. The Python side hands over C-contiguous float64 arrays
//! (python/mdn_priors/_arrays.py converts other real dtypes); here they are read as they lie,
//! without a copy, and checked for shape and finiteness.

use common::domain::{Domain, Point};
use numpy::ndarray::{Array, Dimension};
use numpy::{PyArray, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// A Python `ValueError` with the error's whole chain on one line.
pub fn value_error(e: anyhow::Error) -> PyErr {
    PyValueError::new_err(format!("{e:#}"))
}

/// The rows of an `(n, 2)` float64 array named `name`, each finite.
pub fn points<'a>(a: &'a PyReadonlyArray2<'_, f64>, name: &str) -> PyResult<&'a [Point]> {
    let shape = a.shape();
    if shape.len() != 2 || shape[1] != 2 {
        return Err(PyValueError::new_err(format!(
            "{name} must have shape (n, 2), got {shape:?}"
        )));
    }
    let flat = a.as_slice().map_err(|_| {
        PyValueError::new_err(format!("{name} must be a C-contiguous float64 array"))
    })?;
    if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{name}[{}, {}] is {}: values must be finite",
            i / 2,
            i % 2,
            flat[i]
        )));
    }
    let (rows, rest) = flat.as_chunks::<2>();
    debug_assert!(rest.is_empty());
    Ok(rows)
}

/// [`points`], each row in `domain`'s free region.
pub fn states_in<'a>(
    a: &'a PyReadonlyArray2<'_, f64>,
    name: &str,
    domain: &Domain,
) -> PyResult<&'a [Point]> {
    let rows = points(a, name)?;
    common::prior_model::check_states_in(domain, rows, name).map_err(value_error)?;
    Ok(rows)
}

/// An owned array of `shape` for Python.
pub fn array<'py, D: Dimension>(
    py: Python<'py>,
    shape: D,
    values: Vec<f64>,
) -> Bound<'py, PyArray<f64, D>> {
    let a = Array::from_shape_vec(shape, values).expect("the values fill the shape");
    PyArray::from_owned_array(py, a)
}

/// The `(n, 2)` array `goals`, one goal per state of `n` states, each in `domain`'s free region.
pub fn goal_rows<'a>(
    goals: &'a PyReadonlyArray2<'_, f64>,
    n: usize,
    domain: &Domain,
) -> PyResult<&'a [Point]> {
    let rows = states_in(goals, "goals", domain)?;
    if rows.len() != n {
        return Err(PyValueError::new_err(format!(
            "goals has {} rows for {n} states: give one goal per state",
            rows.len()
        )));
    }
    Ok(rows)
}
