//! Layer 3 of mdn-priors (docs/architecture.md): the algorithm without its transport. The
//! domains and their costs and safety, exploration, replay, the rate limiter, DDPG, prior model
//! files, the training cores (`train`: one `ActorCore`, one `LearnerCore`), checkpoints and
//! records. A fleet plugs in through [`train::PriorSource`] and the `#[repr(C)]`
//! [`train::Episode`] and [`train::Transition`]; this crate cannot name iceoryx2.

pub mod checkpoint;
pub mod ddpg;
pub mod domain;
pub mod explore;
pub mod files;
pub mod final_policy;
pub mod gate;
pub mod limiter;
pub mod perception;
pub mod prior_model;
pub mod record;
pub mod replay;
pub mod safety;
pub mod seed;
pub mod seq;
pub mod step_cost;
pub mod train;

// The lower layers' modules under the names the files use (`crate::nn::Mlp`, `crate::mdn`).
#[cfg(test)]
use mdnp_kernels::gemm;
use mdnp_nn as nn;
use mdnp_nn::mdn;
