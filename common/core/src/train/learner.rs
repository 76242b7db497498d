//! The learner core: the replay buffer, DDPG and the updates-per-step rate ([`Learner`], what a
//! checkpoint holds), and [`LearnerCore`], which also keeps the run's episodes and counters and
//! makes the summary. `learner --solo` and `learner --fleet` both drive [`LearnerCore`].

use super::{Episode, Transition as WireTransition};
use super::{Summary, TrainConfig};
use crate::ddpg::{Ddpg, UpdateLosses};
use crate::domain::Domain;
use crate::explore::{stream, Purpose};
use crate::limiter::{updates_allowed, LagHistogram};
use crate::prior_model::PriorModel;
use crate::replay::{ReplayBuffer, Transition};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// The replay's view of a wire transition: states scaled by the domain (from the f32 raw
/// values, so solo and fleet runs store bit-identical transitions).
pub fn replay_transition(domain: &Domain, t: &WireTransition) -> Transition {
    let scale = |p: [f32; 2]| domain.scale_state([p[0] as f64, p[1] as f64]);
    Transition {
        state: scale(t.state),
        action: t.action,
        reward: t.reward,
        next_state: scale(t.next_state),
        terminated: t.terminated != 0,
    }
}

/// The learner's state: replay, DDPG and the updates-per-step rate.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Learner {
    /// Scales the wire transitions' states for the replay.
    pub domain: Domain,
    pub ddpg: Ddpg,
    pub replay: ReplayBuffer,
    pub minibatch_rng: crate::explore::StreamRng,
    pub warmup: u64,
    pub updates_per_step: f64,
    /// Staleness of every transition taken into replay.
    pub lags: LagHistogram,
    /// The raw state of every exploratory step taken into replay, in order (for
    /// [`paired_exploration`]).
    pub explored_states: Vec<[f32; 2]>,
    /// The minibatch [`Learner::train_one`] refills (not state: a checkpoint does not hold it).
    #[serde(skip)]
    batch: Option<crate::replay::Batch>,
    /// The next minibatch's draws, made during the last update (not state either).
    #[serde(skip)]
    ahead: Option<crate::replay::Ahead<crate::explore::StreamRng>>,
}

impl Learner {
    pub fn new(config: &TrainConfig) -> Self {
        let mut init = stream(config.seed, Purpose::NetworkInit, 0);
        Learner {
            domain: config.domain.clone(),
            ddpg: Ddpg::new(config.ddpg.clone(), &mut init),
            replay: ReplayBuffer::new(config.ddpg.replay_capacity),
            minibatch_rng: stream(config.seed, Purpose::Minibatch, 0),
            warmup: config.warmup.max(1),
            updates_per_step: config.updates_per_step,
            lags: LagHistogram::default(),
            explored_states: Vec::new(),
            batch: None,
            ahead: None,
        }
    }

    /// Store one transition as actors send it, and how stale the policy that chose it was.
    pub fn observe(&mut self, t: &WireTransition) {
        self.lags
            .add(self.ddpg.updates.saturating_sub(t.policy_updates as u64));
        if t.explored != 0 {
            self.explored_states.push(t.state);
        }
        self.replay.push(&replay_transition(&self.domain, t));
    }

    /// Transitions received so far.
    pub fn transitions(&self) -> u64 {
        self.replay.pushed()
    }

    /// Updates the rate allows now: `floor(ratio * (transitions - warmup + 1))` minus those done,
    /// once `warmup` transitions are stored.
    pub fn updates_due(&self) -> u64 {
        updates_allowed(self.transitions(), self.warmup, self.updates_per_step)
            .saturating_sub(self.ddpg.updates)
    }

    pub fn train_one(&mut self) -> Result<UpdateLosses> {
        // sample_ahead draws what sample would (replay.rs), into the batch kept from the last
        // update, from the words drawn ahead during it
        let n = self.ddpg.config.batch_size;
        let batch = match &mut self.batch {
            Some(b) => {
                let rng = &mut self.minibatch_rng;
                self.replay.sample_ahead(n, rng, b, &mut self.ahead);
                b
            }
            slot => slot.insert(self.replay.sample(n, &mut self.minibatch_rng)),
        };
        // the next batch's words, and its rows fetched while this update computes
        self.replay
            .draw_ahead(n, &self.minibatch_rng, &mut self.ahead);
        let losses = self.ddpg.update(batch);
        if !losses.critic_loss.is_finite() || !losses.actor_loss.is_finite() {
            bail!(
                "DDPG diverged at update {}: critic loss {}, actor loss {} (try a smaller --reward-scale or learning rates)",
                self.ddpg.updates,
                losses.critic_loss,
                losses.actor_loss
            );
        }
        Ok(losses)
    }
}

/// Running means of the losses between two episode logs.
#[derive(Default)]
pub struct LossMeans {
    critic: f64,
    actor: f64,
    n: u64,
}

impl LossMeans {
    pub fn add(&mut self, l: UpdateLosses) {
        self.critic += l.critic_loss;
        self.actor += l.actor_loss;
        self.n += 1;
    }
    pub fn critic(&self) -> f64 {
        self.critic / self.n.max(1) as f64
    }
    pub fn actor(&self) -> f64 {
        self.actor / self.n.max(1) as f64
    }
}

/// The learner's side of a run: [`Learner`] plus the episodes in arrival order, the counters
/// the summary sums, and the running loss means between two episode logs.
pub struct LearnerCore {
    pub learner: Learner,
    pub episodes: Vec<Episode>,
    pub prior_fallbacks: u64,
    pub actor_held_s: f64,
    episodes_to_run: u64,
    losses: LossMeans,
}

impl LearnerCore {
    pub fn new(config: &TrainConfig) -> Self {
        Self::resume(config, Learner::new(config), Vec::new(), 0, 0.0)
    }

    /// The current actor network as the run's final policy (`DIR/policy.bin`).
    pub fn final_policy(&self, config: &TrainConfig) -> crate::final_policy::FinalPolicy {
        crate::final_policy::FinalPolicy {
            domain: config.domain.clone(),
            actor: self.learner.ddpg.actor.clone(),
            method: config.method.name().to_string(),
            seed: config.seed,
            updates: self.learner.ddpg.updates,
        }
    }

    /// A core continuing from a checkpoint's parts.
    pub fn resume(
        config: &TrainConfig,
        learner: Learner,
        episodes: Vec<Episode>,
        prior_fallbacks: u64,
        actor_held_s: f64,
    ) -> Self {
        LearnerCore {
            learner,
            episodes,
            prior_fallbacks,
            actor_held_s,
            episodes_to_run: config.episodes,
            losses: LossMeans::default(),
        }
    }

    /// Store one transition.
    pub fn observe(&mut self, t: &WireTransition) {
        self.learner.observe(t);
    }

    /// Run the updates that are due, at most `max`; returns how many ran. (The targets' soft
    /// update is part of each update.)
    pub fn update(&mut self, max: u64) -> Result<u64> {
        let n = self.learner.updates_due().min(max);
        for _ in 0..n {
            let losses = self.learner.train_one()?;
            self.losses.add(losses);
        }
        Ok(n)
    }

    /// Take a finished episode (its `wall_s` already set by the caller's clock) and log it
    /// with the loss means since the last one.
    pub fn observe_episode(&mut self, e: Episode) -> &Episode {
        self.prior_fallbacks += e.prior_fallbacks as u64;
        self.actor_held_s += e.held_s;
        tracing::debug!(
            actor = e.actor,
            episode = e.episode,
            "charts/episodic_return" = e.ret,
            "losses/critic_loss" = self.losses.critic(),
            "losses/actor_loss" = self.losses.actor(),
            eps = e.eps,
        );
        self.losses = LossMeans::default();
        self.episodes.push(e);
        self.episodes.last().expect("just pushed")
    }

    /// Whether the run's episodes are all in.
    pub fn done(&self) -> bool {
        self.episodes.len() as u64 >= self.episodes_to_run
    }

    /// The run's `summary.json` (`wall_s` and `sequence_gaps` are the caller's to fill in);
    /// `measure`: the prior whose exploration the paired metric measures (any method).
    pub fn summary(&self, config: &TrainConfig, measure: Option<&PriorModel>) -> Result<Summary> {
        if !self.learner.ddpg.is_finite() {
            bail!("DDPG diverged: non-finite network weights at the end of the run");
        }
        let mut summary = Summary::from_records(config, &self.episodes);
        summary.count_learner(&self.learner, measure, config.seed)?;
        summary.prior_fallbacks = self.prior_fallbacks;
        summary.actor_held_s = self.actor_held_s;
        Ok(summary)
    }
}
