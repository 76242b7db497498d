//! mdn-priors' facade: the layered crates under `common/` (docs/architecture.md) under the
//! paths the binaries and tests use (`common::nn`, `common::train`, `common::ipc`, ...), and
//! the tools of the binaries that stay here: flags (clap), benches, plots, statistics and the
//! prior's training options.
//!
//! Layers, each a crate that may use only those below it: `mdnp-kernels` (cpu, gemm, tanh) ->
//! `mdnp-nn` (layers, MLP, Adam, the MDN, the column-wise forward) -> `mdnp-core` (domains,
//! exploration, replay, DDPG, prior models, training cores, files) -> `mdnp-ipc` (iceoryx2, the
//! tunnel) -> this crate -> the binaries.

pub use mdnp_core::{
    checkpoint, ddpg, domain, explore, files, final_policy, gate, limiter, perception, prior_model,
    record, replay, safety, step_cost, train,
};
pub use mdnp_ipc as ipc;
pub use mdnp_ipc::tunnel;
pub use mdnp_kernels::{cpu, gemm, tanh};
pub use mdnp_nn as nn;
pub use mdnp_nn::{colwise, mdn};

pub mod bench;
pub mod cli;
#[cfg(feature = "plot")]
pub mod plot;
pub mod prior_train;
pub mod stats;
