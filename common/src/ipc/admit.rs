//! Messages checked at the door: one validation function per message type, run on every
//! message a process takes from iceoryx2 before it is used. A message that fails is dropped,
//! counted per kind ([`dropped_messages`], written into the stats files) and logged once per
//! kind and reason; it never stops the process nor reaches the replay buffer.
//!
//! Two reasons: [`Refusal::OtherInstance`], a message of another fleet instance (two fleets of
//! one name: defence in depth behind the claim of common/src/ipc/claim.rs), and
//! [`Refusal::Invalid`], anything malformed (another schema or dimensions, a length out of
//! bounds, a non-finite float, a state outside the domain's box, an unknown method bit).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::Serialize;

use super::messages::*;
use crate::explore::decode_method_code;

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
    if decode_method_code(h.method).is_none() {
        return invalid(format!("unknown method code {:#x}", h.method));
    }
    flag01("stop", h.stop)?;
    flag01("lockstep", h.lockstep)?;
    finite("eps", h.eps as f64)?;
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
    if !r.actions[..n].iter().all(|a| unit_action(a)) {
        return invalid("an action is not finite or outside [-1, 1]");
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
