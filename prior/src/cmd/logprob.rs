//! The prior's log-density of state-action pairs: CSV sx,sy,ax,ay,log_prob on stdout.

use crate::cli::*;
use anyhow::{bail, Context, Result};
use common::domain::{Domain, Point};
use common::prior_model::{csv_row_error, csv_with_columns};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The flags of `prior logprob`.
#[derive(clap::Args, Clone, Debug)]
pub struct LogprobArgs {
    /// Trained prior.
    #[arg(long)]
    pub model: PathBuf,
    /// A CSV of state-action pairs with columns sx,sy,ax,ay (header line; other columns
    /// ignored, so an expert CSV serves as it is).
    #[arg(long)]
    pub pairs: PathBuf,
    /// Refuse the model unless it was trained for this domain.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Option<Domain>,
    /// Use a model with a --domain other than the one it was trained for.
    #[arg(long)]
    pub allow_domain_mismatch: bool,
}

/// One row of the pairs CSV.
#[derive(Deserialize)]
struct PairRow {
    sx: f64,
    sy: f64,
    ax: f64,
    ay: f64,
}

/// The pairs of a CSV with columns `sx,sy,ax,ay` (by name), every value finite.
fn read_pairs(path: &Path) -> Result<Vec<(Point, [f64; 2])>> {
    let what = path.display();
    let need = ["sx", "sy", "ax", "ay"];
    let (mut r, headers) = csv_with_columns(path, "pairs", &need, "need sx,sy,ax,ay")?;
    let mut out = Vec::new();
    for (i, row) in r.deserialize::<PairRow>().enumerate() {
        let line = i + 2;
        let p = row.map_err(|e| csv_row_error(&what, line, &headers, e))?;
        for (name, v) in need.iter().zip([p.sx, p.sy, p.ax, p.ay]) {
            if !v.is_finite() {
                bail!("{what}: line {line}: `{name}` is {v}, values must be finite");
            }
        }
        out.push(([p.sx, p.sy], [p.ax, p.ay]));
    }
    if out.is_empty() {
        bail!("{what} holds no pairs");
    }
    Ok(out)
}

pub fn run(args: &LogprobArgs) -> Result<()> {
    let m = load_model(
        &args.model,
        args.domain.as_ref(),
        args.allow_domain_mismatch,
    )?;
    let pairs = read_pairs(&args.pairs)?;
    let states: Vec<Point> = pairs.iter().map(|p| p.0).collect();
    let what = args.pairs.display().to_string();
    check_states_in(args.domain.as_ref().unwrap_or(&m.domain), &states, &what)?;
    use std::io::Write;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    let write_err = "writing log-densities to stdout";
    out.write_all(b"sx,sy,ax,ay,log_prob\n")
        .context(write_err)?;
    for (s, a) in &pairs {
        let lp = m.log_density(*s, *a);
        writeln!(out, "{},{},{},{},{lp}", s[0], s[1], a[0], a[1]).context(write_err)?;
    }
    out.flush().context(write_err)?;
    Ok(())
}
