//! `learner scaling plan|report`: the scaling measurement of `scripts/scaling.sh` (docs/scaling.md).
//!
//! `plan` lists the cells to measure (actors, environment copies, step cost, training on or
//! off) with an episode budget each; the script runs one fleet per cell and keeps its files.
//! `report` turns those files into steps/s and learner updates/s per cell, predicts every curve
//! from one actor's measured rate and CPU, `learner bench`'s updates/s and `prior bench`'s
//! throughput, checks the criteria of docs/scaling.md, and writes scaling.json, scaling.md and
//! scaling.png; its last stdout line is `{"cells": [...], ...}`.

use anyhow::Result;
use clap::{Args, Subcommand};
use common::step_cost::{CostKind, StepCost};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ScalingArgs {
    #[command(subcommand)]
    command: ScalingCommand,
}

#[derive(Subcommand, Debug)]
pub(super) enum ScalingCommand {
    /// Print the cells to measure, one per line:
    /// `name<TAB>actors<TAB>envs<TAB>step_cost<TAB>training(0|1)<TAB>episodes`.
    Plan(PlanArgs),
    /// Read the measured cells; write scaling.json, scaling.md and scaling.png into --out.
    Report(ScalingReportArgs),
}

#[derive(Args, Debug)]
pub(super) struct PlanArgs {
    /// Only the cells that docs/scaling.md's three criteria need.
    #[arg(long)]
    pub(super) quick: bool,
    /// Seconds each cell should run (its episode budget follows from a rough rate guess).
    #[arg(long, default_value_t = 6.0)]
    pub(super) seconds: f64,
    /// Steps per episode of the measured domain (cross: 200).
    #[arg(long, default_value_t = 200)]
    pub(super) max_steps: u32,
}

#[derive(Args, Debug)]
pub(super) struct ScalingReportArgs {
    /// Folder of cell folders, each with cell.tsv (its plan line), measure.tsv, summary.json
    /// and actor-N.stats.json.
    #[arg(long)]
    pub(super) runs: PathBuf,
    /// File whose last line is `learner bench`'s JSON.
    #[arg(long)]
    pub(super) learner_bench: PathBuf,
    /// File whose last line is `prior bench`'s JSON.
    #[arg(long)]
    pub(super) prior_bench: PathBuf,
    /// `key<TAB>value` lines about the machine (nproc, date, commit, uptime before/after).
    #[arg(long)]
    pub(super) machine: PathBuf,
    /// Env steps/s one Zenoh tunnel carried (docs/multihost.md, W = 8, training off).
    #[arg(long, default_value_t = 70_000.0)]
    pub(super) tunnel_steps_per_s: f64,
    /// Where scaling.json, scaling.md and scaling.png go.
    #[arg(long)]
    pub(super) out: PathBuf,
}

pub fn run(args: &ScalingArgs) -> Result<()> {
    match &args.command {
        ScalingCommand::Plan(a) => plan(a),
        ScalingCommand::Report(a) => report(a),
    }
}

/// One curve: everything but the actor count.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub(super) struct Curve {
    pub(super) training: bool,
    pub(super) envs: u32,
    pub(super) kind: CostKind,
    pub(super) cost_us: u64,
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
pub(super) struct Cell {
    pub(super) curve: Curve,
    pub(super) actors: u32,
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

pub(super) const ACTORS: [u32; 4] = [1, 2, 4, 8];

pub(super) fn costs() -> Vec<StepCost> {
    ["none", "busy:100us", "busy:1ms", "wait:100us", "wait:1ms"]
        .iter()
        .map(|s| s.parse().expect("literal step costs parse"))
        .collect()
}

pub(super) fn curve(cost: &str, envs: u32, training: bool) -> Curve {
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
pub(super) fn plan_cells(quick: bool) -> Vec<Cell> {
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
pub(super) fn rough_steps_per_s(cell: &Cell, cores: f64) -> f64 {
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
        // about `learner bench` on this machine (11,900 updates/s)
        rate = rate.min(12_000.0);
    }
    rate
}

/// A rough guess of a cell's mean episode length, only to size its episode budget: without
/// training the policy stays poor and episodes run to `max_steps`; with training they end at
/// the goal sooner (cross, 700 episodes with training: 79 steps on average, of at most 200).
pub(super) fn rough_episode_steps(cell: &Cell, max_steps: u32) -> f64 {
    if cell.curve.training {
        0.4 * max_steps as f64
    } else {
        max_steps as f64
    }
}

pub(super) fn plan(args: &PlanArgs) -> Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be a positive number"
    );
    anyhow::ensure!(args.max_steps > 0, "--max-steps must be at least 1");
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    for cell in plan_cells(args.quick) {
        let steps = args.seconds * rough_steps_per_s(&cell, cores);
        // Enough episodes that no copy is still in its first one when the run ends.
        let episodes = ((steps / rough_episode_steps(&cell, args.max_steps)).ceil() as u64)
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

mod measure;
mod model;
mod report;

use measure::*;
use model::*;
use report::*;

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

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
        // Training: the learner has a core of its own, so its CPU per step does not count
        // against the cores the others share: 1 / (25 + 45) µs, not 2 / (113 + 25 + 45) µs.
        let mut on = measured(curve("wait:100us", 1, true), 1, 3600.0, 45e-6);
        (on.cpu.learner, on.cpu.prior) = (113e-6, 25e-6);
        let unbounded = Inputs {
            learner_updates_per_s: 1e9,
            ..inputs()
        };
        let p = predict(&on, 8.0, 2.0, 1, 70_000.0, &unbounded);
        assert_eq!(p.bound, Bound::Cores);
        assert!((p.steps_per_s - 1.0 / 70e-6).abs() < 1e-6);
        let p = predict(&on, 8.0, 2.0, 1, 70_000.0, &inputs());
        assert_eq!((p.bound, p.steps_per_s), (Bound::Learner, 5000.0));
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
