//! The fleet learner's checkpoint `DIR/learner.ckpt`: everything a restarted learner needs to
//! continue the run as if it had not stopped (`learner --fleet F ... --resume`).
//!
//! Written with [`crate::files::save`] (temp file, fsync, rename; magic, kind `ckpt`, format
//! version, CRC), so a crash while saving leaves the previous checkpoint intact. A truncated,
//! corrupted, foreign or wrong-version file, or one written for another run (seed, method,
//! domain, episodes), is refused with an error naming the file.
//!
//! What is *not* in it: experience the learner received after the last checkpoint. After a
//! `kill -9` those transitions and episodes are lost with the learner; the restarted learner
//! rewrites `episodes.csv` to exactly the checkpoint's records, and the actors' messages it
//! missed show up as `sequence_gaps` in the summary (the restored [`SeqTracker`] knows where
//! each actor incarnation stood).

use crate::ipc::SeqTracker;
use crate::train::{Episode, Learner, TrainConfig};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Payload kind tag of a learner checkpoint.
pub const CHECKPOINT_KIND: &str = "ckpt";
/// Format version of [`LearnerCheckpoint`]; bump it whenever the struct (or anything in it) changes.
pub const CHECKPOINT_VERSION: u32 = 2;

/// Identifies the run a checkpoint belongs to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub seed: u64,
    pub method: String,
    pub domain: String,
    pub domain_fingerprint: u64,
    pub episodes: u64,
}

impl RunIdentity {
    pub fn of(config: &TrainConfig) -> Self {
        Self {
            seed: config.seed,
            method: config.method.name().to_string(),
            domain: config.domain.name().to_string(),
            domain_fingerprint: config.domain.fingerprint(),
            episodes: config.episodes,
        }
    }
}

/// The fleet learner's whole state.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerCheckpoint {
    pub run: RunIdentity,
    /// Networks, target networks, both Adam states, the replay buffer and the minibatch RNG.
    pub learner: Learner,
    /// Every episode received, in arrival order (the rows of `episodes.csv`).
    pub records: Vec<Episode>,
    pub prior_fallbacks: u64,
    /// Seconds actors waited for rate-limiter credit in the episodes of `records`.
    pub actor_held_s: f64,
    /// Per-actor sequence state and the gap/duplicate counters.
    pub seq: SeqTracker,
    /// Wall-clock seconds of the run when the checkpoint was written (the run's clock continues).
    pub wall_s: f64,
}

impl LearnerCheckpoint {
    /// Write crash-consistently to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::files::save(path, CHECKPOINT_KIND, CHECKPOINT_VERSION, self)
            .with_context(|| format!("saving checkpoint {}", path.display()))
    }

    /// Decode a checkpoint from bytes (`what` names the source in errors) and check it is
    /// internally consistent.
    pub fn decode(bytes: &[u8], what: &str) -> Result<Self> {
        let c: LearnerCheckpoint =
            crate::files::decode(bytes, CHECKPOINT_KIND, CHECKPOINT_VERSION, what)?;
        c.validate(what)?;
        Ok(c)
    }

    /// Read `path` and check it belongs to the run `config` describes.
    pub fn load_for(path: &Path, config: &TrainConfig) -> Result<Self> {
        let what = path.display().to_string();
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read checkpoint {what}"))?;
        let c = Self::decode(&bytes, &what)?;
        let want = RunIdentity::of(config);
        if c.run != want {
            bail!(
                "{what} belongs to another run ({:?}) than this learner's ({:?}): resume with the same --seed, --method, --domain and --episodes, or remove it",
                c.run,
                want
            );
        }
        if c.learner.ddpg.actor.arch_hash() != crate::ddpg::new_actor(&config.ddpg).arch_hash() {
            bail!("{what} holds an actor network of another architecture than this build's");
        }
        Ok(c)
    }

    fn validate(&self, what: &str) -> Result<()> {
        if !self.learner.ddpg.is_finite() {
            bail!("{what} holds non-finite network weights: corrupted or diverged");
        }
        if !self.learner.replay.is_consistent() {
            bail!("{what} is inconsistent: its replay buffer's fields disagree");
        }
        if self.records.len() as u64 > self.run.episodes {
            bail!(
                "{what} is inconsistent: {} episode records for a run of {}",
                self.records.len(),
                self.run.episodes
            );
        }
        if !self.wall_s.is_finite() || self.wall_s < 0.0 {
            bail!("{what} is inconsistent: wall clock {}", self.wall_s);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::Domain;
    use crate::explore::Method;
    use crate::train::Transition as WireTransition;

    fn config() -> TrainConfig {
        let mut c = TrainConfig::new(Domain::cross(), Method::Ddpg, 5, 3);
        c.warmup = 8;
        c.ddpg.batch_size = 8;
        c.ddpg.replay_capacity = 32;
        c
    }

    fn checkpoint() -> LearnerCheckpoint {
        let c = config();
        let mut learner = Learner::new(&c);
        for i in 0..40 {
            learner.observe(&WireTransition {
                state: [i as f32 * 0.1, 1.0],
                action: [0.5, -0.5],
                reward: -1.0,
                next_state: [i as f32 * 0.1 + 0.1, 1.0],
                ..Default::default()
            });
        }
        for _ in 0..learner.updates_due() {
            learner.train_one().unwrap();
        }
        let mut seq = SeqTracker::new();
        seq.observe(0, 7, 0);
        seq.observe(0, 7, 2);
        LearnerCheckpoint {
            run: RunIdentity::of(&c),
            learner,
            records: Vec::new(),
            prior_fallbacks: 4,
            actor_held_s: 0.5,
            seq,
            wall_s: 1.5,
        }
    }

    #[test]
    fn round_trip_restores_everything_and_refuses_another_run() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.ckpt");
        let c = checkpoint();
        c.save(&path).unwrap();
        let mut back = LearnerCheckpoint::load_for(&path, &config()).unwrap();
        assert_eq!(back.learner.ddpg.updates, c.learner.ddpg.updates);
        assert_eq!(back.learner.replay, c.learner.replay);
        assert_eq!(back.seq.gaps, 1);
        assert_eq!(back.prior_fallbacks, 4);
        // The restored state continues exactly as the original would.
        let mut orig = c.clone();
        assert_eq!(
            orig.learner.train_one().unwrap().critic_loss,
            back.learner.train_one().unwrap().critic_loss
        );
        // The tracker continues where it stood: the next in-order message is no gap.
        assert_eq!(back.seq.observe(0, 7, 3), crate::ipc::SeqStatus::InOrder);
        let mut other = config();
        other.seed = 4;
        let err = format!(
            "{:#}",
            LearnerCheckpoint::load_for(&path, &other).unwrap_err()
        );
        assert!(
            err.contains("another run") && err.contains("learner.ckpt"),
            "{err}"
        );
    }

    use crate::files::fuzz;

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        #[test]
        fn decoding_arbitrary_or_mutated_bytes_never_panics(
            (junk, flips, cut) in fuzz::mutations(),
        ) {
            let _ = LearnerCheckpoint::decode(&junk, "fuzz");
            let framed = crate::files::encode(CHECKPOINT_KIND, CHECKPOINT_VERSION, &checkpoint()).unwrap();
            // Flipped bytes anywhere (header or payload) and truncation are refused.
            let mutated = fuzz::flipped(&framed, &flips);
            if mutated != framed {
                proptest::prop_assert!(LearnerCheckpoint::decode(&mutated, "fuzz").is_err());
            }
            proptest::prop_assert!(LearnerCheckpoint::decode(&framed[..cut % framed.len()], "fuzz").is_err());
            // A mutated payload behind a valid header and CRC must not panic either.
            let payload = fuzz::flipped(&framed[32..], &flips);
            let reframed = fuzz::reframe(CHECKPOINT_KIND, CHECKPOINT_VERSION, &payload);
            let _ = LearnerCheckpoint::decode(&reframed, "fuzz");
        }
    }
}
