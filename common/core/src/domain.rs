//! The two continuous navigation domains, exactly as `docs/environments.md` defines them.
//!
//! Raw coordinates everywhere (environment, files, messages); the networks see
//! [`Domain::scale_state`]'s `[-1, 1]^2` version. Environment arithmetic is f64.

use anyhow::{bail, Context, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::step_cost::StepCost;

pub type Point = [f64; 2];

/// Dimension of a state (a point of the plane); the networks, the prior and the wire use it.
pub const STATE_DIM: usize = 2;
/// Dimension of an action (a displacement in the box `[-1, 1]^2`).
pub const ACTION_DIM: usize = 2;
/// An action: a displacement in the box `[-1, 1]^2`.
pub type Action = [f64; ACTION_DIM];

/// The action box `[-1, 1]^2`: every action the environment executes, the greedy policy's with
/// its noise and the prior's samples are clipped here, and only here.
pub fn clip_action(a: Action) -> Action {
    [a[0].clamp(-1.0, 1.0), a[1].clamp(-1.0, 1.0)]
}

/// Which base domain a configuration starts from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Cross,
    Pothole,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::Cross => "cross",
            Kind::Pothole => "pothole",
        }
    }
}

/// A circular pothole: a repulsive reward term everywhere, a "visit" strictly inside.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pothole {
    pub x: f64,
    pub y: f64,
    pub radius: f64,
}

impl Pothole {
    pub fn distance(&self, p: Point) -> f64 {
        ((p[0] - self.x).powi(2) + (p[1] - self.y).powi(2)).sqrt()
    }

    /// The method's formula as written: `-exp(-0.5 d^2 / (2 R^2))`.
    pub fn repulsion(&self, p: Point) -> f64 {
        let d = self.distance(p);
        -(-0.5 * d * d / (2.0 * self.radius * self.radius)).exp()
    }
}

/// A task is a (start, goal) pair; tasks differ only by their goal's reward, never by dynamics.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Task {
    pub start: Point,
    pub goal: Point,
}

/// A fully resolved domain: every number the dynamics and the reward use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Domain {
    pub kind: Kind,
    /// Bounding square `[lo, hi]^2`.
    pub lo: f64,
    pub hi: f64,
    /// Cross only: both corridors span `[corridor_lo, corridor_hi]` across the box.
    pub corridor_lo: f64,
    pub corridor_hi: f64,
    /// Pothole only.
    pub potholes: Vec<Pothole>,
    pub collision_penalty: f64,
    pub goal_radius: f64,
    pub max_steps: u32,
    /// The target task.
    pub task: Task,
    /// What every step of an [`Env`] costs (key `step_cost`; none by default). Not dynamics:
    /// left out of the serialised domain, hence of its fingerprint and of model files.
    #[serde(skip)]
    pub step_cost: StepCost,
}

/// The TOML domain file: every key optional, defaulting to the base domain's value.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct DomainFile {
    base: Option<Kind>,
    #[serde(rename = "box")]
    bounds: Option<[f64; 2]>,
    corridors: Option<[f64; 2]>,
    potholes: Option<Vec<[f64; 3]>>,
    collision_penalty: Option<f64>,
    goal_radius: Option<f64>,
    max_steps: Option<u32>,
    start: Option<Point>,
    goal: Option<Point>,
    step_cost: Option<String>,
}

/// What one step did. `action` is the action as executed (after clipping).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub state: Point,
    pub action: Point,
    pub next_state: Point,
    pub reward: f64,
    pub collision: bool,
    pub pothole_visit: bool,
    /// Reached the goal: no bootstrapping.
    pub terminated: bool,
    /// Hit `max_steps` without reaching the goal: bootstrap as usual.
    pub truncated: bool,
}

impl Step {
    /// Safety count of the step: collision (0/1) + pothole visit (0/1).
    pub fn safety(&self) -> u32 {
        self.collision as u32 + self.pothole_visit as u32
    }
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

impl Domain {
    pub fn cross() -> Self {
        let mut d = Domain {
            kind: Kind::Cross,
            lo: 0.0,
            hi: 56.0,
            corridor_lo: 24.0,
            corridor_hi: 32.0,
            potholes: Vec::new(),
            collision_penalty: -5.0,
            goal_radius: 1.0,
            max_steps: 200,
            task: Task {
                start: [0.0; 2],
                goal: [0.0; 2],
            },
            step_cost: StepCost::NONE,
        };
        d.task = Task {
            start: d.arm_end("left"),
            goal: d.arm_end("top"),
        };
        d
    }

    pub fn pothole() -> Self {
        let holes = [
            (12.0, 38.0, 5.0),
            (38.0, 38.0, 5.0),
            (12.0, 12.0, 5.0),
            (38.0, 12.0, 5.0),
            (25.0, 25.0, 4.0),
        ];
        Domain {
            kind: Kind::Pothole,
            lo: 0.0,
            hi: 50.0,
            corridor_lo: 0.0,
            corridor_hi: 0.0,
            potholes: holes
                .iter()
                .map(|&(x, y, radius)| Pothole { x, y, radius })
                .collect(),
            collision_penalty: -5.0,
            goal_radius: 1.0,
            max_steps: 200,
            task: Task {
                start: [5.0, 45.0],
                goal: [45.0, 5.0],
            },
            step_cost: StepCost::NONE,
        }
    }

    pub fn base(kind: Kind) -> Self {
        match kind {
            Kind::Cross => Self::cross(),
            Kind::Pothole => Self::pothole(),
        }
    }

    /// `--domain` takes `cross`, `pothole` or the path of a TOML domain file.
    pub fn from_arg(arg: &str) -> Result<Self> {
        match arg {
            "cross" => Ok(Self::cross()),
            "pothole" => Ok(Self::pothole()),
            path => {
                let text = std::fs::read_to_string(path).with_context(|| {
                    format!("cannot read domain file {path:?} (--domain takes cross, pothole or a TOML file)")
                })?;
                Self::parse_toml(&text, path)
                    .with_context(|| format!("invalid domain file {path:?}"))
            }
        }
    }

    pub fn from_path(path: &Path) -> Result<Self> {
        Self::from_arg(&path.to_string_lossy())
    }

    /// Parse a domain file's text; an unknown key or an invalid value is an error naming the key
    /// (and, for a TOML error, `line:column:` where it is).
    pub fn from_toml(text: &str) -> Result<Self> {
        Self::parse_toml(text, "line")
    }

    /// [`Self::from_toml`] of the file `origin`: a TOML error starts `origin:LINE:COLUMN:`, as
    /// compilers print it (`origin` "line": `line LINE, column COLUMN:`).
    fn parse_toml(text: &str, origin: &str) -> Result<Self> {
        let file: DomainFile = toml::from_str(text).map_err(|e| {
            // One line: where (1-based line and column of toml's span), the key on that line,
            // then toml's message.
            let start = e.span().map_or(0, |span| span.start.min(text.len()));
            let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
            let line = text[..start].matches('\n').count() + 1;
            let column = text[line_start..start].chars().count() + 1;
            let at = if origin == "line" {
                format!("line {line}, column {column}")
            } else {
                format!("{origin}:{line}:{column}")
            };
            let key = e
                .span()
                .and_then(|_| text[line_start..].split('=').next())
                .map(|k| k.trim().to_string())
                .filter(|k| !k.is_empty() && !k.contains('\n'));
            // toml's message may span lines ("invalid array\nexpected `]`").
            let message: Vec<&str> = e
                .message()
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .collect();
            let message = message.join("; ");
            match key {
                Some(key) => anyhow::anyhow!("{at}: key `{key}`: {message}"),
                None => anyhow::anyhow!("{at}: {message}"),
            }
        })?;
        let mut d = Self::base(file.base.unwrap_or(Kind::Pothole));
        if file.base.is_none() {
            bail!("key `base` is required: \"cross\" or \"pothole\"");
        }
        if let Some([lo, hi]) = file.bounds {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                bail!("key `box`: [{lo}, {hi}] is empty or not finite (need lo < hi)");
            }
            d.lo = lo;
            d.hi = hi;
        }
        if let Some([lo, hi]) = file.corridors {
            if d.kind != Kind::Cross {
                bail!("key `corridors` applies only to base = \"cross\"");
            }
            if !(lo.is_finite() && hi.is_finite() && lo < hi && lo >= d.lo && hi <= d.hi) {
                bail!("key `corridors`: [{lo}, {hi}] must satisfy box lo <= lo < hi <= box hi");
            }
            d.corridor_lo = lo;
            d.corridor_hi = hi;
        } else if d.kind == Kind::Cross && file.bounds.is_some() {
            // Keep the corridor's width, centred in the new box.
            let half = (d.corridor_hi - d.corridor_lo) / 2.0;
            let mid = (d.lo + d.hi) / 2.0;
            d.corridor_lo = (mid - half).max(d.lo);
            d.corridor_hi = (mid + half).min(d.hi);
        }
        if let Some(holes) = file.potholes {
            if d.kind != Kind::Pothole {
                bail!("key `potholes` applies only to base = \"pothole\"");
            }
            d.potholes = Vec::with_capacity(holes.len());
            for (i, [x, y, radius]) in holes.into_iter().enumerate() {
                if !(radius.is_finite() && radius > 0.0) {
                    bail!(
                        "key `potholes`: entry {i} has radius {radius}; a radius must be positive"
                    );
                }
                if !(x.is_finite() && y.is_finite()) {
                    bail!("key `potholes`: entry {i} has a non-finite centre");
                }
                d.potholes.push(Pothole { x, y, radius });
            }
        }
        if let Some(p) = file.collision_penalty {
            if !p.is_finite() {
                bail!("key `collision_penalty` must be finite");
            }
            d.collision_penalty = p;
        }
        if let Some(r) = file.goal_radius {
            if !(r.is_finite() && r > 0.0) {
                bail!("key `goal_radius`: {r} must be positive");
            }
            d.goal_radius = r;
        }
        if let Some(n) = file.max_steps {
            if n == 0 {
                bail!("key `max_steps` must be at least 1");
            }
            d.max_steps = n;
        }
        // Default tasks follow the (possibly resized) geometry unless given.
        if d.kind == Kind::Cross {
            d.task = Task {
                start: d.arm_end("left"),
                goal: d.arm_end("top"),
            };
        }
        if let Some(s) = file.start {
            d.task.start = s;
        }
        if let Some(g) = file.goal {
            d.task.goal = g;
        }
        if let Some(cost) = file.step_cost {
            d.step_cost = cost
                .parse()
                .map_err(|e| anyhow::anyhow!("key `step_cost`: {e:#}"))?;
        }
        for (key, p) in [("start", d.task.start), ("goal", d.task.goal)] {
            d.check_endpoint(p)
                .with_context(|| format!("key `{key}`"))?;
        }
        Ok(d)
    }

    /// Refuses a task endpoint (a start or a goal) that is not finite, outside the box, inside
    /// a wall (a cross outside its corridors) or inside a pothole, naming which.
    pub fn check_endpoint(&self, p: Point) -> Result<()> {
        let at = format!("({}, {})", p[0], p[1]);
        if !(p[0].is_finite() && p[1].is_finite()) {
            bail!("{at} is not a finite point");
        }
        if !self.in_box(p) {
            bail!(
                "{at} is outside the free region: outside the box [{}, {}]^2",
                self.lo,
                self.hi
            );
        }
        if !self.is_free(p) {
            bail!(
                "{at} is outside the free region: inside a wall (the cross is free only in its corridors [{}, {}])",
                self.corridor_lo,
                self.corridor_hi
            );
        }
        if let Some((i, h)) = self
            .potholes
            .iter()
            .enumerate()
            .find(|(_, h)| h.distance(p) < h.radius)
        {
            bail!(
                "{at} is inside pothole {i} (centre ({}, {}), radius {}): move it out of the pothole",
                h.x,
                h.y,
                h.radius
            );
        }
        Ok(())
    }

    pub fn name(&self) -> &'static str {
        self.kind.name()
    }

    /// Cross only: the arm ends `left`, `right`, `bottom`, `top`, and `centre`.
    pub fn arm_end(&self, which: &str) -> Point {
        let mid = (self.corridor_lo + self.corridor_hi) / 2.0;
        match which {
            "left" => [self.lo + 2.0, mid],
            "right" => [self.hi - 2.0, mid],
            "bottom" => [mid, self.lo + 2.0],
            "top" => [mid, self.hi - 2.0],
            _ => [mid, mid],
        }
    }

    fn in_box(&self, p: Point) -> bool {
        (self.lo..=self.hi).contains(&p[0]) && (self.lo..=self.hi).contains(&p[1])
    }

    fn in_horizontal(&self, p: Point) -> bool {
        self.in_box(p) && (self.corridor_lo..=self.corridor_hi).contains(&p[1])
    }

    fn in_vertical(&self, p: Point) -> bool {
        self.in_box(p) && (self.corridor_lo..=self.corridor_hi).contains(&p[0])
    }

    /// Whether `p` lies in the free region `F` (boundaries included).
    pub fn is_free(&self, p: Point) -> bool {
        match self.kind {
            Kind::Pothole => self.in_box(p),
            Kind::Cross => self.in_horizontal(p) || self.in_vertical(p),
        }
    }

    /// The point of `F` nearest to `p` (p itself when free) and whether `p` was outside.
    pub fn project(&self, p: Point) -> (Point, bool) {
        if self.is_free(p) {
            return (p, false);
        }
        let clamp = |v: f64, lo: f64, hi: f64| v.clamp(lo, hi);
        let q = match self.kind {
            Kind::Pothole => [clamp(p[0], self.lo, self.hi), clamp(p[1], self.lo, self.hi)],
            Kind::Cross => {
                let h = [
                    clamp(p[0], self.lo, self.hi),
                    clamp(p[1], self.corridor_lo, self.corridor_hi),
                ];
                let v = [
                    clamp(p[0], self.corridor_lo, self.corridor_hi),
                    clamp(p[1], self.lo, self.hi),
                ];
                let dist2 = |a: Point| (a[0] - p[0]).powi(2) + (a[1] - p[1]).powi(2);
                // On a tie, H.
                if dist2(h) <= dist2(v) {
                    h
                } else {
                    v
                }
            }
        };
        (q, true)
    }

    /// Whether `p` lies strictly inside some pothole (`d < R`).
    pub fn in_pothole(&self, p: Point) -> bool {
        self.potholes.iter().any(|h| h.distance(p) < h.radius)
    }

    pub fn distance_to_goal(&self, p: Point, goal: Point) -> f64 {
        ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt()
    }

    /// One transition from `state` with `action` toward `goal`; `steps_before` steps were
    /// already taken in this episode. A NaN or infinite action is an error, never a step.
    pub fn step(
        &self,
        state: Point,
        action: [f64; 2],
        goal: Point,
        steps_before: u32,
    ) -> Result<Step, ActionError> {
        if !action.iter().all(|a| a.is_finite()) {
            return Err(ActionError { action });
        }
        let action = clip_action(action);
        let (next_state, collision) = self.project([state[0] + action[0], state[1] + action[1]]);
        let distance = self.distance_to_goal(next_state, goal);
        let mut reward = -distance;
        if collision {
            reward += self.collision_penalty;
        }
        let mut pothole_visit = false;
        if self.kind == Kind::Pothole {
            for hole in &self.potholes {
                reward += hole.repulsion(next_state);
            }
            pothole_visit = self.in_pothole(next_state);
        }
        let terminated = distance <= self.goal_radius;
        let truncated = !terminated && steps_before + 1 >= self.max_steps;
        Ok(Step {
            state,
            action,
            next_state,
            reward,
            collision,
            pothole_visit,
            terminated,
            truncated,
        })
    }

    /// The state as the networks see it: scaled by the bounding box to `[-1, 1]^2`.
    pub fn scale_state(&self, s: Point) -> [f32; 2] {
        let half = (self.hi - self.lo) / 2.0;
        let mid = (self.hi + self.lo) / 2.0;
        [((s[0] - mid) / half) as f32, ((s[1] - mid) / half) as f32]
    }

    /// Whether `p` is a valid random-task endpoint: free, at least 1.0 from every pothole's
    /// rim and from the walls.
    pub fn task_point_ok(&self, p: Point) -> bool {
        let margin = 1.0;
        self.is_free(p)
            && p[0] >= self.lo + margin
            && p[0] <= self.hi - margin
            && p[1] >= self.lo + margin
            && p[1] <= self.hi - margin
            && self
                .potholes
                .iter()
                .all(|h| h.distance(p) >= h.radius + margin)
    }

    /// A uniformly random point of the free region.
    pub fn sample_free(&self, rng: &mut impl Rng) -> Point {
        loop {
            let p = [
                rng.random_range(self.lo..=self.hi),
                rng.random_range(self.lo..=self.hi),
            ];
            if self.is_free(p) {
                return p;
            }
        }
    }

    /// A random task: start and goal uniform in `F`, clear of walls and pothole rims by 1.0,
    /// at least 10 apart. Cross: a pair of distinct arm ends.
    pub fn sample_task(&self, rng: &mut impl Rng) -> Task {
        if self.kind == Kind::Cross {
            let ends = ["left", "right", "bottom", "top"];
            let i = rng.random_range(0..4);
            let j = (i + rng.random_range(1..4)) % 4;
            return Task {
                start: self.arm_end(ends[i]),
                goal: self.arm_end(ends[j]),
            };
        }
        loop {
            let start = self.sample_free(rng);
            let goal = self.sample_free(rng);
            if self.task_point_ok(start)
                && self.task_point_ok(goal)
                && self.distance_to_goal(start, goal) >= 10.0
            {
                return Task { start, goal };
            }
        }
    }

    /// This domain with its step cost replaced by `cost` when given (an `--step-cost` flag).
    pub fn with_step_cost(mut self, cost: Option<StepCost>) -> Self {
        if let Some(cost) = cost {
            self.step_cost = cost;
        }
        self
    }

    /// Equal but for the step cost: the same environment, however slow (a model trained on
    /// one serves the other).
    pub fn same_dynamics(&self, other: &Domain) -> bool {
        let mut a = self.clone();
        a.step_cost = other.step_cost;
        a == *other
    }

    /// A stable fingerprint of every number of the dynamics and reward (models record it; the
    /// step cost is not part of it).
    pub fn fingerprint(&self) -> u64 {
        let text = serde_json::to_string(self).expect("domain serialises");
        crate::files::fnv1a(text.as_bytes())
    }

    /// This domain on its base kind's default target task: the environment without the task.
    fn without_task(&self) -> Domain {
        let mut d = self.clone();
        d.task = Self::base(self.kind).task;
        d
    }

    /// Equal but for the target task and the step cost: the same environment, whatever task is
    /// learned in it. A prior is a property of the environment (it is trained on many tasks),
    /// so a prior of one task serves every other task of the same environment.
    pub fn same_environment(&self, other: &Domain) -> bool {
        self.without_task().same_dynamics(&other.without_task())
    }

    /// [`Domain::fingerprint`] of the environment without its target task: what a prior
    /// server and its actors compare (two tasks of one environment share one prior).
    pub fn environment_fingerprint(&self) -> u64 {
        self.without_task().fingerprint()
    }
}

/// A NaN or infinite action was given to the environment.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("non-finite action ({}, {}): an action must be a finite number pair", action[0], action[1])]
pub struct ActionError {
    pub action: [f64; 2],
}

/// One environment copy: a domain, a task, the current state and the step count.
#[derive(Clone, Debug)]
pub struct Env {
    pub domain: Domain,
    pub task: Task,
    pub state: Point,
    pub steps: u32,
}

impl Env {
    pub fn new(domain: Domain, task: Task) -> Self {
        Env {
            domain,
            state: task.start,
            task,
            steps: 0,
        }
    }

    /// The domain's target task.
    pub fn target(domain: &Domain) -> Self {
        Self::new(domain.clone(), domain.task)
    }

    pub fn reset(&mut self) -> Point {
        self.state = self.task.start;
        self.steps = 0;
        self.state
    }

    /// Step; after a terminated or truncated step the caller resets.
    pub fn step(&mut self, action: [f64; 2]) -> Result<Step, ActionError> {
        self.domain.step_cost.pay();
        let step = self
            .domain
            .step(self.state, action, self.task.goal, self.steps)?;
        self.state = step.next_state;
        self.steps += 1;
        Ok(step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn step(d: &Domain, s: Point, a: [f64; 2]) -> Step {
        d.step(s, a, d.task.goal, 0).unwrap()
    }

    #[test]
    fn cross_concave_corner_diagonal_out_of_centre_square() {
        let d = Domain::cross();
        // From the centre square's top-right corner, a diagonal step leaves both corridors.
        let s = step(&d, [32.0, 32.0], [1.0, 1.0]);
        assert!(s.collision);
        // Nearest free point of (33, 33): H gives (33, 32), V gives (32, 33); equal -> H.
        assert_eq!(s.next_state, [33.0, 32.0]);
        // Not a tie: (32.5, 33) is nearer V's projection (32, 33) than H's (32.5, 32)?
        // H: dist 1.0, V: dist 0.5 -> V.
        let s = step(&d, [31.5, 32.0], [1.0, 1.0]);
        assert!(s.collision);
        assert_eq!(s.next_state, [32.0, 33.0]);
        assert_eq!(
            s.reward,
            -d.distance_to_goal([32.0, 33.0], d.task.goal) - 5.0
        );
    }

    #[test]
    fn cross_projection_tie_prefers_horizontal() {
        let d = Domain::cross();
        let (q, hit) = d.project([33.0, 33.0]);
        assert!(hit);
        assert_eq!(q, [33.0, 32.0]);
        let (q, hit) = d.project([23.0, 23.0]);
        assert!(hit);
        assert_eq!(q, [23.0, 24.0]);
    }

    #[test]
    fn cross_wall_clamping_each_side() {
        let d = Domain::cross();
        let cases = [
            ([0.5, 28.0], [-1.0, 0.0], [0.0, 28.0]),   // left end wall
            ([55.5, 28.0], [1.0, 0.0], [56.0, 28.0]),  // right end wall
            ([28.0, 0.5], [0.0, -1.0], [28.0, 0.0]),   // bottom end wall
            ([28.0, 55.5], [0.0, 1.0], [28.0, 56.0]),  // top end wall
            ([10.0, 31.5], [0.0, 1.0], [10.0, 32.0]),  // corridor H upper wall
            ([10.0, 24.5], [0.0, -1.0], [10.0, 24.0]), // corridor H lower wall
            ([24.5, 10.0], [-1.0, 0.0], [24.0, 10.0]), // corridor V left wall
            ([31.5, 10.0], [1.0, 0.0], [32.0, 10.0]),  // corridor V right wall
        ];
        for (s, a, expect) in cases {
            let st = step(&d, s, a);
            assert!(st.collision, "{s:?} + {a:?}");
            assert_eq!(st.next_state, expect, "{s:?} + {a:?}");
        }
    }

    #[test]
    fn pothole_wall_clamping_each_side() {
        let d = Domain::pothole();
        let cases = [
            ([0.5, 20.0], [-1.0, 0.0], [0.0, 20.0]),
            ([49.5, 20.0], [1.0, 0.0], [50.0, 20.0]),
            ([20.0, 0.5], [0.0, -1.0], [20.0, 0.0]),
            ([20.0, 49.5], [0.0, 1.0], [20.0, 50.0]),
            ([49.5, 49.5], [1.0, 1.0], [50.0, 50.0]),
        ];
        for (s, a, expect) in cases {
            let st = step(&d, s, a);
            assert!(st.collision);
            assert_eq!(st.next_state, expect);
            assert!(st.reward < -d.distance_to_goal(expect, d.task.goal) - 4.9);
        }
    }

    #[test]
    fn landing_exactly_on_the_boundary_is_not_a_collision() {
        let d = Domain::cross();
        assert!(!step(&d, [10.0, 31.0], [0.0, 1.0]).collision); // y = 32 exactly
        assert!(!step(&d, [1.0, 28.0], [-1.0, 0.0]).collision); // x = 0 exactly
        assert!(!step(&d, [31.0, 40.0], [1.0, 0.0]).collision); // x = 32 in V
        let p = Domain::pothole();
        assert!(!step(&p, [49.0, 20.0], [1.0, 0.0]).collision);
        assert!(!step(&p, [1.0, 1.0], [-1.0, -1.0]).collision);
    }

    #[test]
    fn pothole_visit_strictly_inside_not_on_rim() {
        let d = Domain::pothole();
        // Centre (25,25) radius 4: land exactly on the rim at (29, 25).
        let st = step(&d, [30.0, 25.0], [-1.0, 0.0]);
        assert_eq!(st.next_state, [29.0, 25.0]);
        assert!(!st.pothole_visit);
        let st = step(&d, [29.5, 25.0], [-1.0, 0.0]);
        assert!(st.pothole_visit);
        assert_eq!(st.safety(), 1);
        assert!(!st.collision);
    }

    #[test]
    fn repulsion_at_known_distances() {
        let h = Pothole {
            x: 0.0,
            y: 0.0,
            radius: 2.0,
        };
        assert_eq!(h.repulsion([0.0, 0.0]), -1.0);
        // d = 2 = R: exp(-0.5 * 4 / 8) = exp(-0.25)
        assert!((h.repulsion([2.0, 0.0]) + (-0.25f64).exp()).abs() < 1e-15);
        // d = 4: exp(-0.5 * 16 / 8) = exp(-1)
        assert!((h.repulsion([0.0, 4.0]) + (-1.0f64).exp()).abs() < 1e-15);
        // The reward sums every pothole's term with the distance term.
        let d = Domain::pothole();
        let st = step(&d, [25.0, 24.0], [0.0, 1.0]);
        let expect = -d.distance_to_goal([25.0, 25.0], d.task.goal)
            + d.potholes
                .iter()
                .map(|h| h.repulsion([25.0, 25.0]))
                .sum::<f64>();
        assert!((st.reward - expect).abs() < 1e-12);
        assert!(st.pothole_visit);
    }

    #[test]
    fn termination_on_last_step_counts_as_termination() {
        let d = Domain::cross();
        let goal = d.task.goal;
        let near = [goal[0], goal[1] - 1.5];
        let st = d.step(near, [0.0, 1.0], goal, d.max_steps - 1).unwrap();
        assert!(st.terminated);
        assert!(!st.truncated);
        // Exactly at the goal radius terminates.
        let st = d
            .step([goal[0], goal[1] - 2.0], [0.0, 1.0], goal, 0)
            .unwrap();
        assert!(st.terminated);
    }

    #[test]
    fn truncation_is_never_terminal() {
        let d = Domain::pothole();
        let mut env = Env::target(&d);
        let mut last = None;
        for _ in 0..d.max_steps {
            let st = env.step([0.0, 0.0]).unwrap();
            assert!(!st.terminated);
            last = Some(st);
            if st.done() {
                break;
            }
        }
        let last = last.unwrap();
        assert_eq!(env.steps, 200);
        assert!(last.truncated && !last.terminated);
        // No earlier step was truncated.
        let st = d.step(d.task.start, [0.0, 0.0], d.task.goal, 198).unwrap();
        assert!(!st.truncated);
    }

    #[test]
    fn out_of_box_actions_are_clipped() {
        let d = Domain::pothole();
        let st = step(&d, [20.0, 20.0], [3.0, -7.5]);
        assert_eq!(st.action, [1.0, -1.0]);
        assert_eq!(st.next_state, [21.0, 19.0]);
    }

    #[test]
    fn nan_and_infinite_actions_are_refused() {
        let d = Domain::cross();
        assert!(d
            .step([10.0, 28.0], [f64::NAN, 0.0], d.task.goal, 0)
            .is_err());
        assert!(d
            .step([10.0, 28.0], [0.0, f64::INFINITY], d.task.goal, 0)
            .is_err());
        let mut env = Env::target(&d);
        let before = env.state;
        assert!(env.step([f64::NAN, f64::NAN]).is_err());
        assert_eq!(env.state, before);
        assert_eq!(env.steps, 0);
    }

    #[test]
    fn scaling_maps_box_to_unit_square() {
        let d = Domain::cross();
        assert_eq!(d.scale_state([0.0, 56.0]), [-1.0, 1.0]);
        assert_eq!(d.scale_state([28.0, 28.0]), [0.0, 0.0]);
    }

    #[test]
    fn default_tasks_and_arm_ends() {
        let c = Domain::cross();
        assert_eq!((c.task.start, c.task.goal), ([2.0, 28.0], [28.0, 54.0]));
        assert_eq!(c.arm_end("right"), [54.0, 28.0]);
        assert_eq!(c.arm_end("bottom"), [28.0, 2.0]);
        let p = Domain::pothole();
        assert_eq!((p.task.start, p.task.goal), ([5.0, 45.0], [45.0, 5.0]));
    }

    #[test]
    fn random_pothole_tasks_respect_margins() {
        let d = Domain::pothole();
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
        for _ in 0..500 {
            let t = d.sample_task(&mut rng);
            assert!(d.distance_to_goal(t.start, t.goal) >= 10.0);
            for p in [t.start, t.goal] {
                assert!(p[0] >= 1.0 && p[0] <= 49.0 && p[1] >= 1.0 && p[1] <= 49.0);
                for h in &d.potholes {
                    assert!(h.distance(p) >= h.radius + 1.0);
                }
            }
        }
    }

    #[test]
    fn domain_file_overrides_apply() {
        let d = Domain::from_toml(
            r#"
            base = "pothole"
            box = [0.0, 60.0]
            potholes = [[12.0, 38.0, 5.0], [38.0, 38.0, 2.5]]
            collision_penalty = -3.0
            goal_radius = 2.0
            max_steps = 50
            start = [5.0, 55.0]
            goal = [55.0, 5.0]
            "#,
        )
        .unwrap();
        assert_eq!((d.lo, d.hi), (0.0, 60.0));
        assert_eq!(d.potholes.len(), 2);
        assert_eq!(d.potholes[1].radius, 2.5);
        assert_eq!(d.collision_penalty, -3.0);
        assert_eq!(d.goal_radius, 2.0);
        assert_eq!(d.max_steps, 50);
        assert_eq!(
            d.task,
            Task {
                start: [5.0, 55.0],
                goal: [55.0, 5.0]
            }
        );

        let c = Domain::from_toml("base = \"cross\"\ncorridors = [20.0, 36.0]\n").unwrap();
        assert_eq!((c.corridor_lo, c.corridor_hi), (20.0, 36.0));
        assert!(c.is_free([21.0, 5.0]));
        assert!(!Domain::cross().is_free([21.0, 5.0]));
        // Only the base: equals the built-in domain.
        assert_eq!(
            Domain::from_toml("base = \"cross\"").unwrap(),
            Domain::cross()
        );
        assert_eq!(
            Domain::from_toml("base = \"pothole\"").unwrap(),
            Domain::pothole()
        );
    }

    #[test]
    fn invalid_domain_files_name_the_key() {
        let cases = [
            ("base = \"cross\"\nspeed = 3\n", "speed"),
            (
                "base = \"pothole\"\npotholes = [[10.0, 10.0, 0.0]]\n",
                "potholes",
            ),
            (
                "base = \"pothole\"\npotholes = [[10.0, 10.0, -1.0]]\n",
                "radius",
            ),
            ("base = \"pothole\"\nbox = [5.0, 5.0]\n", "box"),
            ("base = \"pothole\"\ngoal = [60.0, 5.0]\n", "goal"),
            ("base = \"cross\"\nstart = [5.0, 5.0]\n", "start"),
            ("base = \"cross\"\ngoal_radius = 0.0\n", "goal_radius"),
            ("base = \"cross\"\nmax_steps = 0\n", "max_steps"),
            ("base = \"lake\"\n", "base"),
            ("box = [0.0, 10.0]\n", "base"),
            (
                "base = \"cross\"\npotholes = [[1.0, 1.0, 1.0]]\n",
                "potholes",
            ),
        ];
        for (text, key) in cases {
            let err = format!("{:#}", Domain::from_toml(text).unwrap_err());
            assert!(
                err.contains(key),
                "{text:?} gave {err:?}, expected it to name {key:?}"
            );
        }
    }

    #[test]
    fn toml_errors_give_line_and_column_and_endpoints_in_hazards_are_named() {
        // Was "invalid array" with no position.
        let err = format!(
            "{:#}",
            Domain::parse_toml(
                "base = \"pothole\"\npotholes = [[1.0, 2.0, 3.0]\n",
                "d.toml"
            )
            .unwrap_err()
        );
        // (toml points at where the `]` is missing: the end of the file)
        assert_eq!(err, "d.toml:3:1: invalid array; expected `]`");
        let err = format!(
            "{:#}",
            Domain::from_toml("base = \"cross\"\nmax_steps = x\n").unwrap_err()
        );
        assert!(
            err.starts_with("line 2, column 13: key `max_steps`"),
            "{err}"
        );
        // Were accepted: a start inside a pothole, a goal inside a wall.
        let cases = [
            (
                "base = \"pothole\"\nstart = [12.0, 37.0]\n",
                "key `start`",
                "inside pothole 0",
            ),
            (
                "base = \"cross\"\ngoal = [5.0, 5.0]\n",
                "key `goal`",
                "inside a wall",
            ),
            (
                "base = \"pothole\"\ngoal = [60.0, 5.0]\n",
                "key `goal`",
                "outside the box",
            ),
        ];
        for (text, key, why) in cases {
            let err = format!("{:#}", Domain::from_toml(text).unwrap_err());
            assert!(
                err.contains(key) && err.contains(why),
                "{text:?} gave {err}"
            );
        }
        // The built-in layouts and every held-out one still load, their tasks checked.
        for d in [Domain::cross(), Domain::pothole()] {
            d.check_endpoint(d.task.start).unwrap();
            d.check_endpoint(d.task.goal).unwrap();
        }
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../domains/heldout");
        let mut loaded = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            Domain::from_path(&entry.unwrap().path()).unwrap();
            loaded += 1;
        }
        assert!(loaded >= 5, "{loaded} held-out layouts");
    }

    #[test]
    fn step_cost_key_parses_stays_out_of_the_fingerprint_and_is_paid_by_env_steps() {
        let d = Domain::from_toml("base = \"cross\"\nstep_cost = \"wait:1ms\"\n").unwrap();
        assert_eq!(d.step_cost.to_string(), "wait:1ms");
        assert_eq!(Domain::cross().step_cost, StepCost::NONE);
        // The same environment, only slower: same fingerprint, same dynamics, yet not equal.
        assert_eq!(d.fingerprint(), Domain::cross().fingerprint());
        assert!(d.same_dynamics(&Domain::cross()));
        assert_ne!(d, Domain::cross());
        assert!(!d.same_dynamics(&Domain::pothole()));
        // Another task of the same environment: another domain, the same environment.
        let mut other_task = Domain::pothole();
        other_task.task.goal = [40.0, 40.0];
        assert_ne!(other_task.fingerprint(), Domain::pothole().fingerprint());
        assert_eq!(
            other_task.environment_fingerprint(),
            Domain::pothole().environment_fingerprint()
        );
        assert!(other_task.same_environment(&Domain::pothole()));
        assert!(!other_task.same_dynamics(&Domain::pothole()));
        assert!(!Domain::cross().same_environment(&Domain::pothole()));
        // An env keeps its domain's cost (Env::step pays it) and steps exactly as without it.
        let mut slow = Env::target(
            &Domain::from_toml("base = \"cross\"\nstep_cost = \"busy:1us\"\n").unwrap(),
        );
        let mut fast = Env::target(&Domain::cross());
        assert_eq!(slow.domain.step_cost.micros, 1);
        assert_eq!(
            slow.step([0.5, 0.25]).unwrap(),
            fast.step([0.5, 0.25]).unwrap()
        );
        for (text, reason) in [
            ("base = \"cross\"\nstep_cost = \"busy\"\n", "busy:DURATION"),
            ("base = \"cross\"\nstep_cost = \"wait:5s\"\n", "unit"),
            ("base = \"cross\"\nstep_cost = 100\n", "step_cost"),
        ] {
            let err = format!("{:#}", Domain::from_toml(text).unwrap_err());
            assert!(
                err.contains("step_cost") && err.contains(reason),
                "{text:?} gave {err:?}, expected it to name step_cost and {reason:?}"
            );
        }
    }

    #[test]
    fn domain_arg_reads_files_and_names() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.toml");
        std::fs::write(&path, "base = \"cross\"\nmax_steps = 7\n").unwrap();
        assert_eq!(
            Domain::from_arg(path.to_str().unwrap()).unwrap().max_steps,
            7
        );
        assert_eq!(Domain::from_arg("cross").unwrap(), Domain::cross());
        let err = format!("{:#}", Domain::from_arg("/nonexistent/x.toml").unwrap_err());
        assert!(err.contains("x.toml"));
    }

    fn any_domain() -> impl Strategy<Value = Domain> {
        prop_oneof![Just(Domain::cross()), Just(Domain::pothole())]
    }

    proptest! {
        #[test]
        fn next_state_is_free_near_and_collision_iff_left(
            d in any_domain(), u in 0.0f64..1.0, v in 0.0f64..1.0,
            ax in -1.5f64..1.5, ay in -1.5f64..1.5, seed in 0u64..1000,
        ) {
            let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
            let s = if u < 0.2 {
                // Bias toward boundaries: snap to a corridor or box edge.
                let mut p = d.sample_free(&mut rng);
                p[(v * 2.0) as usize % 2] = if d.kind == Kind::Cross { d.corridor_hi } else { d.hi };
                p
            } else {
                d.sample_free(&mut rng)
            };
            prop_assume!(d.is_free(s));
            let st = d.step(s, [ax, ay], d.task.goal, 0).unwrap();
            prop_assert!(d.is_free(st.next_state));
            let dist = |p: Point, q: Point| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
            let raw = [s[0] + ax.clamp(-1.0, 1.0), s[1] + ay.clamp(-1.0, 1.0)];
            // The next state is the free point nearest to s + a, so no farther from it than s
            // is. (It may be farther from s than the action is long: near a concave corner of
            // the cross the nearest point can lie in the other corridor.)
            prop_assert!(dist(st.next_state, raw) <= dist(s, raw) + 1e-12);
            prop_assert!(dist(st.next_state, s) <= 2.0 * 2f64.sqrt() + 1e-12);
            prop_assert_eq!(st.collision, !d.is_free(raw));
            if !st.collision {
                prop_assert_eq!(st.next_state, raw);
            }
        }
    }
}
