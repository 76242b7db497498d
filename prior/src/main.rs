//! `prior`: collect expert data, train / sample / plot / evaluate the mixture density prior.

mod collect;
mod planner;
mod plot;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand, ValueEnum};
use common::domain::{Domain, Kind, Point};
use common::prior_model::ExpertData;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "prior",
    version,
    about = "The mixture density network exploration prior: expert data, training, sampling, figures"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Source {
    /// cross: the method's scripted "human expert" (both pure actions per corridor state).
    Scripted,
    /// pothole: an A* planner around the inflated potholes, every trajectory replayed and checked.
    Planner,
    /// pothole: DDPG experts (the method's way), trained with the solo trainer.
    Ddpg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum What {
    /// The expert data as arrows coloured by heading (needs --data and --domain).
    Data,
    /// Actions sampled from the prior at states on a grid (needs --model).
    Samples,
    /// The prior's density over the action square at chosen states (needs --model).
    Density,
}

#[derive(Subcommand)]
enum Command {
    /// Collect expert state-action pairs into the contract's CSV (task,sx,sy,ax,ay).
    Collect {
        /// Domain: cross, pothole or a TOML domain file.
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Domain,
        /// Output CSV path.
        #[arg(long)]
        out: PathBuf,
        /// Where the experts come from (default: scripted for cross, planner for pothole).
        #[arg(long, value_enum)]
        source: Option<Source>,
        /// Random seed (states for scripted, tasks for planner).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Target number of pairs (default 20000 scripted, 25000 planner). Scripted: exactly
        /// this many; planner: whole trajectories until at least this many.
        #[arg(long)]
        pairs: Option<usize>,
        /// Planner: clearance kept from pothole rims and walls (raw units).
        #[arg(long, default_value_t = 0.5)]
        margin: f64,
        /// Planner: A* grid spacing (raw units).
        #[arg(long, default_value_t = 0.25)]
        resolution: f64,
        /// Planner: stop after this many random tasks even if --pairs is not reached.
        #[arg(long)]
        max_tasks: Option<usize>,
        /// ddpg: number of random source tasks.
        #[arg(long, default_value_t = 50)]
        tasks: usize,
        /// ddpg: DDPG seeds per task.
        #[arg(long, default_value_t = 10)]
        seeds: usize,
        /// ddpg: parallel training jobs (default: the number of cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Draw a figure as PNG: the expert data, the prior's samples, or its density.
    Plot {
        /// What to draw (default: data with --data, samples with --model).
        #[arg(long, value_enum)]
        what: Option<What>,
        /// Expert data CSV (for --what data).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Domain of the data (--what data), or the domain a model must match.
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Option<Domain>,
        /// Trained prior (for --what samples / density).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Use a model with a --domain other than the one it was trained for.
        #[arg(long)]
        allow_domain_mismatch: bool,
        /// Output PNG path.
        #[arg(long)]
        out: PathBuf,
        /// States for --what density, repeatable (default: each corridor and the centre for
        /// cross, near the potholes for pothole).
        #[arg(long = "state", value_parser = common::cli::parse_point)]
        states: Vec<Point>,
        /// --what samples: samples per grid state.
        #[arg(long, default_value_t = 3)]
        n: usize,
        /// --what samples: grid states per axis.
        #[arg(long, default_value_t = 18)]
        grid: usize,
        /// --what data: at most this many arrows (a seeded subsample).
        #[arg(long, default_value_t = 3000)]
        max_arrows: usize,
        /// Random seed (subsample, samples).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} {{msg}}"
        ))
        .expect("valid template"),
    );
    bar
}

fn main() -> ExitCode {
    common::cli::run(|| {
        let cli = Cli::parse();
        match cli.command {
            Command::Collect {
                domain,
                out,
                source,
                seed,
                pairs,
                margin,
                resolution,
                max_tasks,
                tasks,
                seeds,
                jobs,
            } => {
                let source = source.unwrap_or(match domain.kind {
                    Kind::Cross => Source::Scripted,
                    Kind::Pothole => Source::Planner,
                });
                let t0 = Instant::now();
                let data = match source {
                    Source::Scripted => {
                        collect::scripted_cross(&domain, pairs.unwrap_or(20_000), seed)?
                    }
                    Source::Planner => {
                        if !(margin >= 0.0 && margin.is_finite()) {
                            bail!("--margin {margin} must be a non-negative number");
                        }
                        if !(resolution > 0.0 && resolution.is_finite()) {
                            bail!("--resolution {resolution} must be positive");
                        }
                        let target = pairs.unwrap_or(25_000);
                        let cfg = planner::PlannerConfig { resolution, margin };
                        let bar = progress_bar(target as u64, "planning");
                        let (data, stats) =
                            collect::planner_pothole(&domain, target, max_tasks, cfg, seed, &bar)?;
                        println!(
                            "planner: {} random tasks, {} safe trajectories kept, {} refused (no path or unsafe replay)",
                            stats.tasks, stats.kept, stats.refused
                        );
                        data
                    }
                    Source::Ddpg => {
                        let _ = (tasks, seeds, jobs);
                        bail!("--source ddpg is not available yet: it needs the solo DDPG trainer (common::train), which has not landed; use --source planner");
                    }
                };
                if data.is_empty() {
                    bail!("no expert pairs were collected");
                }
                data.write_csv(&out)?;
                println!(
                    "wrote {} pairs to {} ({:.2} s)",
                    data.len(),
                    out.display(),
                    t0.elapsed().as_secs_f64()
                );
                Ok(())
            }
            Command::Plot {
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
            } => {
                let what = what.unwrap_or(if data.is_some() {
                    What::Data
                } else {
                    What::Samples
                });
                match what {
                    What::Data => {
                        let path = data.context("--what data needs --data data.csv")?;
                        let domain = domain.context(
                            "--what data needs --domain (the data's domain, drawn as background)",
                        )?;
                        let d = ExpertData::read_csv(&path)?;
                        plot::plot_data(&domain, &d.states, &d.actions, max_arrows, seed, &out)?;
                    }
                    What::Samples | What::Density => {
                        let _ = (model, allow_domain_mismatch, states, n, grid);
                        bail!("plotting a model is not available yet (the MDN has not landed)");
                    }
                }
                println!("wrote {}", out.display());
                Ok(())
            }
        }
    })
}
