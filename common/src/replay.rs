//! The replay buffer: a ring of transitions in struct-of-arrays form (f32, the networks'
//! scaled states), uniform minibatch sampling. Serialisable so checkpoints keep it.

use nalgebra::DMatrix;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// One transition as the networks see it (scaled states). `terminated` only on reaching the
/// goal: a truncated step is stored as non-terminal and bootstraps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    pub state: [f32; 2],
    pub action: [f32; 2],
    pub reward: f32,
    pub next_state: [f32; 2],
    pub terminated: bool,
}

/// A minibatch, one sample per column.
#[derive(Clone, Debug)]
pub struct Batch {
    /// (2, batch)
    pub states: DMatrix<f32>,
    /// (2, batch)
    pub actions: DMatrix<f32>,
    pub rewards: Vec<f32>,
    /// (2, batch)
    pub next_states: DMatrix<f32>,
    /// 1.0 where the transition terminated, else 0.0.
    pub terminated: Vec<f32>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplayBuffer {
    capacity: usize,
    /// Next slot to write.
    head: usize,
    len: usize,
    /// Transitions ever pushed.
    pushed: u64,
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_states: Vec<f32>,
    terminated: Vec<f32>,
}

impl ReplayBuffer {
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        ReplayBuffer {
            capacity,
            head: 0,
            len: 0,
            pushed: 0,
            states: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_states: Vec::new(),
            terminated: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Whether the fields agree with each other (a decoded buffer must, before use).
    pub fn is_consistent(&self) -> bool {
        let n = self.rewards.len();
        self.capacity > 0
            && self.len <= self.capacity
            && n == self.len
            && self.head < self.capacity
            && self.head <= n
            && self.states.len() == 2 * n
            && self.actions.len() == 2 * n
            && self.next_states.len() == 2 * n
            && self.terminated.len() == n
            && self.pushed >= self.len as u64
    }

    pub fn push(&mut self, t: &Transition) {
        let i = self.head;
        if self.len < self.capacity && i == self.rewards.len() {
            // Grow lazily: a 1e6 buffer costs memory only as it fills.
            self.states.extend_from_slice(&t.state);
            self.actions.extend_from_slice(&t.action);
            self.rewards.push(t.reward);
            self.next_states.extend_from_slice(&t.next_state);
            self.terminated.push(t.terminated as u8 as f32);
        } else {
            self.states[2 * i..2 * i + 2].copy_from_slice(&t.state);
            self.actions[2 * i..2 * i + 2].copy_from_slice(&t.action);
            self.rewards[i] = t.reward;
            self.next_states[2 * i..2 * i + 2].copy_from_slice(&t.next_state);
            self.terminated[i] = t.terminated as u8 as f32;
        }
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.pushed += 1;
    }

    pub fn get(&self, i: usize) -> Transition {
        Transition {
            state: [self.states[2 * i], self.states[2 * i + 1]],
            action: [self.actions[2 * i], self.actions[2 * i + 1]],
            reward: self.rewards[i],
            next_state: [self.next_states[2 * i], self.next_states[2 * i + 1]],
            terminated: self.terminated[i] != 0.0,
        }
    }

    /// `batch` indices drawn uniformly with replacement.
    pub fn sample(&self, batch: usize, rng: &mut impl Rng) -> Batch {
        let mut out = Batch {
            states: DMatrix::zeros(2, batch),
            actions: DMatrix::zeros(2, batch),
            rewards: vec![0.0; batch],
            next_states: DMatrix::zeros(2, batch),
            terminated: vec![0.0; batch],
        };
        self.sample_into(batch, rng, &mut out);
        out
    }

    /// [`ReplayBuffer::sample`] into a reused batch (resized if its size differs): the same
    /// draws from `rng` and the same result.
    pub fn sample_into(&self, batch: usize, rng: &mut impl Rng, out: &mut Batch) {
        assert!(!self.is_empty(), "sampling an empty replay buffer");
        if out.states.ncols() != batch {
            out.states = DMatrix::zeros(2, batch);
        }
        if out.actions.ncols() != batch {
            out.actions = DMatrix::zeros(2, batch);
        }
        if out.next_states.ncols() != batch {
            out.next_states = DMatrix::zeros(2, batch);
        }
        out.rewards.resize(batch, 0.0);
        out.terminated.resize(batch, 0.0);
        let (st, ac, ns) = (
            out.states.as_mut_slice(),
            out.actions.as_mut_slice(),
            out.next_states.as_mut_slice(),
        );
        // In chunks: draw the chunk's indices (the same draws in the same order), prefetch
        // every line they touch, then copy. A large buffer's random rows are cache misses, five
        // per row (one per column); copying while drawing left them mostly one after another
        // (sample_into was 12.6% of `learner bench`'s profile).
        const CHUNK: usize = 64;
        let mut rows = [0usize; CHUNK];
        for start in (0..batch).step_by(CHUNK) {
            let rows = &mut rows[..CHUNK.min(batch - start)];
            for i in rows.iter_mut() {
                *i = rng.random_range(0..self.len);
                self.prefetch_row(*i);
            }
            for (k, &i) in rows.iter().enumerate() {
                let j = start + k;
                st[2 * j..2 * j + 2].copy_from_slice(&self.states[2 * i..2 * i + 2]);
                ac[2 * j..2 * j + 2].copy_from_slice(&self.actions[2 * i..2 * i + 2]);
                ns[2 * j..2 * j + 2].copy_from_slice(&self.next_states[2 * i..2 * i + 2]);
                out.rewards[j] = self.rewards[i];
                out.terminated[j] = self.terminated[i];
            }
        }
    }

    /// Asks the CPU to bring row `i` of every column into cache (a hint; no effect on results).
    #[inline]
    fn prefetch_row(&self, i: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let lines = [
                self.states[2 * i..].as_ptr(),
                self.actions[2 * i..].as_ptr(),
                self.next_states[2 * i..].as_ptr(),
                self.rewards[i..].as_ptr(),
                self.terminated[i..].as_ptr(),
            ];
            for p in lines {
                // SAFETY: a prefetch never faults and has no effect on memory; `p` points into
                // a live buffer anyway (SSE is in the x86_64 baseline).
                unsafe { _mm_prefetch::<_MM_HINT_T0>(p as *const i8) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = i;
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Step `k` of the tests' made-up walk: from (k, -k) one to the right, reward -k.
    pub(crate) fn walk_step(k: f32, action: [f32; 2], terminated: bool) -> Transition {
        Transition {
            state: [k, -k],
            action,
            reward: -k,
            next_state: [k + 1.0, -k],
            terminated,
        }
    }

    fn t(k: f32) -> Transition {
        walk_step(k, [0.5, k / 10.0], (k as u32).is_multiple_of(3))
    }

    #[test]
    fn a_sample_is_the_rows_of_successive_draws_at_any_batch_size() {
        // sizes below, at and across the 64-row chunks sample_into draws in
        let mut buf = ReplayBuffer::new(1000);
        for k in 0..1000 {
            buf.push(&t(k as f32));
        }
        for n in [1usize, 63, 64, 65, 150] {
            let mut rng = rand::rngs::StdRng::seed_from_u64(n as u64);
            let mut draws = rng.clone();
            let b = buf.sample(n, &mut rng);
            for j in 0..n {
                let want = buf.get(draws.random_range(0..buf.len()));
                assert_eq!(b.states[(0, j)], want.state[0], "batch {n}, row {j}");
                assert_eq!(b.states[(1, j)], want.state[1]);
                assert_eq!(b.actions[(1, j)], want.action[1]);
                assert_eq!(b.next_states[(0, j)], want.next_state[0]);
                assert_eq!(b.rewards[j], want.reward);
                assert_eq!(b.terminated[j], want.terminated as u8 as f32);
            }
            // and the caller's generator is left where those draws leave it
            assert_eq!(rng.random::<u64>(), draws.random::<u64>());
        }
    }

    #[test]
    fn ring_overwrites_oldest_and_keeps_fields_together() {
        let mut buf = ReplayBuffer::new(4);
        for k in 0..6 {
            buf.push(&t(k as f32));
        }
        assert_eq!(buf.len(), 4);
        assert_eq!(buf.pushed(), 6);
        // Slots 0 and 1 now hold transitions 4 and 5.
        assert_eq!(buf.get(0), t(4.0));
        assert_eq!(buf.get(1), t(5.0));
        assert_eq!(buf.get(2), t(2.0));
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let b = buf.sample(256, &mut rng);
        for j in 0..256 {
            let k = b.states[(0, j)];
            assert!((2.0..=5.0).contains(&k));
            assert_eq!(b.rewards[j], -k);
            assert_eq!(b.next_states[(0, j)], k + 1.0);
            assert_eq!(b.terminated[j], (k as u32).is_multiple_of(3) as u8 as f32);
        }
        // sample_into: same draws, same batch, whatever size the reused batch had
        let mut r1 = rand::rngs::StdRng::seed_from_u64(7);
        let mut r2 = rand::rngs::StdRng::seed_from_u64(7);
        let mut reused = buf.sample(3, &mut r2);
        let mut r2 = rand::rngs::StdRng::seed_from_u64(7);
        for n in [5usize, 5, 2, 9] {
            let fresh = buf.sample(n, &mut r1);
            buf.sample_into(n, &mut r2, &mut reused);
            assert_eq!(fresh.states, reused.states);
            assert_eq!(fresh.actions, reused.actions);
            assert_eq!(fresh.next_states, reused.next_states);
            assert_eq!(fresh.rewards, reused.rewards);
            assert_eq!(fresh.terminated, reused.terminated);
        }
    }
}
