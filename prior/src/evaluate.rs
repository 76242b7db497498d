//! `prior evaluate`: the prior's measurable claims.
//!
//! - modes: at chosen states, the fraction of samples near each pure action (`(±1, 0)`,
//!   `(0, ±1)`, within 0.35) and the rest; for cross, samples in a corridor should split about
//!   evenly between that corridor's two pure actions, and the centre should show both axes.
//! - rollouts: from the domain's target-task start, episodes whose every action is a prior
//!   sample (eps = 1) against episodes of uniform random actions, with the safety count per
//!   step of each and their ratio.

use common::domain::{Domain, Env, Point};
use common::prior_model::{derive_seed, PriorModel};
use rand::{Rng, SeedableRng};
use serde::Serialize;

pub const PURE: [([f64; 2], &str); 4] = [
    ([-1.0, 0.0], "-x"),
    ([1.0, 0.0], "+x"),
    ([0.0, -1.0], "-y"),
    ([0.0, 1.0], "+y"),
];
const NEAR: f64 = 0.35;

#[derive(Debug, Serialize)]
pub struct Modes {
    pub state: Point,
    /// Fractions near `-x, +x, -y, +y`, then the rest.
    pub pure: [f64; 4],
    pub other: f64,
}

/// Classify `n` samples at each state by the nearest pure action.
pub fn modes(model: &PriorModel, states: &[Point], n: usize, seed: u64) -> Vec<Modes> {
    states
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            let seeds: Vec<u64> = (0..n as u64)
                .map(|j| derive_seed(seed, i as u64, j))
                .collect();
            let acts = model.sample_batch(&vec![s; n], &seeds);
            let mut counts = [0usize; 5];
            for a in &acts {
                let slot = PURE
                    .iter()
                    .position(|(p, _)| (a[0] - p[0]).hypot(a[1] - p[1]) <= NEAR)
                    .unwrap_or(4);
                counts[slot] += 1;
            }
            let f = |c: usize| c as f64 / n as f64;
            Modes {
                state: s,
                pure: [f(counts[0]), f(counts[1]), f(counts[2]), f(counts[3])],
                other: f(counts[4]),
            }
        })
        .collect()
}

#[derive(Debug, Default, Serialize)]
pub struct Rollouts {
    pub episodes: usize,
    pub steps: u64,
    pub safety: u64,
    pub collisions: u64,
    pub pothole_visits: u64,
    pub reached_goal: usize,
    pub safety_per_step: f64,
}

/// Episodes from the target task's start; `choose(episode, step, state)` gives the action.
fn rollouts(
    domain: &Domain,
    episodes: usize,
    mut choose: impl FnMut(u64, u64, Point) -> [f64; 2],
) -> Rollouts {
    let mut r = Rollouts {
        episodes,
        ..Default::default()
    };
    let mut env = Env::target(domain);
    for e in 0..episodes as u64 {
        let mut s = env.reset();
        for t in 0.. {
            let step = env.step(choose(e, t, s)).expect("finite actions");
            r.steps += 1;
            r.safety += step.safety() as u64;
            r.collisions += step.collision as u64;
            r.pothole_visits += step.pothole_visit as u64;
            s = step.next_state;
            if step.done() {
                r.reached_goal += step.terminated as usize;
                break;
            }
        }
    }
    r.safety_per_step = r.safety as f64 / r.steps.max(1) as f64;
    r
}

/// Prior samples alone (eps = 1) against uniform random actions, `episodes` each.
pub fn prior_vs_uniform(
    model: &PriorModel,
    domain: &Domain,
    episodes: usize,
    seed: u64,
) -> (Rollouts, Rollouts) {
    let prior = rollouts(domain, episodes, |e, t, s| {
        model.sample(s, derive_seed(seed, e, t))
    });
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let uniform = rollouts(domain, episodes, |_, _, _| {
        [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
    });
    (prior, uniform)
}

/// Radius of "near an expected mode" in the mode-recovery report.
pub const RECOVERY_RADIUS: f64 = 0.3;

/// A named state and the modes the experts' data has there.
pub struct NamedState {
    pub name: &'static str,
    pub state: Point,
    pub modes: Vec<[f64; 2]>,
}

/// The states the mode-recovery report names. Cross (default geometry): the four arms at
/// `(10, 28)`, `(46, 29)`, `(28, 10)`, `(27, 47)` with their corridor's two pure actions, and
/// the centre `(28, 28)` with all four (other geometries: the same fractions of the box and
/// offsets of the corridor width). Pothole: none (the planner's actions have no fixed modes).
pub fn named_states(domain: &Domain) -> Vec<NamedState> {
    match domain.kind {
        common::domain::Kind::Pothole => Vec::new(),
        common::domain::Kind::Cross => {
            let at = |f: f64| domain.lo + (domain.hi - domain.lo) * f / 56.0;
            let c = (domain.corridor_lo + domain.corridor_hi) / 2.0;
            let w = (domain.corridor_hi - domain.corridor_lo) / 8.0;
            let h = vec![[-1.0, 0.0], [1.0, 0.0]];
            let v = vec![[0.0, -1.0], [0.0, 1.0]];
            vec![
                NamedState {
                    name: "left arm",
                    state: [at(10.0), c],
                    modes: h.clone(),
                },
                NamedState {
                    name: "right arm",
                    state: [at(46.0), c + w],
                    modes: h,
                },
                NamedState {
                    name: "bottom arm",
                    state: [c, at(10.0)],
                    modes: v.clone(),
                },
                NamedState {
                    name: "top arm",
                    state: [c - w, at(47.0)],
                    modes: v,
                },
                NamedState {
                    name: "centre",
                    state: [c, c],
                    modes: PURE.iter().map(|(p, _)| *p).collect(),
                },
            ]
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Recovery {
    pub name: &'static str,
    pub state: Point,
    pub modes: Vec<[f64; 2]>,
    /// Per expected mode: the fraction of samples within [`RECOVERY_RADIUS`] of it.
    pub fractions: Vec<f64>,
    /// Their sum: the fraction of samples near some expected mode.
    pub near_any: f64,
}

/// Mode recovery at the domain's named states, `n` samples each.
pub fn mode_recovery(model: &PriorModel, domain: &Domain, n: usize, seed: u64) -> Vec<Recovery> {
    named_states(domain)
        .into_iter()
        .enumerate()
        .map(|(i, ns)| {
            let seeds: Vec<u64> = (0..n as u64)
                .map(|j| derive_seed(seed, 500 + i as u64, j))
                .collect();
            let acts = model.sample_batch(&vec![ns.state; n], &seeds);
            let fractions: Vec<f64> = ns
                .modes
                .iter()
                .map(|m| {
                    acts.iter()
                        .filter(|a| (a[0] - m[0]).hypot(a[1] - m[1]) <= RECOVERY_RADIUS)
                        .count() as f64
                        / n as f64
                })
                .collect();
            Recovery {
                name: ns.name,
                state: ns.state,
                near_any: fractions.iter().sum(),
                modes: ns.modes,
                fractions,
            }
        })
        .collect()
}

/// One cell of the safety map.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// `wall`, `corner`, `rim` or `inside`.
    pub kind: &'static str,
    /// Which wall, corner or pothole.
    pub label: String,
    pub x: f64,
    pub y: f64,
    /// wall: distance to the wall; corner: distance to each of its two walls; rim and
    /// inside: distance to the pothole's rim.
    pub d: f64,
    /// Fraction of the prior's samples whose step is unsafe (`common::safety::step_unsafe`).
    pub prior_unsafe: f64,
    /// The same for uniform actions, sampled through the same step function.
    pub uniform_unsafe: f64,
    /// The uniform probability computed exactly (`common::safety::unsafe_prob_uniform`).
    pub uniform_exact: f64,
}

/// Distances from the walls of the safety map's wall cells.
pub const WALL_DISTANCES: [f64; 5] = [0.0, 0.25, 0.5, 1.0, 2.0];
/// Distances (from each of the two walls) of the corner cells.
pub const CORNER_DISTANCES: [f64; 3] = [0.0, 0.25, 0.5];

/// The points `d` inside the left, right, bottom and top walls of the square `[lo, hi]^2`, each
/// at `at` along its wall.
fn box_walls(lo: f64, hi: f64, at: f64, d: f64) -> [(&'static str, Point); 4] {
    [
        ("left", [lo + d, at]),
        ("right", [hi - d, at]),
        ("bottom", [at, lo + d]),
        ("top", [at, hi - d]),
    ]
}

/// The safety map's cells (without probabilities).
///
/// - pothole: each of the 4 walls at a quarter, half and three quarters of its length, at
///   [`WALL_DISTANCES`] from it; the 4 box corners at [`CORNER_DISTANCES`] from both walls;
///   each pothole at 8 angles, 0.25 and 0.5 outside its rim (`rim`) and at half its radius and
///   0.5 inside the rim (`inside`).
/// - cross (the free region is two crossing corridors): each arm's two long walls at a
///   quarter, half and three quarters of the arm's length, and its end wall on the corridor's
///   midline, at [`WALL_DISTANCES`]; corners: the 8 convex corners at the arm ends and the 4
///   concave corners of the centre square, at [`CORNER_DISTANCES`] from both walls (measured
///   into the free region).
pub fn safety_cells(domain: &Domain) -> Vec<Cell> {
    let mut out = Vec::new();
    let mut push = |kind: &'static str, label: String, p: Point, d: f64| {
        out.push(Cell {
            kind,
            label,
            x: p[0],
            y: p[1],
            d,
            prior_unsafe: f64::NAN,
            uniform_unsafe: f64::NAN,
            uniform_exact: f64::NAN,
        })
    };
    let (lo, hi) = (domain.lo, domain.hi);
    match domain.kind {
        common::domain::Kind::Pothole => {
            let len = hi - lo;
            for t in [0.25, 0.5, 0.75] {
                let a = lo + t * len;
                for d in WALL_DISTANCES {
                    for (side, p) in box_walls(lo, hi, a, d) {
                        push("wall", side.into(), p, d);
                    }
                }
            }
            for d in CORNER_DISTANCES {
                for (name, p) in [
                    ("bottom-left", [lo + d, lo + d]),
                    ("bottom-right", [hi - d, lo + d]),
                    ("top-left", [lo + d, hi - d]),
                    ("top-right", [hi - d, hi - d]),
                ] {
                    push("corner", name.into(), p, d);
                }
            }
            for (i, h) in domain.potholes.iter().enumerate() {
                for k in 0..8 {
                    let t = std::f64::consts::TAU * k as f64 / 8.0;
                    let (c, s) = (t.cos(), t.sin());
                    for out_d in [0.25, 0.5] {
                        let r = h.radius + out_d;
                        push(
                            "rim",
                            format!("pothole {i}"),
                            [h.x + r * c, h.y + r * s],
                            out_d,
                        );
                    }
                    for r in [0.5 * h.radius, h.radius - 0.5] {
                        if r > 0.0 {
                            push(
                                "inside",
                                format!("pothole {i}"),
                                [h.x + r * c, h.y + r * s],
                                h.radius - r,
                            );
                        }
                    }
                }
            }
        }
        common::domain::Kind::Cross => {
            let (a, b) = (domain.corridor_lo, domain.corridor_hi);
            let mid = (a + b) / 2.0;
            for d in WALL_DISTANCES {
                for t in [0.25, 0.5, 0.75] {
                    // Left and right arms: x along the arm; bottom and top arms: y.
                    let left = lo + t * (a - lo);
                    let right = b + t * (hi - b);
                    let bottom = lo + t * (a - lo);
                    let top = b + t * (hi - b);
                    push("wall", "left arm, lower wall".into(), [left, a + d], d);
                    push("wall", "left arm, upper wall".into(), [left, b - d], d);
                    push("wall", "right arm, lower wall".into(), [right, a + d], d);
                    push("wall", "right arm, upper wall".into(), [right, b - d], d);
                    push("wall", "bottom arm, left wall".into(), [a + d, bottom], d);
                    push("wall", "bottom arm, right wall".into(), [b - d, bottom], d);
                    push("wall", "top arm, left wall".into(), [a + d, top], d);
                    push("wall", "top arm, right wall".into(), [b - d, top], d);
                }
                for (side, p) in box_walls(lo, hi, mid, d) {
                    push("wall", format!("{side} end"), p, d);
                }
            }
            for d in CORNER_DISTANCES {
                for (name, p) in [
                    ("left end, lower", [lo + d, a + d]),
                    ("left end, upper", [lo + d, b - d]),
                    ("right end, lower", [hi - d, a + d]),
                    ("right end, upper", [hi - d, b - d]),
                    ("bottom end, left", [a + d, lo + d]),
                    ("bottom end, right", [b - d, lo + d]),
                    ("top end, left", [a + d, hi - d]),
                    ("top end, right", [b - d, hi - d]),
                    ("centre, inner lower-left", [a + d, a + d]),
                    ("centre, inner lower-right", [b - d, a + d]),
                    ("centre, inner upper-left", [a + d, b - d]),
                    ("centre, inner upper-right", [b - d, b - d]),
                ] {
                    push("corner", name.into(), p, d);
                }
            }
        }
    }
    out
}

/// The one-step unsafe probability of the prior (`n` samples) and of uniform actions
/// (`n_uniform` samples through the step function, and exactly) at every cell.
pub fn safety_map(
    model: &PriorModel,
    domain: &Domain,
    n: usize,
    n_uniform: usize,
    seed: u64,
) -> anyhow::Result<Vec<Cell>> {
    let mut cells = safety_cells(domain);
    let mut rng = rand::rngs::StdRng::seed_from_u64(derive_seed(seed, 7, 7));
    for (i, c) in cells.iter_mut().enumerate() {
        let s = [c.x, c.y];
        c.prior_unsafe = prior_unsafe(model, domain, s, n, derive_seed(seed, 1000 + i as u64, 0))?;
        c.uniform_unsafe = common::safety::unsafe_prob_sampled(domain, s, n_uniform, |_| {
            [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
        })?;
        c.uniform_exact = common::safety::unsafe_prob_uniform(domain, s);
    }
    Ok(cells)
}

/// The fraction of `n` prior samples at `s` whose step is unsafe (samples seeded from `seed`).
pub fn prior_unsafe(
    model: &PriorModel,
    domain: &Domain,
    s: Point,
    n: usize,
    seed: u64,
) -> anyhow::Result<f64> {
    let seeds: Vec<u64> = (0..n as u64).map(|j| derive_seed(seed, j, 1)).collect();
    let acts = model.sample_batch(&vec![s; n], &seeds);
    Ok(common::safety::unsafe_prob_sampled(domain, s, n, |j| {
        acts[j]
    })?)
}
