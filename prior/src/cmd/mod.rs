//! One module per `prior` subcommand: its flags (`Args`) and its `run`.

pub mod collect;
pub mod evaluate;
pub mod logprob;
pub mod plot;
pub mod sample;
pub mod serve;
pub mod swap;
pub mod train;
