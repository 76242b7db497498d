//! The replay buffer: a ring of transitions (f32, the networks' scaled states), one 32-byte
//! row each, uniform minibatch sampling. Serialisable so checkpoints keep it.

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

/// One stored transition: `[state 2, action 2, reward, next_state 2, terminated (0/1)]`, one
/// per 32-byte line half, so a random minibatch row costs one cache miss (not one per field).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(32))]
struct Row([f32; 8]);

const STATE: usize = 0;
const ACTION: usize = 2;
const REWARD: usize = 4;
const NEXT_STATE: usize = 5;
const TERMINATED: usize = 7;

impl Row {
    fn of(t: &Transition) -> Row {
        let [s0, s1] = t.state;
        let [a0, a1] = t.action;
        let [n0, n1] = t.next_state;
        Row([s0, s1, a0, a1, t.reward, n0, n1, t.terminated as u8 as f32])
    }

    fn pair(&self, at: usize) -> [f32; 2] {
        [self.0[at], self.0[at + 1]]
    }
}

/// The buffer; its encoding (checkpoints, replay segments) keeps the struct-of-arrays columns
/// it always had, whatever the layout in memory.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(try_from = "ReplayColumns")]
pub struct ReplayBuffer {
    capacity: usize,
    /// Next slot to write.
    head: usize,
    len: usize,
    /// Transitions ever pushed.
    pushed: u64,
    rows: Vec<Row>,
}

/// [`ReplayBuffer`] as it is encoded: one column per field.
#[derive(Serialize, Deserialize)]
struct ReplayColumns {
    capacity: usize,
    head: usize,
    len: usize,
    pushed: u64,
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_states: Vec<f32>,
    terminated: Vec<f32>,
}

/// Fields `at .. at + width` of every row, encoded as one flat sequence (a `Vec<f32>`'s
/// encoding).
struct Column<'a> {
    rows: &'a [Row],
    at: usize,
    width: usize,
}

impl Serialize for Column<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let mut seq = s.serialize_seq(Some(self.rows.len() * self.width))?;
        for r in self.rows {
            for v in &r.0[self.at..self.at + self.width] {
                seq.serialize_element(v)?;
            }
        }
        seq.end()
    }
}

impl Serialize for ReplayBuffer {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let column = |at, width| Column {
            rows: &self.rows,
            at,
            width,
        };
        let mut st = s.serialize_struct("ReplayColumns", 9)?;
        st.serialize_field("capacity", &self.capacity)?;
        st.serialize_field("head", &self.head)?;
        st.serialize_field("len", &self.len)?;
        st.serialize_field("pushed", &self.pushed)?;
        st.serialize_field("states", &column(STATE, 2))?;
        st.serialize_field("actions", &column(ACTION, 2))?;
        st.serialize_field("rewards", &column(REWARD, 1))?;
        st.serialize_field("next_states", &column(NEXT_STATE, 2))?;
        st.serialize_field("terminated", &column(TERMINATED, 1))?;
        st.end()
    }
}

impl TryFrom<ReplayColumns> for ReplayBuffer {
    type Error = String;

    fn try_from(c: ReplayColumns) -> Result<Self, String> {
        let n = c.rewards.len();
        if c.states.len() != 2 * n
            || c.actions.len() != 2 * n
            || c.next_states.len() != 2 * n
            || c.terminated.len() != n
        {
            return Err(format!(
                "replay columns of different lengths ({} rewards, {} states, {} actions, {} next states, {} terminated)",
                n,
                c.states.len() / 2,
                c.actions.len() / 2,
                c.next_states.len() / 2,
                c.terminated.len()
            ));
        }
        let (st, ac, ns) = (&c.states, &c.actions, &c.next_states);
        let rows = (0..n)
            .map(|i| {
                let (a, b) = (2 * i, 2 * i + 1);
                let (r, d) = (c.rewards[i], c.terminated[i]);
                Row([st[a], st[b], ac[a], ac[b], r, ns[a], ns[b], d])
            })
            .collect::<Vec<Row>>();
        advise_huge_pages(&rows);
        Ok(ReplayBuffer {
            capacity: c.capacity,
            head: c.head,
            len: c.len,
            pushed: c.pushed,
            rows,
        })
    }
}

impl ReplayBuffer {
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        ReplayBuffer {
            capacity,
            head: 0,
            len: 0,
            pushed: 0,
            rows: Vec::new(),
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
        let n = self.rows.len();
        self.capacity > 0
            && self.len <= self.capacity
            && n == self.len
            && self.head < self.capacity
            && self.head <= n
            && self.pushed >= self.len as u64
    }

    pub fn push(&mut self, t: &Transition) {
        let i = self.head;
        if self.len < self.capacity && i == self.rows.len() {
            // Grow lazily: a 1e6 buffer costs memory only as it fills.
            let before = self.rows.capacity();
            self.rows.push(Row::of(t));
            if self.rows.capacity() != before {
                advise_huge_pages(&self.rows);
            }
        } else {
            self.rows[i] = Row::of(t);
        }
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.pushed += 1;
    }

    pub fn get(&self, i: usize) -> Transition {
        let r = &self.rows[i];
        Transition {
            state: r.pair(STATE),
            action: r.pair(ACTION),
            reward: r.0[REWARD],
            next_state: r.pair(NEXT_STATE),
            terminated: r.0[TERMINATED] != 0.0,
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

    /// One uniform row index, as every sample draws it.
    #[inline]
    fn draw(&self, rng: &mut impl Rng) -> usize {
        rng.random_range(0..self.len)
    }

    /// Draws the next minibatch's generator words from a copy of `rng` (`rng` is untouched)
    /// into `ahead` and asks the CPU to bring in the rows they pick: called before an update,
    /// the update's time hides the next batch's cache misses, and the next
    /// [`ReplayBuffer::sample_ahead`] uses the words instead of drawing them again. The words
    /// do not depend on the buffer, so rows pushed in between change only which lines were
    /// worth fetching.
    pub fn draw_ahead<R: Rng + Clone>(&self, batch: usize, rng: &R, ahead: &mut Option<Ahead<R>>) {
        let Some(len) = self.len_u32() else {
            *ahead = None;
            return;
        };
        let a = ahead.get_or_insert_with(|| Ahead {
            from: rng.clone(),
            to: rng.clone(),
            words: Vec::new(),
            fresh: false,
        });
        a.from.clone_from(rng);
        a.to.clone_from(rng);
        a.words.clear();
        let Ahead { to, words, .. } = a;
        for _ in 0..batch {
            let i = index_from_words(len, || {
                let w = to.next_u32();
                words.push(w);
                w
            });
            prefetch(&self.rows[i]);
        }
        a.fresh = true;
    }

    /// [`ReplayBuffer::sample_into`] (the same draws from `rng`, the same batch, `rng` left
    /// where those draws leave it), from the words [`ReplayBuffer::draw_ahead`] drew when
    /// `rng` has not moved since; else by drawing.
    pub fn sample_ahead<R: Rng + Clone + PartialEq>(
        &self,
        batch: usize,
        rng: &mut R,
        out: &mut Batch,
        ahead: &mut Option<Ahead<R>>,
    ) {
        let (Some(len), Some(a)) = (self.len_u32(), ahead.as_mut()) else {
            return self.sample_into(batch, rng, out);
        };
        if !a.fresh || a.from != *rng {
            return self.sample_into(batch, rng, out);
        }
        a.fresh = false;
        shape(out, batch);
        let Ahead { to, words, .. } = a;
        let mut used = 0;
        for j in 0..batch {
            // the words drawn ahead, then (a different batch size, or a longer buffer needing
            // more second words) more from where they end
            let i = index_from_words(len, || {
                if used == words.len() {
                    words.push(to.next_u32());
                }
                used += 1;
                words[used - 1]
            });
            self.copy_row(i, j, out);
        }
        if used == words.len() {
            std::mem::swap(rng, to);
        } else {
            // fewer words than drawn ahead: the generator after `used` of them
            rng.clone_from(&a.from);
            for _ in 0..used {
                rng.next_u32();
            }
        }
    }

    /// The length as the `u32` range [`index_from_words`] draws in, if it is one (not empty).
    fn len_u32(&self) -> Option<u32> {
        u32::try_from(self.len).ok().filter(|&n| n > 0)
    }

    /// Row `i` into column `j` of `out`.
    #[inline]
    fn copy_row(&self, i: usize, j: usize, out: &mut Batch) {
        let r = &self.rows[i];
        out.states.as_mut_slice()[2 * j..2 * j + 2].copy_from_slice(&r.0[STATE..STATE + 2]);
        out.actions.as_mut_slice()[2 * j..2 * j + 2].copy_from_slice(&r.0[ACTION..ACTION + 2]);
        out.next_states.as_mut_slice()[2 * j..2 * j + 2]
            .copy_from_slice(&r.0[NEXT_STATE..NEXT_STATE + 2]);
        out.rewards[j] = r.0[REWARD];
        out.terminated[j] = r.0[TERMINATED];
    }

    /// [`ReplayBuffer::sample`] into a reused batch (resized if its size differs): the same
    /// draws from `rng` and the same result.
    pub fn sample_into(&self, batch: usize, rng: &mut impl Rng, out: &mut Batch) {
        assert!(!self.is_empty(), "sampling an empty replay buffer");
        shape(out, batch);
        // In chunks: draw the chunk's indices (the same draws in the same order), prefetch
        // the line of each, then copy. A large buffer's random rows are cache misses; copying
        // while drawing left them one after another.
        const CHUNK: usize = 64;
        let mut rows = [0usize; CHUNK];
        for start in (0..batch).step_by(CHUNK) {
            let rows = &mut rows[..CHUNK.min(batch - start)];
            for i in rows.iter_mut() {
                *i = self.draw(rng);
                prefetch(&self.rows[*i]);
            }
            for (k, &i) in rows.iter().enumerate() {
                self.copy_row(i, start + k, out);
            }
        }
    }
}

/// The next minibatch's generator words, drawn ahead by [`ReplayBuffer::draw_ahead`] for
/// [`ReplayBuffer::sample_ahead`].
#[derive(Clone, Debug)]
pub struct Ahead<R> {
    /// The generator as it was when the words were drawn (one moved since is noticed).
    from: R,
    /// `from` after the words.
    to: R,
    words: Vec<u32>,
    /// The words are unused.
    fresh: bool,
}

/// `out` resized to `batch` columns where its size differs (every element is then written).
fn shape(out: &mut Batch, batch: usize) {
    for m in [&mut out.states, &mut out.actions, &mut out.next_states] {
        if m.ncols() != batch {
            *m = DMatrix::zeros(2, batch);
        }
    }
    out.rewards.resize(batch, 0.0);
    out.terminated.resize(batch, 0.0);
}

/// A uniform index below `len` from successive generator words `next()`, as
/// `rng.random_range(0..len)` draws a `usize` below 2^32 (rand 0.9's `UniformUsize` by way of
/// `UniformInt<u32>::sample_single_inclusive`, Canon's method): the high half of
/// `word * len`, plus the carry of the next word's high half when the low half is within `len`
/// of overflowing. Tested against `random_range`, so a change in rand shows there.
#[inline]
fn index_from_words(len: u32, mut next: impl FnMut() -> u32) -> usize {
    let wmul = |w: u32| {
        let p = u64::from(w) * u64::from(len);
        ((p >> 32) as u32, p as u32)
    };
    let (mut hi, lo) = wmul(next());
    if lo > len.wrapping_neg() {
        let (more, _) = wmul(next());
        hi += u32::from(lo.checked_add(more).is_none());
    }
    hi as usize
}

/// Asks the kernel to back the rows' allocation with 2 MiB pages where it can (a hint, no
/// effect on results; `transparent_hugepage` must be `madvise` or `always`): a full 1e6 buffer
/// spans 8,000 4 KiB pages, more than the TLB holds, so each random minibatch row would miss
/// the TLB as well as the cache.
fn advise_huge_pages(rows: &Vec<Row>) {
    #[cfg(target_os = "linux")]
    {
        const PAGE: usize = 4096;
        let bytes = rows.capacity() * std::mem::size_of::<Row>();
        if bytes < 2 << 20 {
            return;
        }
        let start = rows.as_ptr() as usize;
        let aligned = start.next_multiple_of(PAGE);
        let len = (start + bytes).saturating_sub(aligned) / PAGE * PAGE;
        // SAFETY: the range lies inside the vector's own allocation; MADV_HUGEPAGE changes no
        // contents and cannot fault.
        unsafe { libc::madvise(aligned as *mut libc::c_void, len, libc::MADV_HUGEPAGE) };
    }
    #[cfg(not(target_os = "linux"))]
    let _ = rows;
}

/// Asks the CPU to bring `row`'s line into cache (a hint; no effect on results).
#[inline]
fn prefetch(row: &Row) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // SAFETY: a prefetch never faults and has no effect on memory; the pointer is a live
        // row anyway (SSE is in the x86_64 baseline).
        unsafe { _mm_prefetch::<_MM_HINT_T0>(row as *const Row as *const i8) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = row;
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{RngCore, SeedableRng};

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

    /// [`index_from_words`] gives `random_range`'s draws and consumes the same words, for
    /// lengths where the second word is rare and where it is most draws (3e9, near 2^32).
    #[test]
    fn index_from_words_draws_as_random_range() {
        use rand_chacha::ChaCha8Rng;
        for len in [
            1u32,
            2,
            3,
            7,
            1000,
            100_000,
            1 << 31,
            (1 << 31) + 1,
            3_000_000_000,
        ]
        .into_iter()
        .chain([u32::MAX - 1, u32::MAX])
        {
            let mut a = ChaCha8Rng::seed_from_u64(len as u64);
            let mut b = a.clone();
            let mut words = 0;
            for k in 0..5000 {
                let want = a.random_range(0..len as usize);
                let got = index_from_words(len, || {
                    words += 1;
                    b.next_u32()
                });
                assert_eq!(got, want, "len {len}, draw {k}");
            }
            assert!(a == b, "len {len}: the generators differ after the draws");
            if len >= 3_000_000_000 {
                assert!(words > 7000, "len {len}: only {words} words");
            }
        }
    }

    /// `sample_ahead` after `draw_ahead` gives `sample_into`'s batch and leaves the generator
    /// where `sample_into` does: with nothing in between, rows pushed in between (the length,
    /// which the draws depend on, changes; the ring wraps), another batch size, the generator
    /// moved in between, and no fresh draws at all.
    #[test]
    fn sample_ahead_gives_the_batch_and_generator_of_sample_into() {
        use rand_chacha::ChaCha8Rng;
        let mut buf = ReplayBuffer::new(600);
        for k in 0..500 {
            buf.push(&t(k as f32));
        }
        let mut plain = ChaCha8Rng::seed_from_u64(11);
        let mut fast = plain.clone();
        let (mut want, mut got) = (buf.sample(64, &mut plain), buf.sample(64, &mut fast));
        let mut ahead = None;
        for round in 0..60 {
            let n = [64usize, 64, 10, 100, 1][round % 5];
            if round % 7 != 3 {
                buf.draw_ahead(64, &fast, &mut ahead);
            }
            match round % 4 {
                1 => {
                    for k in 0..10 {
                        buf.push(&t((1000 + 10 * round + k) as f32));
                    }
                }
                2 if round % 3 == 0 => {
                    plain.next_u32();
                    fast.next_u32();
                }
                _ => {}
            }
            buf.sample_into(n, &mut plain, &mut want);
            buf.sample_ahead(n, &mut fast, &mut got, &mut ahead);
            assert_eq!(got.states, want.states, "round {round}");
            assert_eq!(got.actions, want.actions, "round {round}");
            assert_eq!(got.next_states, want.next_states, "round {round}");
            assert_eq!(got.rewards, want.rewards, "round {round}");
            assert_eq!(got.terminated, want.terminated, "round {round}");
            assert!(fast == plain, "round {round}: the generators differ");
        }
        assert_eq!(buf.len(), 600, "the ring did not wrap");
    }

    /// The encoding is the column layout's (so checkpoints and replay segments written before
    /// the rows kept their format), it decodes to the same buffer, and columns of different
    /// lengths are refused with a message.
    #[test]
    fn encodes_as_its_columns_and_decodes_back() {
        let mut buf = ReplayBuffer::new(5);
        for k in 0..7 {
            buf.push(&t(k as f32));
        }
        let rows: Vec<Transition> = (0..5).map(|i| buf.get(i)).collect();
        let mut columns = ReplayColumns {
            capacity: 5,
            head: 2,
            len: 5,
            pushed: 7,
            states: rows.iter().flat_map(|t| t.state).collect(),
            actions: rows.iter().flat_map(|t| t.action).collect(),
            rewards: rows.iter().map(|t| t.reward).collect(),
            next_states: rows.iter().flat_map(|t| t.next_state).collect(),
            terminated: rows.iter().map(|t| t.terminated as u8 as f32).collect(),
        };
        let bytes = crate::files::encode("replay-test", 1, &buf).unwrap();
        assert_eq!(
            bytes,
            crate::files::encode("replay-test", 1, &columns).unwrap()
        );
        let back: ReplayBuffer = crate::files::decode(&bytes, "replay-test", 1, "test").unwrap();
        assert_eq!(back, buf);
        assert!(back.is_consistent());
        columns.terminated.pop();
        let bytes = crate::files::encode("replay-test", 1, &columns).unwrap();
        let err =
            crate::files::decode::<ReplayBuffer>(&bytes, "replay-test", 1, "test").unwrap_err();
        assert!(format!("{err:#}").contains("different lengths"), "{err:#}");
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
