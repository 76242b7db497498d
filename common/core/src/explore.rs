//! Exploration exactly as the method: with probability eps an exploratory action (uniform in
//! the box for `ddpg`, a prior sample for `cap`), else the greedy `clip(mu(s))`; eps decays
//! linearly per episode. Every draw comes from named, seeded ChaCha streams so a run is
//! reproducible bit for bit for its seed.
//!
//! The shield (`--shield`, a reference beyond the method): an exploratory action whose one-step
//! look-ahead with the domain's own step function is unsafe ([`crate::safety::step_unsafe`]) is
//! redrawn from the same explorer, at most [`SHIELD_REDRAWS`] times, and the last draw is kept.
//! It uses the known dynamics, which a prior does not have: it calibrates what a perfect
//! one-step-safe explorer gives.

use crate::domain::{Domain, Point};
use crate::seed::derive_seed;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The random number generator of every stream (serialisable for checkpoints).
pub type StreamRng = ChaCha8Rng;

/// A named stream of the run's seed: streams for different purposes (network init, minibatch
/// sampling, an actor's exploration) never share draws, so adding draws to one leaves the
/// others unchanged.
pub fn stream(seed: u64, purpose: Purpose, index: u64) -> StreamRng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(((purpose as u64) << 48) | (index & 0xffff_ffff_ffff));
    rng
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    NetworkInit = 1,
    Minibatch = 2,
    /// Indexed by actor id (and environment copy).
    Actor = 3,
    Tasks = 4,
    /// The prior samples of the paired exploration metric (`train::paired_exploration`).
    PairedMetric = 5,
}

/// The exploration source: the baseline's uniform noise or the learned prior.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// eps-greedy DDPG: exploratory actions uniform in `[-1, 1]^2`.
    Ddpg,
    /// DDPG-CAP: exploratory actions sampled from the mixture density prior.
    Cap,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Ddpg => "ddpg",
            Method::Cap => "cap",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ddpg" => Ok(Method::Ddpg),
            "cap" => Ok(Method::Cap),
            other => Err(format!("unknown method {other:?}: use ddpg or cap")),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The page's schedule: for episode `k = 1..total`, `eps_k = eps_start (1 - (k-1)/(total-1))`
/// (0.6 decaying to 0 at the last episode); a one-episode run uses `eps_start`. Episodes past
/// `total` get 0.
pub fn eps_for_episode(k: u64, total: u64, eps_start: f64) -> f64 {
    if total <= 1 {
        return if k <= 1 { eps_start } else { 0.0 };
    }
    let frac = (k.max(1) - 1) as f64 / (total - 1) as f64;
    (eps_start * (1.0 - frac)).max(0.0)
}

/// What one step does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Choice {
    /// `clip(mu(s) + noise)`; noise is zero unless Gaussian action noise is on.
    Greedy { noise: [f64; 2] },
    /// The baseline's exploratory action.
    Uniform([f64; 2]),
    /// Ask the prior for a sample at the current state with this seed.
    Prior { seed: u64 },
}

impl Choice {
    pub fn explored(&self) -> bool {
        !matches!(self, Choice::Greedy { .. })
    }

    /// Who chooses the action (a prior request that goes unanswered becomes a
    /// [`Source::Fallback`] where it is sent).
    pub fn source(&self) -> Source {
        match self {
            Choice::Greedy { .. } => Source::Greedy,
            Choice::Uniform(_) => Source::Uniform,
            Choice::Prior { .. } => Source::Prior,
        }
    }
}

/// Who chose an executed action: the trajectory CSV's `source` column.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The policy, `clip(mu(s) + noise)`.
    Greedy,
    /// A sample of the prior.
    Prior,
    /// The baseline's uniform exploration.
    Uniform,
    /// Uniform exploration because the prior did not answer in time.
    Fallback,
}

impl Source {
    pub fn explored(self) -> bool {
        self != Source::Greedy
    }

    pub fn name(self) -> &'static str {
        match self {
            Source::Greedy => "greedy",
            Source::Prior => "prior",
            Source::Uniform => "uniform",
            Source::Fallback => "fallback",
        }
    }
}

/// Draws one environment copy's exploration decisions from its own stream.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Explorer {
    pub method: Method,
    /// Standard deviation of Gaussian noise added to greedy actions (0: off, the method's).
    pub action_noise: f64,
    pub rng: StreamRng,
}

impl Explorer {
    pub fn new(method: Method, action_noise: f64, rng: StreamRng) -> Self {
        Explorer {
            method,
            action_noise,
            rng,
        }
    }

    /// One decision. The draws per step are fixed (a coin, then two uniforms or one seed),
    /// so solo and fleet runs consume the stream identically. With a `shield` (the domain
    /// and the current state) an unsafe uniform action is redrawn from this stream (see
    /// [`shielded`]); a prior sample is shielded where it is sampled, through
    /// [`shielded`] over [`prior_candidate_seed`]s of the one seed drawn here.
    pub fn choose(&mut self, eps: f64, shield: Option<(&Domain, Point)>) -> Choice {
        let coin: f64 = self.rng.random();
        if coin < eps {
            match self.method {
                Method::Ddpg => {
                    let rng = &mut self.rng;
                    Choice::Uniform(shielded(shield, |_| uniform_action(rng)))
                }
                Method::Cap => Choice::Prior {
                    seed: self.rng.random(),
                },
            }
        } else if self.action_noise > 0.0 {
            let n = rand_distr::Normal::new(0.0, self.action_noise).expect("noise std is finite");
            Choice::Greedy {
                noise: [self.rng.sample(n), self.rng.sample(n)],
            }
        } else {
            Choice::Greedy { noise: [0.0, 0.0] }
        }
    }
}

/// Redraws of the shield after the first draw.
pub const SHIELD_REDRAWS: usize = 16;

/// The shield's choice: `draw(0)`, and while its one-step look-ahead from `state` is unsafe,
/// `draw(1)`, ... up to `draw(SHIELD_REDRAWS)`, which is kept whatever it does. Without a
/// shield (`None`) exactly `draw(0)`. An action the step function refuses (non-finite) is
/// returned as is, for the step to refuse it.
pub fn shielded(
    shield: Option<(&Domain, Point)>,
    mut draw: impl FnMut(usize) -> [f64; 2],
) -> [f64; 2] {
    let Some((domain, state)) = shield else {
        return draw(0);
    };
    let mut action = draw(0);
    for i in 1..=SHIELD_REDRAWS {
        match crate::safety::step_unsafe(domain, state, action) {
            Ok(true) => action = draw(i),
            _ => break,
        }
    }
    action
}

/// The seed of the `i`-th prior draw of one exploratory step whose request seed is `seed`:
/// draw 0 is the unshielded method's own sample; the shield's redraws get derived seeds.
pub fn prior_candidate_seed(seed: u64, i: usize) -> u64 {
    if i == 0 {
        seed
    } else {
        derive_seed(seed, SHIELD_STREAM, i as u64)
    }
}

/// Separates the shield's derived prior seeds from every other `derive_seed` use.
const SHIELD_STREAM: u64 = 0x5348_4945_4c44;

pub fn uniform_action(rng: &mut impl Rng) -> [f64; 2] {
    [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
}

/// The baseline's action used when the prior does not answer: a pure function of the request
/// seed, so falling back consumes nothing from the exploration stream.
pub fn fallback_action(seed: u64) -> [f64; 2] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
    uniform_action(&mut rng)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_the_page() {
        assert_eq!(eps_for_episode(1, 200, 0.6), 0.6);
        assert!((eps_for_episode(100, 200, 0.6) - 0.6 * (1.0 - 99.0 / 199.0)).abs() < 1e-15);
        assert_eq!(eps_for_episode(200, 200, 0.6), 0.0);
        assert_eq!(eps_for_episode(250, 200, 0.6), 0.0);
        assert_eq!(eps_for_episode(1, 1, 0.6), 0.6);
        let all: Vec<f64> = (1..=200).map(|k| eps_for_episode(k, 200, 0.6)).collect();
        assert!(all.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn exploration_frequency_follows_eps_and_method() {
        for method in [Method::Ddpg, Method::Cap] {
            let mut e = Explorer::new(method, 0.0, stream(1, Purpose::Actor, 0));
            let n = 20_000;
            let mut explored = 0;
            for _ in 0..n {
                match e.choose(0.3, None) {
                    Choice::Uniform(a) => {
                        assert_eq!(method, Method::Ddpg);
                        assert!(a.iter().all(|v| v.abs() <= 1.0));
                        explored += 1;
                    }
                    Choice::Prior { .. } => {
                        assert_eq!(method, Method::Cap);
                        explored += 1;
                    }
                    Choice::Greedy { noise } => assert_eq!(noise, [0.0, 0.0]),
                }
            }
            let frac = explored as f64 / n as f64;
            assert!((frac - 0.3).abs() < 0.015, "{method}: {frac}");
        }
        let mut e = Explorer::new(Method::Ddpg, 0.0, stream(1, Purpose::Actor, 0));
        assert!((0..100).all(|_| !e.choose(0.0, None).explored()));
    }

    #[test]
    fn the_shield_redraws_unsafe_actions_and_keeps_the_last() {
        let domain = Domain::pothole();
        let corner = [0.25, 0.25];
        let (out, safe) = ([-1.0, -1.0], [0.5, 0.5]);
        // First draw safe: kept, nothing redrawn.
        let mut draws = 0;
        assert_eq!(
            shielded(Some((&domain, corner)), |_| {
                draws += 1;
                safe
            }),
            safe
        );
        assert_eq!(draws, 1);
        // Three unsafe draws, then a safe one.
        let mut seen = Vec::new();
        let a = shielded(Some((&domain, corner)), |i| {
            seen.push(i);
            if i < 3 {
                out
            } else {
                safe
            }
        });
        assert_eq!((a, seen), (safe, vec![0, 1, 2, 3]));
        // Never safe: 1 + SHIELD_REDRAWS draws, the last kept.
        let mut n = 0;
        let a = shielded(Some((&domain, corner)), |i| {
            n += 1;
            [-1.0, -1.0 + 1e-3 * i as f64]
        });
        assert_eq!(n, 1 + SHIELD_REDRAWS);
        assert_eq!(a, [-1.0, -1.0 + 1e-3 * SHIELD_REDRAWS as f64]);
        // No shield: the first draw whatever it does.
        assert_eq!(shielded(None, |_| out), out);
        assert_eq!(prior_candidate_seed(7, 0), 7);
        assert_ne!(prior_candidate_seed(7, 1), prior_candidate_seed(7, 2));
    }

    #[test]
    fn shielded_uniform_exploration_is_safer_at_a_corner() {
        let domain = Domain::pothole();
        let corner = [0.2, 0.3];
        let unsafe_frac = |shield: bool| {
            let mut e = Explorer::new(Method::Ddpg, 0.0, stream(3, Purpose::Actor, 0));
            let n = 4000;
            let bad = (0..n)
                .filter(
                    |_| match e.choose(1.0, shield.then_some((&domain, corner))) {
                        Choice::Uniform(a) => {
                            crate::safety::step_unsafe(&domain, corner, a).unwrap()
                        }
                        other => panic!("uniform exploration chose {other:?}"),
                    },
                )
                .count();
            bad as f64 / n as f64
        };
        // Unshielded: the closed form 1 - (1 + dx)(1 + dy)/4 = 0.61; shielded: 0.61^17 ~ 0.
        assert!((unsafe_frac(false) - 0.61).abs() < 0.03);
        assert!(unsafe_frac(true) < 0.002);
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let draw = |p, i| stream(42, p, i).random::<u64>();
        assert_eq!(draw(Purpose::Actor, 0), draw(Purpose::Actor, 0));
        assert_ne!(draw(Purpose::Actor, 0), draw(Purpose::Actor, 1));
        assert_ne!(draw(Purpose::Actor, 0), draw(Purpose::Minibatch, 0));
        assert_eq!(fallback_action(5), fallback_action(5));
    }
}
