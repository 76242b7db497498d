//! `prior collect`: the expert datasets.
//!
//! - `scripted` (cross): the method's "human expert": states uniform in the free region; a
//!   state only in the horizontal corridor gets both `(-1, 0)` and `(1, 0)`, only in the
//!   vertical corridor `(0, -1)` and `(0, 1)`, in the centre square all four. Exactly `pairs`
//!   pairs (20,000 by default): a centre state that would overshoot the count is redrawn.
//!   `task` is 0 for every row (the scripted expert has no tasks).
//! - `planner` (pothole): random tasks (`Domain::sample_task`) solved by [`crate::planner`],
//!   every trajectory replayed through the environment and kept only when it reaches the goal
//!   with safety count 0; whole trajectories until at least `pairs` pairs. `task` is the index
//!   of the random task.
//! - `ddpg` (pothole, the method's way): needs the solo DDPG trainer (`common::train`).

use crate::planner::{Planner, PlannerConfig};
use anyhow::{bail, Result};
use common::domain::{Domain, Kind};
use common::prior_model::ExpertData;
use rand::SeedableRng;

/// The scripted cross expert.
pub fn scripted_cross(domain: &Domain, pairs: usize, seed: u64) -> Result<ExpertData> {
    if domain.kind != Kind::Cross {
        bail!("--source scripted is the cross domain's expert; the {} domain uses --source planner or ddpg", domain.name());
    }
    if !pairs.is_multiple_of(2) {
        bail!("--pairs {pairs}: the scripted expert gives each state 2 or 4 actions, so the count must be even");
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut data = ExpertData::default();
    let (lo, hi) = (domain.corridor_lo, domain.corridor_hi);
    while data.len() < pairs {
        let s = domain.sample_free(&mut rng);
        let in_h = (lo..=hi).contains(&s[1]);
        let in_v = (lo..=hi).contains(&s[0]);
        let mut actions: Vec<[f64; 2]> = Vec::with_capacity(4);
        if in_h {
            actions.extend([[-1.0, 0.0], [1.0, 0.0]]);
        }
        if in_v {
            actions.extend([[0.0, -1.0], [0.0, 1.0]]);
        }
        if data.len() + actions.len() > pairs {
            continue;
        }
        for a in actions {
            data.push(0, s, a);
        }
    }
    Ok(data)
}

/// Statistics of a planner collection.
#[derive(Debug, Default)]
pub struct PlannerStats {
    pub tasks: usize,
    pub kept: usize,
    pub refused: usize,
}

/// The planner expert on random tasks until at least `pairs` pairs (or `max_tasks` tasks).
pub fn planner_pothole(
    domain: &Domain,
    pairs: usize,
    max_tasks: Option<usize>,
    cfg: PlannerConfig,
    seed: u64,
    progress: &indicatif::ProgressBar,
) -> Result<(ExpertData, PlannerStats)> {
    if domain.kind != Kind::Pothole {
        bail!("--source planner plans around potholes; for the cross domain use --source scripted");
    }
    let planner = Planner::new(domain, cfg);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut data = ExpertData::default();
    let mut stats = PlannerStats::default();
    progress.set_length(pairs as u64);
    while data.len() < pairs && max_tasks.is_none_or(|m| stats.tasks < m) {
        let task = domain.sample_task(&mut rng);
        let index = stats.tasks as u32;
        stats.tasks += 1;
        match planner.plan(task) {
            Some(t) if t.reached_goal && t.safety == 0 => {
                for (s, a) in t.states.iter().zip(&t.actions) {
                    data.push(index, *s, *a);
                }
                stats.kept += 1;
                progress.set_position(data.len().min(pairs) as u64);
            }
            _ => stats.refused += 1,
        }
    }
    progress.finish_and_clear();
    Ok((data, stats))
}
