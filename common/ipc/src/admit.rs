//! Messages checked at the door: one validation function per message type, run on every
//! message a process takes from iceoryx2 before it is used. A message that fails is dropped,
//! counted per kind ([`dropped_messages`], written into the stats files) and logged once per
//! kind and reason; it never stops the process nor reaches the replay buffer.
//!
//! Two reasons: [`Refusal::OtherInstance`], a message of another fleet instance (two fleets of
//! one name: defence in depth behind the claim of common/ipc/src/claim.rs), and
//! [`Refusal::Invalid`], anything malformed (another schema or dimensions, a length out of
//! bounds, a non-finite float, a state outside the domain's box, an unknown method bit).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::Serialize;

use super::messages::*;

/// What a process receives, for the drop counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MsgKind {
    Experience,
    Policy,
    Control,
    Credit,
    Ack,
    PriorRequest,
    PriorResponse,
    PriorSwap,
    PriorSwapReply,
}

impl MsgKind {
    /// Every kind, in the order of the counters.
    pub const ALL: [MsgKind; 9] = [
        MsgKind::Experience,
        MsgKind::Policy,
        MsgKind::Control,
        MsgKind::Credit,
        MsgKind::Ack,
        MsgKind::PriorRequest,
        MsgKind::PriorResponse,
        MsgKind::PriorSwap,
        MsgKind::PriorSwapReply,
    ];

    /// The kind's key in the stats files.
    pub fn name(self) -> &'static str {
        match self {
            MsgKind::Experience => "experience",
            MsgKind::Policy => "policy",
            MsgKind::Control => "control",
            MsgKind::Credit => "credit",
            MsgKind::Ack => "ack",
            MsgKind::PriorRequest => "prior_request",
            MsgKind::PriorResponse => "prior_response",
            MsgKind::PriorSwap => "prior_swap",
            MsgKind::PriorSwapReply => "prior_swap_reply",
        }
    }
}

/// Why a message was dropped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// Sent by a process of another fleet instance (`MsgHeader::instance`).
    OtherInstance { theirs: u64, ours: u64 },
    /// Malformed; the text says what is wrong.
    Invalid(String),
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::OtherInstance { theirs, ours } => write!(
                f,
                "sent by fleet instance {theirs:016x}, this process belongs to instance {ours:016x} (another fleet of the same name)"
            ),
            Refusal::Invalid(why) => f.write_str(why),
        }
    }
}

type Verdict = Result<(), Refusal>;

fn invalid<T>(why: impl Into<String>) -> Result<T, Refusal> {
    Err(Refusal::Invalid(why.into()))
}

const KINDS: usize = MsgKind::ALL.len();
static OTHER_INSTANCE: [AtomicU64; KINDS] = [const { AtomicU64::new(0) }; KINDS];
static INVALID: [AtomicU64; KINDS] = [const { AtomicU64::new(0) }; KINDS];
static LOGGED_OTHER: [AtomicBool; KINDS] = [const { AtomicBool::new(false) }; KINDS];
static LOGGED_INVALID: [AtomicBool; KINDS] = [const { AtomicBool::new(false) }; KINDS];

fn index(kind: MsgKind) -> usize {
    MsgKind::ALL.iter().position(|&k| k == kind).unwrap_or(0)
}

/// Whether a received message of `kind` with `verdict` may be used: a refused one is counted
/// and, the first time for its kind and reason, logged.
pub fn admit(kind: MsgKind, verdict: Verdict) -> bool {
    let Err(refusal) = verdict else {
        return true;
    };
    let i = index(kind);
    let (count, logged) = match refusal {
        Refusal::OtherInstance { .. } => (&OTHER_INSTANCE[i], &LOGGED_OTHER[i]),
        Refusal::Invalid(_) => (&INVALID[i], &LOGGED_INVALID[i]),
    };
    count.fetch_add(1, Ordering::Relaxed);
    if !logged.swap(true, Ordering::Relaxed) {
        tracing::warn!(
            "dropped a {} message: {refusal} (further ones of this kind are only counted, in the stats file's dropped_messages)",
            kind.name()
        );
    }
    false
}

/// The next pending message `receive` gives that `check` lets [`admit`] (the refused ones on
/// the way are dropped and counted), or None once none is pending; a failing `receive` is an
/// error naming `what` was received.
pub(crate) fn receive_admitted<T, E: std::fmt::Debug>(
    kind: MsgKind,
    what: &str,
    mut receive: impl FnMut() -> Result<Option<T>, E>,
    check: impl Fn(&T) -> Verdict,
) -> anyhow::Result<Option<T>> {
    loop {
        match receive() {
            Ok(Some(msg)) => {
                if admit(kind, check(&msg)) {
                    return Ok(Some(msg));
                }
            }
            Ok(None) => return Ok(None),
            Err(e) => anyhow::bail!("receiving {what} failed: {e:?}"),
        }
    }
}

/// Messages this process dropped, per reason and kind (every kind listed, zeros included).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct DroppedMessages {
    /// Of another fleet instance.
    pub other_instance: std::collections::BTreeMap<&'static str, u64>,
    /// Malformed.
    pub invalid: std::collections::BTreeMap<&'static str, u64>,
}

/// The drop counters of this process so far.
pub fn dropped_messages() -> DroppedMessages {
    let read = |counters: &[AtomicU64; KINDS]| {
        MsgKind::ALL
            .iter()
            .map(|&k| (k.name(), counters[index(k)].load(Ordering::Relaxed)))
            .collect()
    };
    DroppedMessages {
        other_instance: read(&OTHER_INSTANCE),
        invalid: read(&INVALID),
    }
}

/// The box `[lo, hi]^2` states must lie in (a little slack for f32 rounding).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateBox {
    pub lo: f64,
    pub hi: f64,
}

impl StateBox {
    /// The box of `domain`.
    pub fn of(domain: &crate::domain::Domain) -> Self {
        Self {
            lo: domain.lo,
            hi: domain.hi,
        }
    }

    fn contains(&self, p: impl IntoIterator<Item = f64>) -> bool {
        let slack = 1e-3 * (self.hi - self.lo).abs().max(1.0);
        p.into_iter()
            .all(|x| x.is_finite() && x >= self.lo - slack && x <= self.hi + slack)
    }
}

fn state_ok(b: Option<StateBox>, p: impl IntoIterator<Item = f64> + Clone) -> bool {
    match b {
        Some(b) => b.contains(p),
        None => p.into_iter().all(f64::is_finite),
    }
}

/// Schema, dimensions and instance of a received header.
pub fn check_header(h: &MsgHeader) -> Verdict {
    let ours = instance();
    if h.instance != ours && h.instance != 0 && ours != 0 {
        return Err(Refusal::OtherInstance {
            theirs: h.instance,
            ours,
        });
    }
    h.check("message")
        .map_err(|e| Refusal::Invalid(format!("{e:#}")))
}

fn flag01(name: &str, v: impl Into<u64>) -> Verdict {
    match v.into() {
        0 | 1 => Ok(()),
        v => invalid(format!("{name} is {v}, not 0 or 1")),
    }
}

fn finite(name: &str, v: f64) -> Verdict {
    if v.is_finite() {
        Ok(())
    } else {
        invalid(format!("{name} is {v}"))
    }
}

fn unit_action(a: &[f32]) -> bool {
    a.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x))
}

/// An [`Experience`] (states checked against `bounds` when given).
pub fn check_experience(m: &Experience, bounds: Option<StateBox>) -> Verdict {
    check_header(&m.header)?;
    if m.flags & !(FLAG_ACKED | FLAG_LAST) != 0 {
        return invalid(format!("unknown flag bits {:#x}", m.flags));
    }
    match m.kind {
        KIND_TRANSITIONS => {
            if m.count as usize > MAX_TRANSITIONS_PER_MSG {
                return invalid(format!(
                    "count {} exceeds MAX_TRANSITIONS_PER_MSG {MAX_TRANSITIONS_PER_MSG}",
                    m.count
                ));
            }
            for (i, t) in m.transitions[..m.count as usize].iter().enumerate() {
                let states = t.state.iter().chain(&t.next_state).map(|&x| x as f64);
                if !state_ok(bounds, states) {
                    return invalid(format!(
                        "transition {i}: a state is not finite or outside the domain's box"
                    ));
                }
                if !unit_action(&t.action) {
                    return invalid(format!("transition {i}: action outside [-1, 1]"));
                }
                finite("reward", t.reward as f64)?;
                flag01("terminated", t.terminated)?;
                flag01("truncated", t.truncated)?;
                flag01("explored", t.explored)?;
                if t.safety > 2 {
                    return invalid(format!("transition {i}: safety {} > 2", t.safety));
                }
            }
            Ok(())
        }
        KIND_EPISODE => {
            if m.count != 0 {
                return invalid(format!("an episode message with count {}", m.count));
            }
            let e = &m.episode;
            finite("episode return", e.ret)?;
            finite("episode wall_s", e.wall_s)?;
            finite("episode held_s", e.held_s)?;
            if !(0.0..=1.0).contains(&e.eps) {
                return invalid(format!("episode eps {} outside [0, 1]", e.eps));
            }
            flag01("reached_goal", e.reached_goal)?;
            if e.safety != e.collisions.wrapping_add(e.pothole_visits) || e.explore_steps > e.length
            {
                return invalid("episode counts do not add up");
            }
            Ok(())
        }
        k => invalid(format!("unknown kind {k}")),
    }
}

/// A [`PolicyHeader`] and its parameters.
pub fn check_policy(h: &PolicyHeader, params: &[f32]) -> Verdict {
    check_header(&h.header)?;
    if h.param_count as usize != params.len() {
        return invalid(format!(
            "header says {} parameters but the message carries {}",
            h.param_count,
            params.len()
        ));
    }
    if MethodCode::decode(h.method).is_none() {
        return invalid(format!("unknown method code {:#x}", h.method));
    }
    flag01("stop", h.stop)?;
    flag01("lockstep", h.lockstep)?;
    for (name, v) in [("eps_start", h.eps_start), ("action_noise", h.action_noise)] {
        finite(name, v)?;
    }
    if !(0.0..=1.0).contains(&h.eps_start) || h.action_noise < 0.0 {
        return invalid("eps_start outside [0, 1] or a negative action_noise");
    }
    if !params.iter().all(|p| p.is_finite()) {
        return invalid("non-finite parameters");
    }
    Ok(())
}

/// A [`Control`].
pub fn check_control(c: &Control) -> Verdict {
    check_header(&c.header)?;
    flag01("stop", c.stop)
}

/// A credit table.
pub fn check_credit(h: &CreditHeader, table: &[Credit]) -> Verdict {
    check_header(&h.header)?;
    if h.count as usize != table.len() || table.len() > super::MAX_ACTORS {
        return invalid(format!(
            "header says {} entries, the message carries {}",
            h.count,
            table.len()
        ));
    }
    Ok(())
}

/// An [`Ack`].
pub fn check_ack(a: &Ack) -> Verdict {
    check_header(&a.header)?;
    if a.durable_seq > a.next_seq {
        return invalid(format!(
            "durable_seq {} beyond next_seq {}",
            a.durable_seq, a.next_seq
        ));
    }
    Ok(())
}

/// A [`PriorRequest`] (states and goal checked against `bounds` when given).
pub fn check_prior_request(r: &PriorRequest, bounds: Option<StateBox>) -> Verdict {
    check_header(&r.header)?;
    let n = r.count as usize;
    if n == 0 || n > MAX_PRIOR_BATCH {
        return invalid(format!("count {} is not in 1..={MAX_PRIOR_BATCH}", r.count));
    }
    flag01("has_goal", r.has_goal)?;
    if r.has_goal == 1 && !state_ok(bounds, r.goal) {
        return invalid("the goal is not finite or outside the domain's box");
    }
    if let Some(i) = r.states[..n].iter().position(|s| !state_ok(bounds, *s)) {
        return invalid(format!(
            "state {i} is not finite or outside the domain's box"
        ));
    }
    Ok(())
}

/// A [`PriorResponse`] to a request of `n` states with id `request_id`.
pub fn check_prior_response(r: &PriorResponse, request_id: u64, n: usize) -> Verdict {
    check_header(&r.header)?;
    if r.request_id != request_id || r.count as usize != n || n > MAX_PRIOR_BATCH {
        return invalid(format!(
            "response {} with {} actions does not answer request {request_id} of {n} states",
            r.request_id, r.count
        ));
    }
    flag01("goal_conditioned", r.goal_conditioned)?;
    // (Finite is enough: the environment clips every action it executes.)
    if !r.actions[..n].iter().flatten().all(|a| a.is_finite()) {
        return invalid("an action is not finite");
    }
    Ok(())
}

/// The UTF-8 text of `bytes[..len]`, if `len` is in `1..=bytes.len()` (`0..` when `empty_ok`).
pub fn text_field(bytes: &[u8], len: u32, empty_ok: bool) -> Result<&str, Refusal> {
    let len = len as usize;
    if len > bytes.len() || (len == 0 && !empty_ok) {
        return invalid(format!("text length {len} not in 1..={}", bytes.len()));
    }
    std::str::from_utf8(&bytes[..len]).or_else(|_| invalid("text is not UTF-8"))
}

/// A [`PriorSwap`]; returns its path.
pub fn check_prior_swap(s: &PriorSwap) -> Result<&str, Refusal> {
    check_header(&s.header)?;
    text_field(&s.path, s.path_len, false)
}

/// A [`PriorSwapReply`]; returns its message.
pub fn check_prior_swap_reply(r: &PriorSwapReply) -> Result<&str, Refusal> {
    check_header(&r.header)?;
    flag01("accepted", r.accepted)?;
    text_field(&r.message, r.message_len, true)
}

#[cfg(test)]
mod tests {
    //! Every receive path's validation and decoding fed random and mutated payloads: no panic,
    //! and whatever is admitted holds what the users of the message rely on.

    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, RngCore, SeedableRng};

    /// Cases per message type (issue 29: at least 100,000).
    const CASES: u32 = 100_000;

    const BOX: StateBox = StateBox { lo: 0.0, hi: 56.0 };

    /// A payload of `T`: random bytes (`random`), or `valid` with `flips` bytes overwritten.
    fn payload<T: Copy>(
        seed: u64,
        random: bool,
        valid: impl Fn(&mut rand::rngs::StdRng) -> T,
        flips: &[(usize, u8)],
    ) -> T {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut value = valid(&mut rng);
        let size = std::mem::size_of::<T>();
        // SAFETY: every message type is plain old data (integers, floats and arrays of them,
        // `#[repr(C)]`): any bytes are a valid value, and `value` is `size` bytes.
        let bytes =
            unsafe { std::slice::from_raw_parts_mut(&mut value as *mut T as *mut u8, size) };
        if random {
            rng.fill_bytes(bytes);
        }
        for &(at, b) in flips {
            bytes[at % size] = b;
        }
        value
    }

    fn header() -> MsgHeader {
        MsgHeader::current()
    }

    fn point(rng: &mut impl Rng) -> [f64; 2] {
        [rng.random_range(0.0..56.0), rng.random_range(0.0..56.0)]
    }

    fn experience(rng: &mut rand::rngs::StdRng) -> Experience {
        let mut m = Experience {
            header: header(),
            actor: rng.random_range(0..4),
            incarnation: 1,
            seq: rng.random_range(0..100),
            kind: rng.random_range(0..2),
            count: 0,
            flags: rng.random_range(0..4),
            _pad: 0,
            resend_from: 0,
            steps_produced: 0,
            episodes_begun: 0,
            transitions: [Transition::default(); MAX_TRANSITIONS_PER_MSG],
            episode: Episode {
                length: 10,
                eps: 0.5,
                ..Episode::default()
            },
        };
        if m.kind == KIND_TRANSITIONS {
            m.count = rng.random_range(0..=MAX_TRANSITIONS_PER_MSG as u32);
            for t in &mut m.transitions[..m.count as usize] {
                let (s, n) = (point(rng), point(rng));
                t.state = [s[0] as f32, s[1] as f32];
                t.next_state = [n[0] as f32, n[1] as f32];
                t.action = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
                t.reward = rng.random_range(-10.0..0.0);
            }
        }
        m
    }

    fn policy(rng: &mut rand::rngs::StdRng) -> (PolicyHeader, [f32; 8]) {
        let mut params = [0f32; 8];
        for p in &mut params {
            *p = rng.random_range(-1.0..1.0);
        }
        let h = PolicyHeader {
            param_count: params.len() as u32,
            method: rng.random_range(0..2),
            eps_start: 0.6,
            ..PolicyHeader::default()
        };
        (h, params)
    }

    fn prior_request(rng: &mut rand::rngs::StdRng) -> PriorRequest {
        let count = rng.random_range(1..=MAX_PRIOR_BATCH);
        let mut r = PriorRequest {
            header: header(),
            actor: 0,
            count: count as u32,
            request_id: 9,
            polls_until_ns: 0,
            has_goal: rng.random_range(0..2),
            _goal_pad: 0,
            goal: point(rng),
            states: [[0.0; STATE_DIM]; MAX_PRIOR_BATCH],
            seeds: [0; MAX_PRIOR_BATCH],
        };
        for s in &mut r.states[..count] {
            *s = point(rng);
        }
        r
    }

    fn prior_response(rng: &mut rand::rngs::StdRng) -> PriorResponse {
        let count = rng.random_range(1..=MAX_PRIOR_BATCH);
        let mut r = PriorResponse {
            header: header(),
            count: count as u32,
            _pad: 0,
            request_id: 9,
            domain_fingerprint: 1,
            model_version: 1,
            polls_until_ns: 0,
            goal_conditioned: 0,
            _goal_pad: 0,
            actions: [[0.0; ACTION_DIM]; MAX_PRIOR_BATCH],
        };
        for a in &mut r.actions[..count] {
            *a = [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)];
        }
        r
    }

    fn swap(rng: &mut rand::rngs::StdRng) -> PriorSwap {
        let mut s = PriorSwap {
            header: header(),
            path_len: rng.random_range(1..=20),
            _pad: 0,
            path: [0; MAX_SWAP_PATH],
        };
        s.path[..20].copy_from_slice(b"/tmp/some/prior.bin.");
        s
    }

    fn swap_reply(rng: &mut rand::rngs::StdRng) -> PriorSwapReply {
        let mut r = PriorSwapReply {
            header: header(),
            accepted: rng.random_range(0..2),
            message_len: rng.random_range(0..=9),
            serving_version: 2,
            message: [0; MAX_SWAP_MESSAGE],
        };
        r.message[..9].copy_from_slice("refusé: x".as_bytes()[..9].try_into().unwrap());
        r
    }

    fn in_box(p: impl IntoIterator<Item = f64>) -> bool {
        p.into_iter()
            .all(|x| x.is_finite() && (-0.1..=56.1).contains(&x))
    }

    fn config() -> ProptestConfig {
        ProptestConfig {
            cases: CASES,
            failure_persistence: None,
            ..ProptestConfig::default()
        }
    }

    fn flips() -> impl Strategy<Value = Vec<(usize, u8)>> {
        proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6)
    }

    proptest! {
        #![proptest_config(config())]

        #[test]
        fn experience_payloads(seed: u64, random: bool, flips in flips()) {
            let m = payload(seed, random, experience, &flips);
            if admit(MsgKind::Experience, check_experience(&m, Some(BOX))) {
                // what the learner does with it: its transitions into the replay buffer, its
                // episode into episodes.csv
                for t in m.transitions() {
                    prop_assert!(in_box(t.state.iter().chain(&t.next_state).map(|&x| x as f64)));
                    prop_assert!(t.action.iter().all(|a| (-1.0..=1.0).contains(a)));
                    prop_assert!(t.reward.is_finite());
                }
                if let Some(e) = m.episode() {
                    prop_assert!(e.ret.is_finite() && (0.0..=1.0).contains(&e.eps));
                }
                prop_assert!(m.kind == KIND_TRANSITIONS || m.kind == KIND_EPISODE);
            }
            // without a box, finite states are enough
            let _ = check_experience(&m, None);
        }

        #[test]
        fn policy_payloads(seed: u64, random: bool, flips in flips(), len in 0usize..10) {
            let (h, params) = payload(seed, random, policy, &flips);
            let params = &params[..len.min(params.len())];
            if admit(MsgKind::Policy, check_policy(&h, params)) {
                prop_assert_eq!(h.param_count as usize, params.len());
                prop_assert!(params.iter().all(|p| p.is_finite()));
                prop_assert!(MethodCode::decode(h.method).is_some());
            }
        }

        #[test]
        fn control_payloads(seed: u64, random: bool, flips in flips()) {
            let c = payload(seed, random, |_| Control { header: header(), stop: 1, _pad: 0 }, &flips);
            if admit(MsgKind::Control, check_control(&c)) {
                prop_assert!(c.stop <= 1);
            }
        }

        #[test]
        fn credit_payloads(seed: u64, random: bool, flips in flips(), len in 0usize..4) {
            let (h, table) = payload(
                seed,
                random,
                |_| (CreditHeader { count: 3, ..CreditHeader::default() }, [Credit::default(); 3]),
                &flips,
            );
            let table = &table[..len.min(3)];
            if admit(MsgKind::Credit, check_credit(&h, table)) {
                prop_assert_eq!(h.count as usize, table.len());
            }
        }

        #[test]
        fn ack_payloads(seed: u64, random: bool, flips in flips()) {
            let a = payload(
                seed,
                random,
                |rng| Ack {
                    header: header(),
                    actor: 1,
                    incarnation: 1,
                    next_seq: 10,
                    durable_seq: rng.random_range(0..=10),
                    epoch: 3,
                    _pad: 0,
                },
                &flips,
            );
            if admit(MsgKind::Ack, check_ack(&a)) {
                prop_assert!(a.durable_seq <= a.next_seq);
            }
        }

        #[test]
        fn prior_request_payloads(seed: u64, random: bool, flips in flips()) {
            let r = payload(seed, random, prior_request, &flips);
            if admit(MsgKind::PriorRequest, check_prior_request(&r, Some(BOX))) {
                // what the prior samples at
                let n = r.count as usize;
                prop_assert!((1..=MAX_PRIOR_BATCH).contains(&n));
                prop_assert!(r.states[..n].iter().all(|s| in_box(*s)));
                prop_assert!(r.has_goal == 0 || in_box(r.goal));
            }
        }

        #[test]
        fn prior_response_payloads(seed: u64, random: bool, flips in flips(), n in 0usize..300) {
            let r = payload(seed, random, prior_response, &flips);
            let n = if n < 257 { r.count as usize } else { n };
            if admit(MsgKind::PriorResponse, check_prior_response(&r, 9, n)) {
                prop_assert!(r.actions[..n].iter().flatten().all(|a| a.is_finite()));
            }
        }

        #[test]
        fn prior_swap_payloads(seed: u64, random: bool, flips in flips()) {
            let s = payload(seed, random, swap, &flips);
            let admitted = check_prior_swap(&s);
            if let Ok(path) = admitted {
                prop_assert!(!path.is_empty() && path.len() <= MAX_SWAP_PATH);
            } else {
                admit(MsgKind::PriorSwap, admitted.map(|_| ()));
            }
        }

        #[test]
        fn prior_swap_reply_payloads(seed: u64, random: bool, flips in flips()) {
            let r = payload(seed, random, swap_reply, &flips);
            match check_prior_swap_reply(&r) {
                Ok(message) => prop_assert!(message.len() <= MAX_SWAP_MESSAGE && r.accepted <= 1),
                Err(e) => prop_assert!(!admit(MsgKind::PriorSwapReply, Err(e))),
            }
        }
    }

    #[test]
    fn valid_messages_are_admitted_and_each_kind_of_damage_is_named() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mut m = experience(&mut rng);
        m.kind = KIND_TRANSITIONS;
        m.count = 1;
        m.transitions[0] = Transition {
            state: [10.0, 28.0],
            next_state: [11.0, 28.0],
            action: [0.5, 0.0],
            ..Transition::default()
        };
        assert_eq!(check_experience(&m, Some(BOX)), Ok(()));
        let named = |m: &Experience, needle: &str| {
            let e = check_experience(m, Some(BOX)).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        };
        let mut bad = m;
        bad.transitions[0].state[0] = 1e9;
        named(&bad, "outside the domain's box");
        let mut bad = m;
        bad.transitions[0].reward = f32::NAN;
        named(&bad, "reward is NaN");
        let mut bad = m;
        bad.count = 65;
        named(&bad, "exceeds MAX_TRANSITIONS_PER_MSG");
        let mut bad = m;
        bad.header.schema += 1;
        named(&bad, "schema");
        let mut bad = m;
        bad.kind = 7;
        named(&bad, "unknown kind 7");
        let (mut h, params) = policy(&mut rng);
        assert_eq!(check_policy(&h, &params), Ok(()));
        h.method = 0x400;
        assert!(check_policy(&h, &params)
            .unwrap_err()
            .to_string()
            .contains("unknown method code 0x400"));
    }
}
