//! Per-actor sequence tracking on the learner: gaps, duplicates, restarts.

use std::collections::HashMap;
use std::fmt::Debug;

/// What [`SeqTracker::observe`] made of one message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqStatus {
    /// The expected next message (or the first of an actor/incarnation starting at 0).
    InOrder,
    /// This many messages before it are missing (counted in [`SeqTracker::gaps`]); use it.
    Gap(u64),
    /// Its sequence number was already seen: a retried send that had reached this learner
    /// (see [`Delivery::TimedOut`]); drop it.
    Duplicate,
    /// Acknowledged delivery only: a message after a missing one that the actor still holds;
    /// drop it, the actor resends from the missing one.
    Early,
}

/// Per-actor sequence accounting on the learner side (serialisable: it is part of the learner's
/// checkpoint, so a restarted learner counts the messages lost with its predecessor as gaps).
#[derive(Debug, Default, Clone, serde::Serialize, serde::Deserialize)]
pub struct SeqTracker {
    next: HashMap<u32, (u32, u64)>,
    resumed: bool,
    /// Messages missing (sequence gaps) over all actors and incarnations.
    pub gaps: u64,
    /// Messages received (duplicates included).
    pub received: u64,
    /// Messages dropped as duplicates.
    pub duplicates: u64,
}

impl SeqTracker {
    /// Tracker of a learner that starts with the fleet: every actor incarnation must start at 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Tracker of a learner restarted into a running fleet: the first message seen from each
    /// actor incarnation sets its baseline instead of counting the earlier ones as gaps (they
    /// went to the previous learner). New incarnations seen later must start at 0.
    pub fn resumed() -> Self {
        Self {
            resumed: true,
            ..Self::default()
        }
    }

    /// Accounts one message of `(actor, incarnation)` with sequence number `seq`.
    pub fn observe(&mut self, actor: u32, incarnation: u32, seq: u64) -> SeqStatus {
        self.received += 1;
        let gap = match self.next.get(&actor) {
            Some(&(inc, next)) if inc == incarnation => {
                if seq < next {
                    self.duplicates += 1;
                    return SeqStatus::Duplicate;
                }
                seq - next
            }
            None if self.resumed => 0,
            _ => seq,
        };
        self.next.insert(actor, (incarnation, seq + 1));
        self.gaps += gap;
        if gap == 0 {
            SeqStatus::InOrder
        } else {
            SeqStatus::Gap(gap)
        }
    }

    /// Accounts one message with [`FLAG_ACKED`]: taken strictly in order. Messages below the
    /// sender's `resend_from` can never come again (an earlier learner acknowledged them): they
    /// count as gaps once, and the message at `resend_from` is taken.
    pub fn observe_acked(
        &mut self,
        actor: u32,
        incarnation: u32,
        seq: u64,
        resend_from: u64,
    ) -> SeqStatus {
        self.received += 1;
        let expected = match self.next.get(&actor) {
            Some(&(inc, next)) if inc == incarnation => next,
            None if self.resumed => resend_from,
            _ => 0,
        };
        let mut gap = 0;
        let expected = if expected < resend_from {
            gap = resend_from - expected;
            self.gaps += gap;
            self.next.insert(actor, (incarnation, resend_from));
            resend_from
        } else {
            expected
        };
        if seq < expected {
            self.duplicates += 1;
            return SeqStatus::Duplicate;
        }
        if seq > expected {
            return SeqStatus::Early;
        }
        self.next.insert(actor, (incarnation, seq + 1));
        if gap == 0 {
            SeqStatus::InOrder
        } else {
            SeqStatus::Gap(gap)
        }
    }

    /// Every actor seen: (actor, incarnation, next sequence number expected), in actor order.
    pub fn positions(&self) -> Vec<(u32, u32, u64)> {
        let mut all: Vec<(u32, u32, u64)> = self
            .next
            .iter()
            .map(|(&actor, &(inc, next))| (actor, inc, next))
            .collect();
        all.sort_unstable();
        all
    }

    /// The incarnation and next sequence number expected from `actor`, if it was seen.
    pub fn expected(&self, actor: u32) -> Option<(u32, u64)> {
        self.next.get(&actor).copied()
    }
}
