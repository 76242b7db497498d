//! `learner bench --report FILE [--json OUT]`: renders BENCHMARKS.md from what scripts/bench.sh
//! collected, and with `--json` writes the same records as JSON (BENCHMARKS.json beside
//! BENCHMARKS.md: `{"machine": [[key, text], ...], "records": [{"kind", "command", "json"}]}`),
//! which `--report` also reads back. The collected file holds one `kind<TAB>command<TAB>payload`
//! line per figure source:
//! - `machine<TAB>key<TAB>text`: facts about the machine (nproc, cpu, load, date, ...);
//! - `learner` / `prior` / `actor<TAB>command<TAB>json`: a bench command's last stdout line;
//! - `fleet:N:train|notrain[:unacked]<TAB>command<TAB>json`: a fleet's summary.json (on one
//!   line); `:unacked` runs its actors with `--ack-window 0`.
//!
//! The ratios against the goals and the peers are computed here, not in shell.

use super::ab::{median, versus, AbRow};
use anyhow::{bail, Context, Result};
use common::bench::{prior_ipc_p50_goal_us, Better, PRIOR_IPC_BATCHED_GOAL_SAMPLES_PER_S};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

/// Stable-Baselines3 DDPG (batch 64, one thread): updates per second.
const PEER_UPDATES_PER_S: f64 = 450.0;
/// The peer's environment steps per second at one update per step.
const PEER_STEPS_PER_S: f64 = 350.0;
const GOAL_UPDATES_PER_S: f64 = 4_500.0;
const GOAL_FLEET_STEPS_PER_S: f64 = 3_500.0;
const GOAL_INPROCESS_BATCHED_SAMPLES_PER_S: f64 = 600_000.0;
/// Batched prior samples over IPC against in-process, measured in the same rounds.
const GOAL_IPC_OVER_INPROCESS: f64 = 0.9;
/// The learner's updates/s against the matmul-bound limit `learner bench` measures.
const GOAL_LIMIT_FRACTION: f64 = 0.85;
/// The learner's GFLOP/s over all updates against the project's own 64^3 kernel's (issue 34).
const GOAL_KERNEL_FRACTION: f64 = 0.8;
/// A 2-actor training fleet's env steps/s with acknowledged delivery against without (issue 34).
const GOAL_ACKED_OVER_UNACKED: f64 = 0.95;
/// 2 training actors' env steps/s against one's (issue 34).
const GOAL_TWO_OVER_ONE: f64 = 1.0;
/// The learner's update against the JAX update inside one lax.scan, and against SB3's, in every
/// alternating round (issue 34).
const GOAL_OVER_JAX: f64 = 2.0;
const GOAL_OVER_SB3: f64 = 30.0;

#[derive(serde::Deserialize)]
pub(super) struct Record {
    pub kind: String,
    pub command: String,
    pub json: Value,
}

/// Machine facts: `(key, text)` in file order.
pub(super) type Machine = Vec<(String, String)>;

/// The `kind<TAB>command<TAB>payload` lines of `path`: machine facts, then the JSON records.
pub(super) fn read_records(path: &Path) -> Result<(Machine, Vec<Record>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if text.trim_start().starts_with('{') {
        return records_from_json(&text, path);
    }
    let mut machine: Vec<(String, String)> = Vec::new();
    let mut records: Vec<Record> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let mut parts = line.splitn(3, '\t');
        let (Some(kind), Some(command), Some(payload)) = (parts.next(), parts.next(), parts.next())
        else {
            bail!(
                "{} line {}: expected kind<TAB>command<TAB>payload",
                path.display(),
                i + 1
            );
        };
        if kind == "machine" {
            machine.push((command.to_string(), payload.trim().to_string()));
            continue;
        }
        let json: Value = serde_json::from_str(payload)
            .with_context(|| format!("{} line {} ({kind}): not JSON", path.display(), i + 1))?;
        records.push(Record {
            kind: kind.to_string(),
            command: command.to_string(),
            json,
        });
    }
    if records.is_empty() {
        bail!(
            "{} holds no benchmark records (kind<TAB>command<TAB>json lines): give the file scripts/bench.sh collects",
            path.display()
        );
    }
    Ok((machine, records))
}

/// The records of a BENCHMARKS.json (see the top of this file).
fn records_from_json(text: &str, path: &Path) -> Result<(Machine, Vec<Record>)> {
    #[derive(serde::Deserialize)]
    struct File {
        machine: Vec<(String, String)>,
        records: Vec<Record>,
    }
    let f: File = serde_json::from_str(text).with_context(|| {
        format!(
            "{} is not a BENCHMARKS.json ({{\"machine\": [[key, text]...], \"records\": [{{kind, command, json}}...]}})",
            path.display()
        )
    })?;
    if f.records.is_empty() {
        bail!("{} holds no benchmark records", path.display());
    }
    Ok((f.machine, f.records))
}

/// The records as BENCHMARKS.json's text (see the top of this file).
pub(super) fn records_json(machine: &Machine, records: &[Record]) -> Result<String> {
    let records: Vec<Value> = records
        .iter()
        .map(|r| serde_json::json!({"kind": r.kind, "command": r.command, "json": r.json}))
        .collect();
    let mut text =
        serde_json::to_string_pretty(&serde_json::json!({"machine": machine, "records": records}))?;
    text.push('\n');
    Ok(text)
}

fn num(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

pub(super) fn fmt(x: f64) -> String {
    if !x.is_finite() {
        "n/a".into()
    } else if x.abs() >= 1000.0 || x.fract() == 0.0 {
        format!("{x:.0}")
    } else if x.abs() >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    }
}

/// A markdown table: its header, the separator, one line per row of cells.
pub(super) fn table(md: &mut String, header: &[&str], rows: impl IntoIterator<Item = Vec<String>>) {
    let line = |md: &mut String, cells: &[&str]| {
        let _ = writeln!(md, "| {} |", cells.join(" | "));
    };
    line(md, header);
    let _ = writeln!(md, "|{}", "---|".repeat(header.len()));
    for r in rows {
        line(md, &r.iter().map(String::as_str).collect::<Vec<_>>());
    }
}

fn verdict(ok: bool, have: f64) -> &'static str {
    if !have.is_finite() {
        "n/a"
    } else if ok {
        "yes"
    } else {
        "no"
    }
}

/// Renders BENCHMARKS.md from the records at `path`, with the scaling table of a
/// `scripts/scaling.sh` JSON (docs/scaling.json) when `scaling` is given.
/// The records by kind (the first of each kind counts).
struct Kinds<'a>(&'a [Record]);

impl<'a> Kinds<'a> {
    fn find(&self, kind: &str) -> Option<&'a Value> {
        self.0.iter().find(|r| r.kind == kind).map(|r| &r.json)
    }
    /// A kind's figures, or null (every figure NaN) when it was not measured.
    fn get(&self, kind: &str) -> &'a Value {
        static NULL: Value = Value::Null;
        self.find(kind).unwrap_or(&NULL)
    }
    /// A fleet's env steps/s and learner updates/s over its wall_s: the medians of its
    /// rounds.
    fn fleet_rate(&self, kind: &str) -> (f64, f64) {
        let (mut steps, mut ups): (Vec<f64>, Vec<f64>) = self
            .0
            .iter()
            .filter(|r| r.kind == kind)
            .map(|r| {
                let wall = num(&r.json, "wall_s");
                (
                    num(&r.json, "transitions") / wall,
                    num(&r.json, "updates") / wall,
                )
            })
            .unzip();
        (median(&mut steps), median(&mut ups))
    }
}

pub fn render(path: &Path, scaling: Option<&Path>, json_name: &str) -> Result<String> {
    let (machine, records) = read_records(path)?;
    let k = Kinds(&records);
    let mut md = String::new();
    header(&mut md, &machine, json_name)?;
    learner_rows(&mut md, k.get("learner"))?;
    prior_rows(&mut md, k.get("prior"))?;
    fleet_rows(&mut md, &k, &machine)?;
    actor_rows(&mut md, &k)?;
    hog_rows(&mut md, &records)?;
    experiment(&mut md, &k, &records)?;
    peer_rows(&mut md, &records)?;
    python_rows(&mut md, &k)?;
    footer(&mut md, &records, scaling, json_name)?;
    Ok(md)
}

fn header(md: &mut String, machine: &Machine, json_name: &str) -> Result<()> {
    writeln!(md, "# Benchmarks\n")?;
    writeln!(
        md,
        "Written by `scripts/bench.sh` (release build) with `learner bench --report`. Every benchmark's command and every figure it printed: \
         [{json_name}]({json_name}), which `scripts/bench.sh --compare` reads back. \
         The machine is shared: other builds and runs may take cores while it runs, so compare the load below.\n"
    )?;
    writeln!(md, "| machine | |\n|---|---|")?;
    for (k, v) in machine {
        writeln!(md, "| {k} | {v} |")?;
    }

    Ok(())
}

/// The learner's rows of the goals table: its rate, and what it is put against.
fn learner_rows(md: &mut String, learner: &Value) -> Result<()> {
    writeln!(md, "\n## Goals and peers\n")?;
    writeln!(
        md,
        "| figure | measured | goal / reference | ratio | goal met |"
    )?;
    writeln!(md, "|---|---|---|---|---|")?;
    let ups = num(learner, "updates_per_s");
    writeln!(
        md,
        "| learner updates/s (batch {}, one thread) | {} | >= {} | {}x the SB3 peer's ~{}/s | {} |",
        fmt(num(learner, "batch")),
        fmt(ups),
        fmt(GOAL_UPDATES_PER_S),
        fmt(ups / PEER_UPDATES_PER_S),
        fmt(PEER_UPDATES_PER_S),
        verdict(ups >= GOAL_UPDATES_PER_S, ups)
    )?;
    let gf = num(learner, "gflops");
    let kernel_fraction = num(learner, "kernel_fraction_all_updates");
    if kernel_fraction.is_finite() {
        writeln!(
            md,
            "| learner GFLOP/s over all updates against the limits measured in the same process | {} | the project's {} 64^3 product kernel {} GFLOP/s; the {} FMA peak probe {} GFLOP/s | {:.1}% of the kernel (goal >= {:.0}%), {:.1}% of the FMA peak | {} |",
            fmt(gf),
            learner["kernel"].as_str().unwrap_or("?"),
            fmt(num(learner, "kernel_gflops_64")),
            learner["fma_peak_unit"].as_str().unwrap_or("?"),
            fmt(num(learner, "fma_peak_gflops")),
            100.0 * kernel_fraction,
            100.0 * GOAL_KERNEL_FRACTION,
            100.0 * num(learner, "fma_peak_fraction_all_updates"),
            verdict(kernel_fraction >= GOAL_KERNEL_FRACTION, kernel_fraction)
        )?;
    }
    let peak = num(learner, "matmul_peak_gflops_512");
    writeln!(
        md,
        "| learner GFLOP/s achieved | {} | 512^3 f32 matmul peak {} GFLOP/s | {:.1}% of peak | |",
        fmt(gf),
        fmt(peak),
        100.0 * gf / peak
    )?;
    let limit = num(learner, "matmul_limit_updates_per_s");
    // the bench's fractions, from its figures (as `learner bench` computes them)
    let reached = num(learner, "updates_per_s_best_chunk") / limit;
    writeln!(
        md,
        "| learner updates/s vs the matmul-bound limit (best chunk) | {} | limit {} ({} flops per update at nalgebra's 64^3 {} GFLOP/s; the {} training kernel: {} GFLOP/s) | {:.1}% of the limit (all updates: {:.1}%; per on-CPU second: {:.1}%) | {} |",
        fmt(num(learner, "updates_per_s_best_chunk")),
        fmt(limit),
        fmt(num(learner, "flops_per_update")),
        fmt(num(learner, "matmul_gflops_64")),
        learner["kernel"].as_str().unwrap_or("?"),
        fmt(num(learner, "kernel_gflops_64")),
        100.0 * reached,
        100.0 * ups / limit,
        100.0 * num(learner, "updates_per_cpu_s")
            / (num(learner, "matmul_gflops_64_per_cpu_s") * 1e9 / num(learner, "flops_per_update")),
        verdict(reached >= GOAL_LIMIT_FRACTION, reached)
    )?;
    Ok(())
}

fn prior_rows(md: &mut String, prior: &Value) -> Result<()> {
    let inproc = num(prior, "inprocess_sample_us_p50");
    let rt = num(prior, "ipc_roundtrip_us_p50");
    let rt_goal = prior_ipc_p50_goal_us(inproc);
    writeln!(
        md,
        "| prior IPC round trip p50 (us, 1 state) | {} (p99 {}) | <= 3 x in-process {} + 10 = {} | {}x in-process | {} |",
        fmt(rt),
        fmt(num(prior, "ipc_roundtrip_us_p99")),
        fmt(inproc),
        fmt(rt_goal),
        fmt(rt / inproc),
        verdict(rt <= rt_goal, rt)
    )?;
    let batched = num(prior, "ipc_batched_samples_per_s");
    writeln!(
        md,
        "| prior IPC samples/s ({} states per request) | {} | >= {} | {}x in-process batched ({}) | {} |",
        fmt(num(prior, "batch")),
        fmt(batched),
        fmt(PRIOR_IPC_BATCHED_GOAL_SAMPLES_PER_S),
        // the median of same-round ratios where the bench gives it
        fmt(Some(num(prior, "ipc_over_inprocess_batched"))
            .filter(|r| r.is_finite())
            .unwrap_or(batched / num(prior, "inprocess_batched_samples_per_s"))),
        fmt(num(prior, "inprocess_batched_samples_per_s")),
        verdict(batched >= PRIOR_IPC_BATCHED_GOAL_SAMPLES_PER_S, batched)
    )?;
    let inproc_batched = num(prior, "inprocess_batched_samples_per_s");
    writeln!(
        md,
        "| prior in-process batched samples/s ({} states per call) | {} | >= {} | | {} |",
        fmt(num(prior, "batch")),
        fmt(inproc_batched),
        fmt(GOAL_INPROCESS_BATCHED_SAMPLES_PER_S),
        verdict(
            inproc_batched >= GOAL_INPROCESS_BATCHED_SAMPLES_PER_S,
            inproc_batched
        )
    )?;
    for b in common::bench::PRIOR_BATCH_SIZES {
        let ipc = num(prior, &format!("b{b}_ipc_samples_per_s"));
        let ratio = num(prior, &format!("b{b}_ipc_over_inprocess"));
        if ipc.is_nan() {
            continue;
        }
        writeln!(
            md,
            "| prior samples/s at {b} state(s) per request: over IPC / in-process | {} / {} | IPC >= {} x in-process (same rounds) | {}x (in-process timed again: {}x) | {} |",
            fmt(ipc),
            fmt(num(prior, &format!("b{b}_inprocess_samples_per_s"))),
            fmt(GOAL_IPC_OVER_INPROCESS),
            fmt(ratio),
            fmt(num(prior, &format!("b{b}_inprocess_repeat"))),
            verdict(ratio >= GOAL_IPC_OVER_INPROCESS, ratio)
        )?;
    }
    Ok(())
}

/// The rows of the `n`-actor fleet at one update per step: its rates against the peer and
/// against `learner bench`.
fn training_fleet_rows(md: &mut String, k: &Kinds, n: usize) -> Result<()> {
    let find = |kind: &str| k.find(kind);
    let learner = k.get("learner");
    let ups = num(learner, "updates_per_s");
    let (steps, fleet_ups) = k.fleet_rate(&format!("fleet:{n}:train"));
    writeln!(
        md,
        "| fleet env steps/s, {n} actor(s), 1 update/step | {} | >= {} | {}x the peer's ~{}/s | {} |",
        fmt(steps),
        fmt(GOAL_FLEET_STEPS_PER_S),
        fmt(steps / PEER_STEPS_PER_S),
        fmt(PEER_STEPS_PER_S),
        verdict(steps >= GOAL_FLEET_STEPS_PER_S, steps)
    )?;
    writeln!(
        md,
        "| learner updates/s inside that fleet | {} | `learner bench` {} | {:.0}% of the bench | |",
        fmt(fleet_ups),
        fmt(ups),
        100.0 * fleet_ups / ups
    )?;
    // wall_s also holds the run's start and end: the rate between its first and last update
    if let Some(k) = find(&format!("ckpt:fleet:{n}:train")) {
        let training = num(k, "training_updates") / num(k, "training_s");
        if training.is_finite() {
            writeln!(
                md,
                "| learner updates/s inside that fleet while it trains (its first update to its last) | {} | `learner bench` {} | {:.0}% of the bench | |",
                fmt(training),
                fmt(ups),
                100.0 * training / ups
            )?;
        }
    }
    if let (Some(s), Some(c)) = (
        find(&format!("fleet:{n}:train")),
        find(&format!("cpu:fleet:{n}:train")),
    ) {
        let run_s = num(c, "learner_run_ns") * 1e-9;
        let wait_s = num(c, "learner_runqueue_wait_ns") * 1e-9;
        let wall = num(s, "wall_s");
        writeln!(
            md,
            "| learner updates per on-CPU second inside that fleet | {} | `learner bench` {} per on-CPU second | on a core {:.0}% of wall_s, runnable but waiting for one {:.0}% | |",
            fmt(num(s, "updates") / run_s),
            fmt(num(learner, "updates_per_cpu_s")),
            100.0 * run_s / wall,
            100.0 * wait_s / wall
        )?;
    }
    Ok(())
}

/// Acknowledged delivery against plain, and 2 training actors against 1, each per round.
fn fleet_comparison_rows(md: &mut String, k: &Kinds) -> Result<()> {
    // Acknowledged delivery (the default: a copy of every message until a checkpoint holds
    // it) against plain delivery (`--ack-window 0`), and 2 training actors against 1, measured
    // in the same bench.sh run (the training ones alternately, `fleet:rounds`): per round the
    // ratio of env steps/s, the goal judged on the median.
    let cost = "the cost of keeping every message until a checkpoint holds it";
    for (what, candidate, baseline, reference, goal) in [
        (
            "2 actors, 1 update/step: acknowledged delivery (default) / without (`--ack-window 0`)",
            "fleet:2:train",
            "fleet:2:train:unacked",
            cost,
            Some(GOAL_ACKED_OVER_UNACKED),
        ),
        (
            "2 actors, training off: acknowledged delivery (default) / without (`--ack-window 0`)",
            "fleet:2:notrain",
            "fleet:2:notrain:unacked",
            cost,
            None,
        ),
        (
            "1 update/step: 2 / 1 actors",
            "fleet:2:train",
            "fleet:1:train",
            "2 training actors at least one's rate",
            Some(GOAL_TWO_OVER_ONE),
        ),
    ] {
        let Some(row) = versus(k.0, baseline, candidate)?.pop() else {
            continue;
        };
        let spread = row.interval();
        writeln!(
            md,
            "| fleet env steps/s, {what} (median of {} round(s)) | {} / {} | {reference}{} | {}x (median [lowest, highest round]) | {} |",
            spread.rounds,
            fmt(median(&mut row.candidate.clone())),
            fmt(median(&mut row.baseline.clone())),
            goal.map_or(String::new(), |g| format!(" (goal >= {g:.2}x)")),
            spread.cell(2),
            goal.map_or("", |g| verdict(spread.median >= g, spread.median))
        )?;
    }
    Ok(())
}

fn fleet_rows(md: &mut String, k: &Kinds, machine: &Machine) -> Result<()> {
    let find = |kind: &str| k.find(kind);
    let fleet_rate = |kind: &str| k.fleet_rate(kind);
    for n in [1, 2] {
        training_fleet_rows(md, k, n)?;
    }
    let (free1, _) = fleet_rate("fleet:1:notrain");
    let (free2, _) = fleet_rate("fleet:2:notrain");
    let ideal = machine
        .iter()
        .find(|(k, _)| k == "nproc")
        .and_then(|(_, v)| v.parse::<f64>().ok())
        .map_or(2.0, |cores: f64| cores.clamp(1.0, 2.0));
    writeln!(
        md,
        "| fleet env steps/s, training off: 1 / 2 actors | {} / {} | scale with cores (ideal {}x here; pinned by `fleet.sh --pin`: the learner alone on core 0, the prior and the actors on the other cores) | {}x | {} |",
        fmt(free1),
        fmt(free2),
        fmt(ideal),
        fmt(free2 / free1),
        verdict(free2 / free1 >= 0.8 * ideal, free2)
    )?;
    fleet_comparison_rows(md, k)?;
    if let (Some(c), Some(f)) = (find("ckpt:fleet:2:train"), find("fleet:2:train")) {
        let saving = num(c, "checkpoint_s");
        writeln!(
            md,
            "| checkpoints inside the 2-actor fleet at 1 update/step (every 5000 updates, replay as incremental segments) | {} saves, {} s, {} MB | | {:.1}% of its wall_s | |",
            fmt(num(c, "checkpoints_saved")),
            fmt(saving),
            fmt(num(c, "checkpoint_bytes") / 1e6),
            100.0 * saving / num(f, "wall_s")
        )?;
    }
    Ok(())
}

fn actor_rows(md: &mut String, k: &Kinds) -> Result<()> {
    let Some(a) = k.find("actor") else {
        return Ok(());
    };
    let eps = format!(" at eps {}", fmt(num(a, "eps")));
    // (what, key stem, the stem's ratio to in-process)
    for (what, how, over) in [
        ("policy only", "policy", None),
        ("prior in-process", "prior_inprocess", None),
        ("prior over IPC", "prior_ipc", Some("ipc_over_inprocess")),
    ] {
        writeln!(
            md,
            "| one actor, steps/s{}: {what} 1 / 64 envs | {} / {} | | {} | |",
            if how == "policy" { "" } else { &eps },
            fmt(num(a, &format!("{how}_envs1_steps_per_s"))),
            fmt(num(a, &format!("{how}_envs64_steps_per_s"))),
            over.map_or(String::new(), |o| format!(
                "{}x / {}x in-process",
                fmt(num(a, &format!("{o}_envs1"))),
                fmt(num(a, &format!("{o}_envs64")))
            ))
        )?;
    }
    Ok(())
}

/// The actor with 64 copies and the prior over IPC against in-process, idle and beside CPU
/// hogs, per alternating round (scripts/bench.sh's `actor:hogs`), with the goals.
fn hog_rows(md: &mut String, records: &[Record]) -> Result<()> {
    // per condition and copies: IPC (the candidate) against in-process, round by round
    let rounds = |n: usize, copies: usize| -> AbRow {
        let of = |how: &str| -> Vec<f64> {
            records
                .iter()
                .filter(|r| r.kind == format!("actor:hogs:{n}"))
                .map(|r| num(&r.json, &format!("prior_{how}_envs{copies}_steps_per_s")))
                .collect()
        };
        AbRow {
            kind: format!("actor:hogs:{n}"),
            figure: format!("ipc_over_inprocess_envs{copies}"),
            better: Better::Higher,
            baseline: of("inprocess"),
            candidate: of("ipc"),
        }
    };
    if rounds(0, 64).baseline.is_empty() {
        return Ok(());
    }
    writeln!(
        md,
        "\n## The prior over IPC beside CPU hogs\n\nOne actor, 64 copies and 1 copy, eps 0.6 (`actor bench`), the prior over IPC / in-process, idle and beside `yes > /dev/null` processes, alternately; steps/s per round, and the ratio's median with the lowest and highest round's (the goals, for 64 copies, must hold in every round):\n"
    )?;
    let mut rows = Vec::new();
    for (n, goal) in [(0, 0.95), (1, 0.8), (2, 0.5)] {
        for copies in [64, 1] {
            let r = rounds(n, copies);
            let spread = r.interval();
            let cells: Vec<String> = r
                .baseline
                .iter()
                .zip(&r.candidate)
                .map(|(inproc, ipc)| format!("{} / {}", fmt(*ipc), fmt(*inproc)))
                .collect();
            let (goal, met) = if copies == 64 {
                let met = verdict(spread.rounds > 0 && spread.lo >= goal, spread.lo);
                (format!(">= {}x", fmt(goal)), met)
            } else {
                (String::new(), "")
            };
            rows.push(vec![
                n.to_string(),
                copies.to_string(),
                cells.join("; "),
                format!("{}x", spread.cell(2)),
                goal,
                met.to_string(),
            ]);
        }
    }
    table(
        md,
        &[
            "hogs",
            "copies",
            "rounds: over IPC / in-process",
            "IPC / in-process: median [lowest, highest round]",
            "goal",
            "goal met in every round",
        ],
        rows,
    );
    Ok(())
}

/// The expert collection's throughput and a full experiment's stages, when measured.
fn experiment(md: &mut String, k: &Kinds, records: &[Record]) -> Result<()> {
    let find = |kind: &str| k.find(kind);
    if let Some(c) = find("collect") {
        writeln!(
            md,
            "\n## The method's expert collection and the full experiment\n"
        )?;
        writeln!(
            md,
            "DDPG expert collection (`prior collect --source ddpg`, the method's pothole protocol on a sample of {} agents, {} threads): **{} agents per minute** ({} s; {} experts, {} pairs); the method's 500 agents at that rate: about {} s.\n",
            fmt(num(c, "agents")),
            fmt(num(c, "jobs")),
            fmt(num(c, "agents_per_minute")),
            fmt(num(c, "wall_s")),
            fmt(num(c, "experts")),
            fmt(num(c, "pairs")),
            fmt(500.0 / num(c, "agents_per_minute") * 60.0)
        )?;
    }
    if let Some(e) = find("experiment") {
        writeln!(
            md,
            "A full `scripts/experiment.sh` run ({} runs, {} at once), wall time per stage:\n",
            fmt(num(e, "runs")),
            fmt(num(e, "parallel"))
        )?;
        writeln!(md, "| stage | wall s |\n|---|---|")?;
        if let Value::Object(map) = e {
            for (k, v) in map {
                if let (Some(stage), Some(secs)) = (k.strip_suffix("_s"), v.as_f64()) {
                    writeln!(md, "| {stage} | {} |", fmt(secs))?;
                }
            }
        }
        writeln!(
            md,
            "\nLoad when it ended: `{}`.\n",
            e["uptime_after"].as_str().unwrap_or("?")
        )?;
        for r in records.iter().filter(|r| r.kind.starts_with("experts:")) {
            let j = &r.json;
            writeln!(
                md,
                "- {}: {} expert data, {} pairs{}",
                &r.kind["experts:".len()..],
                j["source"].as_str().unwrap_or("?"),
                fmt(num(j, "pairs")),
                if j["source"] == "ddpg" {
                    format!(
                        " from {} experts of {} agents, {} agents per minute (the method: 138 experts, 26,328 pairs)",
                        fmt(num(j, "experts")),
                        fmt(num(j, "agents")),
                        fmt(num(j, "agents_per_minute"))
                    )
                } else {
                    String::new()
                }
            )?;
        }
    }
    Ok(())
}

/// The learner's update beside the Python peers, round by round (scripts/bench.sh runs the
/// three alternately on one core), and the goals against them in every round.
fn peer_rows(md: &mut String, records: &[Record]) -> Result<()> {
    let of = |kind: &str, key: &str| -> Vec<f64> {
        records
            .iter()
            .filter(|r| r.kind == kind)
            .map(|r| num(&r.json, key))
            .collect()
    };
    let learner = of("peer:learner", "updates_per_s");
    let scan = of("peer:jax", "scan_updates_per_s");
    let lp = of("peer:jax", "python_loop_updates_per_s");
    let sb3 = of("peer:sb3", "updates_per_s");
    let rounds = learner.len().min(scan.len()).min(sb3.len());
    if rounds == 0 {
        return Ok(());
    }
    writeln!(
        md,
        "\n## The learner's update beside the Python peers\n\n`learner bench`, the JAX DDPG update and SB3's DDPG, alternately, each pinned to the same core, batch 64, the same networks and hyper-parameters; updates/s:\n"
    )?;
    writeln!(md, "| round | learner | JAX, one lax.scan | JAX, Python loop | SB3 | learner / JAX scan | learner / SB3 |\n|---|---|---|---|---|---|---|")?;
    let (mut min_jax, mut min_sb3) = (f64::INFINITY, f64::INFINITY);
    for i in 0..rounds {
        let (rj, rs) = (learner[i] / scan[i], learner[i] / sb3[i]);
        min_jax = min_jax.min(rj);
        min_sb3 = min_sb3.min(rs);
        writeln!(
            md,
            "| {} | {} | {} | {} | {} | {}x | {}x |",
            i + 1,
            fmt(learner[i]),
            fmt(scan[i]),
            fmt(lp.get(i).copied().unwrap_or(f64::NAN)),
            fmt(sb3[i]),
            fmt(rj),
            fmt(rs)
        )?;
    }
    writeln!(
        md,
        "\n- learner >= {}x the JAX lax.scan update in every round: {} (lowest {}x)\n- learner >= {}x SB3 in every round: {} (lowest {}x)",
        fmt(GOAL_OVER_JAX),
        verdict(min_jax >= GOAL_OVER_JAX, min_jax),
        fmt(min_jax),
        fmt(GOAL_OVER_SB3),
        verdict(min_sb3 >= GOAL_OVER_SB3, min_sb3),
        fmt(min_sb3)
    )?;
    // how each ran: threads and pinning from its figures and command, the rest its own words
    for kind in ["peer:learner", "peer:jax", "peer:sb3"] {
        if let Some(r) = records.iter().find(|r| r.kind == kind) {
            let pinned = r
                .command
                .strip_prefix("taskset -c ")
                .and_then(|c| c.split_whitespace().next())
                .map_or("not pinned (no taskset)".to_string(), |core| {
                    format!("pinned to core {core} (taskset)")
                });
            let how = if kind == "peer:learner" {
                "the Rust update compiled ahead of time (no jit), no Python"
            } else {
                r.json["how"].as_str().unwrap_or("?")
            };
            let versions: Vec<String> = ["jax", "sb3", "torch"]
                .iter()
                .filter_map(|k| Some(format!("{k} {}", r.json.get(*k)?.as_str()?)))
                .collect();
            let how = if versions.is_empty() {
                how.to_string()
            } else {
                format!("{how}; {}", versions.join(", "))
            };
            writeln!(
                md,
                "- {}: {} thread(s), {pinned}; {how} (`{}`)",
                &kind[5..],
                if kind == "peer:learner" {
                    "1".to_string()
                } else {
                    fmt(num(&r.json, "threads"))
                },
                r.command
            )?;
        }
    }
    Ok(())
}

/// The Python package's figures (`python -m mdn_priors.bench`, docs/python.md), one process.
fn python_rows(md: &mut String, k: &Kinds) -> Result<()> {
    let Some(p) = k.find("python") else {
        return Ok(());
    };
    let at = |key: &str, n: &str| fmt(p[key][n].as_f64().unwrap_or(f64::NAN));
    writeln!(
        md,
        "\n## The Python package\n\n`python -m mdn_priors.bench` ({} domain, prior K = {}, {} alternating round(s) of {} s; medians), per second:\n",
        p["domain"].as_str().unwrap_or("?"),
        fmt(num(p, "components")),
        fmt(num(p, "rounds")),
        fmt(num(p, "budget_s"))
    )?;
    writeln!(md, "| figure | 1 | 64 | 256 / 1024 |\n|---|---|---|---|")?;
    for (what, key, big) in [
        ("`VectorEnv` steps", "vector_env_steps_per_s", "256"),
        (
            "Gymnasium `SyncVectorEnv` over the pure-Python reference, steps",
            "sync_reference_steps_per_s",
            "256",
        ),
        ("`Prior.sample` samples", "prior_sample_per_s", "1024"),
        (
            "Rust in-process samples (`prior bench`'s loop), same model and states",
            "rust_inprocess_sample_per_s",
            "1024",
        ),
    ] {
        writeln!(
            md,
            "| {what} | {} | {} | {} ({big}) |",
            at(key, "1"),
            at(key, "64"),
            at(key, big)
        )?;
    }
    writeln!(
        md,
        "\n- `VectorEnv` over `SyncVectorEnv` at 256 copies: {}x (goal >= {}x): {}\n- `Prior.sample` over the Rust rate at 1024 states: {}x (goal >= {}x): {}",
        fmt(num(p, "vector_over_sync_at_256")),
        fmt(num(p, "vector_over_sync_goal")),
        verdict(p["vector_over_sync_meets_goal"] == true, num(p, "vector_over_sync_at_256")),
        fmt(num(p, "sample_over_rust_at_1024")),
        fmt(num(p, "sample_over_rust_goal")),
        verdict(p["sample_over_rust_meets_goal"] == true, num(p, "sample_over_rust_at_1024"))
    )?;
    if p.get("prior_client_roundtrip_us_p50").is_some() {
        writeln!(
            md,
            "- one-state round trip to a `prior serve`, p50 / p99 us: `PriorClient` {} / {}, the Rust client {} / {} (p50 gap goal <= {} us): {}",
            fmt(num(p, "prior_client_roundtrip_us_p50")),
            fmt(num(p, "prior_client_roundtrip_us_p99")),
            fmt(num(p, "rust_client_roundtrip_us_p50")),
            fmt(num(p, "rust_client_roundtrip_us_p99")),
            fmt(num(p, "prior_client_gap_goal_us")),
            verdict(p["prior_client_meets_goal"] == true, num(p, "prior_client_minus_rust_p50_us"))
        )?;
    }
    Ok(())
}

fn footer(
    md: &mut String,
    records: &[Record],
    scaling: Option<&Path>,
    json_name: &str,
) -> Result<()> {
    if !records.iter().any(|r| r.kind == "peer:sb3") {
        writeln!(
            md,
            "\nStable-Baselines3 was not timed in this run (`scripts/bench.sh --no-peers`, or a file written before it timed the peers); the peer's figure above (~{}/s) is the last one measured on this machine, where it ranged from 335 to 450 DDPG updates/s.\n",
            fmt(PEER_UPDATES_PER_S)
        )?;
    }

    writeln!(
        md,
        "\n## Scaling\n\nWhat more actors buy when environment steps cost something (steps/s and learner updates/s against actors, the model beside them, and what a larger deployment must replicate first) is measured by `scripts/scaling.sh`, not by this script: [docs/scaling.md](docs/scaling.md)."
    )?;
    if let Some(path) = scaling {
        scaling_criteria(md, path)?;
    }
    writeln!(
        md,
        "\n## Every benchmark and its command\n\nOne line per record of [{json_name}]({json_name}), which holds its figures:\n"
    )?;
    for r in records {
        writeln!(md, "- `{}`: `{}`", r.kind, r.command)?;
    }
    Ok(())
}

/// The scaling run's criteria, from `scripts/scaling.sh`'s JSON at `path` (its steps/s
/// against actors are tabled in docs/scaling.md).
fn scaling_criteria(md: &mut String, path: &Path) -> Result<()> {
    let what = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {what}"))?;
    let json: Value = serde_json::from_str(&text)
        .with_context(|| format!("{what} is not the JSON of scripts/scaling.sh"))?;
    let checks = json["checks"].as_array().with_context(|| {
        format!("{what} has no \"checks\" list: give scripts/scaling.sh's last stdout line")
    })?;
    writeln!(md, "\nThe criteria of the run documented there ({what}):\n")?;
    for check in checks {
        let holds = match check["holds"].as_bool() {
            Some(true) => "holds",
            Some(false) => "**does not hold**",
            None => "not measured",
        };
        writeln!(
            md,
            "- {}: {} ({holds})",
            check["claim"].as_str().unwrap_or("?"),
            check["measured"].as_str().unwrap_or("?")
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_criteria_are_one_line_each() {
        let dir = std::env::temp_dir().join(format!("mdnp-scaling-table-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("scaling.json");
        let json = serde_json::json!({
            "cells": [],
            "checks": [{"claim": "c1", "measured": "m1", "holds": true},
                       {"claim": "c2", "measured": "m2", "holds": false},
                       {"claim": "c3", "measured": "m3", "holds": null}]
        });
        std::fs::write(&path, json.to_string()).unwrap();
        let mut md = String::new();
        scaling_criteria(&mut md, &path).unwrap();
        assert!(md.contains("- c1: m1 (holds)\n"));
        assert!(md.contains("- c2: m2 (**does not hold**)\n"));
        assert!(md.contains("- c3: m3 (not measured)\n"));
        std::fs::write(&path, "{}").unwrap();
        let err = scaling_criteria(&mut String::new(), &path).unwrap_err();
        assert!(
            format!("{err:#}").contains("has no \"checks\" list"),
            "{err:#}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn records_read_back_from_their_json() {
        let dir = std::env::temp_dir().join(format!("mdnp-bench-json-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tsv = dir.join("r.tsv");
        std::fs::write(
            &tsv,
            "machine\tnproc\t2\nlearner\tlearner bench\t{\"updates_per_s\": 15631.25, \"batch\": 64}\n",
        )
        .unwrap();
        let (machine, records) = read_records(&tsv).unwrap();
        let json = dir.join("BENCHMARKS.json");
        std::fs::write(&json, records_json(&machine, &records).unwrap()).unwrap();
        let (m2, r2) = read_records(&json).unwrap();
        assert_eq!(m2, machine);
        assert_eq!(r2.len(), 1);
        assert_eq!(
            (r2[0].kind.as_str(), r2[0].command.as_str()),
            ("learner", "learner bench")
        );
        assert_eq!(r2[0].json, records[0].json);
        assert_eq!(
            render(&json, None, "B.json").unwrap(),
            render(&tsv, None, "B.json").unwrap()
        );
        std::fs::write(&json, "{\"machine\": []}").unwrap();
        let Err(err) = read_records(&json) else {
            panic!("a file without records read back")
        };
        let err = format!("{err:#}");
        assert!(err.contains("is not a BENCHMARKS.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn rec(kind: &str, json: Value) -> Record {
        Record {
            kind: kind.into(),
            command: format!("{kind} command"),
            json,
        }
    }

    /// A fleet round: `steps` env steps/s over 10 s.
    fn fleet(kind: &str, steps: f64) -> Record {
        rec(
            kind,
            serde_json::json!({"transitions": steps * 10.0, "updates": steps * 10.0, "wall_s": 10.0}),
        )
    }

    #[test]
    fn fleet_comparisons_give_the_median_round_ratio_with_its_range_and_judge_the_median() {
        // rounds in bench.sh's rotated order; acked / unacked 0.90, 1.00, 0.96; 2 / 1 actors
        // 1.10, 0.95, 1.05
        let mut records = Vec::new();
        for (one, two, unacked) in [
            (100.0, 110.0, 122.0),
            (120.0, 114.0, 114.0),
            (100.0, 105.0, 109.375),
        ] {
            records.extend([
                fleet("fleet:1:train", one),
                fleet("fleet:2:train", two),
                fleet("fleet:2:train:unacked", unacked),
            ]);
        }
        let mut md = String::new();
        fleet_rows(&mut md, &Kinds(&records), &Vec::new()).unwrap();
        let line = |what: &str| {
            md.lines()
                .find(|l| l.contains(what))
                .unwrap_or_else(|| panic!("no {what} row:\n{md}"))
                .to_string()
        };
        let acked = line("1 update/step: acknowledged delivery");
        assert!(
            acked.contains("(median of 3 round(s)) | 110 / 114 |"),
            "{acked}"
        );
        assert!(
            acked.contains("| 0.96 [0.90, 1.00]x (median [lowest, highest round]) | yes |"),
            "{acked}"
        );
        let two = line("2 / 1 actors");
        assert!(
            two.contains("| 1.05 [0.95, 1.10]x (median [lowest, highest round]) | yes |"),
            "{two}"
        );
        // the single rate rows are the rounds' medians too
        assert!(
            line("fleet env steps/s, 1 actor(s)").contains("| 100 |"),
            "{md}"
        );
        // training off was not measured: no row
        assert!(!md.contains("training off: acknowledged"), "{md}");

        // a median below the goal fails it, whatever the best round
        let slow: Vec<Record> = records
            .iter()
            .map(|r| match r.kind.as_str() {
                "fleet:2:train:unacked" => fleet(&r.kind, 130.0),
                _ => fleet(&r.kind, num(&r.json, "transitions") / 10.0),
            })
            .collect();
        let mut md = String::new();
        fleet_rows(&mut md, &Kinds(&slow), &Vec::new()).unwrap();
        let acked = md
            .lines()
            .find(|l| l.contains("1 update/step: acknowledged"))
            .unwrap();
        assert!(
            acked.contains("| 0.85 [0.81, 0.88]x (median [lowest, highest round]) | no |"),
            "{acked}"
        );
        // unequal rounds are one error naming both kinds
        let err = fleet_rows(&mut String::new(), &Kinds(&records[..8]), &Vec::new()).unwrap_err();
        assert!(
            err.to_string()
                .contains("fleet:2:train / fleet:2:train:unacked"),
            "{err}"
        );
    }

    #[test]
    fn hog_rows_give_per_condition_and_copies_the_median_and_range_and_every_rounds_goal() {
        let actor = |n: usize, ipc64: f64, ipc1: f64| {
            rec(
                &format!("actor:hogs:{n}"),
                serde_json::json!({"prior_ipc_envs64_steps_per_s": ipc64, "prior_inprocess_envs64_steps_per_s": 1000.0,
                    "prior_ipc_envs1_steps_per_s": ipc1, "prior_inprocess_envs1_steps_per_s": 100.0}),
            )
        };
        let mut records = Vec::new();
        for (i64_, i1) in [(990.0, 50.0), (940.0, 60.0), (1000.0, 40.0)] {
            records.extend([
                actor(0, i64_, i1),
                actor(1, 0.9 * i64_, i1),
                actor(2, 0.4 * i64_, i1),
            ]);
        }
        let mut md = String::new();
        hog_rows(&mut md, &records).unwrap();
        assert!(
            md.contains("| 0 | 64 | 990 / 1000; 940 / 1000; 1000 / 1000 | 0.99 [0.94, 1.00]x | >= 0.95x | no |"),
            "{md}"
        );
        assert!(
            md.contains("| 0 | 1 | 50 / 100; 60 / 100; 40 / 100 | 0.50 [0.40, 0.60]x |  |  |"),
            "{md}"
        );
        assert!(md.contains("| 1 | 64 | 891 / 1000; 846 / 1000; 900 / 1000 | 0.89 [0.85, 0.90]x | >= 0.80x | yes |"), "{md}");
        assert!(md.contains("| 2 | 64 | 396 / 1000; 376 / 1000; 400 / 1000 | 0.40 [0.38, 0.40]x | >= 0.50x | no |"), "{md}");
        let mut md = String::new();
        hog_rows(&mut md, &[]).unwrap();
        assert!(md.is_empty());
    }

    #[test]
    fn the_peer_goals_hold_only_when_they_hold_in_every_round() {
        let rounds = |learner: [f64; 3]| -> Vec<Record> {
            (0..3)
                .flat_map(|i| {
                    [
                        rec("peer:learner", serde_json::json!({"updates_per_s": learner[i]})),
                        rec(
                            "peer:jax",
                            serde_json::json!({"scan_updates_per_s": 5000.0, "python_loop_updates_per_s": 2500.0, "how": "jit"}),
                        ),
                        Record {
                            command: "taskset -c 1 python sb3_ddpg.py".into(),
                            ..rec(
                                "peer:sb3",
                                serde_json::json!({"updates_per_s": 300.0, "how": "sb3", "threads": 1, "sb3": "2.9", "torch": "2.1"}),
                            )
                        },
                    ]
                })
                .collect()
        };
        let mut md = String::new();
        peer_rows(&mut md, &rounds([12_000.0, 11_000.0, 10_500.0])).unwrap();
        assert!(
            md.contains("| 3 | 10500 | 5000 | 2500 | 300 | 2.10x | 35x |"),
            "{md}"
        );
        assert!(md.contains("every round: yes (lowest 2.10x)"), "{md}");
        assert!(md.contains("SB3 in every round: yes (lowest 35x)"), "{md}");
        // how each ran
        assert!(md.contains("- learner: 1 thread(s), not pinned (no taskset); the Rust update compiled ahead of time"), "{md}");
        assert!(
            md.contains("- jax: n/a thread(s), not pinned (no taskset); jit (`peer:jax command`)"),
            "{md}"
        );
        assert!(md.contains("- sb3: 1 thread(s), pinned to core 1 (taskset); sb3; sb3 2.9, torch 2.1 (`taskset -c 1 python sb3_ddpg.py`)"), "{md}");
        // one round below the goal fails it
        let mut md = String::new();
        peer_rows(&mut md, &rounds([12_000.0, 9_000.0, 12_000.0])).unwrap();
        assert!(md.contains("every round: no (lowest 1.80x)"), "{md}");
        assert!(md.contains("SB3 in every round: yes (lowest 30x)"), "{md}");
        // no peers measured: no section
        let mut md = String::new();
        peer_rows(&mut md, &[]).unwrap();
        assert!(md.is_empty());
    }
}
