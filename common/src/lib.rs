//! mdn-priors core library: the domains, the hand-written neural networks (MLP, Adam, the
//! mixture density network, DDPG), replay, exploration, file formats and the iceoryx2 fleet
//! plumbing. Every binary is a thin loop around this crate.

pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod colwise;
pub mod ddpg;
pub mod domain;
pub mod explore;
pub mod files;
pub mod final_policy;
pub mod gate;
pub mod gemm;
pub mod ipc;
pub mod limiter;
pub mod mdn;
pub mod nn;
pub mod perception;
#[cfg(feature = "plot")]
pub mod plot;
pub mod prior_model;
pub mod prior_train;
pub mod record;
pub mod replay;
pub mod safety;
pub mod stats;
pub mod step_cost;
pub mod tanh;
pub mod train;
pub mod tunnel;
