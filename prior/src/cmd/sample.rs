//! Sample actions from a trained prior: CSV sx,sy,ax,ay on stdout, N rows per state.

use crate::cli::*;
use anyhow::{bail, Context, Result};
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

/// States sampled in one batch: the output streams, so `--n` is not bounded by memory.
const CHUNK: usize = 4096;

pub fn run(args: &SampleArgs) -> Result<()> {
    if args.n == 0 {
        bail!("--n must be at least 1 (samples per state)");
    }
    let m = load_model(
        &args.model,
        args.domain.as_ref(),
        args.allow_domain_mismatch,
    )?;
    let (states, what) = match &args.states {
        Some(path) => (read_states(path)?, path.display().to_string()),
        None => (args.state.clone(), "--state".to_string()),
    };
    check_states_in(args.domain.as_ref().unwrap_or(&m.domain), &states, &what)?;
    let (n, seed) = (args.n, args.seed);
    use std::io::Write;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let write_err = "writing samples to stdout";
    out.write_all(b"sx,sy,ax,ay\n").context(write_err)?;
    for (i, st) in states.iter().enumerate() {
        for first in (0..n).step_by(CHUNK) {
            let seeds: Vec<u64> = (first..n.min(first + CHUNK))
                .map(|j| derive_seed(seed, i as u64, j as u64))
                .collect();
            for a in m.sample_batch(&vec![*st; seeds.len()], &seeds) {
                writeln!(out, "{},{},{},{}", st[0], st[1], a[0], a[1]).context(write_err)?;
            }
        }
    }
    out.flush().context(write_err)?;
    Ok(())
}
