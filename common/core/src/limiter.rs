//! The fleet's rate limiter: samples-per-insert with Reverb's semantics, counted in environment
//! steps over the whole fleet, enforced by holding actors back (docs/design.md, "Rate limiting").
//!
//! Reverb's `SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)` blocks
//! an insert while `inserts * samples_per_insert - samples` exceeds its offset by more than
//! `error_buffer`. Here an insert is one environment step, a "sample" is one gradient update
//! (`updates_per_step` of them per step), `min_size_to_sample` is the learner's warmup and the
//! error buffer is `tolerance` steps. The learner owns the count and hands each live actor
//! *credit*: a cumulative number of steps its current incarnation may have produced. An actor
//! that has used its credit flushes what it holds and waits for more; it never fills a queue.
//!
//! Invariant (tested below): steps received + credit not yet used by live actors
//! <= [`covered_steps`] + `tolerance`, where `covered_steps(updates)` is the number of steps
//! whose updates are all done. So every action is chosen by a policy at most about
//! `tolerance * updates_per_step` updates (plus the publication period) older than the learner.
//!
//! Lost messages (a learner killed after actors sent them) do not leak credit: an actor reports
//! its cumulative produced steps in every message, and credit is counted from that.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Default `tolerance`: steps the fleet may run ahead of the learner's updates. Two messages'
/// worth, so an actor steps while the learner trains on what it sent before.
pub const DEFAULT_TOLERANCE_STEPS: u64 = 128;

/// An actor with unused credit that sent nothing for this long is taken for dead: its credit
/// goes back to the pool until it sends again.
pub const SILENT_ACTOR: Duration = Duration::from_secs(2);

/// `floor(ratio * (steps - warmup + 1))` once `warmup` steps are stored, else 0: the updates
/// the sequential algorithm has done after `steps` environment steps (see `Learner::updates_due`).
pub fn updates_allowed(steps: u64, warmup: u64, ratio: f64) -> u64 {
    if steps < warmup {
        return 0;
    }
    (ratio * (steps - warmup + 1) as f64).floor() as u64
}

/// The most steps whose updates are all done after `updates` updates: the largest `n` with
/// `updates_allowed(n) <= updates` (`u64::MAX` when the ratio is 0: nothing to wait for).
pub fn covered_steps(updates: u64, warmup: u64, ratio: f64) -> u64 {
    if ratio <= 0.0 {
        return u64::MAX;
    }
    // Start from the real-valued solution and correct the float rounding both ways.
    let guess = ((updates + 1) as f64 / ratio + warmup as f64 - 1.0).max(0.0) as u64;
    let mut n = guess.saturating_sub(2).max(warmup.saturating_sub(1));
    while updates_allowed(n + 1, warmup, ratio) <= updates {
        n += 1;
    }
    while n > 0 && updates_allowed(n, warmup, ratio) > updates {
        n -= 1;
    }
    n
}

/// One actor's standing with the limiter.
#[derive(Clone, Debug)]
struct ActorCredit {
    incarnation: u32,
    /// Cumulative steps this incarnation reported producing (in its latest message).
    produced: u64,
    /// Cumulative steps this incarnation may produce.
    granted: u64,
    /// Episodes this incarnation has begun (its latest message).
    episodes_begun: u64,
    last_seen: Instant,
    /// Silent with unused credit: none is given until it sends again.
    dormant: bool,
    /// The grant round in which it last got credit (the least recently served go first).
    served: u64,
}

impl ActorCredit {
    /// An incarnation the learner has just heard of: nothing produced, no credit yet.
    fn fresh(incarnation: u32, now: Instant) -> Self {
        Self {
            incarnation,
            produced: 0,
            granted: 0,
            episodes_begun: 0,
            last_seen: now,
            dormant: false,
            served: 0,
        }
    }

    fn unused(&self) -> u64 {
        self.granted.saturating_sub(self.produced)
    }
}

/// What the learner publishes to one actor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CreditLine {
    pub actor: u32,
    pub incarnation: u32,
    /// Cumulative steps the incarnation may have produced.
    pub granted_steps: u64,
    /// Episodes begun by every other incarnation the learner knows of (for eps).
    pub episodes_begun_elsewhere: u64,
}

/// The learner's side of the limiter.
#[derive(Clone, Debug)]
pub struct RateLimiter {
    warmup: u64,
    ratio: f64,
    tolerance: u64,
    actors: BTreeMap<u32, ActorCredit>,
    /// Episodes begun by incarnations that were replaced by a restart.
    retired_episodes: u64,
    /// Grant rounds so far.
    rounds: u64,
}

impl RateLimiter {
    /// `warmup` and `ratio` as in `TrainConfig`; `tolerance` in steps (at least 1).
    pub fn new(warmup: u64, ratio: f64, tolerance: u64) -> Self {
        Self {
            warmup,
            ratio,
            tolerance: tolerance.max(1),
            actors: BTreeMap::new(),
            retired_episodes: 0,
            rounds: 0,
        }
    }

    /// A message from `(actor, incarnation)` that had produced `produced` steps and begun
    /// `episodes_begun` episodes when it was sent.
    pub fn observe(
        &mut self,
        actor: u32,
        incarnation: u32,
        produced: u64,
        episodes_begun: u64,
        now: Instant,
    ) {
        let entry = self
            .actors
            .entry(actor)
            .or_insert_with(|| ActorCredit::fresh(incarnation, now));
        if entry.incarnation != incarnation {
            // A restart: the old incarnation's unused credit is gone with it.
            self.retired_episodes += entry.episodes_begun;
            *entry = ActorCredit::fresh(incarnation, now);
        }
        entry.produced = entry.produced.max(produced);
        entry.granted = entry.granted.max(entry.produced);
        entry.episodes_begun = entry.episodes_begun.max(episodes_begun);
        entry.last_seen = now;
        entry.dormant = false;
    }

    /// Steps that may still be produced fleet-wide: the budget after `updates` updates minus
    /// the `received` steps and every live actor's unused credit.
    pub fn free(&self, received: u64, updates: u64) -> u64 {
        let budget = covered_steps(updates, self.warmup, self.ratio).saturating_add(self.tolerance);
        let outstanding: u64 = self
            .actors
            .values()
            .filter(|a| !a.dormant)
            .map(ActorCredit::unused)
            .sum();
        budget.saturating_sub(received.saturating_add(outstanding))
    }

    /// Hands out free credit: split evenly over the live actors, each up to an equal share of
    /// the tolerance, the emptiest and least recently served first (so none starves);
    /// actors silent for [`SILENT_ACTOR`] with unused credit lose it. Returns whether any
    /// actor's credit changed.
    pub fn grant(&mut self, received: u64, updates: u64, now: Instant) -> bool {
        for a in self.actors.values_mut() {
            if !a.dormant && a.unused() > 0 && now.duration_since(a.last_seen) >= SILENT_ACTOR {
                a.dormant = true;
            }
        }
        let mut free = self.free(received, updates);
        let live = self.actors.values().filter(|a| !a.dormant).count() as u64;
        if live == 0 || free == 0 {
            return false;
        }
        let share = self.tolerance.div_ceil(live).max(1);
        let mut order: Vec<(u64, u64, u32)> = self
            .actors
            .iter()
            .filter(|(_, a)| !a.dormant && a.unused() < share)
            .map(|(&id, a)| (a.unused(), a.served, id))
            .collect();
        order.sort_unstable();
        self.rounds += 1;
        let mut changed = false;
        let mut waiting = order.len() as u64;
        for (unused, _, id) in order {
            let give = (share - unused).min(free.div_ceil(waiting)).min(free);
            waiting -= 1;
            if give == 0 {
                continue;
            }
            let a = self.actors.get_mut(&id).expect("listed above");
            a.granted = a.produced.max(a.granted) + give;
            a.served = self.rounds;
            free -= give;
            changed = true;
        }
        changed
    }

    /// Every known actor's line, in actor order.
    pub fn lines(&self) -> Vec<CreditLine> {
        let total: u64 =
            self.retired_episodes + self.actors.values().map(|a| a.episodes_begun).sum::<u64>();
        self.actors
            .iter()
            .map(|(&actor, a)| CreditLine {
                actor,
                incarnation: a.incarnation,
                granted_steps: a.granted,
                episodes_begun_elsewhere: total - a.episodes_begun,
            })
            .collect()
    }
}

/// Staleness of the transitions taken into replay: the learner's update count at insertion
/// minus that of the policy that chose the action, as exact counts per lag value (the values
/// are few, so this stays small however long the run).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LagHistogram {
    counts: BTreeMap<u64, u64>,
}

impl LagHistogram {
    pub fn add(&mut self, lag: u64) {
        *self.counts.entry(lag).or_insert(0) += 1;
    }

    pub fn len(&self) -> u64 {
        self.counts.values().sum()
    }

    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }

    /// The nearest-rank `q`-quantile (0..=1); 0 when empty.
    pub fn quantile(&self, q: f64) -> u64 {
        let n = self.len();
        if n == 0 {
            return 0;
        }
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (&lag, &c) in &self.counts {
            seen += c;
            if seen >= rank {
                return lag;
            }
        }
        self.max()
    }

    pub fn max(&self) -> u64 {
        self.counts.keys().next_back().copied().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn covered_steps_inverts_updates_allowed() {
        for &(warmup, ratio) in &[(256u64, 1.0f64), (64, 0.5), (10, 2.0), (1, 0.3), (100, 1.7)] {
            for updates in [0u64, 1, 2, 5, 17, 100, 1234] {
                let n = covered_steps(updates, warmup, ratio);
                assert!(updates_allowed(n, warmup, ratio) <= updates);
                assert!(
                    updates_allowed(n + 1, warmup, ratio) > updates,
                    "{warmup} {ratio} {updates}"
                );
            }
        }
        // The first update comes with the warmup-th step.
        assert_eq!(covered_steps(0, 256, 1.0), 255);
        assert_eq!(covered_steps(10, 256, 1.0), 265);
        assert_eq!(covered_steps(7, 5, 0.0), u64::MAX);
    }

    #[test]
    fn one_actor_gets_the_tolerance_and_waits_for_updates() {
        let t0 = Instant::now();
        let mut l = RateLimiter::new(10, 1.0, 8);
        l.observe(0, 1, 0, 0, t0);
        // Before any update the budget is the 9 steps before the first update + 8.
        assert!(l.grant(0, 0, t0));
        assert_eq!(l.lines()[0].granted_steps, 8);
        // It produced and delivered its 8 steps: 8 more (the share) fit in 17.
        l.observe(0, 1, 8, 1, t0);
        assert!(l.grant(8, 0, t0));
        assert_eq!(l.lines()[0].granted_steps, 16);
        l.observe(0, 1, 16, 1, t0);
        assert!(l.grant(16, 0, t0));
        assert_eq!(l.lines()[0].granted_steps, 17);
        l.observe(0, 1, 17, 1, t0);
        // No update done: nothing more until the learner trains.
        assert!(!l.grant(17, 0, t0));
        // 17 steps at warmup 10 allow 8 updates; after them 8 more steps are allowed.
        assert!(l.grant(17, 8, t0));
        assert_eq!(l.lines()[0].granted_steps, 25);
    }

    #[test]
    fn two_actors_share_one_budget_and_a_restart_or_silence_frees_credit() {
        let t0 = Instant::now();
        let mut l = RateLimiter::new(1, 1.0, 10);
        l.observe(0, 1, 0, 0, t0);
        l.observe(1, 7, 0, 0, t0);
        l.grant(0, 0, t0);
        let lines = l.lines();
        assert_eq!(lines[0].granted_steps + lines[1].granted_steps, 10);
        assert_eq!(lines[0].granted_steps, 5);
        // Actor 1 restarts: its old credit is forgotten, the new incarnation gets a share.
        l.observe(1, 9, 0, 0, t0);
        l.grant(0, 0, t0);
        let lines = l.lines();
        assert_eq!((lines[1].incarnation, lines[1].granted_steps), (9, 5));
        // Actor 0 goes silent with credit: after SILENT_ACTOR the credit is reclaimed.
        l.observe(1, 9, 5, 2, t0);
        let later = t0 + SILENT_ACTOR;
        l.grant(5, 0, later);
        assert_eq!(l.lines()[1].granted_steps, 5 + 5);
        assert_eq!(l.lines()[0].episodes_begun_elsewhere, 2);
        assert_eq!(l.lines()[1].episodes_begun_elsewhere, 0);
    }

    #[test]
    fn actors_waiting_at_once_share_small_grants_evenly() {
        let t0 = Instant::now();
        let mut l = RateLimiter::new(1, 1.0, 90);
        for a in 0..3 {
            l.observe(a, 1, 0, 0, t0);
        }
        // Use the first 90 steps, then let updates free 30 steps at a time.
        l.grant(0, 0, t0);
        let mut produced = [30u64; 3];
        for (a, p) in produced.iter().enumerate() {
            l.observe(a as u32, 1, *p, 0, t0);
        }
        let mut received = 90;
        for round in 1..=30u64 {
            // Updates consume 30 steps per round (covered = 90 + 30 * round - 90 + ...).
            let updates = received - 90 + 30;
            assert!(l.grant(received, updates, t0), "round {round}");
            for (a, line) in l.lines().iter().enumerate() {
                let n = line.granted_steps - produced[a];
                produced[a] += n;
                received += n;
                l.observe(a as u32, 1, produced[a], 0, t0);
            }
        }
        let (lo, hi) = (
            produced.iter().min().unwrap(),
            produced.iter().max().unwrap(),
        );
        assert!(hi - lo <= 30, "uneven: {produced:?}");
        assert!(*lo > 30 + 200, "an actor starved: {produced:?}");
    }

    proptest! {
        /// Whatever the actors report and however the learner trains, the steps received plus
        /// the live actors' unused credit never exceed the covered steps plus the tolerance.
        #[test]
        fn credit_never_exceeds_the_budget(
            warmup in 1u64..50,
            ratio in prop_oneof![Just(1.0f64), 0.25f64..4.0],
            tolerance in 1u64..200,
            ops in proptest::collection::vec((0u32..4, 0u64..40, any::<bool>()), 1..200),
        ) {
            let t0 = Instant::now();
            let mut l = RateLimiter::new(warmup, ratio, tolerance);
            let mut produced = [0u64; 4];
            let mut received = 0u64;
            let mut updates = 0u64;
            for actor in 0..4u32 {
                l.observe(actor, 1, 0, 0, t0);
            }
            for (actor, steps, train) in ops {
                l.grant(received, updates, t0);
                let line = l.lines()[actor as usize];
                // The actor steps within its credit and delivers what it produced.
                let room = line.granted_steps - produced[actor as usize];
                let n = steps.min(room);
                produced[actor as usize] += n;
                received += n;
                l.observe(actor, 1, produced[actor as usize], 0, t0);
                if train {
                    updates = updates_allowed(received, warmup, ratio);
                }
                let unused: u64 = l.lines().iter().zip(&produced).map(|(c, p)| c.granted_steps - p).sum();
                prop_assert!(received + unused <= covered_steps(updates, warmup, ratio) + tolerance);
            }
        }
    }

    #[test]
    fn lag_quantiles() {
        let mut h = LagHistogram::default();
        assert_eq!((h.quantile(0.5), h.max()), (0, 0));
        for lag in 0..100 {
            h.add(lag);
        }
        assert_eq!(h.len(), 100);
        assert_eq!(h.quantile(0.5), 49);
        assert_eq!(h.quantile(0.99), 98);
        assert_eq!(h.max(), 99);
    }
}
