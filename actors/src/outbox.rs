//! The actor's bounded outbox: experience waits here, in order, while no learner takes it.

use anyhow::Result;
use common::ipc::{Delivery, Episode, ExperiencePublisher, Progress, Transition};
use std::collections::VecDeque;

/// What waits to be sent: transition batches and episodes, each with the actor's counts as of
/// when it was made.
pub enum Outgoing {
    Transitions(Vec<Transition>, Progress),
    Episode(Episode, Progress),
}

pub struct Outbox {
    queue: VecDeque<Outgoing>,
    capacity: usize,
    dropped: u64,
}

impl Outbox {
    pub fn new(capacity: usize) -> Self {
        Outbox {
            queue: VecDeque::new(),
            capacity: capacity.max(1),
            dropped: 0,
        }
    }

    /// Queue `m`; when full, the oldest message is dropped (and counted, and logged).
    pub fn push(&mut self, m: Outgoing) {
        if self.queue.len() >= self.capacity {
            self.queue.pop_front();
            self.dropped += 1;
            tracing::warn!(
                "outbox full: dropped the oldest message ({} dropped so far)",
                self.dropped
            );
        }
        self.queue.push_back(m);
    }

    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Send in order until the learner stops taking; returns `None` when everything went out,
    /// else why the front message did not.
    pub fn flush(&mut self, publisher: &mut ExperiencePublisher) -> Result<Option<Delivery>> {
        while let Some(front) = self.queue.front() {
            let delivery = match front {
                Outgoing::Transitions(ts, p) => publisher.send_transitions(ts, *p)?,
                Outgoing::Episode(e, p) => publisher.send_episode(e, *p)?,
            };
            match delivery {
                Delivery::Delivered => {
                    self.queue.pop_front();
                }
                Delivery::NoSubscriber | Delivery::TimedOut | Delivery::WindowFull => {
                    return Ok(Some(delivery))
                }
            }
        }
        Ok(None)
    }
}
