//! Sample actions from a trained prior: CSV sx,sy,ax,ay on stdout, N rows per state.

use crate::cli::*;
use anyhow::{Context, Result};
use common::domain::{Domain, Point};
use common::prior_model::derive_seed;
use std::path::PathBuf;

/// The flags of `prior sample`.
#[derive(clap::Args, Clone, Debug)]
pub struct SampleArgs {
    /// Trained prior.
    #[arg(long)]
    pub model: PathBuf,
    /// A state X,Y (repeatable).
    #[arg(long = "state", value_parser = common::cli::parse_point, required_unless_present = "states")]
    pub state: Vec<Point>,
    /// A CSV of states with columns sx,sy (header line; other columns ignored).
    #[arg(long, conflicts_with = "state")]
    pub states: Option<PathBuf>,
    /// Samples per state.
    #[arg(long, default_value_t = 1)]
    pub n: usize,
    /// Seed; the output is a pure function of (model, states, n, seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refuse the model unless it was trained for this domain.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Option<Domain>,
    /// Use a model with a --domain other than the one it was trained for.
    #[arg(long)]
    pub allow_domain_mismatch: bool,
}

pub fn run(args: &SampleArgs) -> Result<()> {
    let m = load_model(
        &args.model,
        args.domain.as_ref(),
        args.allow_domain_mismatch,
    )?;
    let states = match &args.states {
        Some(path) => read_states(path)?,
        None => args.state.clone(),
    };
    let (n, seed) = (args.n, args.seed);
    let mut out = String::from("sx,sy,ax,ay\n");
    for (i, st) in states.iter().enumerate() {
        let seeds: Vec<u64> = (0..n as u64)
            .map(|j| derive_seed(seed, i as u64, j))
            .collect();
        for a in m.sample_batch(&vec![*st; n], &seeds) {
            out.push_str(&format!("{},{},{},{}\n", st[0], st[1], a[0], a[1]));
        }
    }
    use std::io::Write;
    std::io::stdout()
        .lock()
        .write_all(out.as_bytes())
        .context("writing samples to stdout")?;
    Ok(())
}
