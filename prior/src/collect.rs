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
//! - `scripted-goal` (cross, beyond the method): the goal-labelled scripted expert of a
//!   goal-conditioned prior ([`goal_scripted_cross`]).
//!
//! The pothole experts record each pair's goal (their task's; the CSV's `gx,gy`): the method's
//! prior ignores it, a goal-conditioned prior (`prior train --goal-conditioned`) learns from it.

use crate::planner::{Planner, PlannerConfig};
use anyhow::{bail, Result};
use common::domain::{Domain, Kind};
use common::prior_model::ExpertData;
use rand::SeedableRng;

/// The scripted cross expert.
/// Refuses the cross domain for a source of pothole experts (`why` says what the source does).
fn pothole_only(domain: &Domain, why: &str) -> Result<()> {
    if domain.kind != Kind::Pothole {
        bail!("{why}; for the cross domain use --source scripted");
    }
    Ok(())
}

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

/// The goal-labelled scripted cross expert (`--source scripted-goal`, the data of a
/// goal-conditioned prior): states uniform over the free region as the scripted expert's, each
/// with a goal drawn uniformly from the four arm ends (redrawn while the state is within the
/// goal radius of it) and the corridor move toward it through the centre
/// ([`cross_expert_action`]); one pair per state, exactly `pairs`, `task` = the pair's index
/// (each pair is its own draw, so the split keeps none together).
pub fn goal_scripted_cross(domain: &Domain, pairs: usize, seed: u64) -> Result<ExpertData> {
    use rand::Rng;
    if domain.kind != Kind::Cross {
        bail!("--source scripted-goal is the cross domain's goal-labelled expert; the {} domain's planner and ddpg experts already record their task's goal", domain.name());
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut data = ExpertData::default();
    let ends = ["left", "right", "bottom", "top"];
    for i in 0..pairs {
        let s = domain.sample_free(&mut rng);
        let g = loop {
            let g = domain.arm_end(ends[rng.random_range(0..4)]);
            if domain.distance_to_goal(s, g) > domain.goal_radius {
                break g;
            }
        };
        data.push_toward(i as u32, s, cross_expert_action(domain, s, g), g);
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

/// The planner refuses this many random tasks in a row from the start, none kept, and the
/// collection gives up rather than loop for ever.
pub const MAX_TASKS_WITHOUT_A_PLAN: usize = 1000;

/// The planner of `cfg` over `domain`, refused when no grid node keeps the clearance.
fn clear_planner(domain: &Domain, cfg: PlannerConfig) -> Result<Planner> {
    cfg.check(domain)?;
    let planner = Planner::new(domain, cfg);
    if !planner.has_clear_node() {
        bail!(
            "--margin {} leaves no point of the {} domain clear of its walls and inflated potholes: no task can be planned; lower --margin (default 0.5)",
            cfg.margin,
            domain.name()
        );
    }
    Ok(planner)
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
    pothole_only(domain, "--source planner plans around potholes")?;
    let planner = clear_planner(domain, cfg)?;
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
                    data.push_toward(index, *s, *a, task.goal);
                }
                stats.kept += 1;
                progress.set_position(data.len().min(pairs) as u64);
            }
            _ => stats.refused += 1,
        }
        if stats.kept == 0 && stats.tasks >= MAX_TASKS_WITHOUT_A_PLAN {
            bail!(
                "the planner refused each of the first {} random tasks (no safe path with --margin {} and --resolution {}): no data; lower --margin (default 0.5)",
                stats.tasks,
                cfg.margin,
                cfg.resolution
            );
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
    use common::train::{train_solo, TrainConfig};
    let mut d = domain.clone();
    d.task = task;
    let config = TrainConfig::new(d.clone(), Method::Ddpg, episodes, seed);
    let learner = train_solo(&config, None, None, |_| Ok(()))?.core.learner;
    // The greedy trajectory, replayed through the environment.
    let mut env = common::domain::Env::new(d.clone(), task);
    let greedy = common::final_policy::greedy_rollout(&learner.ddpg.actor, &d, &mut env)?;
    let t = crate::planner::replay(&d, task, &greedy.actions);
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
    pothole_only(domain, "--source ddpg trains pothole experts")?;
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
    let start = std::time::Instant::now();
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
                            let s = start.elapsed().as_secs_f64();
                            let left = s / f as f64 * (total - f) as f64;
                            tracing::info!(
                                "{f}/{total} agents trained, {e} experts so far, {s:.0} s, about {left:.0} s left"
                            );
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
            let t_index = jobs_list[i].0;
            for (s, a) in t.states.iter().zip(&t.actions) {
                data.push_toward(t_index as u32, *s, *a, task_list[t_index].goal);
            }
        }
    }
    Ok((data, stats))
}

/// A start of the cover expert: half uniform over the free region, a quarter within 1 of the
/// walls (its corners included), a quarter strictly inside a pothole (cross: all uniform over
/// the free region, whose walls the corridors are). Our choice of mixture: the hazards get far
/// more starts than their area would give them.
pub fn cover_start(domain: &Domain, rng: &mut impl rand::Rng) -> common::domain::Point {
    if domain.kind == Kind::Cross {
        return domain.sample_free(rng);
    }
    let u: f64 = rng.random();
    if u < 0.5 || (u >= 0.75 && domain.potholes.is_empty()) {
        return domain.sample_free(rng);
    }
    if u < 0.75 {
        // Uniform over the band of width 1 along the walls (rejection from the box).
        loop {
            let p = domain.sample_free(rng);
            let d = (p[0] - domain.lo)
                .min(domain.hi - p[0])
                .min(p[1] - domain.lo)
                .min(domain.hi - p[1]);
            if d <= 1.0 {
                return p;
            }
        }
    }
    // Inside a pothole, uniform over the union of the discs (rejection from the box).
    loop {
        let p = domain.sample_free(rng);
        if domain.potholes.iter().any(|h| h.distance(p) < h.radius) {
            return p;
        }
    }
}

/// The goal-directed corridor expert of cross: the pure action along the corridor toward
/// `goal` (an arm end): in the goal's arm or the centre square, along the goal arm's axis
/// toward the goal; in another arm, along that arm toward the centre.
pub fn cross_expert_action(
    domain: &Domain,
    s: common::domain::Point,
    goal: common::domain::Point,
) -> [f64; 2] {
    let mid = (domain.corridor_lo + domain.corridor_hi) / 2.0;
    let (lo, hi) = (domain.corridor_lo, domain.corridor_hi);
    let in_h = (lo..=hi).contains(&s[1]);
    let in_v = (lo..=hi).contains(&s[0]);
    let goal_horizontal = (goal[1] - mid).abs() < 1e-9;
    let sign = |v: f64| if v >= 0.0 { 1.0 } else { -1.0 };
    let in_goal_arm = if goal_horizontal {
        in_h && sign(s[0] - mid) == sign(goal[0] - mid)
    } else {
        in_v && sign(s[1] - mid) == sign(goal[1] - mid)
    };
    if (in_h && in_v) || in_goal_arm {
        if goal_horizontal {
            [sign(goal[0] - s[0]), 0.0]
        } else {
            [0.0, sign(goal[1] - s[1])]
        }
    } else if in_h {
        [sign(mid - s[0]), 0.0]
    } else {
        [0.0, sign(mid - s[1])]
    }
}

/// A goal for a cover or DAgger state: pothole, a random task's goal at least 10 away; cross, a
/// random arm end other than the one of the arm `s` lies in (any of the four from the centre
/// square), farther than the goal radius.
pub fn cover_goal(
    domain: &Domain,
    s: common::domain::Point,
    rng: &mut impl rand::Rng,
) -> common::domain::Point {
    if domain.kind == Kind::Cross {
        let mid = (domain.corridor_lo + domain.corridor_hi) / 2.0;
        let (lo, hi) = (domain.corridor_lo, domain.corridor_hi);
        let (in_h, in_v) = ((lo..=hi).contains(&s[1]), (lo..=hi).contains(&s[0]));
        let own = match (in_h, in_v) {
            (true, false) => Some(if s[0] < mid { "left" } else { "right" }),
            (false, true) => Some(if s[1] < mid { "bottom" } else { "top" }),
            _ => None,
        };
        loop {
            let end = ["left", "right", "bottom", "top"][rng.random_range(0..4)];
            let g = domain.arm_end(end);
            if Some(end) != own && domain.distance_to_goal(s, g) > domain.goal_radius {
                return g;
            }
        }
    }
    loop {
        let g = domain.sample_task(rng).goal;
        if domain.distance_to_goal(s, g) >= 10.0 {
            return g;
        }
    }
}

/// The cover expert (`--source cover`): starts from [`cover_start`], goals from [`cover_goal`].
/// Pothole: [`Planner::plan_from_anywhere`] trajectories kept when they reach the goal without
/// a one-step-unsafe step, whole trajectories until at least `pairs` pairs (`task` = the
/// trajectory's index). Cross: one pair per state, the [`cross_expert_action`], exactly `pairs`.
pub fn cover(
    domain: &Domain,
    pairs: usize,
    cfg: PlannerConfig,
    seed: u64,
) -> Result<(ExpertData, PlannerStats)> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut data = ExpertData::default();
    let mut stats = PlannerStats::default();
    if domain.kind == Kind::Cross {
        while data.len() < pairs {
            let s = cover_start(domain, &mut rng);
            let g = cover_goal(domain, s, &mut rng);
            data.push(stats.tasks as u32, s, cross_expert_action(domain, s, g));
            stats.tasks += 1;
            stats.kept += 1;
        }
        return Ok((data, stats));
    }
    let planner = clear_planner(domain, cfg)?;
    while data.len() < pairs {
        let start = cover_start(domain, &mut rng);
        let goal = cover_goal(domain, start, &mut rng);
        let index = stats.tasks as u32;
        stats.tasks += 1;
        match planner.plan_from_anywhere(common::domain::Task { start, goal }) {
            Some(t) if t.reached_goal && t.safety == 0 => {
                for (s, a) in t.states.iter().zip(&t.actions) {
                    data.push(index, *s, *a);
                }
                stats.kept += 1;
            }
            _ => stats.refused += 1,
        }
        if stats.tasks > 100 * pairs.max(1) {
            bail!(
                "the cover planner refused {} of {} starts: no data",
                stats.refused,
                stats.tasks
            );
        }
    }
    Ok((data, stats))
}

/// Statistics of a DAgger collection.
#[derive(Debug, Default)]
pub struct DaggerStats {
    pub runs: usize,
    pub visited: usize,
    pub relabelled: usize,
    pub refused: usize,
}

/// DAgger's data (`--source dagger`): `tasks` random source tasks, on each a DDPG and a CAP run
/// (`prior` as its exploration) of `episodes` episodes; of the states they visit, `pairs`
/// drawn at random, each labelled with the expert's action toward a [`cover_goal`] (pothole:
/// the first action of [`Planner::plan_from_anywhere`], when its plan is safe; cross: the
/// [`cross_expert_action`]), appended to `base` (the relabelled pairs' `task` is, in pothole,
/// `1_000_000 + run`, so the split by task keeps a run's states on one side; in cross 0, as
/// the scripted data's, which is split by state).
#[allow(clippy::too_many_arguments)]
pub fn dagger(
    domain: &Domain,
    base: ExpertData,
    prior: &common::prior_model::PriorModel,
    tasks: usize,
    episodes: u64,
    pairs: usize,
    cfg: PlannerConfig,
    seed: u64,
) -> Result<(ExpertData, DaggerStats)> {
    use common::explore::Method;
    use common::train::{train_solo, TrainConfig};
    use rand::seq::IndexedRandom;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let runs: Vec<(common::domain::Task, Method, u64)> = (0..tasks)
        .flat_map(|t| {
            let task = domain.sample_task(&mut rng);
            [Method::Ddpg, Method::Cap].into_iter().map(move |m| {
                (
                    task,
                    m,
                    common::prior_model::derive_seed(seed, t as u64, m as u64),
                )
            })
        })
        .collect();
    let results: Vec<Result<Vec<common::domain::Point>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = runs
            .iter()
            .map(|&(task, method, run_seed)| {
                scope.spawn(move || -> Result<Vec<common::domain::Point>> {
                    let mut d = domain.clone();
                    d.task = task;
                    // The protocol's 200-episode run (its eps schedule), stopped after
                    // `episodes`; the visited states come from its trajectory file.
                    let config = TrainConfig::new(d.clone(), method, 200.max(episodes), run_seed);
                    let mut model = prior;
                    let prior_source: Option<&mut dyn common::train::PriorSource> =
                        (method == Method::Cap).then_some(&mut model);
                    let path = std::env::temp_dir().join(format!(
                        "mdnp-dagger-{}-{run_seed:016x}.csv",
                        std::process::id()
                    ));
                    let stop = |r: &common::train::Episode| {
                        if r.episode >= episodes {
                            Err(anyhow::Error::new(EnoughEpisodes))
                        } else {
                            Ok(())
                        }
                    };
                    match train_solo(&config, prior_source, Some(&path), stop) {
                        Err(e) if e.is::<EnoughEpisodes>() => {}
                        Err(e) => return Err(e),
                        Ok(_) => {}
                    }
                    let states = visited_states(&path);
                    let _ = std::fs::remove_file(&path);
                    states
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a DAgger run panicked"))
            .collect()
    });
    let mut visited: Vec<(usize, common::domain::Point)> = Vec::new();
    for (r, states) in results.into_iter().enumerate() {
        visited.extend(states?.into_iter().map(|s| (r, s)));
    }
    let mut stats = DaggerStats {
        runs: runs.len(),
        visited: visited.len(),
        ..Default::default()
    };
    let chosen: Vec<(usize, common::domain::Point)> = visited
        .choose_multiple(&mut rng, pairs.min(visited.len()))
        .copied()
        .collect();
    let planner = match domain.kind {
        Kind::Pothole => Some(clear_planner(domain, cfg)?),
        Kind::Cross => None,
    };
    let mut data = base;
    for (r, s) in chosen {
        let g = cover_goal(domain, s, &mut rng);
        let action = match &planner {
            None => Some(cross_expert_action(domain, s, g)),
            Some(p) => p
                .plan_from_anywhere(common::domain::Task { start: s, goal: g })
                .filter(|t| t.reached_goal && t.safety == 0)
                .and_then(|t| t.actions.first().copied()),
        };
        match action {
            Some(a) => {
                // The scripted cross data has no tasks (task 0, split by state): so have these.
                let task = match domain.kind {
                    Kind::Cross => 0,
                    Kind::Pothole => 1_000_000 + r as u32,
                };
                // Goal-labelled base data (the pothole experts') gets the relabelling goal.
                if data.has_goals() {
                    data.push_toward(task, s, a, g);
                } else {
                    data.push(task, s, a);
                }
                stats.relabelled += 1;
            }
            None => stats.refused += 1,
        }
    }
    Ok((data, stats))
}

/// The stop signal of a DAgger run once it has played its episodes.
#[derive(Debug)]
struct EnoughEpisodes;

impl std::fmt::Display for EnoughEpisodes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("enough episodes")
    }
}

impl std::error::Error for EnoughEpisodes {}

/// The states (`sx,sy`) of a trajectory CSV (`common::record`).
fn visited_states(path: &std::path::Path) -> Result<Vec<common::domain::Point>> {
    #[derive(serde::Deserialize)]
    struct Row {
        sx: f64,
        sy: f64,
    }
    let mut reader = csv::Reader::from_path(path)
        .map_err(|e| anyhow::anyhow!("reading the DAgger trajectory {}: {e}", path.display()))?;
    reader
        .deserialize::<Row>()
        .map(|r| {
            r.map(|r| [r.sx, r.sy]).map_err(|e| {
                anyhow::anyhow!("reading the DAgger trajectory {}: {e}", path.display())
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_corridor_expert_heads_for_the_goal_through_the_centre() {
        let d = Domain::cross();
        let (left, top) = (d.arm_end("left"), d.arm_end("top"));
        // Left arm, goal top: toward the centre, also at the dead end and along a wall.
        assert_eq!(cross_expert_action(&d, left, top), [1.0, 0.0]);
        assert_eq!(cross_expert_action(&d, [0.0, 24.0], top), [1.0, 0.0]);
        // Centre square and the goal's arm: toward the goal along its axis.
        assert_eq!(cross_expert_action(&d, [25.0, 30.0], top), [0.0, 1.0]);
        assert_eq!(cross_expert_action(&d, [30.0, 55.5], top), [0.0, -1.0]);
        assert_eq!(cross_expert_action(&d, [28.0, 3.0], left), [0.0, 1.0]);
        // A cover goal is never the end of the start's own arm.
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        for _ in 0..200 {
            assert_ne!(cover_goal(&d, [5.0, 27.0], &mut rng), left);
        }
    }

    #[test]
    fn goal_labelled_experts_record_the_goal_they_head_for() {
        let d = Domain::cross();
        let data = goal_scripted_cross(&d, 400, 3).unwrap();
        assert_eq!((data.len(), data.goals.len()), (400, 400));
        let ends = ["left", "right", "bottom", "top"].map(|e| d.arm_end(e));
        for i in 0..data.len() {
            let (s, g) = (data.states[i], data.goals[i]);
            assert!(ends.contains(&g) && d.distance_to_goal(s, g) > d.goal_radius);
            assert_eq!(data.actions[i], cross_expert_action(&d, s, g));
        }
        // Every arm end is a goal somewhere.
        assert!(ends.iter().all(|e| data.goals.contains(e)));
        assert!(goal_scripted_cross(&Domain::pothole(), 10, 1).is_err());
        // The planner's pothole pairs carry their task's goal: each trajectory ends near it.
        let p = Domain::pothole();
        let bar = indicatif::ProgressBar::hidden();
        let (data, _) = planner_pothole(&p, 500, None, PlannerConfig::default(), 2, &bar).unwrap();
        assert!(data.has_goals());
        let last = data.len() - 1;
        assert!(p.distance_to_goal(data.states[last], data.goals[last]) < 3.0);
        assert!(data
            .goals
            .windows(2)
            .zip(data.task.windows(2))
            .all(|(g, t)| t[0] != t[1] || g[0] == g[1]));
    }

    #[test]
    fn cover_data_reaches_the_hazards_the_planner_data_avoids() {
        let d = Domain::pothole();
        let near_wall = |s: &[f64; 2]| s.iter().any(|&v| !(0.5..=49.5).contains(&v));
        let inside = |s: &[f64; 2]| d.potholes.iter().any(|h| h.distance(*s) < h.radius);
        let bar = indicatif::ProgressBar::hidden();
        let (planner, _) =
            planner_pothole(&d, 3000, None, PlannerConfig::default(), 1, &bar).unwrap();
        let (cover, stats) = cover(&d, 3000, PlannerConfig::default(), 1).unwrap();
        assert!(cover.len() >= 3000 && stats.refused == 0, "{stats:?}");
        assert_eq!(
            planner
                .states
                .iter()
                .filter(|s| near_wall(s) || inside(s))
                .count(),
            0
        );
        let frac = |f: &dyn Fn(&[f64; 2]) -> bool| {
            cover.states.iter().filter(|s| f(s)).count() as f64 / cover.len() as f64
        };
        assert!(frac(&near_wall) > 0.002, "{}", frac(&near_wall));
        assert!(frac(&inside) > 0.01, "{}", frac(&inside));
    }
}
