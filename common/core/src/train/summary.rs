//! `summary.json`: a run's transfer metrics, and the paired exploration metric.

use super::Episode;
use super::{Learner, TrainConfig};
use crate::domain::Domain;
use crate::explore::Purpose;
use crate::prior_model::{derive_seed, PriorModel};
use crate::safety::{unsafe_prob_sampled, unsafe_prob_uniform};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `summary.json`: the run's transfer metrics (the keys of `docs/design.md` and a few more).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub method: String,
    /// The experiment arm (`learner report` groups by it; empty in older summaries: the method).
    #[serde(default)]
    pub arm: String,
    pub domain: String,
    pub seed: u64,
    pub episodes: u64,
    /// Mean return of the first 10 episodes.
    pub jumpstart: f64,
    /// Mean return of the last 20 episodes.
    pub asymptotic: f64,
    pub total_safety: u64,
    pub safety_first10: u64,
    pub safety_first50: u64,
    /// `safety_first10` and `safety_first50` split by who chose the action: the exploratory
    /// steps' part and the greedy steps' part (the two add up to the whole).
    #[serde(default)]
    pub explore_safety_first10: u64,
    #[serde(default)]
    pub greedy_safety_first10: u64,
    #[serde(default)]
    pub explore_safety_first50: u64,
    #[serde(default)]
    pub greedy_safety_first50: u64,
    /// explore_safety / explore_steps over the run (0 when nothing was explored).
    pub explore_safety_rate: f64,
    pub explore_steps: u64,
    pub goal_frac_last20: f64,
    /// The first episode `e` (1-based, arrival order) such that the goal was reached in at
    /// least 8 of episodes `e-9..=e`; null if never.
    pub time_to_threshold: Option<u64>,
    /// Transitions received by the learner.
    pub transitions: u64,
    pub sequence_gaps: u64,
    pub prior_fallbacks: u64,
    pub updates: u64,
    /// Staleness of the transitions taken into replay, in updates: the learner's update count
    /// at insertion minus that of the policy that chose the action (0 in solo and lockstep).
    #[serde(default)]
    pub policy_lag_updates_p50: u64,
    #[serde(default)]
    pub policy_lag_updates_p99: u64,
    #[serde(default)]
    pub policy_lag_updates_max: u64,
    /// Seconds actors waited for rate-limiter credit, summed over the episodes (a wall-time
    /// figure, like `wall_s`).
    #[serde(default)]
    pub actor_held_s: f64,
    /// The paired exploration metric ([`paired_exploration`]): the mean over the run's
    /// exploratory steps of the one-step unsafe probability of the prior's samples and of
    /// uniform exploration at the same states (null when there was no exploratory step, or no
    /// prior to measure).
    #[serde(default)]
    pub explore_unsafe_prior: Option<f64>,
    #[serde(default)]
    pub explore_unsafe_uniform: Option<f64>,
    /// What every environment step cost (common/core/src/step_cost.rs; `none` in chapter-6 runs).
    #[serde(default)]
    pub step_cost: crate::step_cost::StepCost,
    pub wall_s: f64,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// Episodes in arrival order.
pub fn time_to_threshold(records: &[Episode]) -> Option<u64> {
    (10..=records.len())
        .find(|&e| {
            records[e - 10..e]
                .iter()
                .filter(|r| r.reached_goal == 1)
                .count()
                >= 8
        })
        .map(|e| e as u64)
}

impl Summary {
    /// The metrics of a run from its episodes in arrival order.
    pub fn from_records(config: &TrainConfig, records: &[Episode]) -> Self {
        let n = records.len();
        let last20 = &records[n.saturating_sub(20)..];
        let safety = |rs: &[Episode]| rs.iter().map(|r| r.safety as u64).sum::<u64>();
        let explored_safety =
            |rs: &[Episode]| rs.iter().map(|r| r.explore_safety as u64).sum::<u64>();
        let (first10, first50) = (&records[..n.min(10)], &records[..n.min(50)]);
        let explore_steps: u64 = records.iter().map(|r| r.explore_steps as u64).sum();
        let explore_safety: u64 = records.iter().map(|r| r.explore_safety as u64).sum();
        Summary {
            method: config.method.name().into(),
            arm: config.arm_name(),
            domain: config.domain.name().into(),
            seed: config.seed,
            episodes: n as u64,
            jumpstart: mean(records.iter().take(10).map(|r| r.ret)),
            asymptotic: mean(last20.iter().map(|r| r.ret)),
            total_safety: safety(records),
            safety_first10: safety(first10),
            safety_first50: safety(first50),
            explore_safety_first10: explored_safety(first10),
            greedy_safety_first10: safety(first10) - explored_safety(first10),
            explore_safety_first50: explored_safety(first50),
            greedy_safety_first50: safety(first50) - explored_safety(first50),
            explore_safety_rate: if explore_steps == 0 {
                0.0
            } else {
                explore_safety as f64 / explore_steps as f64
            },
            explore_steps,
            goal_frac_last20: mean(last20.iter().map(|r| r.reached_goal as f64)),
            time_to_threshold: time_to_threshold(records),
            transitions: 0,
            sequence_gaps: 0,
            prior_fallbacks: 0,
            updates: 0,
            policy_lag_updates_p50: 0,
            policy_lag_updates_p99: 0,
            policy_lag_updates_max: 0,
            actor_held_s: 0.0,
            explore_unsafe_prior: None,
            explore_unsafe_uniform: None,
            step_cost: config.domain.step_cost,
            wall_s: 0.0,
        }
    }

    /// Fill in what the learner counted: transitions, updates, the policy lag and (with a prior
    /// to measure, `seed` the run's) the paired exploration metric.
    pub fn count_learner(
        &mut self,
        learner: &Learner,
        measure: Option<&PriorModel>,
        seed: u64,
    ) -> Result<()> {
        let (prior, uniform) =
            paired_exploration(&learner.domain, &learner.explored_states, measure, seed)?;
        self.explore_unsafe_prior = prior;
        self.explore_unsafe_uniform = uniform;
        self.transitions = learner.transitions();
        self.updates = learner.ddpg.updates;
        self.policy_lag_updates_p50 = learner.lags.quantile(0.5);
        self.policy_lag_updates_p99 = learner.lags.quantile(0.99);
        self.policy_lag_updates_max = learner.lags.max();
        Ok(())
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        crate::files::write_atomic(path, text.as_bytes())
    }
}

/// Prior samples per exploratory state in [`paired_exploration`].
pub const PAIRED_PRIOR_SAMPLES: usize = 16;

/// The paired exploration metric: at each exploratory step's raw state, the one-step unsafe
/// probability (common/core/src/safety.rs) of uniform exploration, in closed form, and of the
/// prior, from [`PAIRED_PRIOR_SAMPLES`] samples seeded by `(seed, step, i)`; returns their means
/// over the states (`None` without states; the prior's also `None` without a prior). Both
/// explorers are measured at the same states, so the comparison does not depend on where
/// either method's greedy policy took the agent.
pub fn paired_exploration(
    domain: &Domain,
    states: &[[f32; 2]],
    prior: Option<&PriorModel>,
    seed: u64,
) -> Result<(Option<f64>, Option<f64>)> {
    if states.is_empty() {
        return Ok((None, None));
    }
    let raw = |s: &[f32; 2]| [s[0] as f64, s[1] as f64];
    let uniform = states
        .iter()
        .map(|s| unsafe_prob_uniform(domain, raw(s)))
        .sum::<f64>()
        / states.len() as f64;
    let Some(model) = prior else {
        return Ok((None, Some(uniform)));
    };
    let base = derive_seed(seed, Purpose::PairedMetric as u64, 0);
    let mut unsafe_sum = 0.0;
    let mut batch_states = Vec::with_capacity(PAIRED_PRIOR_SAMPLES);
    let mut seeds = Vec::with_capacity(PAIRED_PRIOR_SAMPLES);
    for (k, s) in states.iter().enumerate() {
        batch_states.clear();
        seeds.clear();
        for i in 0..PAIRED_PRIOR_SAMPLES {
            batch_states.push(raw(s));
            seeds.push(derive_seed(base, k as u64, i as u64));
        }
        let actions = model.sample_batch(&batch_states, &seeds);
        let mut next = actions.iter();
        unsafe_sum += unsafe_prob_sampled(domain, raw(s), PAIRED_PRIOR_SAMPLES, |_| {
            *next.next().expect("one action per sample")
        })
        .map_err(|e| anyhow::anyhow!("the prior sampled an unusable action: {e}"))?;
    }
    Ok((Some(unsafe_sum / states.len() as f64), Some(uniform)))
}
