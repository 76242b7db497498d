//! What one cell of a scaling run measured: its files read back.

use anyhow::{bail, Context, Result};
use common::step_cost::StepCost;
use common::train::Summary;
use serde::Serialize;
use serde_json::Value;
use std::path::Path;

use super::*;

/// CPU seconds per environment step, by component (from /proc/PID/schedstat).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub(super) struct CpuPerStep {
    pub(super) learner: f64,
    pub(super) prior: f64,
    pub(super) actors: f64,
}

impl CpuPerStep {
    pub(super) fn total(&self) -> f64 {
        self.learner + self.prior + self.actors
    }
}

#[derive(Clone, Debug)]
pub(super) struct Measured {
    pub(super) cell: Cell,
    pub(super) steps_per_s: f64,
    pub(super) updates_per_s: f64,
    /// Share of steps whose action came from the prior.
    pub(super) explore_fraction: f64,
    pub(super) cpu: CpuPerStep,
    pub(super) load_1min: f64,
    /// The 1, 5 and 15 minute load averages when the cell started.
    pub(super) load: String,
}

pub(super) fn parse_plan_line(line: &str, what: &str) -> Result<Cell> {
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

pub(super) fn read_json_line(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let line = text
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .with_context(|| format!("{} is empty", path.display()))?;
    serde_json::from_str(line).with_context(|| format!("{}: last line is not JSON", path.display()))
}

pub(super) fn load_cell(dir: &Path) -> Result<Measured> {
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
pub(super) fn load_1min(uptime: &str) -> f64 {
    uptime
        .split("load average:")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(f64::NAN)
}
