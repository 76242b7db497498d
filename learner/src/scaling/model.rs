//! The scaling model (the bound of each cell: actors, cores, learner, prior, tunnel) and the criteria.

use anyhow::{Context, Result};
use common::step_cost::CostKind;
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;

use super::*;

/// What caps a predicted rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum Bound {
    /// N actors at one actor's rate: more actors would help.
    Actors,
    /// Every component's CPU per step, over the cores (with training, the prior's and the
    /// actors' over the cores the pinned learner leaves).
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
pub(super) struct Prediction {
    pub(super) steps_per_s: f64,
    pub(super) bound: Bound,
}

/// The model's inputs besides a curve's one-actor cell.
pub(super) struct Inputs {
    pub(super) learner_updates_per_s: f64,
    /// Without training: the learner's CPU per received step when it was busiest (the lowest
    /// of the training-off cells; an idle learner spends more per step on waking up).
    pub(super) learner_ingest_s_per_step: Option<f64>,
    /// `prior bench` samples/s over IPC at 1, 8 and 64 states per request.
    pub(super) prior_samples_per_s: [(f64, f64); 3],
}

impl Inputs {
    pub(super) fn from_benches(learner: &Value, prior: &Value) -> Result<Self> {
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
/// step (training: a pinned learner's core aside, the others' CPU per step), the learner's
/// rate and the prior's; with `hosts` > 1 (of `cores` each, a prior
/// replica on each) every host but the learner's sends through a tunnel of `tunnel` steps/s
/// (measured on loopback: docs/multihost.md).
pub(super) fn predict(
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
    // The CPU per step that shares the cores, and how many cores share it on the learner's
    // host. A training learner has a core to itself (scripts/scaling.sh pins those cells with
    // `fleet.sh --pin`) and is capped as `learner` alone; without training it shares.
    let (shared_cpu, local_cores) = if c.training && cores >= 2.0 {
        (one.cpu.prior + one.cpu.actors, cores - 1.0)
    } else {
        (one.cpu.total(), cores)
    };
    let shared_cpu = shared_cpu.max(1e-12);
    let mut caps = vec![
        (n * one.steps_per_s, Bound::Actors),
        (
            (local_cores + cores * (hosts - 1) as f64) / shared_cpu,
            Bound::Cores,
        ),
        (learner, Bound::Learner),
        (prior, Bound::Prior),
    ];
    if hosts > 1 {
        // The learner's own host steps at its cores' rate; every other host sends through a tunnel.
        let local = local_cores / shared_cpu;
        caps.push((local + tunnel * (hosts - 1) as f64, Bound::Tunnel));
    }
    let (steps_per_s, bound) = caps
        .into_iter()
        .min_by(|a, b| a.0.partial_cmp(&b.0).unwrap_or(std::cmp::Ordering::Equal))
        .expect("caps are never empty");
    Prediction { steps_per_s, bound }
}

#[derive(Serialize)]
pub(super) struct CellJson {
    pub(super) actors: u32,
    pub(super) envs: u32,
    pub(super) kind: CostKind,
    pub(super) cost_us: u64,
    pub(super) training: bool,
    pub(super) steps_per_s: f64,
    pub(super) updates_per_s: f64,
    pub(super) predicted_steps_per_s: Option<f64>,
    pub(super) predicted_bound: Option<Bound>,
    pub(super) load_1min: f64,
}

#[derive(Serialize, Clone)]
pub(super) struct Check {
    pub(super) claim: String,
    pub(super) measured: String,
    pub(super) holds: Option<bool>,
}

/// steps/s of a curve's cell at `actors`.
pub(super) fn rate(by: &BTreeMap<Cell, Measured>, curve: Curve, actors: u32) -> Option<f64> {
    by.get(&Cell { curve, actors }).map(|m| m.steps_per_s)
}

pub(super) fn ratio_check(
    by: &BTreeMap<Cell, Measured>,
    curve: Curve,
    n: u32,
    at_least: f64,
) -> Check {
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
pub(super) fn flat_part_check(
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

pub(super) fn fmt(x: f64) -> String {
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
