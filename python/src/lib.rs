//! `mdn_priors._native`: the library's own types for Python (docs/python.md). Each module
//! registers its classes and functions; the Python package (python/mdn_priors/) builds the
//! Gymnasium API on them. Every error is a Python exception naming what is wrong.

use pyo3::prelude::*;

mod arrays;
mod bench;
mod client;
mod env;
mod prior;
mod run;
mod train;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    env::register(m)?;
    prior::register(m)?;
    train::register(m)?;
    bench::register(m)?;
    client::register(m)?;
    run::register(m)?;
    Ok(())
}
