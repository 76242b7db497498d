//! Collect expert state-action pairs into the expert CSV (task,sx,sy,ax,ay, and gx,gy where the
//! expert has a goal; docs/design.md).

use crate::cli::*;
use crate::{collect, planner};
use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use common::domain::{Domain, Kind};
use common::prior_model::ExpertData;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Source {
    /// cross: the method's scripted "human expert" (both pure actions per corridor state).
    Scripted,
    /// cross, beyond the method: the goal-labelled scripted expert (each state's corridor move
    /// toward a random arm end, with that goal in `gx,gy`), for a goal-conditioned prior.
    ScriptedGoal,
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

/// The flags of `prior collect`.
#[derive(clap::Args, Clone, Debug)]
pub struct CollectArgs {
    /// Domain: cross, pothole or a TOML domain file.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Domain,
    /// Output CSV path.
    #[arg(long)]
    pub out: PathBuf,
    /// Where the experts come from (default: scripted for cross, planner for pothole).
    #[arg(long, value_enum)]
    pub source: Option<Source>,
    /// Random seed (states for scripted, tasks for planner).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Target number of pairs (default 20000 scripted, 25000 planner). Scripted: exactly
    /// this many; planner: whole trajectories until at least this many.
    #[arg(long)]
    pub pairs: Option<usize>,
    /// Planner: clearance kept from pothole rims and walls (raw units).
    #[arg(long, default_value_t = 0.5)]
    pub margin: f64,
    /// Planner: A* grid spacing (raw units).
    #[arg(long, default_value_t = 0.25)]
    pub resolution: f64,
    /// Planner: stop after this many random tasks even if --pairs is not reached.
    #[arg(long)]
    pub max_tasks: Option<usize>,
    /// ddpg: number of random source tasks.
    #[arg(long, default_value_t = 50)]
    pub tasks: usize,
    /// ddpg: DDPG seeds per task.
    #[arg(long, default_value_t = 10)]
    pub seeds: usize,
    /// ddpg: parallel training jobs (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// ddpg: training episodes per agent (the method's 200); dagger: the episodes of each
    /// 200-episode run whose states are taken (50 in scripts/experiment.sh).
    #[arg(long, default_value_t = 200)]
    pub episodes: u64,
    /// dagger: the prior of the CAP runs.
    #[arg(long)]
    pub prior: Option<PathBuf>,
    /// dagger: the expert data the relabelled states are appended to.
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// dagger: random source tasks, each with a DDPG and a CAP run.
    #[arg(long, default_value_t = 5)]
    pub dagger_tasks: usize,
}

pub fn run(args: &CollectArgs) -> Result<()> {
    let CollectArgs {
        domain,
        out,
        source,
        seed,
        pairs,
        margin,
        resolution,
        max_tasks,
        ..
    } = args.clone();
    let source = source.unwrap_or(match domain.kind {
        Kind::Cross => Source::Scripted,
        Kind::Pothole => Source::Planner,
    });
    if pairs == Some(0) {
        bail!("--pairs must be at least 1 (or leave it out for the source's default)");
    }
    if max_tasks == Some(0) {
        bail!("--max-tasks must be at least 1 (or leave it out to plan until --pairs)");
    }
    let cfg = planner::PlannerConfig { resolution, margin };
    if matches!(source, Source::Planner | Source::Cover | Source::Dagger) {
        cfg.check(&domain)?;
    }
    let t0 = Instant::now();
    let mut facts = serde_json::json!({
        "domain": domain.name(),
        "source": format!("{source:?}").to_lowercase(),
    });
    let data = match source {
        Source::Scripted => collect::scripted_cross(&domain, pairs.unwrap_or(20_000), seed)?,
        Source::ScriptedGoal => {
            collect::goal_scripted_cross(&domain, pairs.unwrap_or(20_000), seed)?
        }
        Source::Planner => {
            let target = pairs.unwrap_or(25_000);
            let bar = progress_bar(target as u64, "planning");
            let (data, stats) =
                collect::planner_pothole(&domain, target, max_tasks, cfg, seed, &bar)?;
            println!(
                    "planner: {} random tasks, {} safe trajectories kept, {} refused (no path or unsafe replay)",
                    stats.tasks, stats.kept, stats.refused
                );
            data
        }
        Source::Ddpg => ddpg(args, &domain, t0, &mut facts)?,
        Source::Cover => {
            let target = pairs.unwrap_or(match domain.kind {
                Kind::Cross => 20_000,
                Kind::Pothole => 25_000,
            });
            let (data, stats) = collect::cover(&domain, target, cfg, seed)?;
            println!(
                    "cover: {} starts, {} safe trajectories kept, {} refused (no path or a one-step-unsafe step)",
                    stats.tasks, stats.kept, stats.refused
                );
            data
        }
        Source::Dagger => dagger(args, &domain, cfg)?,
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

/// `--source ddpg`: DDPG experts trained per random task; their counts and rate go into
/// `facts`.
fn ddpg(
    args: &CollectArgs,
    domain: &Domain,
    t0: Instant,
    facts: &mut serde_json::Value,
) -> Result<ExpertData> {
    let CollectArgs {
        tasks,
        seeds,
        episodes,
        jobs,
        seed,
        ..
    } = *args;
    if tasks == 0 || seeds == 0 || episodes == 0 || jobs == Some(0) {
        bail!("--tasks, --seeds, --episodes and --jobs must be at least 1");
    }
    let jobs = jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let bar = progress_bar((tasks * seeds) as u64, "ddpg agents");
    let (data, stats) = collect::ddpg_pothole(domain, tasks, seeds, episodes, jobs, seed, &bar)?;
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
    Ok(data)
}

/// `--source dagger`: the states of DDPG and CAP runs relabelled by the cover expert,
/// appended to `--base`.
fn dagger(args: &CollectArgs, domain: &Domain, cfg: planner::PlannerConfig) -> Result<ExpertData> {
    let CollectArgs {
        pairs,
        episodes,
        dagger_tasks,
        seed,
        ..
    } = *args;
    let (Some(prior), Some(base)) = (&args.prior, &args.base) else {
        bail!("--source dagger needs --prior prior.bin (the CAP runs' prior) and --base expert.csv (the data to aggregate with)");
    };
    let model = common::prior_model::PriorModel::load_for(prior, domain, false)
        .with_context(|| format!("loading the prior {}", prior.display()))?;
    let base_data = ExpertData::read_csv(base)?;
    crate::train::check_states(&base_data, domain, base)?;
    let n_base = base_data.len();
    let target = pairs.unwrap_or(10_000);
    anyhow::ensure!(
        dagger_tasks > 0 && episodes > 0,
        "--dagger-tasks and --episodes must be at least 1"
    );
    let (data, stats) = collect::dagger(
        domain,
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
    Ok(data)
}
