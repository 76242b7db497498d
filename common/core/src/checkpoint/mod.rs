//! The fleet learner's checkpoint `DIR/learner.ckpt`: everything a restarted learner needs to
//! continue the run as if it had not stopped (`learner --fleet F ... --resume`).
//!
//! Written with [`crate::files`] framing (temp file, fsync, rename; magic, kind `ckpt`, format
//! version, CRC), so a crash while saving leaves the previous checkpoint intact. A truncated,
//! corrupted, foreign or wrong-version file, or one written for another run (seed, method,
//! domain, episodes), is refused with an error naming the file.
//!
//! The replay buffer and the exploratory states are not in `learner.ckpt` itself but in the
//! segment files of `DIR/replay/` ([`ReplayLog`]): each save writes only what arrived since the
//! previous one, and the checkpoint names the segments it covers.
//!
//! What is *not* in it: experience the learner received after the last checkpoint. Actors keep
//! every message until an ack says a checkpoint holds it (common/ipc/src/experience.rs), so a
//! learner restarted after a `kill -9` gets those messages again; the restored [`SeqTracker`]
//! knows where each actor incarnation stood.

mod replay_log;

pub use replay_log::{AppendFigures, ReplayLog, ReplayPosition};

use crate::replay::ReplayBuffer;
use crate::seq::SeqTracker;
use crate::train::{Episode, Learner, TrainConfig};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Payload kind tag of a learner checkpoint.
pub const CHECKPOINT_KIND: &str = "ckpt";
/// Format version of [`LearnerCheckpoint`]; bump it whenever the struct (or anything in it) changes.
pub const CHECKPOINT_VERSION: u32 = 3;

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
    /// Networks, target networks, both Adam states and the minibatch RNG; the replay buffer and
    /// the exploratory states once [`LearnerCheckpoint::load_for`] restored them from `replay`.
    pub learner: Learner,
    /// The replay segments (`DIR/replay/`) that hold its replay buffer.
    pub replay: ReplayPosition,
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

/// What [`save_checkpoint`] is given: the learner's state, borrowed.
pub struct CheckpointState<'a> {
    pub run: RunIdentity,
    /// Its replay and exploratory states go to the segment log; taken out while the rest is
    /// encoded, then put back.
    pub learner: &'a mut Learner,
    pub records: &'a [Episode],
    pub prior_fallbacks: u64,
    pub actor_held_s: f64,
    pub seq: &'a SeqTracker,
    pub wall_s: f64,
}

/// [`LearnerCheckpoint`]'s fields, borrowed (bincode encodes both alike).
#[derive(Serialize)]
struct CheckpointView<'a> {
    run: &'a RunIdentity,
    learner: &'a Learner,
    replay: &'a ReplayPosition,
    records: &'a [Episode],
    prior_fallbacks: u64,
    actor_held_s: f64,
    seq: &'a SeqTracker,
    wall_s: f64,
}

/// What one save wrote.
#[derive(Clone, Copy, Debug, Default)]
pub struct SaveFigures {
    pub checkpoint_bytes: u64,
    pub segment: AppendFigures,
}

/// The previous checkpoint of the one at `path`: `learner.prev.ckpt` beside `learner.ckpt`,
/// what `--resume` takes when the newest is damaged.
pub fn previous_path(path: &Path) -> std::path::PathBuf {
    path.with_extension("prev.ckpt")
}

/// Test-only fault injection (the tests in tests/reliability.rs): `MDNP_TEST_CRASH_IN_CHECKPOINT=N`
/// aborts the process in the middle of its N-th save (its replay segment and half of the
/// checkpoint's temporary file written), `MDNP_TEST_CHECKPOINT_WRITE_FAILS=N` makes its N-th
/// and later saves fail as a full disk does.
pub const CRASH_ENV: &str = "MDNP_TEST_CRASH_IN_CHECKPOINT";
/// See [`CRASH_ENV`].
pub const WRITE_FAILS_ENV: &str = "MDNP_TEST_CHECKPOINT_WRITE_FAILS";

static SAVES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn fault_at(var: &str) -> Option<u64> {
    std::env::var(var).ok().and_then(|v| v.trim().parse().ok())
}

/// Writes `state` crash-consistently: the replay's new segment to `log` first, then `path`
/// naming it (so every checkpoint on disk names segments that are on disk); the checkpoint it
/// replaces becomes [`previous_path`] (the newest file is never missing: it is linked there
/// before the new one is renamed over it).
pub fn save_checkpoint(
    path: &Path,
    log: &mut ReplayLog,
    state: CheckpointState<'_>,
) -> Result<SaveFigures> {
    let what = || format!("saving checkpoint {}", path.display());
    let save = SAVES.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    if fault_at(WRITE_FAILS_ENV).is_some_and(|n| save >= n) {
        return Err(anyhow::Error::from(std::io::Error::from_raw_os_error(
            libc::ENOSPC,
        )))
        .with_context(|| format!("{} (injected by {WRITE_FAILS_ENV})", what()));
    }
    let learner = state.learner;
    let (at, segment) = log
        .append(&learner.replay, &learner.explored_states)
        .with_context(what)?;
    let capacity = learner.replay.capacity();
    let replay = std::mem::replace(&mut learner.replay, ReplayBuffer::new(capacity));
    let explored = std::mem::take(&mut learner.explored_states);
    let encoded = crate::files::encode(
        CHECKPOINT_KIND,
        CHECKPOINT_VERSION,
        &CheckpointView {
            run: &state.run,
            learner,
            replay: &at,
            records: state.records,
            prior_fallbacks: state.prior_fallbacks,
            actor_held_s: state.actor_held_s,
            seq: state.seq,
            wall_s: state.wall_s,
        },
    );
    learner.replay = replay;
    learner.explored_states = explored;
    let bytes = encoded.with_context(what)?;
    if fault_at(CRASH_ENV) == Some(save) {
        // Half a temporary file, as a process killed while writing it leaves.
        let tmp = path.with_extension("ckpt.crash-tmp");
        let _ = std::fs::write(&tmp, &bytes[..bytes.len() / 2]);
        std::process::abort();
    }
    if path.exists() {
        let prev = previous_path(path);
        let link = prev.with_extension("ckpt.tmp");
        let _ = std::fs::remove_file(&link);
        std::fs::hard_link(path, &link)
            .and_then(|()| std::fs::rename(&link, &prev))
            .with_context(|| format!("keeping the previous checkpoint as {}", prev.display()))?;
    }
    crate::files::write_atomic(path, &bytes).with_context(what)?;
    log.committed()?;
    Ok(SaveFigures {
        checkpoint_bytes: bytes.len() as u64,
        segment,
    })
}

/// The replay segments' folder of the checkpoint at `path`: `replay/` beside it.
pub fn replay_dir(path: &Path) -> std::path::PathBuf {
    path.with_file_name("replay")
}

impl LearnerCheckpoint {
    /// [`Self::load_for`] of `path`; when that file is damaged or missing and
    /// [`previous_path`] exists, of the previous checkpoint instead (one logged line; the
    /// damaged file is kept as `learner.damaged.ckpt` and the previous one linked in its place,
    /// so a newest checkpoint always exists). Returns the file resumed from too.
    pub fn load_latest_for(
        path: &Path,
        config: &TrainConfig,
    ) -> Result<(Self, ReplayLog, std::path::PathBuf)> {
        let newest = match Self::load_for(path, config) {
            Ok((c, log)) => return Ok((c, log, path.to_path_buf())),
            Err(e) => e,
        };
        let prev = previous_path(path);
        if !prev.exists() {
            return Err(newest);
        }
        let (c, log) = Self::load_for(&prev, config)
            .with_context(|| format!("{newest:#}; and the previous checkpoint"))?;
        tracing::warn!(
            "{newest:#}: resuming from the previous checkpoint {}",
            prev.display()
        );
        if path.exists() {
            let damaged = path.with_extension("damaged.ckpt");
            std::fs::rename(path, &damaged)
                .with_context(|| format!("moving {} aside", path.display()))?;
        }
        std::fs::hard_link(&prev, path)
            .with_context(|| format!("linking {} to {}", prev.display(), path.display()))?;
        Ok((c, log, prev))
    }

    /// Decode a checkpoint from bytes (`what` names the source in errors) and check it is
    /// internally consistent (its replay is not restored).
    pub fn decode(bytes: &[u8], what: &str) -> Result<Self> {
        let c: LearnerCheckpoint =
            crate::files::decode(bytes, CHECKPOINT_KIND, CHECKPOINT_VERSION, what)?;
        c.validate(what)?;
        Ok(c)
    }

    /// Read `path`, check it belongs to the run `config` describes, and restore its replay
    /// from [`replay_dir`]; returns it with the segment log to continue.
    pub fn load_for(path: &Path, config: &TrainConfig) -> Result<(Self, ReplayLog)> {
        let what = path.display().to_string();
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read checkpoint {what}"))?;
        let mut c = Self::decode(&bytes, &what)?;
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
        let (log, replay, explored) =
            ReplayLog::restore(&replay_dir(path), &c.replay, c.learner.replay.capacity())
                .with_context(|| format!("restoring the replay of {what}"))?;
        c.learner.replay = replay;
        c.learner.explored_states = explored;
        Ok((c, log))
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
            replay: ReplayPosition::default(),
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
        let mut c = checkpoint();
        let mut log = ReplayLog::create(&replay_dir(&path)).unwrap();
        let save = |c: &mut LearnerCheckpoint, log: &mut ReplayLog| {
            save_checkpoint(
                &path,
                log,
                CheckpointState {
                    run: c.run.clone(),
                    learner: &mut c.learner,
                    records: &c.records,
                    prior_fallbacks: c.prior_fallbacks,
                    actor_held_s: c.actor_held_s,
                    seq: &c.seq,
                    wall_s: c.wall_s,
                },
            )
            .unwrap()
        };
        let first = save(&mut c, &mut log);
        // Saving left the learner whole.
        assert_eq!(c.learner.replay.len(), 32);
        // A second save after more transitions writes only the new ones, beside a checkpoint
        // that does not hold the buffer.
        for i in 0..5 {
            c.learner.observe(&WireTransition {
                state: [i as f32, 0.0],
                ..Default::default()
            });
        }
        let second = save(&mut c, &mut log);
        assert!(first.segment.base && !second.segment.base);
        assert!(
            second.segment.bytes < first.segment.bytes,
            "{first:?} {second:?}"
        );
        let (mut back, _) = LearnerCheckpoint::load_for(&path, &config()).unwrap();
        assert_eq!(back.learner.ddpg.updates, c.learner.ddpg.updates);
        assert_eq!(back.learner.replay, c.learner.replay);
        assert_eq!(back.learner.explored_states, c.learner.explored_states);
        assert_eq!(back.seq.gaps, 1);
        assert_eq!(back.prior_fallbacks, 4);
        // The restored state continues exactly as the original would.
        let mut orig = c.clone();
        assert_eq!(
            orig.learner.train_one().unwrap().critic_loss,
            back.learner.train_one().unwrap().critic_loss
        );
        // The tracker continues where it stood: the next in-order message is no gap.
        assert_eq!(back.seq.observe(0, 7, 3), crate::seq::SeqStatus::InOrder);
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
        // Without its segments a checkpoint is refused, naming what is missing.
        std::fs::remove_dir_all(replay_dir(&path)).unwrap();
        let err = format!(
            "{:#}",
            LearnerCheckpoint::load_for(&path, &config()).unwrap_err()
        );
        assert!(
            err.contains("learner.ckpt") && err.contains(".seg"),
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
