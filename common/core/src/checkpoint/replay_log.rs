//! `DIR/replay/`: the replay buffer of the learner's checkpoints, as a chain of segment files, so
//! a checkpoint writes only what arrived since the previous one instead of the whole buffer.
//!
//! A chain starts with a *base* segment (the whole buffer) and continues with *deltas* (the
//! transitions pushed since the previous segment, and the exploratory states taken with them).
//! A checkpoint names its chain and how many of its segments it covers ([`ReplayPosition`]);
//! segments are written (crash-consistently, like every framed file) *before* the checkpoint
//! that names them, so a crash in between leaves at most a segment that no checkpoint names,
//! which the next save overwrites. A new chain (a base) starts when the deltas would not fit
//! the ring (more pushed since the last save than it holds) or add up to more than it holds (so
//! the files stay within about twice the buffer); the older chains are removed once a
//! checkpoint names the new one, except the chain of the checkpoint before it (kept as
//! `learner.prev.ckpt`, the fallback of a damaged newest one).

use crate::replay::{ReplayBuffer, Transition};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Payload kind tag of a replay segment.
pub const SEGMENT_KIND: &str = "replay";
/// Format version of [`Segment`].
pub const SEGMENT_VERSION: u32 = 1;

/// Which segments hold a checkpoint's replay, and what they add up to.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayPosition {
    pub chain: u64,
    /// Segments `0..segments` of the chain.
    pub segments: u64,
    /// `ReplayBuffer::pushed` after them.
    pub pushed: u64,
    /// Exploratory states after them.
    pub explored: u64,
}

#[derive(Serialize, Deserialize)]
enum Segment {
    Base {
        replay: ReplayBuffer,
        explored: Vec<[f32; 2]>,
    },
    Delta {
        /// `pushed` before these transitions.
        first: u64,
        transitions: Vec<Transition>,
        /// Exploratory states before these.
        explored_first: u64,
        explored: Vec<[f32; 2]>,
    },
}

/// The writer's side: where the chain stands.
#[derive(Debug)]
pub struct ReplayLog {
    dir: PathBuf,
    at: ReplayPosition,
    /// Transitions in the chain's deltas.
    delta_transitions: u64,
    /// A chain was started since the last [`ReplayLog::committed`].
    new_chain: bool,
    /// The chain of the last committed checkpoint: kept with the newest one's, so the checkpoint
    /// before the newest (`learner.prev.ckpt`, common/core/src/checkpoint/mod.rs) stays restorable.
    previous_chain: u64,
}

/// What one [`ReplayLog::append`] wrote.
#[derive(Clone, Copy, Debug, Default)]
pub struct AppendFigures {
    pub bytes: u64,
    /// A whole-buffer segment (a new chain).
    pub base: bool,
}

impl ReplayLog {
    /// A log in `dir` for a fresh run: any earlier run's segments are removed.
    pub fn create(dir: &Path) -> Result<Self> {
        if dir.exists() {
            std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            at: ReplayPosition::default(),
            delta_transitions: 0,
            new_chain: true,
            previous_chain: 0,
        })
    }

    /// The buffer and exploratory states a checkpoint at `at` holds (an empty buffer of
    /// `capacity` before the first segment), and the log to continue it.
    pub fn restore(
        dir: &Path,
        at: &ReplayPosition,
        capacity: usize,
    ) -> Result<(Self, ReplayBuffer, Vec<[f32; 2]>)> {
        let mut replay = ReplayBuffer::new(capacity);
        let mut explored = Vec::new();
        let mut delta_transitions = 0;
        for i in 0..at.segments {
            let path = segment_path(dir, at.chain, i);
            let segment: Segment = crate::files::load(&path, SEGMENT_KIND, SEGMENT_VERSION)?;
            let what = path.display();
            match segment {
                Segment::Base {
                    replay: r,
                    explored: e,
                } if i == 0 => {
                    if !r.is_consistent() || r.capacity() != capacity {
                        bail!("{what} holds a replay buffer that does not fit this run's (capacity {capacity})");
                    }
                    replay = r;
                    explored = e;
                }
                Segment::Delta {
                    first,
                    transitions,
                    explored_first,
                    explored: e,
                } if i > 0 => {
                    if first != replay.pushed() || explored_first != explored.len() as u64 {
                        bail!("{what} does not continue the segments before it: remove the run folder's learner.ckpt and replay/ to start over");
                    }
                    for t in &transitions {
                        replay.push(t);
                    }
                    delta_transitions += transitions.len() as u64;
                    explored.extend_from_slice(&e);
                }
                _ => bail!("{what} is out of place in its chain (a base segment starts a chain, deltas follow)"),
            }
        }
        if replay.pushed() != at.pushed || explored.len() as u64 != at.explored {
            bail!(
                "the replay segments in {} hold {} transitions and {} exploratory states, the checkpoint expects {} and {}",
                dir.display(),
                replay.pushed(),
                explored.len(),
                at.pushed,
                at.explored
            );
        }
        let log = Self {
            dir: dir.to_path_buf(),
            at: at.clone(),
            delta_transitions,
            new_chain: false,
            previous_chain: at.chain,
        };
        Ok((log, replay, explored))
    }

    /// Writes what `replay` and `explored` gained since the last append as the chain's next
    /// segment; returns the position to record in the checkpoint.
    pub fn append(
        &mut self,
        replay: &ReplayBuffer,
        explored: &[[f32; 2]],
    ) -> Result<(ReplayPosition, AppendFigures)> {
        let new = replay.pushed() - self.at.pushed;
        let capacity = replay.capacity() as u64;
        let start_chain = self.at.segments == 0
            || new > capacity
            || self.delta_transitions + new > capacity
            || (explored.len() as u64) < self.at.explored;
        let (segment, chain, index) = if start_chain {
            let chain = if self.at.segments == 0 {
                self.at.chain
            } else {
                self.at.chain + 1
            };
            let segment = Segment::Base {
                replay: replay.clone(),
                explored: explored.to_vec(),
            };
            (segment, chain, 0)
        } else {
            // Transition n (0-based, ever pushed) sits in slot n % capacity.
            let transitions = (self.at.pushed..replay.pushed())
                .map(|n| replay.get((n % capacity) as usize))
                .collect();
            let segment = Segment::Delta {
                first: self.at.pushed,
                transitions,
                explored_first: self.at.explored,
                explored: explored[self.at.explored as usize..].to_vec(),
            };
            (segment, self.at.chain, self.at.segments)
        };
        let bytes = crate::files::encode(SEGMENT_KIND, SEGMENT_VERSION, &segment)?;
        let path = segment_path(&self.dir, chain, index);
        crate::files::write_atomic(&path, &bytes)
            .with_context(|| format!("saving replay segment {}", path.display()))?;
        if start_chain {
            self.delta_transitions = 0;
            self.new_chain = true;
        } else {
            self.delta_transitions += new;
        }
        self.at = ReplayPosition {
            chain,
            segments: index + 1,
            pushed: replay.pushed(),
            explored: explored.len() as u64,
        };
        let figures = AppendFigures {
            bytes: bytes.len() as u64,
            base: start_chain,
        };
        Ok((self.at.clone(), figures))
    }

    /// A checkpoint naming the current position is on disk: segments of chains other than its
    /// own and the previous checkpoint's are no longer needed.
    pub fn committed(&mut self) -> Result<()> {
        let previous = std::mem::replace(&mut self.previous_chain, self.at.chain);
        if !std::mem::take(&mut self.new_chain) {
            return Ok(());
        }
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return Ok(());
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let chain = name.split('-').next().and_then(|c| c.parse::<u64>().ok());
            if chain.is_some_and(|c| c != self.at.chain && c != previous) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        Ok(())
    }
}

fn segment_path(dir: &Path, chain: u64, index: u64) -> PathBuf {
    dir.join(format!("{chain:06}-{index:06}.seg"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(k: u64) -> Transition {
        let k = k as f32;
        crate::replay::tests::walk_step(k, [0.1, k / 100.0], (k as u64).is_multiple_of(5))
    }

    /// Pushes `n` transitions (every third explored) into both.
    fn grow(replay: &mut ReplayBuffer, explored: &mut Vec<[f32; 2]>, n: u64) {
        for _ in 0..n {
            let k = replay.pushed();
            replay.push(&t(k));
            if k.is_multiple_of(3) {
                explored.push([k as f32, 0.5]);
            }
        }
    }

    #[test]
    fn restored_segments_equal_the_buffer_through_wraps_and_new_chains() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay");
        let capacity = 50;
        let mut replay = ReplayBuffer::new(capacity);
        let mut explored = Vec::new();
        let mut log = ReplayLog::create(&path).unwrap();
        let mut bases = 0;
        let mut previous: Option<(ReplayPosition, ReplayBuffer, Vec<[f32; 2]>)> = None;
        // Small steps (deltas), a step larger than the ring (a new chain), an empty step.
        for n in [0u64, 7, 20, 13, 0, 30, 120, 5, 9] {
            grow(&mut replay, &mut explored, n);
            let (at, figures) = log.append(&replay, &explored).unwrap();
            bases += figures.base as u32;
            log.committed().unwrap();
            let (_, back, back_explored) = ReplayLog::restore(&path, &at, capacity).unwrap();
            assert_eq!(back, replay, "after {} pushed", replay.pushed());
            assert_eq!(back_explored, explored);
            // The checkpoint before still restores (learner.prev.ckpt names it).
            if let Some((prev_at, prev_replay, prev_explored)) = &previous {
                let (_, back, back_explored) =
                    ReplayLog::restore(&path, prev_at, capacity).unwrap();
                assert_eq!(&back, prev_replay);
                assert_eq!(&back_explored, prev_explored);
            }
            previous = Some((at, replay.clone(), explored.clone()));
            // Only the current chain's files and the previous checkpoint's are kept.
            let chains: std::collections::BTreeSet<String> = std::fs::read_dir(&path)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy()[..6].to_string())
                .collect();
            assert!(chains.len() <= 2, "{chains:?}");
        }
        // The first save, the jump of 120 and the deltas reaching the capacity start chains.
        assert!(bases >= 3, "{bases} bases");
        // The deltas since the last base never exceed the ring.
        assert!(log.delta_transitions <= capacity as u64);
    }

    #[test]
    fn a_segment_missing_or_out_of_order_is_refused_with_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay");
        let mut replay = ReplayBuffer::new(100);
        let mut explored = Vec::new();
        let mut log = ReplayLog::create(&path).unwrap();
        for n in [10, 10, 10] {
            grow(&mut replay, &mut explored, n);
            log.append(&replay, &explored).unwrap();
        }
        let (at, _) = log.append(&replay, &explored).unwrap();
        // A position beyond what was written.
        let mut beyond = at.clone();
        beyond.segments += 1;
        let err = format!("{:#}", ReplayLog::restore(&path, &beyond, 100).unwrap_err());
        assert!(err.contains("000000-000004.seg"), "{err}");
        // A segment replaced by another one.
        std::fs::copy(
            path.join("000000-000001.seg"),
            path.join("000000-000002.seg"),
        )
        .unwrap();
        let err = format!("{:#}", ReplayLog::restore(&path, &at, 100).unwrap_err());
        assert!(err.contains("does not continue"), "{err}");
        // Another capacity than the run's.
        let err = format!("{:#}", ReplayLog::restore(&path, &at, 64).unwrap_err());
        assert!(err.contains("capacity 64"), "{err}");
    }
}
