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

/// Statistics of a DDPG expert collection.
#[derive(Debug, Default)]
pub struct DdpgStats {
    pub agents: usize,
    pub experts: usize,
}

/// Train one DDPG agent (the solo algorithm of `common::train`, method ddpg, `episodes`
/// episodes) on `task`, then run its greedy policy once; the trajectory when it reaches the
/// goal with safety count 0 (the method's expert criterion), else `None`.
pub fn ddpg_agent(
    domain: &Domain,
    task: common::domain::Task,
    episodes: u64,
    seed: u64,
) -> Result<Option<crate::planner::Trajectory>> {
    use common::explore::Method;
    use common::train::{greedy_action, train_solo, TrainConfig};
    let mut d = domain.clone();
    d.task = task;
    let config = TrainConfig::new(d.clone(), Method::Ddpg, episodes, seed);
    let learner = train_solo(&config, None, None, |_| Ok(()))?.core.learner;
    // The greedy trajectory, replayed through the environment.
    let mut env = common::domain::Env::new(d.clone(), task);
    let mut actions = Vec::new();
    let mut s = env.reset();
    loop {
        let a = greedy_action(&learner.ddpg.actor, d.scale_state(s), [0.0, 0.0]);
        let step = env.step(a)?;
        actions.push(step.action);
        s = step.next_state;
        if step.done() {
            break;
        }
    }
    let t = crate::planner::replay(&d, task, &actions);
    Ok((t.reached_goal && t.safety == 0).then_some(t))
}

/// The method's expert data: DDPG agents on `tasks` random tasks x `seeds` seeds, trained in
/// parallel on `jobs` threads; experts' greedy trajectories concatenated in (task, seed) order
/// (deterministic whatever the scheduling). `task` in the CSV is the random task's index.
pub fn ddpg_pothole(
    domain: &Domain,
    tasks: usize,
    seeds: usize,
    episodes: u64,
    jobs: usize,
    seed: u64,
    progress: &indicatif::ProgressBar,
) -> Result<(ExpertData, DdpgStats)> {
    if domain.kind != Kind::Pothole {
        bail!("--source ddpg trains pothole experts; for the cross domain use --source scripted");
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let task_list: Vec<common::domain::Task> =
        (0..tasks).map(|_| domain.sample_task(&mut rng)).collect();
    let jobs_list: Vec<(usize, usize)> = (0..tasks)
        .flat_map(|t| (0..seeds).map(move |s| (t, s)))
        .collect();
    progress.set_length(jobs_list.len() as u64);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![None; jobs_list.len()]);
    let failure = std::sync::Mutex::new(None::<anyhow::Error>);
    let finished = std::sync::atomic::AtomicUsize::new(0);
    let experts = std::sync::atomic::AtomicUsize::new(0);
    let total = jobs_list.len();
    let every = (total / 20).max(1);
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= jobs_list.len() || failure.lock().unwrap().is_some() {
                    break;
                }
                let (t, s) = jobs_list[i];
                let agent_seed = common::prior_model::derive_seed(seed, t as u64, s as u64);
                match ddpg_agent(domain, task_list[t], episodes, agent_seed) {
                    Ok(r) => {
                        let expert = r.is_some();
                        results.lock().unwrap()[i] = Some(r);
                        progress.inc(1);
                        use std::sync::atomic::Ordering::Relaxed;
                        let e = experts.fetch_add(expert as usize, Relaxed) + expert as usize;
                        let f = finished.fetch_add(1, Relaxed) + 1;
                        if progress.is_hidden() && (f.is_multiple_of(every) || f == total) {
                            tracing::info!("{f}/{total} agents trained, {e} experts so far");
                        }
                        tracing::debug!(
                            "task {t} seed {s}: {}",
                            if expert { "expert" } else { "not an expert" }
                        );
                    }
                    Err(e) => {
                        *failure.lock().unwrap() =
                            Some(e.context(format!("training the agent for task {t}, seed {s}")));
                    }
                }
            });
        }
    });
    progress.finish_and_clear();
    if let Some(e) = failure.into_inner().unwrap() {
        return Err(e);
    }
    let mut data = ExpertData::default();
    let mut stats = DdpgStats {
        agents: jobs_list.len(),
        experts: 0,
    };
    for (i, r) in results.into_inner().unwrap().into_iter().enumerate() {
        if let Some(Some(t)) = r {
            stats.experts += 1;
            for (s, a) in t.states.iter().zip(&t.actions) {
                data.push(jobs_list[i].0 as u32, *s, *a);
            }
        }
    }
    Ok((data, stats))
}
