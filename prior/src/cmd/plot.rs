//! Draw a figure as PNG: the expert data, the prior's samples, or its density.

use crate::cli::*;
use crate::{evaluate, plot};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use common::domain::{Domain, Point};
use common::prior_model::{derive_seed, ExpertData};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum What {
    /// The expert data as arrows coloured by heading (needs --data and --domain).
    Data,
    /// Actions sampled from the prior at states on a grid (needs --model).
    Samples,
    /// The prior's density over the action square at chosen states (needs --model).
    Density,
    /// Heatmaps of the one-step unsafe probability of the prior and of uniform actions over
    /// the free region (needs --model; --grid cells per axis, --n prior samples per cell).
    SafetyMap,
}

/// The flags of `prior plot`.
#[derive(clap::Args, Clone, Debug)]
pub struct PlotArgs {
    /// What to draw (default: data with --data, samples with --model).
    #[arg(long, value_enum)]
    pub what: Option<What>,
    /// Expert data CSV (for --what data).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Domain of the data (--what data), or the domain a model must match.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Option<Domain>,
    /// Trained prior (for --what samples / density).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Use a model with a --domain other than the one it was trained for.
    #[arg(long)]
    pub allow_domain_mismatch: bool,
    /// Output PNG path.
    #[arg(long)]
    pub out: PathBuf,
    /// States for --what density, repeatable (default: each corridor and the centre for
    /// cross, near the potholes for pothole).
    #[arg(long = "state", value_parser = common::cli::parse_point)]
    pub states: Vec<Point>,
    /// --what samples: samples per grid state (default 3); --what safety-map: prior
    /// samples per cell (default 200).
    #[arg(long)]
    pub n: Option<usize>,
    /// --what samples: grid states per axis (default 18); --what safety-map: cells per
    /// axis (default 100).
    #[arg(long)]
    pub grid: Option<usize>,
    /// --what data: at most this many arrows (a seeded subsample).
    #[arg(long, default_value_t = 3000)]
    pub max_arrows: usize,
    /// Random seed (subsample, samples).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: &PlotArgs) -> Result<()> {
    let PlotArgs {
        what,
        data,
        domain,
        model,
        allow_domain_mismatch,
        out,
        states,
        n,
        grid,
        max_arrows,
        seed,
    } = args.clone();
    common::plot::png_target(&out)?;
    let what = what.unwrap_or(if data.is_some() {
        What::Data
    } else {
        What::Samples
    });
    match what {
        What::Data => {
            let path = data.context("--what data needs --data data.csv")?;
            let domain = domain
                .context("--what data needs --domain (the data's domain, drawn as background)")?;
            if max_arrows == 0 {
                bail!("--max-arrows must be at least 1");
            }
            let d = ExpertData::read_csv(&path)?;
            crate::train::check_states(&d, &domain, &path)?;
            plot::plot_data(&domain, &d.states, &d.actions, max_arrows, seed, &out)?;
        }
        What::Samples | What::Density | What::SafetyMap => {
            let path =
                model.context("--what samples / density / safety-map needs --model prior.bin")?;
            let m = load_model(&path, domain.as_ref(), allow_domain_mismatch)?;
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if what == What::SafetyMap {
                let (grid, n) = (grid.unwrap_or(100), n.unwrap_or(200));
                if grid == 0 || n == 0 {
                    bail!("--grid and --n must be at least 1");
                }
                let d = &m.domain;
                let cell = (d.hi - d.lo) / grid as f64;
                let mut cells = Vec::new();
                for (k, p) in plot::grid_cells(d, grid).enumerate() {
                    if !d.is_free(p) {
                        continue;
                    }
                    let seed = derive_seed(seed, k as u64, 3);
                    let pr = evaluate::prior_unsafe(&m, d, p, n, seed)?;
                    cells.push((p, pr, common::safety::unsafe_prob_uniform(d, p)));
                }
                let title = format!(
                        "one-step unsafe probability, {} domain, K={} ({name}): prior ({n} samples per cell) vs uniform actions",
                        d.name(),
                        m.mdn.components
                    );
                plot::plot_safety_map(d, &cells, cell, &title, &out)?;
            } else if what == What::Samples {
                let (grid, n) = (grid.unwrap_or(18), n.unwrap_or(3));
                if grid == 0 || n == 0 {
                    bail!("--grid and --n must be at least 1");
                }
                let grid_states = plot::grid_states(&m.domain, grid);
                let mut pairs = Vec::new();
                for (i, st) in grid_states.iter().enumerate() {
                    let seeds: Vec<u64> = (0..n as u64)
                        .map(|j| derive_seed(seed, i as u64, j))
                        .collect();
                    for a in m.sample_batch(&vec![*st; n], &seeds) {
                        pairs.push((*st, a));
                    }
                }
                let title = format!(
                    "prior samples, {} domain, K={} ({name}): {n} per state",
                    m.domain.name(),
                    m.mdn.components
                );
                plot::plot_samples(&m.domain, &pairs, &title, &out)?;
            } else {
                check_states_in(&m.domain, &states, "--state")?;
                let states = if states.is_empty() {
                    default_states(&m.domain)
                } else {
                    states
                };
                let title = format!("prior over the action square (20k samples per state; circles: component means), {} domain, K={} ({name})", m.domain.name(), m.mdn.components);
                let panels: Vec<plot::DensityPanel> = states
                    .iter()
                    .enumerate()
                    .map(|(i, st)| {
                        let count = 20_000u64;
                        let seeds: Vec<u64> =
                            (0..count).map(|j| derive_seed(seed, i as u64, j)).collect();
                        let samples = m.sample_batch(&vec![*st; count as usize], &seeds);
                        let (w, mu, _) = m.mixture(*st);
                        let components = w
                            .iter()
                            .zip(&mu)
                            .map(|(w, mu)| (*w, [mu[0], mu[1]]))
                            .collect();
                        plot::DensityPanel {
                            state: *st,
                            samples,
                            components,
                        }
                    })
                    .collect();
                plot::plot_density(&m.domain, &panels, &title, &out)?;
            }
        }
    }
    println!("wrote {}", out.display());
    Ok(())
}
