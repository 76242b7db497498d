//! Spinning only while it pays: a waiter that yields its core to poll for an answer (the prior
//! client, the prior server) stops spinning for a while once a yield shows the core is
//! contended (another runnable process took it, e.g. a fleet with more processes than cores).
//! A yield to a CPU hog costs the hog's whole time slice (milliseconds: round trips of about
//! 2 ms were measured beside two hogs), and a process that keeps spinning loses the scheduler's
//! wake-up preference; one that sleeps on its listener is woken by the peer's notification and
//! preempts the hog. A waiter that stops spinning promises its peer no polling
//! (`polls_until_ns` now), so the peer notifies it.

use std::time::{Duration, Instant};

/// A yield longer than this means another runnable process ran meanwhile (an uncontended
/// `sched_yield` returns in about a microsecond).
pub const CONTENDED_YIELD: Duration = Duration::from_micros(50);

/// Round trips (client) or batches (server) without spinning after a contended yield; then one
/// spins again and looks whether the core is still contended.
pub const CONTENDED_BACKOFF: u32 = 256;

/// Whether to spin, from what the last yields showed.
#[derive(Debug, Default, Clone)]
pub struct SpinBackoff {
    left: u32,
}

impl SpinBackoff {
    /// Yields the core; a long yield turns spinning off for [`CONTENDED_BACKOFF`] rounds.
    pub fn yield_now(&mut self) {
        let t = Instant::now();
        std::thread::yield_now();
        if t.elapsed() > CONTENDED_YIELD {
            self.left = CONTENDED_BACKOFF;
        }
    }

    /// Whether the next round may spin (counts one round off while it may not).
    pub fn may_spin(&mut self) -> bool {
        if self.left > 0 {
            self.left -= 1;
            false
        } else {
            true
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_contended_yield_turns_spinning_off_for_the_backoff() {
        let mut b = SpinBackoff::default();
        assert!(b.may_spin());
        b.left = CONTENDED_BACKOFF;
        for _ in 0..CONTENDED_BACKOFF {
            assert!(!b.may_spin());
        }
        assert!(b.may_spin());
    }
}
