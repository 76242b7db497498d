//! Spinning only while it pays: a waiter that yields its core to poll for an answer (the prior
//! client, the prior server) stops spinning for a while once a yield shows the core is
//! contended (another runnable process took it, e.g. a fleet with more processes than cores).
//! A yield to a CPU hog costs the hog's whole time slice (milliseconds: round trips of about
//! 2 ms were measured beside two hogs), and a process that keeps spinning loses the scheduler's
//! wake-up preference; one that sleeps on its listener is woken by the peer's notification and
//! preempts the hog. A waiter that stops spinning promises its peer no polling
//! (`polls_until_ns` now), so the peer notifies it.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};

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

// ---------------------------------------------------------------------------------------------
// A short time slice for the processes that wait for each other
// ---------------------------------------------------------------------------------------------

/// The time slice the prior server and an actor asking it over IPC request
/// ([`request_latency_slice`]); Linux takes 0.1 to 100 ms (its default is a few ms).
pub const LATENCY_SLICE: Duration = Duration::from_micros(100);

/// Overrides [`LATENCY_SLICE`] in microseconds; `0` leaves the scheduler's default.
pub const LATENCY_SLICE_ENV: &str = "MDNP_LATENCY_SLICE_US";

/// What [`request_latency_slice`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SliceOutcome {
    /// The scheduler took it: the calling thread's slice now reads back as this.
    Applied(Duration),
    /// [`LATENCY_SLICE_ENV`] is 0: nothing asked.
    Off,
    /// The thread is not under the fair scheduler (`SCHED_OTHER`): left as it is.
    NotFair,
    /// The call failed or was ignored (a kernel before 6.12 takes no slice for
    /// `SCHED_OTHER`; a sandbox may refuse the call): the scheduler's default slice stays.
    Unsupported(&'static str),
}

/// `struct sched_attr` of sched_setattr(2), its first version (48 bytes).
#[repr(C)]
#[derive(Debug, Default, Clone, Copy)]
struct SchedAttr {
    size: u32,
    policy: u32,
    flags: u64,
    nice: i32,
    priority: u32,
    runtime: u64,
    deadline: u64,
    period: u64,
}

/// The calling thread's scheduling attributes (sched_getattr(2)).
fn thread_attr() -> std::io::Result<SchedAttr> {
    let mut attr = SchedAttr::default();
    let size = std::mem::size_of::<SchedAttr>() as u32;
    // SAFETY: a valid out-pointer of `size` bytes; pid 0 is the calling thread.
    let r = unsafe {
        libc::syscall(
            libc::SYS_sched_getattr,
            0,
            &mut attr as *mut SchedAttr,
            size,
            0,
        )
    };
    if r != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(attr)
}

/// The slice the scheduler gives the calling thread (`sched_attr::sched_runtime` of a fair
/// thread, Linux 6.12 and later; 0 before).
pub fn thread_slice() -> Result<Duration> {
    let attr =
        thread_attr().context("reading this thread's scheduling attributes (sched_getattr)")?;
    Ok(Duration::from_nanos(attr.runtime))
}

/// The slice asked for: [`LATENCY_SLICE`], or [`LATENCY_SLICE_ENV`]'s microseconds.
fn latency_slice_wanted() -> Result<Duration> {
    match std::env::var(LATENCY_SLICE_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(LATENCY_SLICE),
        Err(e) => Err(e).context(format!("reading {LATENCY_SLICE_ENV}")),
        Ok(v) => {
            let us: u64 = v.trim().parse().with_context(|| {
                format!("{LATENCY_SLICE_ENV}={v:?} is not a whole number of microseconds (0: the scheduler's default)")
            })?;
            Ok(Duration::from_micros(us))
        }
    }
}

/// Asks the scheduler for a short time slice for the calling thread, which waits for a peer
/// process (the prior server for requests, an actor for answers). Under EEVDF (Linux 6.6 and
/// later) a woken task preempts the running one only when its virtual deadline, its vruntime
/// plus its slice, comes first, and the running task keeps the core for its whole slice
/// otherwise (milliseconds, and the next tick is up to 4 ms away at HZ=250): beside CPU hogs
/// every round trip then waited for a hog's slice. A short slice gives the woken waiter the
/// earlier deadline (and, from Linux 6.12, cancels the running task's slice protection), so
/// it runs when it is woken; it does not change the share of the core it gets. Linux 6.12
/// and later take `sched_runtime` for `SCHED_OTHER` without privileges; an older kernel
/// ignores it and a sandbox may refuse the call: then the default slice stays, the waits are
/// only slower beside hogs, and the outcome says why. Keeps the thread's nice value and
/// reset-on-fork flag; threads created later inherit the slice.
pub fn request_latency_slice() -> Result<SliceOutcome> {
    let want = latency_slice_wanted()?;
    if want.is_zero() {
        return Ok(SliceOutcome::Off);
    }
    let Ok(mut attr) = thread_attr() else {
        return Ok(SliceOutcome::Unsupported("sched_getattr failed"));
    };
    if attr.policy != libc::SCHED_OTHER as u32 {
        return Ok(SliceOutcome::NotFair);
    }
    attr.size = std::mem::size_of::<SchedAttr>() as u32;
    attr.runtime = want.as_nanos() as u64;
    attr.deadline = 0;
    attr.period = 0;
    // SAFETY: a valid, initialised sched_attr of `size` bytes; pid 0 is the calling thread.
    let r = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, &attr as *const SchedAttr, 0) };
    if r != 0 {
        return Ok(SliceOutcome::Unsupported(
            "sched_setattr refused a SCHED_OTHER slice",
        ));
    }
    match thread_attr() {
        Ok(now) if now.runtime > 0 => Ok(SliceOutcome::Applied(Duration::from_nanos(now.runtime))),
        _ => Ok(SliceOutcome::Unsupported(
            "the kernel ignores a SCHED_OTHER slice (Linux 6.12 or later takes one)",
        )),
    }
}

/// [`request_latency_slice`] for a process's waiting thread, its outcome logged (`who`: the
/// process, e.g. "prior serve"); a failed request is no error, the default slice stays.
pub fn use_latency_slice(who: &str) -> Result<SliceOutcome> {
    let outcome = request_latency_slice()?;
    match outcome {
        SliceOutcome::Applied(d) => tracing::debug!("{who}: time slice {} us", d.as_micros()),
        SliceOutcome::Off => tracing::debug!("{who}: {LATENCY_SLICE_ENV}=0, the default time slice"),
        SliceOutcome::NotFair => {
            tracing::debug!("{who}: not under the fair scheduler, its time slice left as it is")
        }
        SliceOutcome::Unsupported(why) => tracing::info!(
            "{who}: the default time slice stays ({why}): beside CPU hogs its waits for a peer may take a hog's slice"
        ),
    }
    Ok(outcome)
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

    /// (major, minor) of the running kernel.
    fn kernel_release() -> (u32, u32) {
        let release = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap();
        let mut parts = release
            .trim()
            .split(|c: char| !c.is_ascii_digit())
            .map(|p| p.parse::<u32>().unwrap_or(0));
        (parts.next().unwrap_or(0), parts.next().unwrap_or(0))
    }

    /// Runs `f` on a thread of its own, so the test thread's scheduling stays as it was.
    fn on_thread<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        std::thread::spawn(f).join().unwrap()
    }

    #[test]
    fn a_latency_slice_is_applied_and_reads_back_or_says_why_not() {
        let (outcome, after) =
            on_thread(|| (request_latency_slice().unwrap(), thread_slice().unwrap()));
        match outcome {
            SliceOutcome::Applied(d) => {
                // the kernel clamps to [0.1 ms, 100 ms]; LATENCY_SLICE lies inside
                assert_eq!(d, latency_slice_wanted().unwrap());
                assert_eq!(after, d);
            }
            // (a sandbox, or a test runner with another policy; a kernel before 6.12)
            SliceOutcome::Unsupported(why) => assert!(
                kernel_release() < (6, 12),
                "Linux {:?} takes a SCHED_OTHER slice, yet: {why}",
                kernel_release()
            ),
            SliceOutcome::NotFair => {}
            SliceOutcome::Off => assert!(latency_slice_wanted().unwrap().is_zero()),
        }
    }

    #[test]
    fn a_latency_slice_keeps_the_nice_value() {
        let (before, after) = on_thread(|| {
            // SAFETY: plain syscalls on the calling thread (who 0 is this thread on Linux)
            unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 7) };
            let before = thread_attr().unwrap().nice;
            request_latency_slice().unwrap();
            (before, thread_attr().unwrap().nice)
        });
        assert_eq!(before, 7);
        assert_eq!(after, 7);
    }
}
