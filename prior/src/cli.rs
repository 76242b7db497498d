//! What the `prior` subcommands share: progress bars, loading a model against a domain, and
//! the states they are asked about.

use anyhow::{bail, Result};
use common::domain::{Domain, Kind, Point};
use common::prior_model::{csv_row_error, csv_with_columns, PriorModel};
use serde::Deserialize;
use std::io::IsTerminal;
use std::path::Path;

pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} (about {{eta}} left) {{msg}}"
        ))
        .expect("valid template"),
    );
    bar
}

/// Load a model, checking it against `--domain` when one is given.
pub fn load_model(
    path: &std::path::Path,
    domain: Option<&Domain>,
    allow_mismatch: bool,
) -> Result<PriorModel> {
    match domain {
        Some(d) => PriorModel::load_for(path, d, allow_mismatch),
        None => PriorModel::load(path),
    }
}

/// Default states for density plots and the mode table: each corridor and the centre for
/// cross; near the potholes (and the target start) for pothole.
pub fn default_states(domain: &Domain) -> Vec<Point> {
    match domain.kind {
        Kind::Cross => {
            let c = (domain.corridor_lo + domain.corridor_hi) / 2.0;
            let q1 = domain.lo + (domain.hi - domain.lo) * 0.2;
            let q3 = domain.lo + (domain.hi - domain.lo) * 0.8;
            vec![[q1, c], [q3, c], [c, q1], [c, q3], [c, c]]
        }
        Kind::Pothole => {
            let mut out = vec![domain.task.start];
            // Just outside each pothole's rim, on the side facing the box centre, plus the
            // midpoint between the first two potholes.
            let mid = (domain.lo + domain.hi) / 2.0;
            for h in domain.potholes.iter().take(5) {
                let (dx, dy) = (mid - h.x, mid - h.y);
                let norm = dx.hypot(dy);
                let (ux, uy) = if norm > 1e-9 {
                    (dx / norm, dy / norm)
                } else {
                    (0.0, 1.0)
                };
                let p = [h.x + ux * (h.radius + 1.5), h.y + uy * (h.radius + 1.5)];
                if domain.is_free(p) && !domain.in_pothole(p) {
                    out.push(p);
                }
            }
            out.truncate(6);
            out
        }
    }
}

pub use common::prior_model::check_states_in;

/// One row of a states CSV (`sx,sy`; other columns ignored).
#[derive(Deserialize)]
struct StateRow {
    sx: f64,
    sy: f64,
}

/// A CSV of states: columns `sx,sy` by name (header line), other columns ignored.
pub fn read_states(path: &Path) -> Result<Vec<Point>> {
    let what = path.display();
    let (mut r, headers) = csv_with_columns(path, "states", &["sx", "sy"], "need sx,sy")?;
    let mut out = Vec::new();
    for (i, row) in r.deserialize::<StateRow>().enumerate() {
        let line = i + 2;
        let row = row.map_err(|e| csv_row_error(&what, line, &headers, e))?;
        for (name, v) in [("sx", row.sx), ("sy", row.sy)] {
            if !v.is_finite() {
                bail!("{what}: line {line}: `{name}` is {v}, states must be finite");
            }
        }
        out.push([row.sx, row.sy]);
    }
    if out.is_empty() {
        bail!("{what} holds no states");
    }
    Ok(out)
}
