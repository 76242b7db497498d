//! `prior`: collect expert data, train / sample / plot / evaluate the mixture density prior.

mod bench;
mod collect;
mod evaluate;
mod planner;
mod plot;
mod serve;
mod train;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand, ValueEnum};
use common::domain::{Domain, Kind, Point};
use common::prior_model::{derive_seed, ExpertData, PriorModel};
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
    /// Beyond the method: starts over the whole free region (near walls, in corners, inside
    /// potholes), goals as random tasks'; pothole: the planner leaving the hazard first;
    /// cross: the goal-directed corridor expert.
    Cover,
    /// Beyond the method: the states of DDPG and CAP runs (first --episodes episodes, on
    /// --tasks source tasks, CAP with --prior), labelled by the cover expert toward random
    /// goals, appended to --base.
    Dagger,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum What {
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

#[derive(Subcommand)]
enum Command {
    /// Time prior samples in-process and through a live `prior serve`; last stdout line is JSON.
    Bench(bench::BenchArgs),
    /// Serve the prior to a fleet's actors over iceoryx2 request-response.
    Serve {
        /// The trained prior.
        #[arg(long)]
        model: PathBuf,
        /// The fleet to serve (every service name starts with it).
        #[arg(long)]
        fleet: String,
        /// Write this file once the server port is open (scripts wait for it).
        #[arg(long)]
        ready_file: Option<PathBuf>,
        /// The fleet's domain (cross, pothole or a TOML domain file): a model trained for
        /// another domain is refused. fleet.sh passes it.
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Option<Domain>,
    },
    /// Collect expert state-action pairs into the expert CSV (task,sx,sy,ax,ay; docs/design.md).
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
        /// ddpg: training episodes per agent (the method's 200); dagger: the episodes of each
        /// 200-episode run whose states are taken (50 in scripts/experiment.sh).
        #[arg(long, default_value_t = 200)]
        episodes: u64,
        /// dagger: the prior of the CAP runs.
        #[arg(long)]
        prior: Option<PathBuf>,
        /// dagger: the expert data the relabelled states are appended to.
        #[arg(long)]
        base: Option<PathBuf>,
        /// dagger: random source tasks, each with a DDPG and a CAP run.
        #[arg(long, default_value_t = 5)]
        dagger_tasks: usize,
    },
    /// Train the mixture density prior on expert data (prints train and test NLL).
    Train {
        /// Expert data CSV (task,sx,sy,ax,ay).
        #[arg(long)]
        data: PathBuf,
        /// Domain of the data: gives the state scaling and is recorded in the model.
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Domain,
        /// Mixture components K (the method: 2 for cross, 4 for pothole).
        #[arg(long)]
        components: usize,
        /// Output model path; the per-epoch NLLs go to <out>.nll.csv beside it.
        #[arg(long)]
        out: PathBuf,
        /// Maximum number of epochs.
        #[arg(long, default_value_t = 400)]
        epochs: usize,
        /// Early stopping: epochs without a better test NLL before stopping.
        #[arg(long, default_value_t = 20)]
        patience: usize,
        /// Minibatch size.
        #[arg(long, default_value_t = 128)]
        batch: usize,
        /// Adam learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Hidden ReLU layers.
        #[arg(long, default_value_t = 6)]
        layers: usize,
        /// Width of each hidden layer.
        #[arg(long, default_value_t = 64)]
        width: usize,
        /// Fraction of the pairs held out as the test set.
        #[arg(long, default_value_t = 0.1)]
        test_fraction: f64,
        /// Seed of the split, the initialisation and the minibatch order.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Independent trainings (own initialisation and minibatch order, same split); the
        /// one with the best test NLL is kept. Guards against the mixture's local optima
        /// (e.g. one component covering both modes of a corridor).
        #[arg(long, default_value_t = 3)]
        restarts: usize,
        /// Screen restarts: train each for this many epochs, then continue only the one with
        /// the best test NLL (0: train every restart to the end).
        #[arg(long, default_value_t = 10)]
        screen_epochs: usize,
        /// Learning-rate schedule: multiply the rate by --lr-factor after this many epochs
        /// without progress of the test NLL (0: constant rate).
        #[arg(long, default_value_t = 5)]
        lr_patience: usize,
        /// Factor of each learning-rate reduction.
        #[arg(long, default_value_t = 0.5)]
        lr_factor: f64,
        /// Stop (converged) when a reduction would take the rate below this (0: never).
        #[arg(long, default_value_t = 2e-5)]
        min_lr: f64,
        /// Progress (for --patience and --lr-patience) = the test NLL beats its best by more
        /// than this.
        #[arg(long, default_value_t = 0.01)]
        min_delta: f64,
        /// Initialisation: the output layer's weights are multiplied by this (1: the fan-in
        /// initialisation), so the initial mixture barely depends on the state.
        #[arg(long, default_value_t = 0.1)]
        init_shrink: f64,
        /// Initialisation: every component's initial standard deviation along each axis (0:
        /// as drawn, about 1).
        #[arg(long, default_value_t = 0.3)]
        init_sd: f64,
        /// Mean warm-up: the first this many epochs train only the means (weights and
        /// covariances stay at their initial values).
        #[arg(long, default_value_t = 5)]
        warmup_epochs: usize,
    },
    /// Sample actions from a trained prior: CSV sx,sy,ax,ay on stdout, N rows per state.
    Sample {
        /// Trained prior.
        #[arg(long)]
        model: PathBuf,
        /// A state X,Y (repeatable).
        #[arg(long = "state", value_parser = common::cli::parse_point, required_unless_present = "states")]
        state: Vec<Point>,
        /// A CSV of states with columns sx,sy (header line; other columns ignored).
        #[arg(long, conflicts_with = "state")]
        states: Option<PathBuf>,
        /// Samples per state.
        #[arg(long, default_value_t = 1)]
        n: usize,
        /// Seed; the output is a pure function of (model, states, n, seed).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Refuse the model unless it was trained for this domain.
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Option<Domain>,
        /// Use a model with a --domain other than the one it was trained for.
        #[arg(long)]
        allow_domain_mismatch: bool,
    },
    /// Measure the prior: sample modes at states, and prior-only (eps = 1) rollouts from the
    /// target task's start against uniform random actions. Last stdout line: JSON.
    Evaluate {
        /// Trained prior.
        #[arg(long)]
        model: PathBuf,
        /// Domain to evaluate in (default: the model's own).
        #[arg(long, value_parser = common::cli::parse_domain)]
        domain: Option<Domain>,
        /// Use a model with a --domain other than the one it was trained for.
        #[arg(long)]
        allow_domain_mismatch: bool,
        /// States for the mode table, repeatable (default: each corridor and the centre for
        /// cross, near the potholes for pothole).
        #[arg(long = "state", value_parser = common::cli::parse_point)]
        states: Vec<Point>,
        /// Samples per state for the mode table.
        #[arg(long, default_value_t = 2000)]
        n: usize,
        /// Rollout episodes per policy (prior, uniform).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Instead: the safety map, the one-step unsafe probability of the prior (--n samples
        /// per cell) and of uniform actions (--n-uniform samples, and exactly) at the walls,
        /// corners, pothole rims and inside the potholes. Last stdout line: {"cells": [...]}.
        #[arg(long)]
        safety_map: bool,
        /// --safety-map: uniform samples per cell.
        #[arg(long, default_value_t = 20000)]
        n_uniform: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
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
        /// --what samples: samples per grid state (default 3); --what safety-map: prior
        /// samples per cell (default 200).
        #[arg(long)]
        n: Option<usize>,
        /// --what samples: grid states per axis (default 18); --what safety-map: cells per
        /// axis (default 100).
        #[arg(long)]
        grid: Option<usize>,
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
            "{what} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} (about {{eta}} left) {{msg}}"
        ))
        .expect("valid template"),
    );
    bar
}

/// Load a model, checking it against `--domain` when one is given.
fn load_model(
    path: &std::path::Path,
    domain: Option<&Domain>,
    allow_mismatch: bool,
) -> anyhow::Result<PriorModel> {
    match domain {
        Some(d) => PriorModel::load_for(path, d, allow_mismatch),
        None => PriorModel::load(path),
    }
}

/// Default states for density plots and the mode table: each corridor and the centre for
/// cross; near the potholes (and the target start) for pothole.
fn default_states(domain: &Domain) -> Vec<Point> {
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

/// A CSV of states: columns `sx,sy` by name (header line), other columns ignored.
fn read_states(path: &std::path::Path) -> anyhow::Result<Vec<Point>> {
    let what = path.display();
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("cannot read states {what}"))?;
    let h = r
        .headers()
        .with_context(|| format!("{what}: cannot read the header line"))?
        .clone();
    let col = |name: &str| {
        h.iter()
            .position(|c| c == name)
            .with_context(|| format!("{what}: missing column `{name}` (need sx,sy)"))
    };
    let (cx, cy) = (col("sx")?, col("sy")?);
    let mut out = Vec::new();
    for (i, rec) in r.records().enumerate() {
        let line = i + 2;
        let rec = rec.with_context(|| format!("{what}: line {line} is not valid CSV"))?;
        let mut p = [0.0; 2];
        for (slot, (c, name)) in p.iter_mut().zip([(cx, "sx"), (cy, "sy")]) {
            let t = rec
                .get(c)
                .with_context(|| format!("{what}: line {line} has no `{name}`"))?;
            let v: f64 = t
                .parse()
                .with_context(|| format!("{what}: line {line}: `{name}` {t:?} is not a number"))?;
            if !v.is_finite() {
                bail!("{what}: line {line}: `{name}` is {t}, states must be finite");
            }
            *slot = v;
        }
        out.push(p);
    }
    if out.is_empty() {
        bail!("{what} holds no states");
    }
    Ok(out)
}

fn main() -> ExitCode {
    common::cli::run(|| {
        let cli = common::cli::parse::<Cli>();
        match cli.command {
            Command::Bench(args) => bench::run(&args),
            Command::Serve {
                model,
                fleet,
                ready_file,
                domain,
            } => {
                let m = PriorModel::load(&model)?;
                if let Some(d) = &domain {
                    serve::check_domain(&m, &model, d)?;
                }
                serve::run(&m, &fleet, ready_file.as_deref())
            }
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
                episodes,
                prior,
                base,
                dagger_tasks,
            } => {
                let source = source.unwrap_or(match domain.kind {
                    Kind::Cross => Source::Scripted,
                    Kind::Pothole => Source::Planner,
                });
                let t0 = Instant::now();
                let mut facts = serde_json::json!({
                    "domain": domain.name(),
                    "source": format!("{source:?}").to_lowercase(),
                });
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
                        let jobs = jobs.unwrap_or_else(|| {
                            std::thread::available_parallelism()
                                .map(|n| n.get())
                                .unwrap_or(1)
                        });
                        let bar = progress_bar((tasks * seeds) as u64, "ddpg agents");
                        let (data, stats) = collect::ddpg_pothole(
                            &domain, tasks, seeds, episodes, jobs, seed, &bar,
                        )?;
                        println!(
                            "ddpg: {} of {} agents ({} tasks x {} seeds, {} episodes each) were experts (greedy trajectory reaches the goal with safety 0)",
                            stats.experts, stats.agents, tasks, seeds, episodes
                        );
                        let minutes = t0.elapsed().as_secs_f64() / 60.0;
                        facts["agents"] = stats.agents.into();
                        facts["experts"] = stats.experts.into();
                        facts["tasks"] = tasks.into();
                        facts["seeds"] = seeds.into();
                        facts["episodes"] = episodes.into();
                        facts["jobs"] = jobs.into();
                        facts["agents_per_minute"] = (stats.agents as f64 / minutes).into();
                        data
                    }
                    Source::Cover => {
                        let target = pairs.unwrap_or(match domain.kind {
                            Kind::Cross => 20_000,
                            Kind::Pothole => 25_000,
                        });
                        let cfg = planner::PlannerConfig { resolution, margin };
                        let (data, stats) = collect::cover(&domain, target, cfg, seed)?;
                        println!(
                            "cover: {} starts, {} safe trajectories kept, {} refused (no path or a one-step-unsafe step)",
                            stats.tasks, stats.kept, stats.refused
                        );
                        data
                    }
                    Source::Dagger => {
                        let (Some(prior), Some(base)) = (prior, base) else {
                            bail!("--source dagger needs --prior prior.bin (the CAP runs' prior) and --base expert.csv (the data to aggregate with)");
                        };
                        let model =
                            common::prior_model::PriorModel::load_for(&prior, &domain, false)
                                .with_context(|| {
                                    format!("loading the prior {}", prior.display())
                                })?;
                        let base_data = ExpertData::read_csv(&base)?;
                        let n_base = base_data.len();
                        let cfg = planner::PlannerConfig { resolution, margin };
                        let target = pairs.unwrap_or(10_000);
                        anyhow::ensure!(
                            dagger_tasks > 0 && episodes > 0,
                            "--dagger-tasks and --episodes must be at least 1"
                        );
                        let (data, stats) = collect::dagger(
                            &domain,
                            base_data,
                            &model,
                            dagger_tasks,
                            episodes,
                            target,
                            cfg,
                            seed,
                        )?;
                        println!(
                            "dagger: {} runs ({} source tasks x ddpg, cap; first {} episodes), {} states visited, {} relabelled, {} refused (no safe plan); {} base pairs",
                            stats.runs, dagger_tasks, episodes, stats.visited, stats.relabelled, stats.refused, n_base
                        );
                        data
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
                // Where the data came from, beside it (experiment.sh's summary names it) and
                // as the last stdout line (scripts/bench.sh records it).
                facts["pairs"] = data.len().into();
                facts["wall_s"] = t0.elapsed().as_secs_f64().into();
                let facts_path = out.with_extension("collect.json");
                common::files::write_atomic(&facts_path, facts.to_string().as_bytes())
                    .with_context(|| format!("writing {}", facts_path.display()))?;
                println!("{facts}");
                Ok(())
            }
            Command::Train {
                data,
                domain,
                components,
                out,
                epochs,
                patience,
                batch,
                lr,
                layers,
                width,
                test_fraction,
                seed,
                restarts,
                screen_epochs,
                lr_patience,
                lr_factor,
                min_lr,
                min_delta,
                init_shrink,
                init_sd,
                warmup_epochs,
            } => {
                let bar = progress_bar(epochs as u64, "training");
                let args = train::TrainArgs {
                    data,
                    domain,
                    components,
                    out: out.clone(),
                    epochs,
                    patience,
                    batch,
                    lr,
                    layers,
                    width,
                    test_fraction,
                    seed,
                    restarts,
                    lr_patience,
                    lr_factor,
                    min_lr,
                    min_delta,
                    init_shrink,
                    init_sd,
                    screen_epochs,
                    warmup_epochs,
                };
                let m = train::train(args, &bar)?;
                let t = &m.train;
                println!(
                    "trained K={} on {} pairs ({} train, {} test): {} epochs{}, best epoch {}",
                    m.mdn.components,
                    m.data_pairs,
                    t.train_pairs,
                    t.test_pairs,
                    t.epochs_run,
                    if t.epochs_run < t.config.epochs {
                        " (early stop)"
                    } else {
                        ""
                    },
                    t.best_epoch
                );
                println!(
                    "train NLL {:.4}  test NLL {:.4}  wall {:.1} s",
                    t.train_nll, t.test_nll, t.wall_s
                );
                println!(
                    "wrote {} and {}",
                    out.display(),
                    train::nll_log_path(&out).display()
                );
                println!(
                    "{}",
                    serde_json::json!({
                        "components": m.mdn.components, "pairs": m.data_pairs, "epochs_run": t.epochs_run,
                        "best_epoch": t.best_epoch, "train_nll": t.train_nll, "test_nll": t.test_nll, "wall_s": t.wall_s,
                    })
                );
                Ok(())
            }
            Command::Sample {
                model,
                state,
                states,
                n,
                seed,
                domain,
                allow_domain_mismatch,
            } => {
                let m = load_model(&model, domain.as_ref(), allow_domain_mismatch)?;
                let states = match states {
                    Some(path) => read_states(&path)?,
                    None => state,
                };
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
            Command::Evaluate {
                model,
                domain,
                allow_domain_mismatch,
                states,
                n,
                episodes,
                safety_map,
                n_uniform,
                seed,
            } => {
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
                            c.kind,
                            c.label,
                            c.x,
                            c.y,
                            c.d,
                            c.prior_unsafe,
                            c.uniform_unsafe,
                            c.uniform_exact
                        );
                    }
                    println!("{}", serde_json::json!({ "cells": cells }));
                    return Ok(());
                }
                let states = if states.is_empty() {
                    default_states(&domain)
                } else {
                    states
                };
                let modes = evaluate::modes(&m, &states, n.max(1), seed);
                let recovery = evaluate::mode_recovery(&m, &domain, n.max(1), seed);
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
                println!(
                    "mixture at those states (weight, mean, std devs, correlation per component):"
                );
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
                    What::Samples | What::Density | What::SafetyMap => {
                        let path = model.context(
                            "--what samples / density / safety-map needs --model prior.bin",
                        )?;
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
                            for j in 0..grid {
                                for i in 0..grid {
                                    let p = [
                                        d.lo + (i as f64 + 0.5) * cell,
                                        d.lo + (j as f64 + 0.5) * cell,
                                    ];
                                    if !d.is_free(p) {
                                        continue;
                                    }
                                    let k = (j * grid + i) as u64;
                                    let pr = evaluate::prior_unsafe(
                                        &m,
                                        d,
                                        p,
                                        n,
                                        derive_seed(seed, k, 3),
                                    )?;
                                    cells.push((p, pr, common::safety::unsafe_prob_uniform(d, p)));
                                }
                            }
                            let title = format!(
                                "one-step unsafe probability, {} domain, K={} ({name}): prior ({n} samples per cell) vs uniform actions",
                                d.name(),
                                m.mdn.components
                            );
                            plot::plot_safety_map(d, &cells, cell, &title, &out)?;
                        } else if what == What::Samples {
                            let (grid, n) = (grid.unwrap_or(18), n.unwrap_or(3));
                            let grid_states = plot::grid_states(&m.domain, grid.max(1));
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
                                    let seeds: Vec<u64> = (0..count)
                                        .map(|j| derive_seed(seed, i as u64, j))
                                        .collect();
                                    let samples =
                                        m.sample_batch(&vec![*st; count as usize], &seeds);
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
        }
    })
}
