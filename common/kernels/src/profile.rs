//! Per-shape timing of the products and transposes (feature `profile`; off in every build the
//! project ships): each outermost [`crate::gemm::gemm_with_ep`] and [`crate::gemm::transpose_with`]
//! call is timed with the time-stamp counter and summed per shape, so that
//! common/core/examples/product_shapes.rs can print where an update's product time goes.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// One kind of call: the operation, its shape and the right operand's layout and epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Key {
    /// "gemm" or "transpose".
    pub op: &'static str,
    pub m: usize,
    pub n: usize,
    /// The inner dimension (0 for a transpose).
    pub p: usize,
    /// The right operand's layout: "col" (column-major), "tr" (a transposed view), "strided".
    pub rhs: &'static str,
    /// The epilogue's name.
    pub ep: &'static str,
}

/// Calls and time-stamp-counter ticks of one [`Key`]; a call longer than [`PREEMPTED`] ticks
/// was interrupted (the machine is shared) and is counted apart, without its time.
#[derive(Clone, Copy, Debug, Default)]
pub struct Stat {
    pub calls: u64,
    pub ticks: u64,
    pub preempted: u64,
}

/// Ticks (about 30 us at 3.3 GHz) beyond which a call counts as preempted: the longest
/// product of an update, 64×64×64, takes about 3 us.
pub const PREEMPTED: u64 = 100_000;

thread_local! {
    static DEPTH: Cell<u32> = const { Cell::new(0) };
    static STATS: RefCell<BTreeMap<Key, Stat>> = const { RefCell::new(BTreeMap::new()) };
}

fn ticks() -> u64 {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: rdtsc exists on every x86_64 CPU.
    unsafe {
        std::arch::x86_64::_rdtsc()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        0
    }
}

/// Times the call it lives in, from [`Timer::start`] to its drop, unless it is nested in
/// another timed call (the few-row products' inner product and transposes count as theirs).
pub struct Timer {
    key: Option<Key>,
    start: u64,
}

impl Timer {
    pub fn start(key: Key) -> Timer {
        let outer = DEPTH.with(|d| {
            d.set(d.get() + 1);
            d.get() == 1
        });
        Timer {
            key: outer.then_some(key),
            start: ticks(),
        }
    }
}

impl Drop for Timer {
    fn drop(&mut self) {
        let end = ticks();
        DEPTH.with(|d| d.set(d.get() - 1));
        if let Some(key) = self.key {
            STATS.with(|s| {
                let mut s = s.borrow_mut();
                let e = s.entry(key).or_default();
                let dt = end.wrapping_sub(self.start);
                if dt > PREEMPTED {
                    e.preempted += 1;
                } else {
                    e.calls += 1;
                    e.ticks += dt;
                }
            });
        }
    }
}

/// Clears this thread's statistics.
pub fn reset() {
    STATS.with(|s| s.borrow_mut().clear());
}

/// This thread's statistics since the last [`reset`].
pub fn take() -> Vec<(Key, Stat)> {
    STATS.with(|s| std::mem::take(&mut *s.borrow_mut()).into_iter().collect())
}

/// Time-stamp-counter ticks per nanosecond, measured over `over`.
pub fn ticks_per_ns(over: Duration) -> f64 {
    let (t0, c0) = (Instant::now(), ticks());
    while t0.elapsed() < over {
        std::hint::spin_loop();
    }
    let (dt, dc) = (t0.elapsed(), ticks() - c0);
    dc as f64 / dt.as_nanos() as f64
}

/// The layout name of a right operand with strides `rs`, `cs` for a `p`×`n` view.
pub fn layout(rs: usize, cs: usize, p: usize, n: usize) -> &'static str {
    match (rs, cs) {
        (1, c) if c == p => "col",
        (r, 1) if r == n => "tr",
        _ => "strided",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gemm::{gemm, transpose, Rhs};

    /// Outermost calls are counted once each under their shape; a few-row product's inner
    /// product and transposes are not counted separately.
    #[test]
    fn outermost_calls_are_counted_per_shape() {
        reset();
        let a = vec![1.0f32; 64 * 64];
        let b = vec![1.0f32; 64 * 64];
        let mut out = vec![0.0f32; 64 * 64];
        for _ in 0..3 {
            gemm(64, 64, 64, &a, Rhs::colmajor(&b, 64), &mut out);
        }
        gemm(2, 64, 64, &a[..128], Rhs::colmajor(&b, 64), &mut out[..128]);
        transpose(&a, 64, 64, &mut out);
        let stats = take();
        let calls: Vec<_> = stats
            .iter()
            .map(|(k, s)| (k.op, k.m, k.n, k.p, k.rhs, s.calls))
            .collect();
        assert_eq!(
            calls,
            vec![
                ("gemm", 2, 64, 64, "col", 1),
                ("gemm", 64, 64, 64, "col", 3),
                ("transpose", 64, 64, 0, "-", 1),
            ]
        );
        assert!(take().is_empty());
    }
}
