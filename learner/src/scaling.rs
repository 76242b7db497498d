//! `learner scaling plan|report`: the scaling measurement of `scripts/scaling.sh` (docs/scaling.md).
//!
//! `plan` lists the cells to measure (actors, environment copies, step cost, training on or
//! off) with an episode budget each; the script runs one fleet per cell and keeps its files.
//! `report` turns those files into steps/s and learner updates/s per cell, predicts every curve
//! from one actor's measured rate and CPU, `learner bench`'s updates/s and `prior bench`'s
//! throughput, checks the criteria of docs/scaling.md, and writes scaling.json, scaling.md and
//! scaling.png; its last stdout line is `{"cells": [...], ...}`.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use common::plot::{draw_err, register_font};
use common::step_cost::{CostKind, StepCost};
use common::train::Summary;
use plotters::prelude::*;
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ScalingArgs {
    #[command(subcommand)]
    command: ScalingCommand,
}

#[derive(Subcommand, Debug)]
enum ScalingCommand {
    /// Print the cells to measure, one per line:
    /// `name<TAB>actors<TAB>envs<TAB>step_cost<TAB>training(0|1)<TAB>episodes`.
    Plan(PlanArgs),
    /// Read the measured cells; write scaling.json, scaling.md and scaling.png into --out.
    Report(ScalingReportArgs),
}

#[derive(Args, Debug)]
struct PlanArgs {
    /// Only the cells that docs/scaling.md's three criteria need.
    #[arg(long)]
    quick: bool,
    /// Seconds each cell should run (its episode budget follows from a rough rate guess).
    #[arg(long, default_value_t = 6.0)]
    seconds: f64,
    /// Steps per episode of the measured domain (cross: 200).
    #[arg(long, default_value_t = 200)]
    max_steps: u32,
}

#[derive(Args, Debug)]
struct ScalingReportArgs {
    /// Folder of cell folders, each with cell.tsv (its plan line), measure.tsv, summary.json
    /// and actor-N.stats.json.
    #[arg(long)]
    runs: PathBuf,
    /// File whose last line is `learner bench`'s JSON.
    #[arg(long)]
    learner_bench: PathBuf,
    /// File whose last line is `prior bench`'s JSON.
    #[arg(long)]
    prior_bench: PathBuf,
    /// `key<TAB>value` lines about the machine (nproc, date, commit, uptime before/after).
    #[arg(long)]
    machine: PathBuf,
    /// Env steps/s one Zenoh tunnel carried (docs/multihost.md, W = 8, training off).
    #[arg(long, default_value_t = 70_000.0)]
    tunnel_steps_per_s: f64,
    /// Where scaling.json, scaling.md and scaling.png go.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &ScalingArgs) -> Result<()> {
    match &args.command {
        ScalingCommand::Plan(a) => plan(a),
        ScalingCommand::Report(a) => report(a),
    }
}

/// One curve: everything but the actor count.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
struct Curve {
    training: bool,
    envs: u32,
    kind: CostKind,
    cost_us: u64,
}

impl Curve {
    fn cost(&self) -> StepCost {
        StepCost {
            kind: self.kind,
            micros: self.cost_us,
        }
    }

    fn label(&self) -> String {
        let envs = if self.envs == 1 {
            String::new()
        } else {
            format!(", {} envs", self.envs)
        };
        format!("{}{envs}", self.cost())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
struct Cell {
    curve: Curve,
    actors: u32,
}

impl Cell {
    fn name(&self) -> String {
        let c = &self.curve;
        format!(
            "a{}-e{}-{}{}-{}",
            self.actors,
            c.envs,
            c.kind.name(),
            c.cost_us,
            if c.training { "on" } else { "off" }
        )
    }
}

const ACTORS: [u32; 4] = [1, 2, 4, 8];

fn costs() -> Vec<StepCost> {
    ["none", "busy:100us", "busy:1ms", "wait:100us", "wait:1ms"]
        .iter()
        .map(|s| s.parse().expect("literal step costs parse"))
        .collect()
}

fn curve(cost: &str, envs: u32, training: bool) -> Curve {
    let c: StepCost = cost.parse().expect("literal step costs parse");
    Curve {
        training,
        envs,
        kind: c.kind,
        cost_us: c.micros,
    }
}

/// Every cell, or (quick) those the criteria need: wait 1 ms and busy 100 µs without training
/// (plus the one-actor wait-100 µs cell the training criterion compares with), and wait 100 µs
/// with training, where one actor already keeps the learner busy.
fn plan_cells(quick: bool) -> Vec<Cell> {
    let mut cells = Vec::new();
    let mut add = |curve: Curve, actors: &[u32]| {
        cells.extend(actors.iter().map(|&actors| Cell { curve, actors }));
    };
    if quick {
        add(curve("wait:1ms", 1, false), &ACTORS);
        add(curve("busy:100us", 1, false), &[1, 2]);
        add(curve("wait:100us", 1, false), &[1]);
        add(curve("wait:100us", 1, true), &ACTORS);
    } else {
        for training in [false, true] {
            for envs in [1, 16] {
                for cost in costs() {
                    let c = Curve {
                        training,
                        envs,
                        kind: cost.kind,
                        cost_us: cost.micros,
                    };
                    add(c, &ACTORS);
                }
            }
        }
    }
    cells
}

/// A rough guess of a cell's steps/s, only to size its episode budget (the report measures).
fn rough_steps_per_s(cell: &Cell, cores: f64) -> f64 {
    let c = &cell.curve;
    let overhead_s = if c.envs > 1 { 3e-6 } else { 10e-6 };
    let cost_s = c.cost_us as f64 * 1e-6;
    let per_actor = 1.0 / (cost_s + overhead_s);
    let cpu_per_step = overhead_s
        + 4e-6
        + if c.kind == CostKind::Busy {
            cost_s
        } else {
            0.0
        };
    let mut rate = (cell.actors as f64 * per_actor)
        .min(cores / cpu_per_step)
        .min(120_000.0);
    if c.training {
        rate = rate.min(5_500.0);
    }
    rate
}

fn plan(args: &PlanArgs) -> Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be a positive number"
    );
    anyhow::ensure!(args.max_steps > 0, "--max-steps must be at least 1");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    for cell in plan_cells(args.quick) {
        let steps = args.seconds * rough_steps_per_s(&cell, cores);
        // Enough episodes that no copy is still in its first one when the run ends.
        let episodes = ((steps / args.max_steps as f64).ceil() as u64)
            .max(2 * (cell.actors * cell.curve.envs) as u64)
            .max(3);
        println!(
            "{}\t{}\t{}\t{}\t{}\t{}",
            cell.name(),
            cell.actors,
            cell.curve.envs,
            cell.curve.cost(),
            cell.curve.training as u8,
            episodes
        );
    }
    Ok(())
}

/// CPU seconds per environment step, by component (from /proc/PID/schedstat).
#[derive(Clone, Copy, Debug, Default, Serialize)]
struct CpuPerStep {
    learner: f64,
    prior: f64,
    actors: f64,
}

impl CpuPerStep {
    fn total(&self) -> f64 {
        self.learner + self.prior + self.actors
    }
}

#[derive(Clone, Debug)]
struct Measured {
    cell: Cell,
    steps_per_s: f64,
    updates_per_s: f64,
    /// Share of steps whose action came from the prior.
    explore_fraction: f64,
    cpu: CpuPerStep,
    load_1min: f64,
    /// The 1, 5 and 15 minute load averages when the cell started.
    load: String,
}

fn parse_plan_line(line: &str, what: &str) -> Result<Cell> {
    let f: Vec<&str> = line.trim_end().split('\t').collect();
    if f.len() != 6 {
        bail!("{what}: expected a plan line of 6 tab-separated fields, got {line:?}");
    }
    let num = |i: usize| -> Result<u32> {
        f[i].parse()
            .with_context(|| format!("{what}: field {} ({:?}) is not a count", i + 1, f[i]))
    };
    let cost: StepCost = f[3].parse().with_context(|| what.to_string())?;
    Ok(Cell {
        actors: num(1)?,
        curve: Curve {
            envs: num(2)?,
            kind: cost.kind,
            cost_us: cost.micros,
            training: f[4] == "1",
        },
    })
}

fn read_json_line(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let line = text
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .with_context(|| format!("{} is empty", path.display()))?;
    serde_json::from_str(line).with_context(|| format!("{}: last line is not JSON", path.display()))
}

fn load_cell(dir: &Path) -> Result<Measured> {
    let what = dir.display().to_string();
    let read = |name: &str| {
        std::fs::read_to_string(dir.join(name))
            .with_context(|| format!("cannot read {what}/{name}"))
    };
    let cell = parse_plan_line(&read("cell.tsv")?, &format!("{what}/cell.tsv"))?;
    let summary: Summary = serde_json::from_str(&read("summary.json")?)
        .with_context(|| format!("{what}/summary.json is not a run summary"))?;
    if summary.step_cost != cell.curve.cost() {
        bail!(
            "{what}: the learner recorded step cost {} but the cell is {}",
            summary.step_cost,
            cell.curve.cost()
        );
    }
    // The window from the first actor's first step to the end of the run, on one clock: the
    // last actor's exit or the learner's (summary.json's mtime, when the script kept it), as a
    // learner that ingests slower than actors produce takes their queued steps afterwards.
    let (mut first, mut last) = (f64::INFINITY, f64::NEG_INFINITY);
    for id in 0..cell.actors {
        let name = format!("actor-{id}.stats.json");
        let v: Value = serde_json::from_str(&read(&name)?)
            .with_context(|| format!("{what}/{name} is not JSON"))?;
        let (Some(start), Some(wall)) = (v["start_unix_s"].as_f64(), v["wall_s"].as_f64()) else {
            bail!("{what}/{name} lacks start_unix_s or wall_s");
        };
        if v["step_cost"].as_str() != Some(cell.curve.cost().to_string().as_str()) {
            bail!("{what}/{name}: the actor paid another step cost than the cell's");
        }
        first = first.min(start);
        last = last.max(start + wall);
    }
    // learner_end.txt: the script's reading of summary.json's time; else the file's own time,
    // unless a copy that did not keep it made it younger than the run.
    let learner_end = match std::fs::read_to_string(dir.join("learner_end.txt")) {
        Ok(text) => Some(
            text.trim()
                .parse::<f64>()
                .with_context(|| format!("{what}/learner_end.txt is not a time in seconds"))?,
        ),
        Err(_) => std::fs::metadata(dir.join("summary.json"))
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_secs_f64())
            .filter(|&t| t < last + 60.0),
    };
    if let Some(learner_end) = learner_end {
        last = last.max(learner_end);
    }
    let steps = summary.transitions;
    let window = last - first;
    if window.is_nan() || window <= 0.0 || steps == 0 {
        bail!("{what}: the learner received nothing");
    }
    let m = read("measure.tsv")?;
    let f: Vec<&str> = m.trim_end().splitn(4, '\t').collect();
    if f.len() != 4 {
        bail!("{what}/measure.tsv: expected learner_ns, prior_ns, actors_ns and uptime");
    }
    let ns = |i: usize| -> Result<f64> {
        f[i].parse::<f64>()
            .with_context(|| format!("{what}/measure.tsv: field {} is not a number", i + 1))
    };
    let per_step = |x: f64| x * 1e-9 / steps as f64;
    let uptime = f[3].trim().to_string();
    Ok(Measured {
        cell,
        steps_per_s: steps as f64 / window,
        updates_per_s: summary.updates as f64 / window,
        explore_fraction: summary.explore_steps as f64 / summary.transitions.max(1) as f64,
        cpu: CpuPerStep {
            learner: per_step(ns(0)?),
            prior: per_step(ns(1)?),
            actors: per_step(ns(2)?),
        },
        load_1min: load_1min(&uptime),
        load: uptime
            .split("load average:")
            .nth(1)
            .unwrap_or("?")
            .trim()
            .to_string(),
    })
}

/// The 1-minute load average of an `uptime` line (NaN when absent).
fn load_1min(uptime: &str) -> f64 {
    uptime
        .split("load average:")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

/// What caps a predicted rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Bound {
    /// N actors at one actor's rate: more actors would help.
    Actors,
    /// Every component's CPU per step, over the cores.
    Cores,
    /// One learner thread: `learner bench`'s updates/s with training, its measured per-step
    /// CPU without.
    Learner,
    /// One prior process at `prior bench`'s throughput for the request size.
    Prior,
    /// One Zenoh tunnel between hosts.
    Tunnel,
}

#[derive(Clone, Copy, Debug, Serialize)]
struct Prediction {
    steps_per_s: f64,
    bound: Bound,
}

/// The model's inputs besides a curve's one-actor cell.
struct Inputs {
    learner_updates_per_s: f64,
    /// Without training: the learner's CPU per received step when it was busiest (the lowest
    /// of the training-off cells; an idle learner spends more per step on waking up).
    learner_ingest_s_per_step: Option<f64>,
    /// `prior bench` samples/s over IPC at 1, 8 and 64 states per request.
    prior_samples_per_s: [(f64, f64); 3],
}

impl Inputs {
    fn from_benches(learner: &Value, prior: &Value) -> Result<Self> {
        let get = |v: &Value, key: &str, what: &str| {
            v[key]
                .as_f64()
                .with_context(|| format!("{what} has no number {key:?}"))
        };
        Ok(Inputs {
            learner_updates_per_s: get(learner, "updates_per_s", "the learner bench")?,
            learner_ingest_s_per_step: None,
            prior_samples_per_s: [
                (1.0, get(prior, "b1_ipc_samples_per_s", "the prior bench")?),
                (8.0, get(prior, "b8_ipc_samples_per_s", "the prior bench")?),
                (
                    64.0,
                    get(prior, "b64_ipc_samples_per_s", "the prior bench")?,
                ),
            ],
        })
    }

    /// Prior samples/s at the request size nearest `states` (geometrically).
    fn prior_at(&self, states: f64) -> f64 {
        let s = states.max(1.0);
        self.prior_samples_per_s
            .iter()
            .min_by(|a, b| {
                (a.0 / s)
                    .ln()
                    .abs()
                    .partial_cmp(&(b.0 / s).ln().abs())
                    .unwrap()
            })
            .map(|p| p.1)
            .unwrap_or(f64::INFINITY)
    }
}

/// The caps of a curve, from its one-actor cell: a fleet of `n` actors on `cores` cores runs
/// at the lowest of `n` times one actor's rate, the cores over every component's CPU per
/// step, the learner's rate and the prior's; with `hosts` > 1 (of `cores` each, a prior
/// replica on each) every host but the learner's sends through a tunnel of `tunnel` steps/s
/// (measured on loopback: docs/multihost.md).
fn predict(
    one: &Measured,
    n: f64,
    cores: f64,
    hosts: u32,
    tunnel: f64,
    inputs: &Inputs,
) -> Prediction {
    let c = &one.cell.curve;
    let ingest = inputs.learner_ingest_s_per_step.unwrap_or(one.cpu.learner);
    let learner = if c.training {
        inputs.learner_updates_per_s
    } else if ingest > 0.0 {
        1.0 / ingest
    } else {
        f64::INFINITY
    };
    // One prior replica per host (`fleet.sh join` starts one on every actor site).
    let prior = if one.explore_fraction > 0.0 {
        hosts as f64 * inputs.prior_at(c.envs as f64 * one.explore_fraction) / one.explore_fraction
    } else {
        f64::INFINITY
    };
    let mut caps = vec![
        (n * one.steps_per_s, Bound::Actors),
        (
            cores * hosts as f64 / one.cpu.total().max(1e-12),
            Bound::Cores,
        ),
        (learner, Bound::Learner),
        (prior, Bound::Prior),
    ];
    if hosts > 1 {
        // The learner's own host steps at its cores' rate; every other host sends through a tunnel.
        let local = cores / one.cpu.total().max(1e-12);
        caps.push((local + tunnel * (hosts - 1) as f64, Bound::Tunnel));
    }
    let (steps_per_s, bound) = caps
        .into_iter()
        .min_by(|a, b| a.0.partial_cmp(&b.0).unwrap_or(std::cmp::Ordering::Equal))
        .expect("caps are never empty");
    Prediction { steps_per_s, bound }
}

#[derive(Serialize)]
struct CellJson {
    actors: u32,
    envs: u32,
    kind: CostKind,
    cost_us: u64,
    training: bool,
    steps_per_s: f64,
    updates_per_s: f64,
    predicted_steps_per_s: Option<f64>,
    predicted_bound: Option<Bound>,
    load_1min: f64,
}

#[derive(Serialize, Clone)]
struct Check {
    claim: String,
    measured: String,
    holds: Option<bool>,
}

/// steps/s of a curve's cell at `actors`.
fn rate(by: &BTreeMap<Cell, Measured>, curve: Curve, actors: u32) -> Option<f64> {
    by.get(&Cell { curve, actors }).map(|m| m.steps_per_s)
}

fn ratio_check(by: &BTreeMap<Cell, Measured>, curve: Curve, n: u32, at_least: f64) -> Check {
    let claim = format!(
        "{}, training off: {n} actors >= {at_least}x the steps/s of one",
        curve.cost()
    );
    match (rate(by, curve, 1), rate(by, curve, n)) {
        (Some(one), Some(many)) => Check {
            claim,
            measured: format!("{:.2}x ({} / {} steps/s)", many / one, fmt(many), fmt(one)),
            holds: Some(many / one >= at_least),
        },
        _ => Check {
            claim,
            measured: "not measured".into(),
            holds: None,
        },
    }
}

/// Training on: a curve's flat part is the cells the model has held by the learner (their
/// actors' rate above `learner bench`'s); each must run within 20% of that bench's updates/s.
/// A curve that never reaches the learner (busy actors held by the cores) is not judged; no
/// curve reaching it is a failed check.
fn flat_part_check(
    by: &BTreeMap<Cell, Measured>,
    cores: f64,
    tunnel: f64,
    inputs: &Inputs,
) -> Vec<Check> {
    let bench = inputs.learner_updates_per_s;
    let claim = |what: &str| {
        format!(
            "{what}, training on: the curve flattens at the learner's rate, within 20% of `learner bench` ({} updates/s)",
            fmt(bench)
        )
    };
    let mut checks = Vec::new();
    let curves: std::collections::BTreeSet<Curve> = by
        .keys()
        .map(|c| c.curve)
        .filter(|c| c.training && c.envs == 1)
        .collect();
    for curve in curves {
        let Some(one) = by.get(&Cell { curve, actors: 1 }) else {
            continue;
        };
        let flat: Vec<&Measured> = by
            .values()
            .filter(|m| {
                m.cell.curve == curve
                    && predict(one, m.cell.actors as f64, cores, 1, tunnel, inputs).bound
                        == Bound::Learner
            })
            .collect();
        if flat.is_empty() {
            continue;
        }
        let parts: Vec<String> = flat
            .iter()
            .map(|m| {
                format!(
                    "{} actors: {} updates/s ({:.0}%)",
                    m.cell.actors,
                    fmt(m.updates_per_s),
                    100.0 * m.updates_per_s / bench
                )
            })
            .collect();
        checks.push(Check {
            claim: claim(&curve.cost().to_string()),
            measured: format!("flat part: {}", parts.join(", ")),
            holds: Some(
                flat.iter()
                    .all(|m| (m.updates_per_s / bench - 1.0).abs() <= 0.2),
            ),
        });
    }
    if checks.is_empty() {
        checks.push(Check {
            claim: claim("any cost"),
            measured: "no measured training curve reaches the learner's rate in the model".into(),
            holds: None,
        });
    }
    checks
}

fn fmt(x: f64) -> String {
    if !x.is_finite() {
        return "∞".into();
    }
    let r = x.round() as i64;
    let s = r.abs().to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    if r < 0 {
        format!("-{out}")
    } else {
        out
    }
}

fn report(args: &ScalingReportArgs) -> Result<()> {
    let learner_bench = read_json_line(&args.learner_bench)?;
    let prior_bench = read_json_line(&args.prior_bench)?;
    let mut inputs = Inputs::from_benches(&learner_bench, &prior_bench)?;
    let machine_text = std::fs::read_to_string(&args.machine)
        .with_context(|| format!("cannot read {}", args.machine.display()))?;
    let machine: Vec<(String, String)> = machine_text
        .lines()
        .filter_map(|l| l.split_once('\t'))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let cores: f64 = machine
        .iter()
        .find(|(k, _)| k == "nproc")
        .and_then(|(_, v)| v.trim().parse().ok())
        .context("the machine file has no nproc line")?;
    let mut by: BTreeMap<Cell, Measured> = BTreeMap::new();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&args.runs)
        .with_context(|| format!("cannot read {}", args.runs.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|d| d.join("cell.tsv").is_file())
        .collect();
    dirs.sort();
    if dirs.is_empty() {
        bail!(
            "{} holds no measured cell (no */cell.tsv)",
            args.runs.display()
        );
    }
    for d in dirs {
        let m = load_cell(&d)?;
        by.insert(m.cell, m);
    }
    inputs.learner_ingest_s_per_step = by
        .values()
        .filter(|m| !m.cell.curve.training && m.cpu.learner > 0.0)
        .map(|m| m.cpu.learner)
        .min_by(|a, b| a.total_cmp(b));
    let inputs = inputs;
    let predicted = |m: &Measured| -> Option<Prediction> {
        let one = by.get(&Cell {
            curve: m.cell.curve,
            actors: 1,
        })?;
        Some(predict(
            one,
            m.cell.actors as f64,
            cores,
            1,
            args.tunnel_steps_per_s,
            &inputs,
        ))
    };
    let cells: Vec<CellJson> = by
        .values()
        .map(|m| {
            let p = predicted(m);
            CellJson {
                actors: m.cell.actors,
                envs: m.cell.curve.envs,
                kind: m.cell.curve.kind,
                cost_us: m.cell.curve.cost_us,
                training: m.cell.curve.training,
                steps_per_s: m.steps_per_s,
                updates_per_s: m.updates_per_s,
                predicted_steps_per_s: p.map(|p| p.steps_per_s),
                predicted_bound: p.map(|p| p.bound),
                load_1min: m.load_1min,
            }
        })
        .collect();
    let mut checks = vec![
        ratio_check(&by, curve("wait:1ms", 1, false), 4, 3.5),
        ratio_check(&by, curve("wait:1ms", 1, false), 8, 6.0),
        ratio_check(&by, curve("busy:100us", 1, false), 2, 1.7),
    ];
    checks.extend(flat_part_check(
        &by,
        cores,
        args.tunnel_steps_per_s,
        &inputs,
    ));

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let png = args.out.join("scaling.png");
    plot(&png, &by, cores, args.tunnel_steps_per_s, &inputs)?;
    let md = markdown(&by, &machine, &checks, cores, args, &inputs, &learner_bench)?;
    common::files::write_atomic(&args.out.join("scaling.md"), md.as_bytes())?;
    let json = serde_json::json!({
        "cells": cells,
        "learner_bench_updates_per_s": inputs.learner_updates_per_s,
        "prior_bench_b64_ipc_samples_per_s": inputs.prior_samples_per_s[2].1,
        "checks": checks,
    });
    let line = serde_json::to_string(&json)?;
    common::files::write_atomic(&args.out.join("scaling.json"), line.as_bytes())?;
    tracing::info!(
        "wrote scaling.md, scaling.png and scaling.json in {}",
        args.out.display()
    );
    println!("{line}");
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn markdown(
    by: &BTreeMap<Cell, Measured>,
    machine: &[(String, String)],
    checks: &[Check],
    cores: f64,
    args: &ScalingReportArgs,
    inputs: &Inputs,
    learner_bench: &Value,
) -> Result<String> {
    let mut md = String::new();
    writeln!(md, "| scaling run | |\n|---|---|")?;
    for (k, v) in machine {
        writeln!(md, "| {k} | {v} |")?;
    }
    writeln!(
        md,
        "\nModel inputs: `learner bench` {} updates/s (its `updates_per_cpu_s` {}); `prior bench` over IPC {} / {} / {} samples/s at 1 / 8 / 64 states per request; the learner's CPU per received step without training, at its busiest, {} µs; {} cores.\n",
        fmt(inputs.learner_updates_per_s),
        learner_bench["updates_per_cpu_s"].as_f64().map_or("?".into(), fmt),
        fmt(inputs.prior_samples_per_s[0].1),
        fmt(inputs.prior_samples_per_s[1].1),
        fmt(inputs.prior_samples_per_s[2].1),
        inputs
            .learner_ingest_s_per_step
            .map_or("?".into(), |s| format!("{:.1}", s * 1e6)),
        cores
    )?;
    writeln!(
        md,
        "**Criteria**\n\n| claim | measured | holds |\n|---|---|---|"
    )?;
    for c in checks {
        let holds = match c.holds {
            Some(true) => "yes",
            Some(false) => "**no**",
            None => "not measured",
        };
        writeln!(md, "| {} | {} | {holds} |", c.claim, c.measured)?;
    }
    writeln!(
        md,
        "\n**Every cell**\n\nsteps/s: the transitions the learner received over the window from the first actor's first step to the end of the run (the last of the actors' and the learner's exits); updates/s: the learner's updates over that window. CPU µs per step: from /proc/PID/schedstat of the learner, the prior and the actors. Model: the lowest cap, from the curve's one-actor cell (docs/scaling.md).\n"
    )?;
    writeln!(md, "| training | envs | step cost | actors | steps/s | updates/s | model steps/s (bound) | CPU µs/step learner / prior / actors | explore share | load average (1, 5, 15 min) |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|---|")?;
    for m in by.values() {
        let c = &m.cell.curve;
        let model = by
            .get(&Cell {
                curve: *c,
                actors: 1,
            })
            .map(|one| {
                predict(
                    one,
                    m.cell.actors as f64,
                    cores,
                    1,
                    args.tunnel_steps_per_s,
                    inputs,
                )
            })
            .map_or("-".into(), |p| {
                format!("{} ({})", fmt(p.steps_per_s), bound_name(p.bound))
            });
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {:.1} / {:.1} / {:.1} | {:.2} | {} |",
            if c.training { "on" } else { "off" },
            c.envs,
            c.cost(),
            m.cell.actors,
            fmt(m.steps_per_s),
            fmt(m.updates_per_s),
            model,
            m.cpu.learner * 1e6,
            m.cpu.prior * 1e6,
            m.cpu.actors * 1e6,
            m.explore_fraction,
            m.load
        )?;
    }
    writeln!(
        md,
        "\n**On paper: more cores, more hosts**\n\nThe same model with each curve's one-actor figures, for as many actors as it takes: the plateau and what sets it. Several hosts: 64 cores each, every host but the learner's sending through one Zenoh tunnel of {} steps/s (docs/multihost.md).\n",
        fmt(args.tunnel_steps_per_s)
    )?;
    writeln!(
        md,
        "| training | envs | step cost | 2 cores | 16 cores | 64 cores | 4 hosts x 64 cores |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|")?;
    for m in by.values().filter(|m| m.cell.actors == 1) {
        let c = &m.cell.curve;
        let at = |cores: f64, hosts: u32| {
            let p = predict(
                m,
                f64::INFINITY,
                cores,
                hosts,
                args.tunnel_steps_per_s,
                inputs,
            );
            format!("{} ({})", fmt(p.steps_per_s), bound_name(p.bound))
        };
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            if c.training { "on" } else { "off" },
            c.envs,
            c.cost(),
            at(2.0, 1),
            at(16.0, 1),
            at(64.0, 1),
            at(64.0, 4)
        )?;
    }
    Ok(md)
}

fn bound_name(b: Bound) -> &'static str {
    match b {
        Bound::Actors => "actors",
        Bound::Cores => "cores",
        Bound::Learner => "learner",
        Bound::Prior => "prior",
        Bound::Tunnel => "tunnel",
    }
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
];

/// steps/s against actors (log-log), training off and on side by side; one colour per step
/// cost (one environment copy per actor): measured points joined by lines, the model dashed.
fn plot(
    path: &Path,
    by: &BTreeMap<Cell, Measured>,
    cores: f64,
    tunnel: f64,
    inputs: &Inputs,
) -> Result<()> {
    register_font();
    let root = BitMapBackend::new(path, (1400, 620)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let panels = root.split_evenly((1, 2));
    let rates: Vec<f64> = by.values().map(|m| m.steps_per_s).collect();
    let lo = rates.iter().cloned().fold(f64::INFINITY, f64::min).max(1.0) / 1.5;
    // Room above the highest curve for the legend.
    let hi = rates.iter().cloned().fold(0.0, f64::max).max(lo * 2.0) * 10.0;
    let all_curves: Vec<Curve> = by
        .keys()
        .map(|c| c.curve)
        .filter(|c| c.envs == 1)
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut colour_of: BTreeMap<(CostKind, u64), RGBColor> = BTreeMap::new();
    for c in &all_curves {
        let next = PALETTE[colour_of.len() % PALETTE.len()];
        colour_of.entry((c.kind, c.cost_us)).or_insert(next);
    }
    for (panel, training) in panels.iter().zip([false, true]) {
        let title = if training {
            "training on, 1 update per step"
        } else {
            "training off"
        };
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("steps/s, {title} (dashed: model)"),
                ("sans-serif", 22),
            )
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(80)
            .build_cartesian_2d(-0.15f64..3.15f64, (lo..hi).log_scale())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("actors (one environment copy each)")
            .y_desc("env steps/s")
            // x is log2(actors): ticks at 1, 2, 4, 8.
            .x_labels(4)
            .x_label_formatter(&|x| format!("{:.0}", 2f64.powf(*x)))
            .y_label_formatter(&|y| fmt(*y))
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(draw_err)?;
        for curve in all_curves.iter().filter(|c| c.training == training) {
            let colour = colour_of[&(curve.kind, curve.cost_us)];
            let points: Vec<(f64, f64)> = by
                .values()
                .filter(|m| m.cell.curve == *curve)
                .map(|m| ((m.cell.actors as f64).log2(), m.steps_per_s))
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                .map_err(draw_err)?
                .label(format!("step cost {}", curve.label()))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3))
                });
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 5, colour.filled())))
                .map_err(draw_err)?;
            if let Some(one) = by.get(&Cell {
                curve: *curve,
                actors: 1,
            }) {
                let model: Vec<(f64, f64)> = (0..=30)
                    .map(|i| 2f64.powf(i as f64 / 10.0))
                    .map(|n| {
                        let p = predict(one, n, cores, 1, tunnel, inputs);
                        (n.log2(), p.steps_per_s)
                    })
                    .collect();
                chart
                    .draw_series(DashedLineSeries::new(model, 8, 6, colour.stroke_width(2)))
                    .map_err(draw_err)?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn measured(curve: Curve, actors: u32, steps_per_s: f64, cpu_actor: f64) -> Measured {
        Measured {
            cell: Cell { curve, actors },
            steps_per_s,
            updates_per_s: if curve.training { steps_per_s } else { 0.0 },
            explore_fraction: 0.3,
            cpu: CpuPerStep {
                learner: 4e-6,
                prior: 1e-6,
                actors: cpu_actor,
            },
            load_1min: 0.5,
            load: String::new(),
        }
    }

    fn inputs() -> Inputs {
        Inputs {
            learner_updates_per_s: 5000.0,
            learner_ingest_s_per_step: None,
            prior_samples_per_s: [(1.0, 100_000.0), (8.0, 500_000.0), (64.0, 900_000.0)],
        }
    }

    #[test]
    fn the_model_bends_where_cores_learner_or_prior_bind() {
        // Waiting actors scale until the learner (training) or the cores bind.
        let wait = measured(curve("wait:1ms", 1, true), 1, 900.0, 10e-6);
        let p = predict(&wait, 4.0, 2.0, 1, 70_000.0, &inputs());
        assert_eq!((p.bound, p.steps_per_s), (Bound::Actors, 3600.0));
        let p = predict(&wait, 8.0, 2.0, 1, 70_000.0, &inputs());
        assert_eq!((p.bound, p.steps_per_s), (Bound::Learner, 5000.0));
        // Busy actors stop at the cores: 2 / (100 + 4 + 1) µs.
        let busy = measured(curve("busy:100us", 1, false), 1, 9000.0, 100e-6);
        let p = predict(&busy, 8.0, 2.0, 1, 70_000.0, &inputs());
        assert_eq!(p.bound, Bound::Cores);
        assert!((p.steps_per_s - 2.0 / 105e-6).abs() < 1e-6);
        // Free steps on many cores: the learner's ingest (1 / 4 µs) binds before the prior's
        // 1-state requests (100k / 0.3) ...
        let mut free = measured(curve("none", 1, false), 1, 100_000.0, 5e-6);
        let p = predict(&free, f64::INFINITY, 64.0, 1, 70_000.0, &inputs());
        assert_eq!((p.bound, p.steps_per_s), (Bound::Learner, 250_000.0));
        // ... and the prior binds once the learner takes a step in 2 µs.
        free.cpu.learner = 2e-6;
        let p = predict(&free, f64::INFINITY, 64.0, 1, 70_000.0, &inputs());
        assert_eq!(p.bound, Bound::Prior);
        // Several hosts: what the remote hosts send is capped by their tunnels.
        let mut remote = measured(curve("busy:100us", 1, false), 1, 9000.0, 100e-6);
        remote.cpu.learner = 1e-8;
        remote.cpu.prior = 0.0;
        remote.explore_fraction = 0.0;
        let p = predict(&remote, f64::INFINITY, 64.0, 4, 70_000.0, &inputs());
        assert_eq!(p.bound, Bound::Tunnel);
        assert!((p.steps_per_s - (64.0 / 100.01e-6 + 3.0 * 70_000.0)).abs() < 1.0);
    }

    #[test]
    fn plan_lines_round_trip_and_quick_covers_the_criteria() {
        let quick = plan_cells(true);
        for cell in plan_cells(false).iter().chain(&quick) {
            let line = format!(
                "{}\t{}\t{}\t{}\t{}\t9",
                cell.name(),
                cell.actors,
                cell.curve.envs,
                cell.curve.cost(),
                cell.curve.training as u8
            );
            assert_eq!(parse_plan_line(&line, "t").unwrap(), *cell);
        }
        assert_eq!(plan_cells(false).len(), 4 * 2 * 5 * 2);
        for (cost, training, actors) in [
            ("wait:1ms", false, 8),
            ("wait:1ms", false, 4),
            ("busy:100us", false, 2),
            ("wait:100us", true, 8),
        ] {
            for n in [1, actors] {
                let cell = Cell {
                    curve: curve(cost, 1, training),
                    actors: n,
                };
                assert!(quick.contains(&cell), "{cell:?}");
            }
        }
        assert!(parse_plan_line("a\t1\t1\tbusy\t0\t3", "t").is_err());
    }

    #[test]
    fn criteria_hold_or_fail_on_the_numbers() {
        let mut by = BTreeMap::new();
        let wait = curve("wait:1ms", 1, false);
        for (n, r) in [(1, 900.0), (4, 3000.0), (8, 6500.0)] {
            by.insert(
                Cell {
                    curve: wait,
                    actors: n,
                },
                measured(wait, n, r, 10e-6),
            );
        }
        assert_eq!(ratio_check(&by, wait, 4, 3.5).holds, Some(false));
        assert_eq!(ratio_check(&by, wait, 8, 6.0).holds, Some(true));
        assert_eq!(
            ratio_check(&by, curve("busy:100us", 1, false), 2, 1.7).holds,
            None
        );
        // Training on: the model holds 8 waiting actors (8 x 880 steps/s) by the learner
        // (5000 updates/s), not 2 or 4; busy 1 ms actors never reach it (cores).
        let on = curve("wait:1ms", 1, true);
        for (n, r) in [(1, 880.0), (2, 1000.0), (4, 3400.0), (8, 4500.0)] {
            by.insert(
                Cell {
                    curve: on,
                    actors: n,
                },
                measured(on, n, r, 10e-6),
            );
        }
        let busy = curve("busy:1ms", 1, true);
        for (n, r) in [(1, 900.0), (8, 1500.0)] {
            by.insert(
                Cell {
                    curve: busy,
                    actors: n,
                },
                measured(busy, n, r, 1000e-6),
            );
        }
        let c = flat_part_check(&by, 2.0, 70_000.0, &inputs());
        assert_eq!(c.len(), 1, "only the waiting curve is judged");
        assert_eq!(c[0].holds, Some(true), "{}", c[0].measured);
        assert!(c[0].measured.contains("8 actors") && !c[0].measured.contains("2 actors"));
        by.insert(
            Cell {
                curve: on,
                actors: 8,
            },
            measured(on, 8, 3000.0, 10e-6),
        );
        let c = flat_part_check(&by, 2.0, 70_000.0, &inputs());
        assert_eq!(c[0].holds, Some(false), "{}", c[0].measured);
        by.retain(|cell, _| !cell.curve.training || cell.curve == busy);
        assert_eq!(
            flat_part_check(&by, 2.0, 70_000.0, &inputs())[0].holds,
            None
        );
    }

    #[test]
    fn load_and_numbers_format() {
        assert_eq!(
            load_1min(" 05:56:25 up  2:48,  0 user,  load average: 3.92, 4.45, 3.38"),
            3.92
        );
        assert!(load_1min("nothing").is_nan());
        assert_eq!(fmt(1234567.4), "1,234,567");
        assert_eq!(fmt(999.0), "999");
    }
}
