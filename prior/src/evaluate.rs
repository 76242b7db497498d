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
