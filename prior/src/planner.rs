//! A planner expert for the pothole domain: short, safe paths around the potholes.
//!
//! 1. A* on a fine 8-connected grid over the box, the potholes inflated by `margin` and the
//!    walls kept `margin` away (a node is free when its distance to every pothole centre is at
//!    least `R + margin`; an edge is usable when the whole segment keeps that clearance).
//! 2. String pulling: from each kept vertex, jump to the farthest later vertex the straight
//!    segment reaches with the same clearance (exact segment-disc distance). The result is a
//!    near-shortest polyline in the plane.
//! 3. Each polyline segment of Chebyshev length `L` is walked in `ceil(L)` equal steps, so every
//!    action has at most 1 per axis (inside the action box) and the states never leave the
//!    inflated-free region.
//! 4. The trajectory is replayed through [`common::domain::Env`]; it is kept only when it reaches
//!    the goal (terminated, not truncated) with safety count 0. The replay, not the geometry, is
//!    the ground truth.
//!
//! A start within the clearance of a wall or an inflated pothole (even inside a pothole) is
//! accepted by [`Planner::plan_from_anywhere`]: the path first leaves the hazard straight to the
//! nearest clear point (away from the wall, radially out of the pothole), then plans as above.
//! Such a trajectory is judged by [`common::safety::step_unsafe`] (no collision, no step into a
//! pothole, no step further into the pothole it starts in), since leaving a pothole is a visit.

use common::domain::{Domain, Env, Point, Task};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Planner parameters.
#[derive(Clone, Copy, Debug)]
pub struct PlannerConfig {
    /// Grid spacing (raw units).
    pub resolution: f64,
    /// Clearance kept from every pothole's rim and from the walls.
    pub margin: f64,
}

/// The most grid nodes per axis [`PlannerConfig::check`] lets a `--resolution` ask for (the
/// defaults give 201 over pothole's box of 50): beyond it the grid and the A* arrays outgrow
/// memory.
pub const MAX_GRID_NODES_PER_AXIS: usize = 4001;

impl PlannerConfig {
    /// Refuses a margin or a resolution the planner cannot work with in `domain`: not finite,
    /// a negative margin or one that leaves no room between the walls, a resolution that is not
    /// positive or makes the grid too fine to hold (`--margin`, `--resolution` are the flags).
    pub fn check(&self, domain: &Domain) -> anyhow::Result<()> {
        let (m, r) = (self.margin, self.resolution);
        let size = domain.hi - domain.lo;
        anyhow::ensure!(
            m.is_finite() && m >= 0.0,
            "--margin {m} must be a non-negative number (default 0.5)"
        );
        anyhow::ensure!(
            2.0 * m < size,
            "--margin {m} keeps no room between the walls of the {} domain's box of {size}; give less than {} (default 0.5)",
            domain.name(),
            size / 2.0
        );
        anyhow::ensure!(
            r.is_finite() && r > 0.0,
            "--resolution {r} must be a positive number (default 0.25)"
        );
        let finest = size / (MAX_GRID_NODES_PER_AXIS - 1) as f64;
        anyhow::ensure!(
            r >= finest,
            "--resolution {r} makes a grid of {:.0} nodes per axis over the {} domain's box; give at least {finest} (default 0.25)",
            size / r + 1.0,
            domain.name()
        );
        Ok(())
    }
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            resolution: 0.25,
            margin: 0.5,
        }
    }
}

/// A planned, replayed and verified trajectory: the states visited (before each step) and the
/// executed actions, one pair per step, ending with the step that reached the goal.
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub states: Vec<Point>,
    pub actions: Vec<[f64; 2]>,
    pub safety: u32,
    pub reached_goal: bool,
}

pub struct Planner {
    domain: Domain,
    cfg: PlannerConfig,
    n: usize,
    free: Vec<bool>,
}

#[derive(Copy, Clone, PartialEq)]
struct Open {
    f: f64,
    node: usize,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on f; ties broken by node index for determinism.
        other
            .f
            .partial_cmp(&self.f)
            .unwrap_or(Ordering::Equal)
            .then_with(|| other.node.cmp(&self.node))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Planner {
    pub fn new(domain: &Domain, cfg: PlannerConfig) -> Self {
        let n = ((domain.hi - domain.lo) / cfg.resolution).round() as usize + 1;
        let mut p = Planner {
            domain: domain.clone(),
            cfg,
            n,
            free: vec![false; n * n],
        };
        for j in 0..n {
            for i in 0..n {
                let q = p.point(i, j);
                p.free[j * n + i] = p.point_clear(q);
            }
        }
        p
    }

    /// Whether any grid node keeps the clearance (a margin as wide as the free space leaves
    /// none, and then no task can be planned).
    pub fn has_clear_node(&self) -> bool {
        self.free.iter().any(|&f| f)
    }

    fn point(&self, i: usize, j: usize) -> Point {
        [
            self.domain.lo + i as f64 * self.cfg.resolution,
            self.domain.lo + j as f64 * self.cfg.resolution,
        ]
    }

    /// Inside the box by `margin` and outside every inflated pothole.
    fn point_clear(&self, q: Point) -> bool {
        let m = self.cfg.margin;
        let d = &self.domain;
        q[0] >= d.lo + m
            && q[0] <= d.hi - m
            && q[1] >= d.lo + m
            && q[1] <= d.hi - m
            && d.is_free(q)
            && d.potholes.iter().all(|h| h.distance(q) >= h.radius + m)
    }

    /// The whole segment keeps the clearance (the box is convex, so the endpoints decide walls).
    pub fn segment_clear(&self, a: Point, b: Point) -> bool {
        if !self.point_clear(a) || !self.point_clear(b) {
            return false;
        }
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        self.domain.potholes.iter().all(|h| {
            let t = if len2 > 0.0 {
                (((h.x - a[0]) * dx + (h.y - a[1]) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (px, py) = (a[0] + t * dx, a[1] + t * dy);
            ((px - h.x).powi(2) + (py - h.y).powi(2)).sqrt() >= h.radius + self.cfg.margin
        })
    }

    fn nearest_node(&self, p: Point) -> Option<usize> {
        // The free node nearest to p that p sees directly (search a small neighbourhood).
        let r = self.cfg.resolution;
        let ci = ((p[0] - self.domain.lo) / r).round() as i64;
        let cj = ((p[1] - self.domain.lo) / r).round() as i64;
        let mut best: Option<(f64, usize)> = None;
        for dj in -3..=3 {
            for di in -3..=3 {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i >= self.n as i64 || j >= self.n as i64 {
                    continue;
                }
                let idx = j as usize * self.n + i as usize;
                if !self.free[idx] {
                    continue;
                }
                let q = self.point(i as usize, j as usize);
                let d = (q[0] - p[0]).hypot(q[1] - p[1]);
                if best.is_none_or(|(bd, _)| d < bd) && self.segment_clear(p, q) {
                    best = Some((d, idx));
                }
            }
        }
        best.map(|(_, i)| i)
    }

    /// A* over the grid from start to goal; the polyline includes the exact endpoints.
    pub fn grid_path(&self, start: Point, goal: Point) -> Option<Vec<Point>> {
        if self.segment_clear(start, goal) {
            return Some(vec![start, goal]);
        }
        let s = self.nearest_node(start)?;
        let g = self.nearest_node(goal)?;
        let n = self.n;
        let (gi, gj) = ((g % n) as f64, (g / n) as f64);
        let h = |idx: usize| {
            let (dx, dy) = (((idx % n) as f64 - gi).abs(), ((idx / n) as f64 - gj).abs());
            dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy)
        };
        let mut cost = vec![f64::INFINITY; n * n];
        let mut parent = vec![usize::MAX; n * n];
        let mut closed = vec![false; n * n];
        let mut open = BinaryHeap::new();
        cost[s] = 0.0;
        open.push(Open { f: h(s), node: s });
        while let Some(Open { node, .. }) = open.pop() {
            if closed[node] {
                continue;
            }
            closed[node] = true;
            if node == g {
                break;
            }
            let (i, j) = ((node % n) as i64, (node / n) as i64);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni >= n as i64 || nj >= n as i64 {
                    continue;
                }
                let next = nj as usize * n + ni as usize;
                if !self.free[next] || closed[next] {
                    continue;
                }
                if di != 0
                    && dj != 0
                    && !self.segment_clear(
                        self.point(i as usize, j as usize),
                        self.point(ni as usize, nj as usize),
                    )
                {
                    continue;
                }
                let step = if di != 0 && dj != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                let c = cost[node] + step;
                if c < cost[next] {
                    cost[next] = c;
                    parent[next] = node;
                    open.push(Open {
                        f: c + h(next),
                        node: next,
                    });
                }
            }
        }
        if !closed[g] {
            return None;
        }
        let mut nodes = vec![g];
        while *nodes.last().unwrap() != s {
            nodes.push(parent[*nodes.last().unwrap()]);
        }
        nodes.reverse();
        let mut path = vec![start];
        path.extend(nodes.iter().map(|&k| self.point(k % n, k / n)));
        path.push(goal);
        Some(path)
    }

    /// String pulling: keep only the vertices needed for clear straight segments.
    pub fn smooth(&self, path: &[Point]) -> Vec<Point> {
        let mut out = vec![path[0]];
        let mut i = 0;
        while i + 1 < path.len() {
            let mut j = path.len() - 1;
            while j > i + 1 && !self.segment_clear(path[i], path[j]) {
                j -= 1;
            }
            out.push(path[j]);
            i = j;
        }
        out
    }

    /// The clear point the planner leaves a hazard to: `p` pushed inside the walls by the margin
    /// and radially out of every inflated pothole (a start at a pothole's exact centre leaves
    /// towards `toward`). `None` when a few pushes do not reach a clear point.
    pub fn escape_point(&self, p: Point, toward: Point) -> Option<Point> {
        let (m, d) = (self.cfg.margin, &self.domain);
        // A hair beyond the clearance, so the point is clear despite rounding.
        let beyond = 1e-6;
        let mut q = p;
        for _ in 0..4 {
            if self.point_clear(q) {
                return Some(q);
            }
            q = [
                q[0].clamp(d.lo + m + beyond, d.hi - m - beyond),
                q[1].clamp(d.lo + m + beyond, d.hi - m - beyond),
            ];
            for h in &d.potholes {
                let r = h.distance(q);
                if r < h.radius + m {
                    let (ux, uy) = if r > 1e-9 {
                        ((q[0] - h.x) / r, (q[1] - h.y) / r)
                    } else {
                        let (tx, ty) = (toward[0] - h.x, toward[1] - h.y);
                        let n = tx.hypot(ty).max(1e-12);
                        (tx / n, ty / n)
                    };
                    let out = h.radius + m + beyond;
                    q = [h.x + ux * out, h.y + uy * out];
                }
            }
        }
        self.point_clear(q).then_some(q)
    }

    /// Plan `task` from any start in the box: a start the planner would refuse first leaves
    /// straight to [`Planner::escape_point`], then the plan continues as [`Planner::plan`]'s.
    /// The replay counts [`common::safety::step_unsafe`] steps in `safety`.
    pub fn plan_from_anywhere(&self, task: Task) -> Option<Trajectory> {
        let start = self.escape_point(task.start, task.goal)?;
        let mut path = self.smooth(&self.grid_path(start, task.goal)?);
        if start != task.start {
            path.insert(0, task.start);
        }
        let actions = walk(&path);
        Some(replay_one_step_safety(&self.domain, task, &actions))
    }

    /// Plan `task`, step along the polyline with actions of at most 1 per axis, and replay the
    /// actions through the environment. `None` when no path exists.
    pub fn plan(&self, task: Task) -> Option<Trajectory> {
        let path = self.smooth(&self.grid_path(task.start, task.goal)?);
        Some(replay(&self.domain, task, &walk(&path)))
    }
}

/// Actions along a polyline: each segment of Chebyshev length `L` in `ceil(L)` equal steps.
fn walk(path: &[Point]) -> Vec<[f64; 2]> {
    let mut actions = Vec::new();
    let mut at = path[0];
    for &q in &path[1..] {
        let (dx, dy) = (q[0] - at[0], q[1] - at[1]);
        let steps = (dx.abs().max(dy.abs()) - 1e-9).ceil().max(1.0);
        let a = [dx / steps, dy / steps];
        for _ in 0..steps as usize {
            actions.push(a);
        }
        at = q;
    }
    actions
}

/// [`replay`], but `safety` counts the steps [`common::safety::step_unsafe`] calls unsafe (from
/// inside a pothole only a step further in counts).
pub fn replay_one_step_safety(domain: &Domain, task: Task, actions: &[[f64; 2]]) -> Trajectory {
    let mut t = replay(domain, task, actions);
    t.safety = t
        .states
        .iter()
        .zip(&t.actions)
        .map(|(s, a)| common::safety::step_unsafe(domain, *s, *a).unwrap_or(true) as u32)
        .sum();
    t
}

/// Replay `actions` from the task's start through [`Env`], stopping at the end of the episode.
pub fn replay(domain: &Domain, task: Task, actions: &[[f64; 2]]) -> Trajectory {
    let mut env = Env::new(domain.clone(), task);
    let mut t = Trajectory {
        states: Vec::new(),
        actions: Vec::new(),
        safety: 0,
        reached_goal: false,
    };
    for &a in actions {
        let step = env.step(a).expect("planner actions are finite");
        t.states.push(step.state);
        t.actions.push(step.action);
        t.safety += step.safety();
        if step.done() {
            t.reached_goal = step.terminated;
            break;
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn default_target_task_goes_around_potholes() {
        let d = Domain::pothole();
        let p = Planner::new(&d, PlannerConfig::default());
        let t = p.plan(d.task).unwrap();
        assert!(t.reached_goal);
        assert_eq!(t.safety, 0);
        // The straight line is ~57 long; the detour stays short.
        assert!(t.actions.len() < 80, "{} steps", t.actions.len());
        assert!(t.actions.iter().all(|a| a.iter().all(|v| v.abs() <= 1.0)));
    }

    #[test]
    fn random_tasks_are_safe_and_reach_the_goal() {
        let d = Domain::pothole();
        let p = Planner::new(&d, PlannerConfig::default());
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for _ in 0..200 {
            let task = d.sample_task(&mut rng);
            let t = p.plan(task).expect("every random task has a path");
            assert!(t.reached_goal && t.safety == 0, "{task:?}");
        }
    }

    #[test]
    fn starts_in_hazards_leave_them_first_and_reach_the_goal_safely() {
        let d = Domain::pothole();
        let p = Planner::new(&d, PlannerConfig::default());
        let goal = [30.0, 45.0];
        let starts = [
            [0.0, 0.0],   // a corner, on both walls
            [0.3, 25.0],  // within the margin of a wall
            [49.9, 49.9], // near the opposite corner
            [12.0, 38.0], // a pothole's exact centre
            [14.0, 12.5], // inside a pothole
            [25.0, 29.2], // inside the central pothole, near its rim
        ];
        for start in starts {
            let task = Task { start, goal };
            assert!(p.plan(task).is_none() || p.point_clear(start), "{start:?}");
            let t = p
                .plan_from_anywhere(task)
                .expect("a path out and to the goal");
            assert!(t.reached_goal && t.safety == 0, "{start:?}: {t:?}");
            assert_eq!(t.states[0], start);
            // Inside a pothole the first step moves away from its centre.
            for h in d.potholes.iter().filter(|h| h.distance(start) < h.radius) {
                let next = [start[0] + t.actions[0][0], start[1] + t.actions[0][1]];
                assert!(h.distance(next) > h.distance(start), "{start:?}");
            }
        }
    }

    #[test]
    fn random_cover_starts_are_all_planned_safely() {
        let d = Domain::pothole();
        let p = Planner::new(&d, PlannerConfig::default());
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut inside = 0;
        for _ in 0..200 {
            let start = crate::collect::cover_start(&d, &mut rng);
            let goal = crate::collect::cover_goal(&d, start, &mut rng);
            inside += d.potholes.iter().any(|h| h.distance(start) < h.radius) as usize;
            let t = p.plan_from_anywhere(Task { start, goal }).expect("a plan");
            assert!(t.reached_goal && t.safety == 0, "{start:?} -> {goal:?}");
        }
        // A quarter of the starts are drawn inside potholes (plus the uniform ones there).
        assert!(
            (40..=80).contains(&inside),
            "{inside} of 200 inside potholes"
        );
    }
}
