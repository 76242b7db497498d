//! `prior bench`'s in-process timing loop (common::bench::time_inprocess_batched), so that
//! `python -m mdn_priors.bench` measures the Rust rate and `Prior.sample` in one process.

use crate::arrays::array;
use crate::env::domain_arg;
use crate::prior::Prior;
use numpy::ndarray::Ix2;
use numpy::PyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// `prior bench`'s pool of `n` states spread over the domain's box.
#[pyfunction]
fn state_pool<'py>(
    py: Python<'py>,
    domain: &Bound<'py, PyAny>,
    n: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let d = domain_arg(domain)?;
    let pool = common::bench::prior_state_pool(&d, n);
    Ok(array(py, Ix2(n, 2), pool.into_flattened()))
}

/// Samples per second of `reps` in-process `sample_batch` calls of `batch` states from the
/// pool of 4096 states (round `round`), as `prior bench` times them.
#[pyfunction]
fn inprocess_sample_rate(
    py: Python<'_>,
    prior: &Prior,
    batch: usize,
    reps: usize,
    round: usize,
) -> PyResult<f64> {
    let pool = common::bench::prior_state_pool(&prior.model.domain, 4096);
    if !(1..pool.len()).contains(&batch) || reps == 0 {
        return Err(PyValueError::new_err(format!(
            "batch {batch} must be in 1..{} and reps {reps} at least 1",
            pool.len()
        )));
    }
    let mut seeds = vec![0u64; batch];
    let model = &prior.model;
    Ok(py.detach(|| {
        common::bench::time_inprocess_batched(model, &pool, batch, reps, round, &mut seeds, 1.0)
    }))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(state_pool, m)?)?;
    m.add_function(wrap_pyfunction!(inprocess_sample_rate, m)?)?;
    Ok(())
}
