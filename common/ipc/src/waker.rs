//! Waiting on several listeners at once (spin briefly, then sleep in a WaitSet).

use std::fmt::Debug;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder};
use iceoryx2::waitset::WaitSetRunResult;

use super::*;

// ---------------------------------------------------------------------------------------------
// Waiting
// ---------------------------------------------------------------------------------------------

/// What ended a [`Waker::wait`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one listener was notified; bit i set = listener i (of the slice passed). `0`
    /// means woken without a known cause (e.g. a signal other than SIGINT/SIGTERM): just drain
    /// and wait again.
    Notified(u64),
    /// The timeout passed without a notification.
    Timeout,
    /// SIGINT or SIGTERM was received: end the loop, save, exit.
    Terminate,
}

/// Waits on one or more listeners: a short spin (non-blocking checks with `yield`), then a
/// WaitSet sleep until a notification, the timeout, or a termination request.
pub struct Waker {
    waitset: iceoryx2::waitset::WaitSet<Ipc>,
    spin: Duration,
}

impl Waker {
    /// A waker that spins for `spin` before sleeping ([`DEFAULT_SPIN`] is a good start; use
    /// `Duration::ZERO` when the peer needs this core).
    pub fn new(spin: Duration) -> Result<Self> {
        let waitset = WaitSetBuilder::new()
            .create::<Ipc>()
            .map_err(|e| anyhow!("creating a WaitSet failed: {e:?}"))?;
        Ok(Self { waitset, spin })
    }

    fn poll(listeners: &[&Listener<Ipc>]) -> Result<u64> {
        let mut mask = 0u64;
        for (i, l) in listeners.iter().enumerate() {
            let n = l
                .try_wait(|_| {})
                .map_err(|e| anyhow!("polling listener {i} failed: {e:?}"))?;
            if n > 0 {
                mask |= 1 << i.min(63);
            }
        }
        Ok(mask)
    }

    /// Waits until one of `listeners` (at most 64) is notified, `timeout` passes, or termination
    /// is requested. Consumes the notifications, so drain the data ports after it returns and
    /// before the next wait.
    pub fn wait(&self, listeners: &[&Listener<Ipc>], timeout: Duration) -> Result<Wake> {
        if listeners.is_empty() || listeners.len() > 64 {
            bail!(
                "Waker::wait needs 1 to 64 listeners, got {}",
                listeners.len()
            );
        }
        if termination_requested() {
            return Ok(Wake::Terminate);
        }
        let start = Instant::now();
        let mask = Self::poll(listeners)?;
        if mask != 0 {
            return Ok(Wake::Notified(mask));
        }
        let spin = self.spin.min(timeout);
        while start.elapsed() < spin {
            std::thread::yield_now();
            let mask = Self::poll(listeners)?;
            if mask != 0 {
                return Ok(Wake::Notified(mask));
            }
        }
        let remaining = timeout.saturating_sub(start.elapsed());
        if remaining.is_zero() {
            return Ok(Wake::Timeout);
        }
        let mut guards = Vec::with_capacity(listeners.len());
        for (i, l) in listeners.iter().enumerate() {
            guards.push(
                self.waitset
                    .attach_notification(*l)
                    .map_err(|e| anyhow!("attaching listener {i} to the WaitSet failed: {e:?}"))?,
            );
        }
        let mut notified = false;
        let result = self
            .waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    notified = true;
                    CallbackProgression::Continue
                },
                remaining,
            )
            .map_err(|e| anyhow!("WaitSet wait failed: {e:?}"))?;
        drop(guards);
        match result {
            // the WaitSet consumed the signal: remember it
            WaitSetRunResult::TerminationRequest => {
                record_termination();
                return Ok(Wake::Terminate);
            }
            // EINTR: a signal arrived; it is a termination request if the flag says so
            WaitSetRunResult::Interrupt => notified = true,
            WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {}
        }
        if termination_requested() {
            return Ok(Wake::Terminate);
        }
        let mask = Self::poll(listeners)?;
        if mask != 0 {
            Ok(Wake::Notified(mask))
        } else if notified {
            // woken but the notification was consumed concurrently: report it anyway
            Ok(Wake::Notified(0))
        } else {
            Ok(Wake::Timeout)
        }
    }
}
