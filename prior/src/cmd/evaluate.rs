//! Measure the prior: sample modes at states, and prior-only (eps = 1) rollouts from the
//! target task's start against uniform random actions. Last stdout line: JSON.

use crate::cli::*;
use crate::evaluate;
use anyhow::{bail, Result};
use common::domain::{Domain, Point};
use std::path::PathBuf;

/// The flags of `prior evaluate`.
#[derive(clap::Args, Clone, Debug)]
pub struct EvaluateArgs {
    /// Trained prior.
    #[arg(long)]
    pub model: PathBuf,
    /// Domain to evaluate in (default: the model's own).
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Option<Domain>,
    /// Use a model with a --domain other than the one it was trained for.
    #[arg(long)]
    pub allow_domain_mismatch: bool,
    /// States for the mode table, repeatable (default: each corridor and the centre for
    /// cross, near the potholes for pothole).
    #[arg(long = "state", value_parser = common::cli::parse_point)]
    pub states: Vec<Point>,
    /// Samples per state for the mode table.
    #[arg(long, default_value_t = 2000)]
    pub n: usize,
    /// Rollout episodes per policy (prior, uniform).
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Instead: the safety map, the one-step unsafe probability of the prior (--n samples
    /// per cell) and of uniform actions (--n-uniform samples, and exactly) at the walls,
    /// corners, pothole rims and inside the potholes. Last stdout line: {"cells": [...]}.
    #[arg(long)]
    pub safety_map: bool,
    /// --safety-map: uniform samples per cell.
    #[arg(long, default_value_t = 20000)]
    pub n_uniform: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: &EvaluateArgs) -> Result<()> {
    let EvaluateArgs {
        model,
        domain,
        allow_domain_mismatch,
        states,
        n,
        episodes,
        safety_map,
        n_uniform,
        seed,
    } = args.clone();
    let m = load_model(&model, domain.as_ref(), allow_domain_mismatch)?;
    let domain = domain.unwrap_or_else(|| m.domain.clone());
    if safety_map {
        if n == 0 || n_uniform == 0 {
            bail!("--n and --n-uniform must be at least 1");
        }
        let cells = evaluate::safety_map(&m, &domain, n, n_uniform, seed)?;
        println!(
                "one-step unsafe probability ({n} prior samples, {n_uniform} uniform samples per cell; exact = closed form):"
            );
        println!(
            "{:>7} {:>28} {:>8} {:>8} {:>6} {:>8} {:>8} {:>8}",
            "kind", "where", "x", "y", "d", "prior", "uniform", "exact"
        );
        for c in &cells {
            println!(
                "{:>7} {:>28} {:>8.2} {:>8.2} {:>6.2} {:>8.4} {:>8.4} {:>8.4}",
                c.kind, c.label, c.x, c.y, c.d, c.prior_unsafe, c.uniform_unsafe, c.uniform_exact
            );
        }
        println!("{}", serde_json::json!({ "cells": cells }));
        return Ok(());
    }
    if n == 0 || episodes == 0 {
        bail!("--n (samples per state) and --episodes (rollouts per policy) must be at least 1");
    }
    check_states_in(&domain, &states, "--state")?;
    let states = if states.is_empty() {
        default_states(&domain)
    } else {
        states
    };
    let modes = evaluate::modes(&m, &states, n, seed);
    let recovery = evaluate::mode_recovery(&m, &domain, n, seed);
    if !recovery.is_empty() {
        println!(
            "mode recovery ({n} samples per state; fraction within {} of each expected mode):",
            evaluate::RECOVERY_RADIUS
        );
        for r in &recovery {
            let parts: Vec<String> = r
                .modes
                .iter()
                .zip(&r.fractions)
                .map(|(md, f)| format!("({:+},{:+}) {f:.3}", md[0], md[1]))
                .collect();
            println!(
                "{:>11} ({:.1},{:.1}): {}  near any {:.3}",
                r.name,
                r.state[0],
                r.state[1],
                parts.join("  "),
                r.near_any
            );
        }
    }
    println!("sample modes ({n} samples per state; fraction within 0.35 of each pure action):");
    println!(
        "{:>14} {:>6} {:>6} {:>6} {:>6} {:>6}",
        "state", "-x", "+x", "-y", "+y", "other"
    );
    for md in &modes {
        let st = format!("({:.1},{:.1})", md.state[0], md.state[1]);
        let p = md.pure;
        println!(
            "{st:>14} {:>6.3} {:>6.3} {:>6.3} {:>6.3} {:>6.3}",
            p[0], p[1], p[2], p[3], md.other
        );
    }
    println!("mixture at those states (weight, mean, std devs, correlation per component):");
    for st in &states {
        let (w, mu, cov) = m.mixture(*st);
        let comps: Vec<String> = (0..w.len())
            .map(|k| {
                let (sx, sy) = (cov[k][(0, 0)].sqrt(), cov[k][(1, 1)].sqrt());
                let rho = cov[k][(0, 1)] / (sx * sy);
                format!(
                    "w {:.3} mu ({:+.3},{:+.3}) sd ({:.3},{:.3}) rho {:+.2}",
                    w[k], mu[k][0], mu[k][1], sx, sy, rho
                )
            })
            .collect();
        println!("  ({:.1},{:.1}): {}", st[0], st[1], comps.join(" | "));
    }
    let (prior, uniform) = evaluate::prior_vs_uniform(&m, &domain, episodes, seed);
    let ratio = uniform.safety_per_step / prior.safety_per_step;
    for (name, r) in [("prior (eps=1)", &prior), ("uniform", &uniform)] {
        println!(
                "{name:>14}: {} episodes, {} steps, safety {} ({} collisions, {} pothole visits), {:.4} per step, goal reached {}",
                r.episodes, r.steps, r.safety, r.collisions, r.pothole_visits, r.safety_per_step, r.reached_goal
            );
    }
    println!("uniform / prior safety per step: {ratio:.2}");
    println!(
        "{}",
        serde_json::json!({ "modes": modes, "mode_recovery": recovery, "prior": prior, "uniform": uniform, "uniform_over_prior_safety_per_step": ratio })
    );
    Ok(())
}
