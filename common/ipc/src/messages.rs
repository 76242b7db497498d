//! The wire contract: every `#[repr(C)]` message type, its header and its limits.
//! A layout change must bump [`SCHEMA_VERSION`].

use std::fmt::Debug;

use anyhow::{bail, Result};
use iceoryx2::prelude::ZeroCopySend;

// ---------------------------------------------------------------------------------------------
// Message header and message types
// ---------------------------------------------------------------------------------------------

use crate::explore::Method;
pub use crate::train::{Episode, Transition};

/// [`PolicyHeader::method`]: a bit field. Bits 0-7 are the exploration method
/// ([`METHOD_DDPG`], [`METHOD_CAP`]); the flags above them say how it explores.
pub const METHOD_DDPG: u32 = 0;
/// See [`METHOD_DDPG`].
pub const METHOD_CAP: u32 = 1;
/// The exploratory actions are shielded (`--shield`).
pub const METHOD_SHIELD_BIT: u32 = 0x100;
/// The prior is asked toward the target task's goal (`--prior-goal`, a goal-conditioned
/// prior beyond the method): the actors send the goal.
pub const METHOD_PRIOR_GOAL_BIT: u32 = 0x200;

/// What a [`PolicyHeader::method`] code says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodCode {
    pub method: Method,
    pub shield: bool,
    pub prior_goal: bool,
}

impl MethodCode {
    /// The code's bits.
    pub fn encode(self) -> u32 {
        let base = match self.method {
            Method::Ddpg => METHOD_DDPG,
            Method::Cap => METHOD_CAP,
        };
        let flag = |on: bool, bit: u32| if on { bit } else { 0 };
        base | flag(self.shield, METHOD_SHIELD_BIT) | flag(self.prior_goal, METHOD_PRIOR_GOAL_BIT)
    }

    /// The inverse of [`MethodCode::encode`], or `None` for an unknown method or bit.
    pub fn decode(code: u32) -> Option<Self> {
        let method = match code & !(METHOD_SHIELD_BIT | METHOD_PRIOR_GOAL_BIT) {
            METHOD_DDPG => Method::Ddpg,
            METHOD_CAP => Method::Cap,
            _ => return None,
        };
        Some(Self {
            method,
            shield: code & METHOD_SHIELD_BIT != 0,
            prior_goal: code & METHOD_PRIOR_GOAL_BIT != 0,
        })
    }
}

/// Version of every message layout below; bump it whenever any of them changes.
pub const SCHEMA_VERSION: u32 = 12;
pub use crate::domain::{ACTION_DIM, STATE_DIM};

/// This process's fleet instance (see [`MsgHeader::instance`]; 0 until set).
static INSTANCE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// The fleet instance this process stamps on its messages and accepts (0: none known).
pub fn instance() -> u64 {
    INSTANCE.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sets this process's fleet instance (the learner's claim does).
pub fn set_instance(id: u64) {
    INSTANCE.store(id, std::sync::atomic::Ordering::Relaxed)
}

/// Sets this process's fleet instance to `id` only if it has none yet ([`super::open_node`]
/// does): one compare-and-swap, so a node opened on another thread cannot overwrite an
/// instance set meanwhile.
pub fn adopt_instance_if_unset(id: u64) {
    use std::sync::atomic::Ordering;
    let _ = INSTANCE.compare_exchange(0, id, Ordering::Relaxed, Ordering::Relaxed);
}

/// First field of every message: what the sender was built for.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("mdnp::MsgHeader")]
pub struct MsgHeader {
    /// [`SCHEMA_VERSION`] of the sender.
    pub schema: u32,
    /// [`STATE_DIM`] of the sender.
    pub state_dim: u32,
    /// [`ACTION_DIM`] of the sender.
    pub action_dim: u32,
    /// Zero; room for a later field without changing the layout.
    pub _reserved: u32,
    /// The fleet instance of the sender ([`instance`]): a receiver drops and counts a message
    /// of another instance (common/ipc/src/admit.rs). 0: a process that knows no instance.
    pub instance: u64,
}

impl MsgHeader {
    /// The header this build writes.
    pub fn current() -> Self {
        Self {
            schema: SCHEMA_VERSION,
            state_dim: STATE_DIM as u32,
            action_dim: ACTION_DIM as u32,
            _reserved: 0,
            instance: instance(),
        }
    }

    /// Refuses a message written by a build with another schema or other dimensions; `what`
    /// names the message (e.g. "experience from actor 3").
    pub fn check(&self, what: &str) -> Result<()> {
        if self.schema != SCHEMA_VERSION {
            bail!(
                "{what}: peer speaks schema {}, this build speaks {}: rebuild all components from the same commit",
                self.schema,
                SCHEMA_VERSION
            );
        }
        if self.state_dim != STATE_DIM as u32 || self.action_dim != ACTION_DIM as u32 {
            bail!(
                "{what}: peer was built for state_dim {} and action_dim {}, this build for state_dim {} and action_dim {}: rebuild all components from the same commit",
                self.state_dim,
                self.action_dim,
                STATE_DIM,
                ACTION_DIM
            );
        }
        Ok(())
    }
}

/// Most states one prior request can carry.
pub const MAX_PRIOR_BATCH: usize = 256;

/// Actor -> prior: sample one action for each of `count` states.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("mdnp::PriorRequest")]
pub struct PriorRequest {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// Id of the requesting actor: the prior notifies `F/actor/{actor}/wake` after responding.
    pub actor: u32,
    /// Number of valid entries in `states` and `seeds` (1..=MAX_PRIOR_BATCH).
    pub count: u32,
    /// Client-chosen id echoed in the response (per client, increasing).
    pub request_id: u64,
    /// The client polls for its response at least once at or after this [`monotonic_ns`]
    /// time before it sleeps: a response sent well before it needs no wake-up notification
    /// (0: always notify).
    pub polls_until_ns: u64,
    /// 1 when `goal` is given: the actor asks a goal-conditioned prior toward its target
    /// task's goal (a prior of the other kind is refused by the actor, see
    /// `PriorResponse::goal_conditioned`); 0 without a goal.
    pub has_goal: u32,
    /// Zero.
    pub _goal_pad: u32,
    /// The goal (raw coordinates) when `has_goal` is 1, else zeros.
    pub goal: [f64; STATE_DIM],
    /// Raw (unscaled) states, in f64 as the environment holds them: the prior scales them with
    /// its model's own domain, exactly as `PriorModel::sample` does in solo runs.
    pub states: [[f64; STATE_DIM]; MAX_PRIOR_BATCH],
    /// One seed per state: a sample is a pure function of (model, state, seed).
    pub seeds: [u64; MAX_PRIOR_BATCH],
}

/// Prior -> actor: the sampled actions, in request order.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("mdnp::PriorResponse")]
pub struct PriorResponse {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// Number of valid entries in `actions` (equals the request's count).
    pub count: u32,
    /// Zero.
    pub _pad: u32,
    /// The request's `request_id`.
    pub request_id: u64,
    /// `Domain::environment_fingerprint` of the domain the serving model was trained for
    /// (its environment, whatever its task): an actor of another environment refuses the answer.
    pub domain_fingerprint: u64,
    /// `PriorModel::version` of the model that answered (it changes when `prior swap` swaps
    /// the served model).
    pub model_version: u64,
    /// The prior polls its request port at least once at or after this [`monotonic_ns`] time
    /// before it sleeps: a request sent well before it needs no wake-up notification.
    pub polls_until_ns: u64,
    /// 1 when the serving model is goal-conditioned: an actor that gave no goal refuses the
    /// answer, as one that gave a goal refuses a 0.
    pub goal_conditioned: u32,
    /// Zero.
    pub _goal_pad: u32,
    /// `PriorModel::sample` of each state: clipped to `[-1, 1]^2`, and exact in f32 (the
    /// model's f32 sample, clipped), so widening gives solo's f64 action bit for bit.
    pub actions: [[f32; ACTION_DIM]; MAX_PRIOR_BATCH],
}

/// Most transitions one [`Experience`] message carries.
pub const MAX_TRANSITIONS_PER_MSG: usize = 64;

/// `Experience::kind` of a batch of transitions.
pub const KIND_TRANSITIONS: u32 = 0;
/// `Experience::kind` of one episode's statistics.
pub const KIND_EPISODE: u32 = 1;
/// `Experience::flags` bit: the actor keeps the message until an [`Ack`] says a checkpoint holds
/// it, and resends what a learner did not take (a message dropped by a Zenoh tunnel, or lost
/// with a killed learner); the learner takes such an actor's messages strictly in order
/// ([`SeqTracker::observe_acked`]).
pub const FLAG_ACKED: u32 = 1;
/// `Experience::flags` bit: the incarnation is stopping (SIGTERM, scale down) and waits a
/// moment for a checkpoint to hold what it sent: the learner saves one soon.
pub const FLAG_LAST: u32 = 2;

/// One message kind for all actor->learner traffic so one sequence space detects any loss.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct Experience {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// Actor id (`--id`).
    pub actor: u32,
    /// Distinguishes restarts of the same actor id; a new incarnation restarts `seq` at 0.
    pub incarnation: u32,
    /// Per (actor, incarnation) message counter, 0, 1, 2, ... without gaps when nothing is lost.
    pub seq: u64,
    /// [`KIND_TRANSITIONS`] or [`KIND_EPISODE`].
    pub kind: u32,
    /// Valid entries in `transitions` (kind 0), 0 for kind 1.
    pub count: u32,
    /// [`FLAG_ACKED`] or 0.
    pub flags: u32,
    /// Zero.
    pub _pad: u32,
    /// With [`FLAG_ACKED`]: the lowest sequence number the actor can still resend (messages
    /// below it were acknowledged, possibly by an earlier learner); otherwise 0.
    pub resend_from: u64,
    /// Steps this incarnation had produced when the message was made (cumulative; the rate
    /// limiter counts credit from it, so a lost message does not leak credit).
    pub steps_produced: u64,
    /// Episodes this incarnation had begun when the message was made (cumulative; for eps).
    pub episodes_begun: u64,
    /// The transitions (kind 0); entries past `count` are zero.
    pub transitions: [Transition; MAX_TRANSITIONS_PER_MSG],
    /// The episode's statistics (kind 1); zero for kind 0.
    pub episode: Episode,
}

// SAFETY: `#[repr(C)]` and plain numbers only: the header, integers and the training core's
// `#[repr(C)]` Transition and Episode (train/records.rs), which the derive cannot check because
// they are defined in a crate without iceoryx2.
unsafe impl ZeroCopySend for Experience {
    unsafe fn type_name() -> &'static str {
        "mdnp::Experience"
    }
}

impl Experience {
    /// The valid transitions (empty for an episode message).
    pub fn transitions(&self) -> &[Transition] {
        if self.kind == KIND_TRANSITIONS {
            &self.transitions[..(self.count as usize).min(MAX_TRANSITIONS_PER_MSG)]
        } else {
            &[]
        }
    }

    /// The episode statistics of a kind-1 message.
    pub fn episode(&self) -> Option<&Episode> {
        (self.kind == KIND_EPISODE).then_some(&self.episode)
    }
}

/// User header of the policy message, whose payload is the actor network's flat `[f32]` params.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("mdnp::PolicyHeader")]
pub struct PolicyHeader {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// 1 when the run is over: actors finish and exit.
    pub stop: u32,
    /// Number of parameters in the payload slice (checked against the slice length).
    pub param_count: u32,
    /// Differs between learner processes: a resumed learner's update counts start again from
    /// its checkpoint, so (epoch, updates) names a policy, not the updates alone.
    pub epoch: u32,
    /// Zero.
    pub _pad: u32,
    /// Hash of the actor network's architecture: an actor refuses parameters of another shape.
    pub arch_hash: u64,
    /// Gradient updates done when publishing: the policy's version (an idle learner republishes
    /// the same one).
    pub updates: u64,
    /// Transitions the learner had trained on when publishing.
    pub env_steps: u64,
    /// The run's seed: actors derive their exploration streams from it.
    pub seed: u64,
    /// `Domain::fingerprint` of the learner's domain: an actor on another domain refuses to run.
    pub domain_fingerprint: u64,
    /// The exploration: a [`MethodCode`] (bits: [`METHOD_CAP`], [`METHOD_SHIELD_BIT`],
    /// [`METHOD_PRIOR_GOAL_BIT`]).
    pub method: u32,
    /// 1 in `--lockstep` mode: actors wait for the policy trained on every step they sent.
    pub lockstep: u32,
    /// Wall clock (ns since the Unix epoch) at publication, stamped by [`PolicyPublisher`]:
    /// actors measure how long weights took to reach them (exact within one host; across
    /// hosts it includes their clock offset).
    pub published_unix_ns: u64,
    /// The run's episode count: with `eps_start`, the eps schedule actors follow.
    pub episodes: u64,
    /// eps of the first episode.
    pub eps_start: f64,
    /// Std of the Gaussian noise actors add to greedy actions (0: off).
    pub action_noise: f64,
}

impl Default for PolicyHeader {
    /// The current [`MsgHeader`], everything else zero (iceoryx2 requires a default user header).
    fn default() -> Self {
        Self {
            header: MsgHeader::current(),
            stop: 0,
            param_count: 0,
            epoch: 0,
            _pad: 0,
            arch_hash: 0,
            updates: 0,
            env_steps: 0,
            seed: 0,
            domain_fingerprint: 0,
            method: 0,
            lockstep: 0,
            published_unix_ns: 0,
            episodes: 0,
            eps_start: 0.0,
            action_noise: 0.0,
        }
    }
}

/// Learner -> everyone (actors and prior).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("mdnp::Control")]
pub struct Control {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// 1: the run is over, finish and exit cleanly.
    pub stop: u32,
    /// Zero.
    pub _pad: u32,
}

/// Longest model path a [`PriorSwap`] carries, in bytes.
pub const MAX_SWAP_PATH: usize = 512;
/// Longest refusal a [`PriorSwapReply`] carries, in bytes (a longer one is cut at a char
/// boundary).
pub const MAX_SWAP_MESSAGE: usize = 512;

/// `prior swap` -> prior: load the model at `path`, check it and serve it from the next request on.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("mdnp::PriorSwap")]
pub struct PriorSwap {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// Valid bytes of `path` (UTF-8, 1..=MAX_SWAP_PATH).
    pub path_len: u32,
    /// Zero.
    pub _pad: u32,
    /// The new model's path, as the prior process can open it (absolute).
    pub path: [u8; MAX_SWAP_PATH],
}

/// Prior -> `prior swap`: whether the new model is served now, and why not.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("mdnp::PriorSwapReply")]
pub struct PriorSwapReply {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// 1: the new model answers every later request; 0: refused, the old one keeps serving.
    pub accepted: u32,
    /// Valid bytes of `message` (UTF-8).
    pub message_len: u32,
    /// The version served after the request (the new one when accepted, else the old one).
    pub serving_version: u64,
    /// Empty when accepted; else the one-line reason.
    pub message: [u8; MAX_SWAP_MESSAGE],
}

/// Learner -> actors with [`FLAG_ACKED`]: every message of `(actor, incarnation)` below
/// `next_seq` has been taken, and every one below `durable_seq` is in a checkpoint on disk (the
/// actor may forget it). Cumulative, so a lost or overwritten ack costs nothing. An ack of
/// another `epoch` than before comes from a restarted learner: the actor resends from
/// `next_seq`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("mdnp::Ack")]
pub struct Ack {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// The acknowledged actor.
    pub actor: u32,
    /// Its incarnation (acks of a predecessor are ignored).
    pub incarnation: u32,
    /// The next sequence number the learner takes from it.
    pub next_seq: u64,
    /// Messages below it are in the learner's last checkpoint.
    pub durable_seq: u64,
    /// The learner process's epoch ([`PolicyHeader::epoch`]).
    pub epoch: u32,
    /// Zero.
    pub _pad: u32,
}

/// User header of `F/credit`, whose payload is one [`Credit`] per actor the learner knows.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("mdnp::CreditHeader")]
pub struct CreditHeader {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// The publishing learner's policy epoch ([`PolicyHeader::epoch`]).
    pub epoch: u32,
    /// Number of entries in the payload.
    pub count: u32,
    /// Gradient updates done when publishing: the policy's version (an idle learner republishes
    /// the same one).
    pub updates: u64,
}

impl Default for CreditHeader {
    fn default() -> Self {
        Self {
            header: MsgHeader::current(),
            epoch: 0,
            count: 0,
            updates: 0,
        }
    }
}

/// Learner -> one actor: rate-limiter credit (common/core/src/limiter.rs).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("mdnp::Credit")]
pub struct Credit {
    pub actor: u32,
    /// Credit of another incarnation is not this actor's.
    pub incarnation: u32,
    /// Cumulative steps the incarnation may have produced.
    pub granted_steps: u64,
    /// Episodes begun by every other incarnation the learner knows of: an episode starting
    /// when k episodes have begun fleet-wide uses eps_k.
    pub episodes_begun_elsewhere: u64,
    /// The highest episode number the learner holds from this actor id: a restarted actor
    /// numbers its episodes from the one after it, so (actor, episode) stays unique.
    pub episode_base: u64,
}

// The layouts are part of the wire contract: a change must bump SCHEMA_VERSION.
const _: () = {
    assert!(std::mem::size_of::<MsgHeader>() == 24);
    assert!(std::mem::size_of::<Transition>() == 36);
    assert!(std::mem::size_of::<Episode>() == 104);
    assert!(std::mem::size_of::<Experience>() == 80 + 36 * MAX_TRANSITIONS_PER_MSG + 104);
    assert!(std::mem::size_of::<CreditHeader>() == 40);
    assert!(std::mem::size_of::<Credit>() == 32);
    assert!(std::mem::size_of::<Ack>() == 56);
    assert!(std::mem::size_of::<PriorRequest>() == 72 + 24 * MAX_PRIOR_BATCH);
    assert!(std::mem::size_of::<PriorResponse>() == 72 + 8 * MAX_PRIOR_BATCH);
    assert!(std::mem::size_of::<PriorSwap>() == 32 + MAX_SWAP_PATH);
    assert!(std::mem::size_of::<PriorSwapReply>() == 40 + MAX_SWAP_MESSAGE);
    assert!(std::mem::size_of::<PolicyHeader>() == 120);
    assert!(std::mem::size_of::<Control>() == 32);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_codes_round_trip() {
        for method in [Method::Ddpg, Method::Cap] {
            for shield in [false, true] {
                for prior_goal in [false, true] {
                    let code = MethodCode {
                        method,
                        shield,
                        prior_goal,
                    };
                    assert_eq!(MethodCode::decode(code.encode()), Some(code));
                }
            }
        }
        let cap = MethodCode {
            method: Method::Cap,
            shield: false,
            prior_goal: false,
        };
        assert_eq!(cap.encode(), METHOD_CAP);
        assert_eq!(MethodCode::decode(2), None);
        assert_eq!(MethodCode::decode(METHOD_CAP | 0x400), None);
        let goal = MethodCode::decode(METHOD_CAP | METHOD_SHIELD_BIT | METHOD_PRIOR_GOAL_BIT);
        assert_eq!(
            goal,
            Some(MethodCode {
                method: Method::Cap,
                shield: true,
                prior_goal: true
            })
        );
    }
}
