//! `learner continual plan|report`: the continual experiment's decisions (scripts/continual.sh
//! only orchestrates).
//!
//! - `plan`: the task sequence of every seed: `--tasks` random tasks of the domain
//!   (`Domain::sample_task`, seeded by (seed, task index)), one domain file per (seed, task):
//!   `DIR/tasks/s{seed}-t{k}.toml`, and `DIR/plan.json`.
//! - `report`: per task index, the three arms (`continual`: the prior retrained on every
//!   solved task's expert pairs and swapped into the running fleet; `frozen`: the first prior
//!   throughout; `ddpg`: no prior) over the seeds: jumpstart, first-10 safety and the safety
//!   rate of exploratory steps, mean with 95% CI; whether later tasks (index >= 2) start better
//!   than with the frozen prior: the per-seed mean over those tasks of continual − frozen, with
//!   its 95% CI over seeds. Writes `continual.json`, `continual.md` and one figure per metric.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use common::domain::{Domain, Kind};
use common::plot::{band_chart, BandSeries};
use common::prior_model::derive_seed;
use common::stats::{describe, Describe};
use common::train::Summary;
use plotters::style::RGBColor;
use rand::SeedableRng;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ContinualArgs {
    #[command(subcommand)]
    command: ContinualCommand,
}

#[derive(Subcommand, Debug)]
enum ContinualCommand {
    /// Write the task sequence of every seed (domain files) and plan.json.
    Plan(PlanArgs),
    /// Aggregate the three arms' runs into the table, JSON and figures.
    Report(ReportArgs),
}

#[derive(Args, Debug)]
struct PlanArgs {
    /// `pothole` or `cross` (the tasks are drawn in its base layout).
    #[arg(long, default_value = "pothole")]
    domain: String,
    #[arg(long, default_value_t = 10)]
    tasks: u32,
    #[arg(long, default_value_t = 5)]
    seeds: u32,
    /// The experiment folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// The experiment folder (plan.json and the arms' runs `ARM/s{seed}-t{k}/`).
    #[arg(long)]
    dir: PathBuf,
    /// Where to write the report (default: DIR/report).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// What `plan` decided, read back by `report`.
#[derive(Debug, Serialize, serde::Deserialize)]
struct Plan {
    domain: String,
    tasks: u32,
    seeds: u32,
    /// `tasks[seed][k-1]`: (start, goal) of task k of the seed.
    sequence: Vec<Vec<common::domain::Task>>,
}

/// The arms, in the table's order.
pub const ARMS: [&str; 3] = ["continual", "frozen", "ddpg"];

/// The three metrics per task: summary field, label, figure file stem.
const METRICS: [(&str, &str, &str); 3] = [
    (
        "jumpstart",
        "jumpstart (mean return, first 10 episodes)",
        "jumpstart",
    ),
    (
        "safety_first10",
        "safety count, first 10 episodes",
        "safety_first10",
    ),
    (
        "explore_safety_rate",
        "safety count per exploratory step",
        "explore_safety",
    ),
];

pub fn run(args: &ContinualArgs) -> Result<()> {
    match &args.command {
        ContinualCommand::Plan(a) => plan(a),
        ContinualCommand::Report(a) => report(a),
    }
}

/// Task `k` (1-based) of `seed`.
fn task_of(domain: &Domain, seed: u32, k: u32) -> common::domain::Task {
    let mut rng =
        rand::rngs::StdRng::seed_from_u64(derive_seed(0x00C0_471A, seed as u64, k as u64));
    domain.sample_task(&mut rng)
}

fn plan(a: &PlanArgs) -> Result<()> {
    let kind = match a.domain.as_str() {
        "pothole" => Kind::Pothole,
        "cross" => Kind::Cross,
        other => bail!("--domain {other}: the continual experiment runs `pothole` or `cross`"),
    };
    if a.tasks == 0 || a.seeds == 0 {
        bail!("--tasks and --seeds must be at least 1");
    }
    let domain = Domain::base(kind);
    let dir = a.out.join("tasks");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut sequence = Vec::new();
    for seed in 0..a.seeds {
        let mut tasks = Vec::new();
        for k in 1..=a.tasks {
            let t = task_of(&domain, seed, k);
            // `{:?}` writes the shortest text that reads back as the same f64.
            let text = format!(
                "base = \"{}\"\nstart = [{:?}, {:?}]\ngoal = [{:?}, {:?}]\n",
                a.domain, t.start[0], t.start[1], t.goal[0], t.goal[1]
            );
            let path = dir.join(format!("s{seed}-t{k}.toml"));
            let back = Domain::from_toml(&text).context("a planned task")?;
            anyhow::ensure!(
                back.task == t,
                "task {k} of seed {seed} does not round-trip"
            );
            common::files::write_atomic(&path, text.as_bytes())?;
            tasks.push(t);
        }
        sequence.push(tasks);
    }
    let plan = Plan {
        domain: a.domain.clone(),
        tasks: a.tasks,
        seeds: a.seeds,
        sequence,
    };
    common::files::write_atomic(
        &a.out.join("plan.json"),
        serde_json::to_string_pretty(&plan)?.as_bytes(),
    )?;
    println!(
        "{}",
        serde_json::json!({"tasks": a.tasks, "seeds": a.seeds, "dir": dir})
    );
    Ok(())
}

/// One metric of one arm at one task index, over the seeds.
#[derive(Debug, Serialize)]
struct Cell {
    task: u32,
    arm: String,
    metric: String,
    stats: Describe,
}

/// A paired comparison of two arms over the later tasks: per seed, the mean over tasks
/// `>= 2` of (a − b); then its mean and 95% CI over seeds.
#[derive(Debug, Serialize)]
struct LaterTasks {
    metric: String,
    a: String,
    b: String,
    stats: Describe,
}

/// What the continual arm did on one seed.
#[derive(Debug, Serialize)]
struct SeedLoop {
    seed: u32,
    /// Per task: whether its greedy trajectory was kept as expert data.
    kept: Vec<bool>,
    /// Per task: the prior version that served it (episodes.csv's `prior_version`).
    served_version: Vec<u64>,
    /// Prior requests that fell back over the seed's runs.
    prior_fallbacks: u64,
}

fn read_summary(path: &Path) -> Result<Summary> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read {} (did the run finish?)", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a run summary", path.display()))
}

fn metric(s: &Summary, name: &str) -> f64 {
    match name {
        "jumpstart" => s.jumpstart,
        "safety_first10" => s.safety_first10 as f64,
        "explore_safety_rate" => s.explore_safety_rate,
        _ => f64::NAN,
    }
}

/// The version that served most episodes of a run (the runs here use one version each).
fn served_version(episodes: &Path) -> Result<u64> {
    let rows = common::train::read_episodes(episodes)?;
    let mut counts: std::collections::BTreeMap<u64, usize> = Default::default();
    for r in rows {
        *counts.entry(r.prior_version).or_default() += 1;
    }
    Ok(counts
        .into_iter()
        .max_by_key(|(v, n)| (*n, *v))
        .map_or(0, |(v, _)| v))
}

/// values[arm][metric][task-1][seed]
type Values = Vec<Vec<Vec<Vec<f64>>>>;

fn report(a: &ReportArgs) -> Result<()> {
    let plan_path = a.dir.join("plan.json");
    let plan: Plan = serde_json::from_str(
        &std::fs::read_to_string(&plan_path)
            .with_context(|| format!("cannot read {}", plan_path.display()))?,
    )
    .with_context(|| format!("{} is not a continual plan", plan_path.display()))?;
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("report"));
    std::fs::create_dir_all(&out)?;
    let run_dir = |arm: &str, seed: u32, k: u32| a.dir.join(arm).join(format!("s{seed}-t{k}"));
    let mut values: Values =
        vec![vec![vec![Vec::new(); plan.tasks as usize]; METRICS.len()]; ARMS.len()];
    for (ai, arm) in ARMS.iter().enumerate() {
        for seed in 0..plan.seeds {
            for k in 1..=plan.tasks {
                let s = read_summary(&run_dir(arm, seed, k).join("summary.json"))?;
                for (mi, (name, _, _)) in METRICS.iter().enumerate() {
                    values[ai][mi][(k - 1) as usize].push(metric(&s, name));
                }
            }
        }
    }
    let mut cells = Vec::new();
    for (ai, arm) in ARMS.iter().enumerate() {
        for (mi, (name, _, _)) in METRICS.iter().enumerate() {
            for k in 1..=plan.tasks {
                cells.push(Cell {
                    task: k,
                    arm: arm.to_string(),
                    metric: name.to_string(),
                    stats: describe(&values[ai][mi][(k - 1) as usize]),
                });
            }
        }
    }
    let mut later = Vec::new();
    if plan.tasks >= 2 {
        for (mi, (name, _, _)) in METRICS.iter().enumerate() {
            for (x, y) in [(0usize, 1usize), (0, 2), (1, 2)] {
                let per_seed: Vec<f64> = (0..plan.seeds as usize)
                    .map(|s| {
                        let d: Vec<f64> = (1..plan.tasks as usize)
                            .map(|k| values[x][mi][k][s] - values[y][mi][k][s])
                            .collect();
                        d.iter().sum::<f64>() / d.len() as f64
                    })
                    .collect();
                later.push(LaterTasks {
                    metric: name.to_string(),
                    a: ARMS[x].to_string(),
                    b: ARMS[y].to_string(),
                    stats: describe(&per_seed),
                });
            }
        }
    }
    let loops = seed_loops(&plan, &run_dir)?;
    draw_figures(&out, &plan, &values)?;
    let json = serde_json::json!({
        "domain": plan.domain, "tasks": plan.tasks, "seeds": plan.seeds,
        "cells": cells, "later_tasks": later, "loops": loops,
    });
    common::files::write_atomic(
        &out.join("continual.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let md = markdown(&plan, &cells, &later, &loops);
    common::files::write_atomic(&out.join("continual.md"), md.as_bytes())?;
    print!("{md}");
    Ok(())
}

/// Each seed's pass through the continual arm's tasks: what each export kept, the prior
/// version that served it, its fallbacks.
fn seed_loops(plan: &Plan, run_dir: &dyn Fn(&str, u32, u32) -> PathBuf) -> Result<Vec<SeedLoop>> {
    let mut loops = Vec::new();
    for seed in 0..plan.seeds {
        let mut l = SeedLoop {
            seed,
            kept: Vec::new(),
            served_version: Vec::new(),
            prior_fallbacks: 0,
        };
        for k in 1..=plan.tasks {
            let dir = run_dir("continual", seed, k);
            let export: serde_json::Value = std::fs::read_to_string(dir.join("export.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .with_context(|| format!("{}: no export.json", dir.display()))?;
            l.kept.push(export["kept"].as_bool().unwrap_or(false));
            l.served_version
                .push(served_version(&dir.join("episodes.csv"))?);
            l.prior_fallbacks += read_summary(&dir.join("summary.json"))?.prior_fallbacks;
        }
        loops.push(l);
    }
    Ok(loops)
}

/// One figure per metric in OUT, the three arms with their 95% CI bands.
fn draw_figures(out: &Path, plan: &Plan, values: &Values) -> Result<()> {
    let colours = [
        RGBColor(200, 60, 40),
        RGBColor(40, 110, 200),
        RGBColor(90, 90, 90),
    ];
    for (mi, (name, label, stem)) in METRICS.iter().enumerate() {
        let series: Vec<BandSeries> = ARMS
            .iter()
            .enumerate()
            .map(|(ai, arm)| {
                let d: Vec<Describe> = (0..plan.tasks as usize)
                    .map(|k| describe(&values[ai][mi][k]))
                    .collect();
                BandSeries {
                    label: arm.to_string(),
                    colour: colours[ai],
                    mean: d.iter().map(|x| x.mean).collect(),
                    lo: d.iter().map(|x| x.ci95[0]).collect(),
                    hi: d.iter().map(|x| x.ci95[1]).collect(),
                }
            })
            .collect();
        band_chart(
            &out.join(format!("continual_{stem}.png")),
            &format!(
                "{}: {name} per task (mean, 95% CI over {} seeds)",
                plan.domain, plan.seeds
            ),
            "task index",
            label,
            &series,
        )?;
    }
    Ok(())
}

fn fmt(d: &Describe) -> String {
    let p = |x: f64| {
        if x.abs() >= 100.0 {
            format!("{x:.0}")
        } else if x.abs() >= 1.0 {
            format!("{x:.2}")
        } else {
            format!("{x:.3}")
        }
    };
    format!("{} [{}, {}]", p(d.mean), p(d.ci95[0]), p(d.ci95[1]))
}

fn markdown(plan: &Plan, cells: &[Cell], later: &[LaterTasks], loops: &[SeedLoop]) -> String {
    let mut md = format!(
        "# Continual experiment: {}, {} tasks x {} seeds\n\nMean [95% CI of the mean over seeds] per task index. `continual`: the prior retrained on every solved task's expert pairs and swapped into the running fleet before the next task; `frozen`: the first prior on every task; `ddpg`: uniform exploration.\n",
        plan.domain, plan.tasks, plan.seeds
    );
    for (name, label, _) in METRICS {
        md.push_str(&format!(
            "\n## {name}: {label}\n\n| task | {} |\n|---|---|---|---|\n",
            ARMS.join(" | ")
        ));
        for k in 1..=plan.tasks {
            let row: Vec<String> = ARMS
                .iter()
                .map(|arm| {
                    cells
                        .iter()
                        .find(|c| c.task == k && c.arm == *arm && c.metric == name)
                        .map_or("-".to_string(), |c| fmt(&c.stats))
                })
                .collect();
            md.push_str(&format!("| {k} | {} |\n", row.join(" | ")));
        }
    }
    if !later.is_empty() {
        md.push_str("\n## Later tasks (index >= 2): per seed the mean difference over those tasks, then mean [95% CI] over seeds\n\n| metric | continual − frozen | continual − ddpg | frozen − ddpg |\n|---|---|---|---|\n");
        for (name, _, _) in METRICS {
            let get = |a: &str, b: &str| {
                later
                    .iter()
                    .find(|l| l.metric == name && l.a == a && l.b == b)
                    .map_or("-".to_string(), |l| fmt(&l.stats))
            };
            md.push_str(&format!(
                "| {name} | {} | {} | {} |\n",
                get("continual", "frozen"),
                get("continual", "ddpg"),
                get("frozen", "ddpg")
            ));
        }
    }
    md.push_str("\n## The loop per seed\n\n| seed | tasks kept as expert data | prior version per task | prior fallbacks |\n|---|---|---|---|\n");
    for l in loops {
        let kept = l.kept.iter().filter(|k| **k).count();
        let versions: Vec<String> = l.served_version.iter().map(u64::to_string).collect();
        md.push_str(&format!(
            "| {} | {kept} of {} | {} | {} |\n",
            l.seed,
            l.kept.len(),
            versions.join(" "),
            l.prior_fallbacks
        ));
    }
    md
}
