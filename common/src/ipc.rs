//! iceoryx2 (0.10, `ipc::Service`) plumbing shared by `prior serve`, `actor` and `learner --fleet`.
//!
//! # Fleet isolation
//! Every process of fleet `F` builds its node from [`fleet_config`]`(F, ..)`: iceoryx2's
//! `global.prefix` is `mdnp_F.` and starts the name of every file iceoryx2 creates: the POSIX
//! shared memory in `/dev/shm` and, under `global.root_path` = `/tmp/iceoryx2/mdnp/` (shared by
//! all fleets, separate from default iceoryx2 users), the static service/node files and the event
//! sockets. iceoryx2 lists nodes and services by prefix, so fleets are isolated completely. Fleet
//! names cannot contain `.`, so `mdnp_F.*` matches exactly one fleet.
//!
//! (A per-fleet root directory would be tidier, but an event socket is
//! `root + prefix + listener id (up to 39 digits) + ".event"` and unix socket paths are limited
//! to 107 bytes: with the fleet name in both root and prefix, names longer than 18 characters
//! fail. With the shared root the longest socket path of a 32-character fleet is 102 bytes.)
//!
//! `fleet.sh down F` after stopping every process: [`purge_fleet`], or in shell
//! ```text
//! R=/tmp/iceoryx2/mdnp; P="mdnp_F."
//! for m in "$R"/nodes/"$P"*.node_monitor; do [ -e "$m" ] || continue
//!   id=${m#"$R/nodes/$P"}; rm -rf "$R/nodes/${id%%.*}"; done   # node detail dirs
//! find "$R" -name "$P*" -delete; rm -f /dev/shm/"$P"*
//! ```
//! Service names also start with `F/` (a contract of `docs/design.md`).
//!
//! # Topology (who opens which port)
//! ```text
//! service                kind               actor i                  learner                 prior
//! F/experience           pub/sub, lossless  ExperiencePublisher      ExperienceSubscriber    -
//! F/learner/wake         event              notifies (after send)    listens                 -
//! F/prior                request-response   PriorClient              -                       PriorServer
//! F/prior/wake           event              notifies (after request) -                       listens
//! F/actor/{i}/wake       event              listens (own id)         -                       notifies actor i after responding
//! F/policy               pub/sub [f32]+hdr  PolicySubscriber         PolicyPublisher         -
//!                        history 1
//! F/control              pub/sub history 1  ControlSubscriber        ControlPublisher        ControlSubscriber
//! F/broadcast/wake       event              listens                  notifies (after policy  listens
//!                                                                    control or ack publish)
//! F/acks                 pub/sub            AckSubscriber (only      AckPublisher            -
//!                                           with --ack-window)
//! ```
//! Why one event service per actor for prior responses but one broadcast for the learner: a
//! listener wakes on *every* notification of its service, so a shared "responses" event would wake
//! all N actors for each of the N responses (N^2 context switches on 2 cores). Policy and control
//! messages are for everybody, so one broadcast service is exactly right there.
//!
//! # Loops
//! A subscriber cannot be waited on; each data service has a paired event service and every sender
//! notifies after sending. A receive loop is: drain every port, then [`Waker::wait`] on the
//! listeners (it spins briefly, then sleeps in a WaitSet) — never the other way round, so no wake-up
//! is lost. A wait returns [`Wake::Terminate`] after SIGINT/SIGTERM (iceoryx2's handler, installed
//! by [`open_node`], so SIGTERM no longer kills the process by itself): loops must then save and
//! exit. Long computations between waits should poll [`termination_requested`] (sticky; iceoryx2's
//! own check consumes the signal). Ports are not `Send`: create them in the thread that uses them.
//!
//! # Robustness
//! * A SIGKILLed peer stays "alive" in shared memory until a node cleans it: [`open_node`] does at
//!   start-up, [`cleanup_stale`] on demand, and [`ExperiencePublisher`] after a backpressure
//!   timeout.
//! * `F/experience` never overflows (backpressure), but a blocked send gives up after
//!   `backpressure_timeout` ([`Delivery::TimedOut`]) instead of blocking forever on a dead learner.
//! * [`PriorClient::request`] returns `Ok(None)` on timeout or when no prior is connected: the
//!   caller falls back (e.g. to uniform exploration) and counts a `prior_fallback`.
//! * Every receive checks [`MsgHeader`] (schema version and dimensions) and refuses a mismatch with
//!   an error naming it.
//! * The learner owns sequence-gap accounting: [`SeqTracker`].

use std::collections::{HashMap, VecDeque};
use std::fmt::Debug;
use std::mem::MaybeUninit;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeState};
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::{
    BackpressureStrategy, CallbackProgression, FileName, NodeName, Path, PortFactory as _,
    SemanticString, ServiceName, WaitSetBuilder, ZeroCopySend,
};
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;
use iceoryx2::waitset::WaitSetRunResult;

/// The iceoryx2 service flavour used by every fleet process (inter-process, ports not `Send`).
pub type Ipc = iceoryx2::service::ipc::Service;

// ---------------------------------------------------------------------------------------------
// Message header and message types
// ---------------------------------------------------------------------------------------------

/// Version of every message layout below; bump it whenever any of them changes.
pub const SCHEMA_VERSION: u32 = 5;
/// State dimension the messages were built for.
pub const STATE_DIM: usize = 2;
/// Action dimension the messages were built for.
pub const ACTION_DIM: usize = 2;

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
}

impl MsgHeader {
    /// The header this build writes.
    pub fn current() -> Self {
        Self {
            schema: SCHEMA_VERSION,
            state_dim: STATE_DIM as u32,
            action_dim: ACTION_DIM as u32,
            _reserved: 0,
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
    /// `Domain::fingerprint` of the domain the serving model was trained for: an actor of
    /// another domain refuses the answer.
    pub domain_fingerprint: u64,
    /// `PriorModel::sample` of each state: clipped to `[-1, 1]^2`, and exact in f32 (the
    /// model's f32 sample, clipped), so widening gives solo's f64 action bit for bit.
    pub actions: [[f32; ACTION_DIM]; MAX_PRIOR_BATCH],
}

/// One environment step, in raw (unscaled) coordinates.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("mdnp::Transition")]
pub struct Transition {
    /// State before the step (raw coordinates).
    pub state: [f32; STATE_DIM],
    /// Action as executed (after clipping).
    pub action: [f32; ACTION_DIM],
    /// Reward of the step.
    pub reward: f32,
    /// State after the step (raw coordinates).
    pub next_state: [f32; STATE_DIM],
    /// 1 when the goal was reached (no bootstrapping), else 0.
    pub terminated: u8,
    /// 1 when the step limit ended the episode (bootstrap as usual), else 0.
    pub truncated: u8,
    /// 1 when the action was exploratory (prior sample or uniform noise), else 0.
    pub explored: u8,
    /// Safety count of the step (collision + pothole visit).
    pub safety: u8,
    /// `PolicyHeader::updates` of the policy the actor held when it chose the action (the
    /// learner measures staleness from it).
    pub policy_updates: u32,
}

/// Statistics of one finished episode (one row of `episodes.csv`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("mdnp::EpisodeStats")]
pub struct EpisodeStats {
    /// Actor-local episode index (0-based, per incarnation).
    pub episode: u64,
    /// Undiscounted return.
    pub ret: f64,
    /// Number of steps.
    pub length: u32,
    /// Steps that collided.
    pub collisions: u32,
    /// Steps that ended inside a pothole.
    pub pothole_visits: u32,
    /// Safety count of the episode.
    pub safety: u32,
    /// Steps whose action was exploratory.
    pub explore_steps: u32,
    /// Safety count of the exploratory steps.
    pub explore_safety: u32,
    /// 1 when the episode terminated at the goal.
    pub reached_goal: u32,
    /// Exploratory steps where the prior did not answer in time and uniform noise was used.
    pub prior_fallbacks: u32,
    /// Exploration probability used during the episode.
    pub eps: f32,
    /// Zero.
    pub _pad: u32,
    /// Version of the policy the episode started with.
    pub policy_version: u64,
    /// Wall-clock seconds since the actor started, at the episode's end.
    pub wall_s: f64,
    /// Seconds the actor waited for rate-limiter credit during the episode.
    pub held_s: f64,
}

/// Most transitions one [`Experience`] message carries.
pub const MAX_TRANSITIONS_PER_MSG: usize = 64;

/// `Experience::kind` of a batch of transitions.
pub const KIND_TRANSITIONS: u32 = 0;
/// `Experience::kind` of one episode's statistics.
pub const KIND_EPISODE: u32 = 1;
/// `Experience::flags` bit: the actor keeps the message until an [`Ack`] covers it and resends
/// it when none comes (actors beyond a Zenoh tunnel, which may drop messages); the learner takes
/// such an actor's messages strictly in order ([`SeqTracker::observe_acked`]).
pub const FLAG_ACKED: u32 = 1;

/// One message kind for all actor->learner traffic so one sequence space detects any loss.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("mdnp::Experience")]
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
    pub episode: EpisodeStats,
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
    pub fn episode(&self) -> Option<&EpisodeStats> {
        (self.kind == KIND_EPISODE).then_some(&self.episode)
    }

    fn validate(&self) -> Result<()> {
        let what = format!("experience from actor {} (seq {})", self.actor, self.seq);
        self.header.check(&what)?;
        match self.kind {
            KIND_TRANSITIONS if self.count as usize <= MAX_TRANSITIONS_PER_MSG => Ok(()),
            KIND_TRANSITIONS => bail!(
                "{what}: count {} exceeds MAX_TRANSITIONS_PER_MSG {}",
                self.count,
                MAX_TRANSITIONS_PER_MSG
            ),
            KIND_EPISODE => Ok(()),
            k => bail!("{what}: unknown kind {k}"),
        }
    }
}

/// User header of the policy message, whose payload is the actor network's flat `[f32]` params.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("mdnp::PolicyHeader")]
pub struct PolicyHeader {
    /// Schema and dimensions of the sender.
    pub header: MsgHeader,
    /// Policy version, increasing with every publication of one learner.
    pub version: u64,
    /// Exploration probability the actors shall use now (the learner owns the schedule).
    pub eps: f32,
    /// 1 when the run is over: actors finish and exit.
    pub stop: u32,
    /// Number of parameters in the payload slice (checked against the slice length).
    pub param_count: u32,
    /// Differs between learner processes: a resumed learner's versions start again from its
    /// checkpoint, so (epoch, version) names a policy, not the version alone.
    pub epoch: u32,
    /// Hash of the actor network's architecture: an actor refuses parameters of another shape.
    pub arch_hash: u64,
    /// Gradient updates done when publishing.
    pub updates: u64,
    /// Transitions the learner had trained on when publishing.
    pub env_steps: u64,
    /// The run's seed: actors derive their exploration streams from it.
    pub seed: u64,
    /// `Domain::fingerprint` of the learner's domain: an actor on another domain refuses to run.
    pub domain_fingerprint: u64,
    /// Exploration method: 0 ddpg (uniform), 1 cap (prior samples).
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
            version: 0,
            eps: 0.0,
            stop: 0,
            param_count: 0,
            epoch: 0,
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

impl PolicyHeader {
    fn check(&self, param_len: usize) -> Result<()> {
        let what = format!("policy version {}", self.version);
        self.header.check(&what)?;
        if self.param_count as usize != param_len {
            bail!(
                "{what}: header says {} parameters but the message carries {}",
                self.param_count,
                param_len
            );
        }
        Ok(())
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

/// Learner -> actors with [`FLAG_ACKED`]: every message of `(actor, incarnation)` below
/// `next_seq` has been taken. Cumulative, so a lost or overwritten ack costs nothing.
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
    /// Gradient updates done when publishing.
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

/// Learner -> one actor: rate-limiter credit (common/src/limiter.rs).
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
}

// The layouts are part of the wire contract: a change must bump SCHEMA_VERSION.
const _: () = {
    assert!(std::mem::size_of::<MsgHeader>() == 16);
    assert!(std::mem::size_of::<Transition>() == 36);
    assert!(std::mem::size_of::<EpisodeStats>() == 80);
    assert!(std::mem::size_of::<Experience>() == 72 + 36 * MAX_TRANSITIONS_PER_MSG + 80);
    assert!(std::mem::size_of::<CreditHeader>() == 32);
    assert!(std::mem::size_of::<Credit>() == 24);
    assert!(std::mem::size_of::<Ack>() == 32);
    assert!(std::mem::size_of::<PriorRequest>() == 32 + 24 * MAX_PRIOR_BATCH);
    assert!(std::mem::size_of::<PriorResponse>() == 40 + 8 * MAX_PRIOR_BATCH);
    assert!(std::mem::size_of::<PolicyHeader>() == 120);
    assert!(std::mem::size_of::<Control>() == 24);
};

// ---------------------------------------------------------------------------------------------
// Fleet config, nodes, stale cleanup
// ---------------------------------------------------------------------------------------------

/// Longest accepted fleet name.
pub const MAX_FLEET_NAME: usize = 32;
/// Actor slots every service is sized for when the caller knows fewer (or passes 0): processes
/// that do not know the actor count (an `actor`) then size services exactly like the learner.
pub const DEFAULT_ACTOR_CAPACITY: usize = 64;
/// Hard upper bound on the actor count.
pub const MAX_ACTORS: usize = 1024;
/// Ports beyond the actor slots: learner, prior, tools, and restarted processes whose dead
/// predecessor is not cleaned up yet.
const PORT_HEADROOM: usize = 8;
/// Per-connection queue (messages) from one actor (or one Zenoh tunnel) to the learner before
/// backpressure. A tunnel is one connection for all the actors beyond it: with (remote actors x
/// ack window) <= this, it never blocks on a learner that is not draining.
pub const EXPERIENCE_BUFFER: usize = 32;
/// Largest subscriber queue `F/experience` allows. A Zenoh tunnel subscribes with it and also
/// receives its own publications (it skips them when it reads): a queue no larger than what it
/// publishes in one round (up to its 64-frame inbox) would fill with them and block it for good.
const EXPERIENCE_MAX_BUFFER: usize = 128;
/// Experience subscribers (the learner, a Zenoh tunnel, a restarted learner and tools).
const EXPERIENCE_SUBSCRIBERS: usize = 4;
/// Acks one actor's queue holds (every actor reads every actor's acks).
const ACK_BUFFER: usize = 256;
/// Default most messages an acked actor has in flight. The learner queues [`EXPERIENCE_BUFFER`]
/// messages from a Zenoh tunnel (then the tunnel blocks, and its 64-frame inbox overflows), so
/// (remote actors x window) must stay <= 32.
pub const DEFAULT_ACK_WINDOW: usize = 8;
/// Default wait for an ack before an acked actor resends what is unacknowledged.
pub const DEFAULT_RESEND_AFTER: Duration = Duration::from_secs(2);
/// Default bound on a blocked experience send.
pub const DEFAULT_BACKPRESSURE_TIMEOUT: Duration = Duration::from_secs(5);
/// Default busy-wait before sleeping in a wait.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(20);

/// Root of all fleets' iceoryx2 directories.
pub const FLEET_ROOT: &str = "/tmp/iceoryx2/mdnp";

/// Refuses a fleet name outside `[A-Za-z0-9_-]{1,32}`.
pub fn validate_fleet_name(fleet: &str) -> Result<()> {
    if fleet.is_empty() {
        bail!("fleet name is empty: use 1 to {MAX_FLEET_NAME} characters of [A-Za-z0-9_-]");
    }
    if fleet.len() > MAX_FLEET_NAME {
        bail!(
            "fleet name {fleet:?} has {} characters, at most {MAX_FLEET_NAME} are allowed",
            fleet.len()
        );
    }
    if let Some(c) = fleet
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        bail!("fleet name {fleet:?} contains {c:?}: only [A-Za-z0-9_-] are allowed");
    }
    Ok(())
}

/// Environment variable naming the iceoryx2 *site* a process belongs to (see [`FleetPaths`]).
pub const SITE_ENV: &str = "MDNP_SITE";
/// Longest accepted site name.
pub const MAX_SITE_NAME: usize = 8;
/// Longest unix socket path (`sun_path` holds 108 bytes with the terminating zero).
const MAX_SOCKET_PATH: usize = 107;
/// Longest file name iceoryx2 appends to root + prefix: a listener id (a u128, up to 39 digits)
/// and `.event`.
const LONGEST_SUFFIX: usize = 39 + ".event".len();

/// Refuses a site name outside `[a-z0-9]{1,8}` (no `_`: the site ends at the first `_` of the
/// prefix `mdnp-<site>_<fleet>.`, so two (site, fleet) pairs never share a prefix).
pub fn validate_site_name(site: &str) -> Result<()> {
    if site.is_empty()
        || site.len() > MAX_SITE_NAME
        || !site
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit())
    {
        bail!("site name {site:?} (from {SITE_ENV}) is invalid: use 1 to {MAX_SITE_NAME} characters of [a-z0-9]");
    }
    Ok(())
}

/// The site of this process: `$MDNP_SITE` (validated), or `None` (the default site) when unset
/// or empty.
pub fn site_from_env() -> Result<Option<String>> {
    match std::env::var(SITE_ENV) {
        Ok(site) if site.is_empty() => Ok(None),
        Ok(site) => validate_site_name(&site).map(|()| Some(site)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            bail!("{SITE_ENV} is not valid UTF-8: use 1 to {MAX_SITE_NAME} characters of [a-z0-9]")
        }
    }
}

/// Where one fleet's iceoryx2 resources live (for `fleet.sh down`; see the module docs).
///
/// A *site* is one iceoryx2 system: everything that shares its root and prefix sees each other,
/// nothing else does. A host normally is one site (the default). Several sites on one host stand
/// in for several hosts (a loopback test of the Zenoh tunnel): the default site of fleet `F` is
/// root `/tmp/iceoryx2/mdnp/`, prefix `mdnp_F.`; site `S` is root `/tmp/iceoryx2/mdnp-S/`,
/// prefix `mdnp-S_F.`. A process joins site `S` when `MDNP_SITE=S` is set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetPaths {
    /// iceoryx2 `global.root_path`: [`FLEET_ROOT`]`/` (or [`FLEET_ROOT`]`-<site>/`), shared by
    /// all fleets of the site; the fleet's files there are `<prefix>*` (anywhere below) and the
    /// node detail directories `nodes/<node id>/` of its nodes (ids from
    /// `nodes/<prefix><id>.node_monitor`).
    pub root: PathBuf,
    /// iceoryx2 `global.prefix`: `mdnp_<fleet>.` (or `mdnp-<site>_<fleet>.`); shared memory is
    /// `/dev/shm/<prefix>*`.
    pub prefix: String,
}

impl FleetPaths {
    /// The paths of `fleet` (validated) in this process's site ([`site_from_env`]).
    pub fn of(fleet: &str) -> Result<Self> {
        Self::at(fleet, site_from_env()?.as_deref())
    }

    /// The paths of `fleet` in site `site` (`None`: the default site).
    pub fn at(fleet: &str, site: Option<&str>) -> Result<Self> {
        validate_fleet_name(fleet)?;
        let paths = match site {
            None => Self {
                root: PathBuf::from(format!("{FLEET_ROOT}/")),
                prefix: format!("mdnp_{fleet}."),
            },
            Some(site) => {
                validate_site_name(site)?;
                Self {
                    root: PathBuf::from(format!("{FLEET_ROOT}-{site}/")),
                    prefix: format!("mdnp-{site}_{fleet}."),
                }
            }
        };
        let longest = paths.root.as_os_str().len() + paths.prefix.len() + LONGEST_SUFFIX;
        if longest > MAX_SOCKET_PATH {
            bail!(
                "fleet {fleet:?} in site {:?}: iceoryx2's event socket paths would reach {longest} bytes, unix sockets allow {MAX_SOCKET_PATH}: shorten the fleet name by {} characters",
                site.unwrap_or("default"),
                longest - MAX_SOCKET_PATH
            );
        }
        Ok(paths)
    }
}

fn capacity(actors: usize) -> Result<usize> {
    if actors > MAX_ACTORS {
        bail!("{actors} actors requested, at most {MAX_ACTORS} are supported");
    }
    Ok(actors.max(DEFAULT_ACTOR_CAPACITY))
}

/// The iceoryx2 config of fleet `fleet`: own `prefix` (complete isolation from other fleets and
/// from default iceoryx2 users) and limits sized for `actors` actors (at least
/// [`DEFAULT_ACTOR_CAPACITY`], so pass 0 when unknown). The first process to open a service fixes
/// its limits: for more than 64 actors, pass the same count to every process of the fleet.
pub fn fleet_config(fleet: &str, actors: usize) -> Result<Config> {
    let paths = FleetPaths::of(fleet)?;
    let cap = capacity(actors)?;
    let ports = cap + PORT_HEADROOM;
    let nodes = ports + PORT_HEADROOM;

    let mut config = Config::default();
    let root = paths.root.to_string_lossy().into_owned();
    let root = Path::new(root.as_bytes())
        .map_err(|e| anyhow!("fleet {fleet}: root path {root:?} rejected by iceoryx2: {e:?}"))?;
    config.global.set_root_path(&root);
    config.global.prefix = FileName::new(paths.prefix.as_bytes()).map_err(|e| {
        anyhow!(
            "fleet {fleet}: prefix {:?} rejected by iceoryx2: {e:?}",
            paths.prefix
        )
    })?;

    let ps = &mut config.defaults.publish_subscribe;
    ps.max_publishers = ports;
    ps.max_subscribers = ports;
    ps.max_nodes = nodes;
    ps.subscriber_max_buffer_size = EXPERIENCE_BUFFER;
    ps.subscriber_max_borrowed_samples = 4;
    ps.publisher_max_loaned_samples = 2;

    let ev = &mut config.defaults.event;
    ev.max_listeners = ports;
    ev.max_notifiers = ports;
    ev.max_nodes = nodes;

    let rr = &mut config.defaults.request_response;
    rr.max_clients = ports;
    rr.max_servers = 4;
    rr.max_nodes = nodes;
    rr.max_active_requests_per_client = 4;
    rr.max_response_buffer_size = 2;
    rr.max_loaned_requests = 2;
    rr.max_borrowed_responses_per_pending_response = 2;
    Ok(config)
}

/// Result of a stale-resource sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Nodes of live processes.
    pub alive: usize,
    /// Dead nodes whose resources were removed now.
    pub removed: usize,
    /// Dead nodes that could not be removed (permissions, another process cleaning them).
    pub failed: usize,
}

/// Removes the resources of every dead node (e.g. a SIGKILLed process) of `config`'s fleet.
pub fn cleanup_stale_config(config: &Config) -> Result<CleanupReport> {
    let mut report = CleanupReport::default();
    Node::<Ipc>::list(config, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) => report.removed += 1,
                Err(e) => {
                    tracing::warn!("could not remove a dead iceoryx2 node: {e:?}");
                    report.failed += 1;
                }
            },
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                tracing::warn!("iceoryx2 node {id:?} is inaccessible or undefined");
                report.failed += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing the nodes of the fleet failed: {e:?}"))?;
    if report.removed > 0 {
        tracing::info!("removed the resources of {} dead node(s)", report.removed);
    }
    Ok(report)
}

/// [`cleanup_stale_config`] for fleet `fleet` (callable on demand, e.g. by `fleet.sh`).
pub fn cleanup_stale(fleet: &str, actors: usize) -> Result<CleanupReport> {
    cleanup_stale_config(&fleet_config(fleet, actors)?).with_context(|| format!("fleet {fleet}"))
}

/// Creates this process's node of fleet `fleet` (`name` e.g. "learner", "actor-3", "prior"),
/// after removing the resources of dead nodes so a restart after `kill -9` just works. Also
/// installs iceoryx2's SIGINT/SIGTERM handler now (not at the first wait), so a termination
/// request during start-up is seen by the first wait instead of killing the process.
pub fn open_node(fleet: &str, actors: usize, name: &str) -> Result<Node<Ipc>> {
    let config = fleet_config(fleet, actors)?;
    let _ = termination_requested();
    // Creating a node already cleans dead nodes (cleanup_dead_nodes_on_creation); the explicit
    // sweep first reports what it found.
    let report = cleanup_stale_config(&config).with_context(|| format!("fleet {fleet}"))?;
    if report.failed > 0 {
        tracing::warn!(
            "fleet {fleet}: {} dead node(s) could not be cleaned",
            report.failed
        );
    }
    let node_name = NodeName::new(name)
        .map_err(|e| anyhow!("fleet {fleet}: node name {name:?} rejected: {e:?}"))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .create::<Ipc>()
        .map_err(|e| anyhow!("fleet {fleet}: creating iceoryx2 node {name:?} failed: {e:?}"))
}

/// Removes every file of fleet `fleet`: its node detail directories, its `<prefix>*` files under
/// the root, and `/dev/shm/<prefix>*`. Only for when no process of the fleet is alive
/// (`fleet.sh down` after stopping everything); other fleets are untouched. Returns the number
/// of files and directories removed.
pub fn purge_fleet(fleet: &str) -> Result<usize> {
    fn remove_prefixed(dir: &std::path::Path, prefix: &str, removed: &mut usize) -> Result<()> {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return Ok(());
        };
        for entry in entries.flatten() {
            let path = entry.path();
            let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
            if is_dir {
                remove_prefixed(&path, prefix, removed)?;
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                match std::fs::remove_file(&path) {
                    Ok(()) => *removed += 1,
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        return Err(e).with_context(|| format!("removing {}", path.display()))
                    }
                }
            }
        }
        Ok(())
    }

    let paths = FleetPaths::of(fleet)?;
    let mut removed = 0;
    // node detail directories are named by node id; the fleet's ids are in its monitor files
    let nodes = paths.root.join("nodes");
    if let Ok(entries) = std::fs::read_dir(&nodes) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(rest) = name.strip_prefix(&paths.prefix) else {
                continue;
            };
            let id = rest.split('.').next().unwrap_or("");
            if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
                continue;
            }
            let dir = nodes.join(id);
            if dir.is_dir() {
                std::fs::remove_dir_all(&dir)
                    .with_context(|| format!("removing {}", dir.display()))?;
                removed += 1;
            }
        }
    }
    remove_prefixed(&paths.root, &paths.prefix, &mut removed)?;
    remove_prefixed(
        std::path::Path::new("/dev/shm"),
        &paths.prefix,
        &mut removed,
    )?;
    Ok(removed)
}

static TERMINATION: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// True once SIGINT or SIGTERM was received (installs iceoryx2's handler on the first call).
///
/// Sticky: iceoryx2's own `SignalHandler::termination_requested()` *consumes* the signal (and
/// `WaitSet` and `Node::wait` call it), so a second check would miss it. Use this function (and
/// [`Waker`], which records what its WaitSet reports) instead of iceoryx2's, and avoid
/// `Node::wait`.
pub fn termination_requested() -> bool {
    use std::sync::atomic::Ordering;
    if TERMINATION.load(Ordering::Relaxed) {
        return true;
    }
    if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
        TERMINATION.store(true, Ordering::Relaxed);
        return true;
    }
    false
}

fn record_termination() {
    TERMINATION.store(true, std::sync::atomic::Ordering::Relaxed);
}

// ---------------------------------------------------------------------------------------------
// Service names and services
// ---------------------------------------------------------------------------------------------

/// The service names of one fleet (all start with the fleet name).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Services {
    /// The fleet name.
    pub fleet: String,
}

impl Services {
    /// Names of fleet `fleet` (validated).
    pub fn new(fleet: &str) -> Result<Self> {
        validate_fleet_name(fleet)?;
        Ok(Self {
            fleet: fleet.to_string(),
        })
    }
    /// `F/prior`: request-response, actors -> prior.
    pub fn prior(&self) -> String {
        format!("{}/prior", self.fleet)
    }
    /// `F/prior/wake`: event, actors notify after sending a request.
    pub fn prior_wake(&self) -> String {
        format!("{}/prior/wake", self.fleet)
    }
    /// `F/actor/{id}/wake`: event, the prior notifies after answering actor `id`.
    pub fn actor_wake(&self, id: u32) -> String {
        format!("{}/actor/{id}/wake", self.fleet)
    }
    /// `F/experience`: pub/sub, actors -> learner, lossless.
    pub fn experience(&self) -> String {
        format!("{}/experience", self.fleet)
    }
    /// `F/learner/wake`: event, actors notify after sending experience.
    pub fn learner_wake(&self) -> String {
        format!("{}/learner/wake", self.fleet)
    }
    /// `F/policy`: pub/sub `[f32]` + [`PolicyHeader`], history 1.
    pub fn policy(&self) -> String {
        format!("{}/policy", self.fleet)
    }
    /// `F/control`: pub/sub [`Control`], history 1.
    pub fn control(&self) -> String {
        format!("{}/control", self.fleet)
    }
    /// `F/broadcast/wake`: event, the learner notifies after publishing policy, control or acks.
    pub fn broadcast_wake(&self) -> String {
        format!("{}/broadcast/wake", self.fleet)
    }
    /// `F/acks`: pub/sub [`Ack`], learner -> actors with [`FLAG_ACKED`].
    pub fn acks(&self) -> String {
        format!("{}/acks", self.fleet)
    }
    /// `F/credit`: pub/sub `[Credit]` + [`CreditHeader`], history 1, learner -> actors.
    pub fn credit(&self) -> String {
        format!("{}/credit", self.fleet)
    }
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("service name {name:?} rejected: {e:?}"))
}

const REBUILD_HINT: &str =
    "(an incompatible type or setting means components were built from different commits: rebuild all)";

/// Opens or creates an event service.
pub fn event_service(node: &Node<Ipc>, name: &str) -> Result<EventFactory<Ipc>> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("opening event service {name:?} failed: {e:?}"))
}

/// Opens or creates `F/experience` (no safe overflow: backpressure instead of loss).
pub fn experience_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<PubSubFactory<Ipc, Experience, ()>> {
    let name = Services::new(fleet)?.experience();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<Experience>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(EXPERIENCE_MAX_BUFFER)
        .max_subscribers(EXPERIENCE_SUBSCRIBERS)
        .history_size(0)
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Opens or creates `F/policy` (slice of f32 with [`PolicyHeader`], history 1, safe overflow).
pub fn policy_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<PubSubFactory<Ipc, [f32], PolicyHeader>> {
    let name = Services::new(fleet)?.policy();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<PolicyHeader>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Opens or creates `F/control` (history 1, safe overflow).
pub fn control_service(node: &Node<Ipc>, fleet: &str) -> Result<PubSubFactory<Ipc, Control, ()>> {
    let name = Services::new(fleet)?.control();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<Control>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Opens or creates `F/acks` (no history: acks are cumulative; safe overflow: a newer ack
/// replaces an older one nobody read).
pub fn acks_service(node: &Node<Ipc>, fleet: &str) -> Result<PubSubFactory<Ipc, Ack, ()>> {
    let name = Services::new(fleet)?.acks();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<Ack>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(ACK_BUFFER)
        .max_publishers(4)
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Opens or creates `F/prior` (request-response).
pub fn prior_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<ReqResFactory<Ipc, PriorRequest, (), PriorResponse, ()>> {
    let name = Services::new(fleet)?.prior();
    node.service_builder(&service_name(&name)?)
        .request_response::<PriorRequest, PriorResponse>()
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

fn notifier(node: &Node<Ipc>, name: &str) -> Result<Notifier<Ipc>> {
    event_service(node, name)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("creating a notifier on {name:?} failed: {e:?}"))
}

/// A listener on event service `name` (for [`Waker::wait`]).
pub fn listener(node: &Node<Ipc>, name: &str) -> Result<Listener<Ipc>> {
    event_service(node, name)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("creating a listener on {name:?} failed: {e:?}"))
}

fn notify(notifier: &Notifier<Ipc>, name: &str) -> Result<()> {
    notifier
        .notify()
        .map(|_| ())
        .map_err(|e| anyhow!("notifying {name:?} failed: {e:?}"))
}

/// Loans an uninitialised payload and zeroes it (every message type here is valid all-zero, and
/// zeroing also clears the padding that goes over the wire).
fn zero<T>(slot: &mut MaybeUninit<T>) -> &mut T {
    // SAFETY: all message types are repr(C) structs of integers/floats/arrays: all-zero is valid.
    unsafe {
        std::ptr::write_bytes(slot.as_mut_ptr(), 0, 1);
        slot.assume_init_mut()
    }
}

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

// ---------------------------------------------------------------------------------------------
// Experience (actor -> learner)
// ---------------------------------------------------------------------------------------------

/// An actor incarnation's cumulative counts as of one message ([`Experience::steps_produced`],
/// [`Experience::episodes_begun`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub steps_produced: u64,
    pub episodes_begun: u64,
}

/// Outcome of one experience send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Delivered to the learner (and any other subscriber); the sequence number was used.
    Delivered,
    /// Nobody subscribes (learner not up, or gone and cleaned): nothing was sent, the sequence
    /// number was not used; keep the data and retry later.
    NoSubscriber,
    /// A subscriber's queue stayed full for the whole backpressure timeout (dead or stuck
    /// learner) or termination was requested: sequence number not used. Dead nodes were
    /// cleaned, so a retry either succeeds or reports `NoSubscriber` quickly. (With a dead *and*
    /// a live learner subscribed at once, the live one may have received it: the retry then
    /// arrives as a [`SeqStatus::Duplicate`], which the learner drops.)
    TimedOut,
    /// Acknowledged delivery only: the window of unacknowledged messages is full; nothing was
    /// sent. Wait for the learner's acks (a `F/broadcast/wake` notification) and retry.
    WindowFull,
}

/// Actor side of `F/experience` + `F/learner/wake` (and `F/acks` once [`Self::enable_acks`]).
pub struct ExperiencePublisher {
    service: PubSubFactory<Ipc, Experience, ()>,
    publisher: Publisher<Ipc, Experience, ()>,
    backpressure_timeout: Duration,
    wake: Notifier<Ipc>,
    wake_name: String,
    config: Config,
    actor: u32,
    incarnation: u32,
    seq: u64,
    acked: Option<AckedSends>,
}

/// End-to-end delivery for an actor whose messages cross a lossy hop (a Zenoh tunnel, whose
/// receiving side drops what it cannot buffer): at most `window` messages unacknowledged, each
/// kept until an [`Ack`] covers it and resent (go-back-N) when no ack progress came for
/// `resend_after`.
struct AckedSends {
    window: usize,
    resend_after: Duration,
    acks: Subscriber<Ipc, Ack, ()>,
    /// Sent, not yet acknowledged, in sequence order.
    unacked: VecDeque<Pending>,
    /// Resending after a stall: no new message goes out until every marked one went again.
    recovering: bool,
    /// Send-to-ack round trips of messages acknowledged without a resend, in microseconds.
    round_trips_us: Vec<u32>,
    /// When the oldest unacknowledged message was sent or acknowledgements last progressed.
    last_progress: Instant,
    resent: u64,
}

/// One sent, unacknowledged message.
struct Pending {
    msg: Box<Experience>,
    /// When it was first sent; `None` once resent (its round trip would be ambiguous).
    first_sent: Option<Instant>,
    /// Marked for resending (recovery after a stall).
    resend: bool,
}

/// Messages resent per ack during recovery (x remote actors must fit the tunnel's buffer).
const RESEND_CHUNK: usize = 4;

impl ExperiencePublisher {
    /// `incarnation` must differ between restarts of actor `actor` (e.g. derived from the pid
    /// and start time). A send blocked by a full learner queue gives up after
    /// `backpressure_timeout`.
    pub fn new(
        node: &Node<Ipc>,
        fleet: &str,
        actor: u32,
        incarnation: u32,
        backpressure_timeout: Duration,
    ) -> Result<Self> {
        let services = Services::new(fleet)?;
        let service = experience_service(node, fleet)?;
        let publisher = service
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if info.elapsed_time >= backpressure_timeout || termination_requested() {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a publisher on {:?} failed: {e:?}",
                    services.experience()
                )
            })?;
        let wake_name = services.learner_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            service,
            publisher,
            backpressure_timeout,
            wake,
            wake_name,
            config: node.config().clone(),
            actor,
            incarnation,
            seq: 0,
            acked: None,
        })
    }

    /// Switches to acknowledged delivery (see [`FLAG_ACKED`]): at most `window` messages in
    /// flight, resent after `resend_after` without ack progress. Acks arrive with a
    /// `F/broadcast/wake` notification, so wait on the policy listener while
    /// [`Delivery::WindowFull`].
    pub fn enable_acks(
        &mut self,
        node: &Node<Ipc>,
        fleet: &str,
        window: usize,
        resend_after: Duration,
    ) -> Result<()> {
        if window == 0 {
            bail!("the ack window must be at least 1 message");
        }
        let name = Services::new(fleet)?.acks();
        let acks = acks_service(node, fleet)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("creating a subscriber on {name:?} failed: {e:?}"))?;
        self.acked = Some(AckedSends {
            window,
            resend_after,
            acks,
            unacked: VecDeque::with_capacity(window),
            recovering: false,
            round_trips_us: Vec::new(),
            last_progress: Instant::now(),
            resent: 0,
        });
        Ok(())
    }

    /// Sequence number the next delivered message gets.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Messages sent but not acknowledged yet (0 without acks).
    pub fn unacked(&self) -> usize {
        self.acked.as_ref().map_or(0, |a| a.unacked.len())
    }

    /// Messages resent because no ack came in time (0 without acks).
    pub fn resent(&self) -> u64 {
        self.acked.as_ref().map_or(0, |a| a.resent)
    }

    /// Send-to-ack round trips (µs) of the messages acknowledged without a resend.
    pub fn round_trips_us(&self) -> &[u32] {
        self.acked.as_ref().map_or(&[], |a| &a.round_trips_us)
    }

    /// Reads every pending ack; when acks stalled for `resend_after`, starts resending every
    /// unacknowledged message, a few at a time. Called by every send; call it while waiting.
    pub fn service_acks(&mut self) -> Result<()> {
        let Some(acked) = &mut self.acked else {
            return Ok(());
        };
        let mut progressed = false;
        while let Some(sample) = acked
            .acks
            .receive()
            .map_err(|e| anyhow!("receiving acks failed: {e:?}"))?
        {
            let ack = sample.payload();
            ack.header.check("ack from the learner")?;
            if ack.actor != self.actor || ack.incarnation != self.incarnation {
                continue;
            }
            while acked
                .unacked
                .front()
                .is_some_and(|p| p.msg.seq < ack.next_seq)
            {
                if let Some(Pending {
                    first_sent: Some(sent),
                    ..
                }) = acked.unacked.pop_front()
                {
                    let us = sent.elapsed().as_micros().min(u32::MAX as u128) as u32;
                    acked.round_trips_us.push(us);
                }
                progressed = true;
            }
        }
        if progressed {
            acked.last_progress = Instant::now();
        }
        if acked.unacked.is_empty() {
            acked.recovering = false;
            return Ok(());
        }
        if acked.last_progress.elapsed() >= acked.resend_after {
            // Go-back-N: the learner takes only the next expected message, so everything
            // unacknowledged goes again. Paced: a burst of a whole window from every actor at
            // once can overflow the tunnel again and never recover.
            tracing::warn!(
                "actor {}: no ack for {:?}: resending {} message(s) from seq {}",
                self.actor,
                acked.resend_after,
                acked.unacked.len(),
                acked.unacked.front().map_or(self.seq, |p| p.msg.seq)
            );
            for p in acked.unacked.iter_mut() {
                p.resend = true;
                p.first_sent = None;
            }
            acked.recovering = true;
            acked.last_progress = Instant::now();
        } else if !(acked.recovering && progressed) {
            return Ok(());
        }
        self.resend_next()
    }

    /// Resends the next [`RESEND_CHUNK`] messages marked for resending.
    fn resend_next(&mut self) -> Result<()> {
        let Some(acked) = &mut self.acked else {
            return Ok(());
        };
        let mut pending = std::mem::take(&mut acked.unacked);
        let resend_from = pending.front().map_or(self.seq, |p| p.msg.seq);
        let mut sent = 0u64;
        for p in pending.iter_mut().filter(|p| p.resend).take(RESEND_CHUNK) {
            let msg = &p.msg;
            let delivery = self.transmit(&|m: &mut Experience| {
                *m = **msg;
                m.resend_from = resend_from;
            })?;
            if delivery != Delivery::Delivered {
                break;
            }
            p.resend = false;
            sent += 1;
        }
        let acked = self.acked.as_mut().expect("acked sends are enabled");
        acked.recovering = pending.iter().any(|p| p.resend);
        acked.unacked = pending;
        acked.resent += sent;
        Ok(())
    }

    fn send_with(&mut self, fill: &dyn Fn(&mut Experience)) -> Result<Delivery> {
        self.service_acks()?;
        let (flags, resend_from) = match &self.acked {
            None => (0, 0),
            Some(a) if a.recovering || a.unacked.len() >= a.window => {
                return Ok(Delivery::WindowFull)
            }
            Some(a) => (
                FLAG_ACKED,
                a.unacked.front().map_or(self.seq, |p| p.msg.seq),
            ),
        };
        let (actor, incarnation, seq) = (self.actor, self.incarnation, self.seq);
        let stamp = |m: &mut Experience| {
            m.header = MsgHeader::current();
            m.actor = actor;
            m.incarnation = incarnation;
            m.seq = seq;
            m.flags = flags;
            m.resend_from = resend_from;
            fill(m);
        };
        if self.acked.is_none() {
            // Written straight into shared memory: nothing is kept.
            let delivery = self.transmit(&stamp)?;
            if delivery == Delivery::Delivered {
                self.seq += 1;
            }
            return Ok(delivery);
        }
        // Acked: build the message once, send it, keep it until an ack covers it.
        let mut msg = Box::new(zeroed_experience());
        stamp(&mut msg);
        let delivery = self.transmit(&|m: &mut Experience| *m = *msg)?;
        if delivery == Delivery::Delivered {
            self.seq += 1;
            let acked = self.acked.as_mut().expect("acked sends are enabled");
            if acked.unacked.is_empty() {
                acked.last_progress = Instant::now();
            }
            acked.unacked.push_back(Pending {
                msg,
                first_sent: Some(Instant::now()),
                resend: false,
            });
        }
        Ok(delivery)
    }

    /// Loans, fills (`fill` writes every field that matters) and sends one message, retrying
    /// within the backpressure timeout; wakes the learner on delivery.
    fn transmit(&mut self, fill: &dyn Fn(&mut Experience)) -> Result<Delivery> {
        let start = Instant::now();
        loop {
            let mut sample = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("loaning an experience sample failed: {e:?}"))?;
            let msg = zero(sample.payload_mut());
            fill(msg);
            // SAFETY: zero() initialised the whole payload.
            let sample = unsafe { sample.assume_init() };
            match sample.send() {
                Ok(0) => {
                    // Nobody received it. Either nobody subscribes, or the subscriber has not
                    // connected its end yet (it connects at its first receive) and the queue is
                    // full: iceoryx2 then drops the sample instead of applying backpressure.
                    // Retry within the backpressure timeout in the second case.
                    let subscribers = self.service.dynamic_config().number_of_subscribers();
                    let elapsed = start.elapsed();
                    if subscribers == 0 {
                        return Ok(Delivery::NoSubscriber);
                    }
                    if elapsed >= self.backpressure_timeout || termination_requested() {
                        return self.timed_out();
                    }
                    if elapsed < Duration::from_micros(200) {
                        std::thread::yield_now();
                    } else {
                        std::thread::sleep(Duration::from_micros(200));
                    }
                }
                Ok(_) => {
                    notify(&self.wake, &self.wake_name)?;
                    return Ok(Delivery::Delivered);
                }
                // The backpressure handler gave up: some subscriber's queue stayed full (a dead
                // learner keeps its connection until someone removes its node).
                Err(SendError::UnableToDeliver) => return self.timed_out(),
                // A learner killed mid-send (its shared memory removed while connected): like a
                // timeout, clean and let the caller retry. If a live subscriber did get it, the
                // retry arrives as a duplicate, which the learner drops.
                Err(
                    e @ (SendError::InternalError
                    | SendError::ConnectionCorrupted
                    | SendError::ConnectionError(_)),
                ) => {
                    tracing::warn!(
                        "actor {}: sending experience seq {} failed ({e:?}): retrying later",
                        self.actor,
                        self.seq
                    );
                    return self.timed_out();
                }
                Err(e) => bail!("sending experience seq {} failed: {e:?}", self.seq),
            }
        }
    }

    fn timed_out(&mut self) -> Result<Delivery> {
        let report = cleanup_stale_config(&self.config)?;
        tracing::warn!(
            "actor {}: experience seq {} not delivered within the backpressure timeout {:?} (dead nodes cleaned: {})",
            self.actor,
            self.seq,
            self.backpressure_timeout,
            report.removed
        );
        Ok(Delivery::TimedOut)
    }

    /// Sends up to [`MAX_TRANSITIONS_PER_MSG`] transitions as one message and wakes the learner.
    /// An empty batch is a valid message: an actor that holds nothing announces itself with it
    /// (the rate limiter gives credit only to actors it has heard of).
    pub fn send_transitions(
        &mut self,
        transitions: &[Transition],
        progress: Progress,
    ) -> Result<Delivery> {
        if transitions.len() > MAX_TRANSITIONS_PER_MSG {
            bail!(
                "send_transitions takes 0 to {MAX_TRANSITIONS_PER_MSG} transitions, got {}",
                transitions.len()
            );
        }
        self.send_with(&|m: &mut Experience| {
            m.kind = KIND_TRANSITIONS;
            m.count = transitions.len() as u32;
            m.transitions[..transitions.len()].copy_from_slice(transitions);
            m.steps_produced = progress.steps_produced;
            m.episodes_begun = progress.episodes_begun;
        })
    }

    /// Sends one finished episode's statistics and wakes the learner.
    pub fn send_episode(&mut self, stats: &EpisodeStats, progress: Progress) -> Result<Delivery> {
        self.send_with(&|m: &mut Experience| {
            m.kind = KIND_EPISODE;
            m.count = 0;
            m.episode = *stats;
            m.steps_produced = progress.steps_produced;
            m.episodes_begun = progress.episodes_begun;
        })
    }
}

/// Nanoseconds since the Unix epoch (0 if the clock is before it).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn zeroed_experience() -> Experience {
    let mut m = MaybeUninit::<Experience>::uninit();
    *zero(&mut m)
}

/// A received experience message (zero-copy view into shared memory; drop it soon).
pub struct ExperienceSample(Sample<Ipc, Experience, ()>);

impl std::ops::Deref for ExperienceSample {
    type Target = Experience;
    fn deref(&self) -> &Experience {
        self.0.payload()
    }
}

/// Learner side of `F/experience` + `F/learner/wake`.
pub struct ExperienceSubscriber {
    subscriber: Subscriber<Ipc, Experience, ()>,
    listener: Listener<Ipc>,
}

impl ExperienceSubscriber {
    /// Subscribes to fleet `fleet`'s experience.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let subscriber = experience_service(node, fleet)?
            .subscriber_builder()
            .buffer_size(EXPERIENCE_BUFFER)
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a subscriber on {:?} failed: {e:?}",
                    services.experience()
                )
            })?;
        let listener = listener(node, &services.learner_wake())?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// The next message, if any; a header mismatch or malformed message is an error.
    pub fn receive(&mut self) -> Result<Option<ExperienceSample>> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                sample.payload().validate()?;
                Ok(Some(ExperienceSample(sample)))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(anyhow!("receiving experience failed: {e:?}")),
        }
    }

    /// Calls `f` on every pending message (validated); returns how many.
    pub fn drain(&mut self, mut f: impl FnMut(&Experience)) -> Result<usize> {
        let mut n = 0;
        while let Some(msg) = self.receive()? {
            f(&msg);
            n += 1;
        }
        Ok(n)
    }

    /// The `F/learner/wake` listener, to combine with others in a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

/// What [`SeqTracker::observe`] made of one message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqStatus {
    /// The expected next message (or the first of an actor/incarnation starting at 0).
    InOrder,
    /// This many messages before it are missing (counted in [`SeqTracker::gaps`]); use it.
    Gap(u64),
    /// Its sequence number was already seen: a retried send that had reached this learner
    /// (see [`Delivery::TimedOut`]); drop it.
    Duplicate,
    /// Acknowledged delivery only: a message after a missing one that the actor still holds;
    /// drop it, the actor resends from the missing one.
    Early,
}

/// Per-actor sequence accounting on the learner side (serialisable: it is part of the learner's
/// checkpoint, so a restarted learner counts the messages lost with its predecessor as gaps).
#[derive(Debug, Default, Clone, serde::Serialize, serde::Deserialize)]
pub struct SeqTracker {
    next: HashMap<u32, (u32, u64)>,
    resumed: bool,
    /// Messages missing (sequence gaps) over all actors and incarnations.
    pub gaps: u64,
    /// Messages received (duplicates included).
    pub received: u64,
    /// Messages dropped as duplicates.
    pub duplicates: u64,
}

impl SeqTracker {
    /// Tracker of a learner that starts with the fleet: every actor incarnation must start at 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Tracker of a learner restarted into a running fleet: the first message seen from each
    /// actor incarnation sets its baseline instead of counting the earlier ones as gaps (they
    /// went to the previous learner). New incarnations seen later must start at 0.
    pub fn resumed() -> Self {
        Self {
            resumed: true,
            ..Self::default()
        }
    }

    /// Accounts one message of `(actor, incarnation)` with sequence number `seq`.
    pub fn observe(&mut self, actor: u32, incarnation: u32, seq: u64) -> SeqStatus {
        self.received += 1;
        let gap = match self.next.get(&actor) {
            Some(&(inc, next)) if inc == incarnation => {
                if seq < next {
                    self.duplicates += 1;
                    return SeqStatus::Duplicate;
                }
                seq - next
            }
            None if self.resumed => 0,
            _ => seq,
        };
        self.next.insert(actor, (incarnation, seq + 1));
        self.gaps += gap;
        if gap == 0 {
            SeqStatus::InOrder
        } else {
            SeqStatus::Gap(gap)
        }
    }

    /// Accounts one message with [`FLAG_ACKED`]: taken strictly in order. Messages below the
    /// sender's `resend_from` can never come again (an earlier learner acknowledged them): they
    /// count as gaps once, and the message at `resend_from` is taken.
    pub fn observe_acked(
        &mut self,
        actor: u32,
        incarnation: u32,
        seq: u64,
        resend_from: u64,
    ) -> SeqStatus {
        self.received += 1;
        let expected = match self.next.get(&actor) {
            Some(&(inc, next)) if inc == incarnation => next,
            None if self.resumed => resend_from,
            _ => 0,
        };
        let mut gap = 0;
        let expected = if expected < resend_from {
            gap = resend_from - expected;
            self.gaps += gap;
            self.next.insert(actor, (incarnation, resend_from));
            resend_from
        } else {
            expected
        };
        if seq < expected {
            self.duplicates += 1;
            return SeqStatus::Duplicate;
        }
        if seq > expected {
            return SeqStatus::Early;
        }
        self.next.insert(actor, (incarnation, seq + 1));
        if gap == 0 {
            SeqStatus::InOrder
        } else {
            SeqStatus::Gap(gap)
        }
    }

    /// The incarnation and next sequence number expected from `actor`, if it was seen.
    pub fn expected(&self, actor: u32) -> Option<(u32, u64)> {
        self.next.get(&actor).copied()
    }
}

/// Learner side of `F/acks` (with a `F/broadcast/wake` notifier): acknowledges actors that send
/// with [`FLAG_ACKED`].
pub struct AckPublisher {
    publisher: Publisher<Ipc, Ack, ()>,
    wake: Notifier<Ipc>,
    wake_name: String,
}

impl AckPublisher {
    /// The learner's ack port of fleet `fleet`.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let publisher = acks_service(node, fleet)?
            .publisher_builder()
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a publisher on {:?} failed: {e:?}",
                    services.acks()
                )
            })?;
        let wake_name = services.broadcast_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            publisher,
            wake,
            wake_name,
        })
    }

    /// Publishes one ack per `(actor, incarnation, next_seq)`, then wakes everyone once.
    pub fn send(&mut self, acks: &[(u32, u32, u64)]) -> Result<()> {
        if acks.is_empty() {
            return Ok(());
        }
        for &(actor, incarnation, next_seq) in acks {
            let mut sample = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("loaning an ack failed: {e:?}"))?;
            let ack = zero(sample.payload_mut());
            *ack = Ack {
                header: MsgHeader::current(),
                actor,
                incarnation,
                next_seq,
            };
            // SAFETY: the whole payload was written.
            let sample = unsafe { sample.assume_init() };
            sample
                .send()
                .map_err(|e| anyhow!("sending an ack to actor {actor} failed: {e:?}"))?;
        }
        notify(&self.wake, &self.wake_name)
    }
}

// ---------------------------------------------------------------------------------------------
// Policy and control (learner -> everyone)
// ---------------------------------------------------------------------------------------------

/// Learner side of `F/policy` and `F/control`, plus the `F/broadcast/wake` notifier.
pub struct PolicyPublisher {
    service: PubSubFactory<Ipc, [f32], PolicyHeader>,
    publisher: Publisher<Ipc, [f32], PolicyHeader>,
    wake: Notifier<Ipc>,
    wake_name: String,
    param_count: usize,
    subscribers_seen: usize,
}

impl PolicyPublisher {
    /// A publisher of `param_count` parameters per message.
    pub fn new(node: &Node<Ipc>, fleet: &str, param_count: usize) -> Result<Self> {
        if param_count == 0 || param_count > u32::MAX as usize {
            bail!("a policy needs 1..=u32::MAX parameters, got {param_count}");
        }
        let services = Services::new(fleet)?;
        let service = policy_service(node, fleet)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(param_count)
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a publisher on {:?} failed: {e:?}",
                    services.policy()
                )
            })?;
        let wake_name = services.broadcast_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            service,
            publisher,
            wake,
            wake_name,
            param_count,
            subscribers_seen: 0,
        })
    }

    /// Publishes `params` with `header` (its `header` and `param_count` fields are set here) and
    /// wakes everyone.
    pub fn publish(&mut self, header: PolicyHeader, params: &[f32]) -> Result<()> {
        if params.len() != self.param_count {
            bail!(
                "publishing a policy of {} parameters on a publisher made for {}",
                params.len(),
                self.param_count
            );
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(params.len())
            .map_err(|e| anyhow!("loaning a policy sample failed: {e:?}"))?;
        let h = sample.user_header_mut();
        *h = header;
        h.header = MsgHeader::current();
        h.param_count = params.len() as u32;
        h.published_unix_ns = unix_ns();
        let sample = sample.write_from_slice(params);
        sample
            .send()
            .map_err(|e| anyhow!("sending policy version {} failed: {e:?}", header.version))?;
        self.subscribers_seen = self.service.dynamic_config().number_of_subscribers();
        notify(&self.wake, &self.wake_name)
    }

    /// Call regularly (every loop iteration is fine: cheap when nothing changed): hands the
    /// latest policy to subscribers that joined since the last send (history 1 is delivered by
    /// the publisher, not fetched by the subscriber) and wakes them.
    pub fn maintain(&mut self) -> Result<()> {
        let n = self.service.dynamic_config().number_of_subscribers();
        if n != self.subscribers_seen {
            self.publisher
                .update_connections()
                .map_err(|e| anyhow!("updating policy connections failed: {e:?}"))?;
            if n > self.subscribers_seen {
                notify(&self.wake, &self.wake_name)?;
            }
            self.subscribers_seen = n;
        }
        Ok(())
    }
}

/// A received policy (zero-copy view into shared memory; copy the parameters and drop it).
pub struct PolicySample(Sample<Ipc, [f32], PolicyHeader>);

impl PolicySample {
    /// The header (already checked).
    pub fn header(&self) -> &PolicyHeader {
        self.0.user_header()
    }
    /// The flat actor-network parameters.
    pub fn params(&self) -> &[f32] {
        self.0.payload()
    }
}

/// Actor side of `F/policy` (plus the `F/broadcast/wake` listener shared with control).
pub struct PolicySubscriber {
    subscriber: Subscriber<Ipc, [f32], PolicyHeader>,
    listener: Listener<Ipc>,
}

impl PolicySubscriber {
    /// Subscribes to fleet `fleet`'s policy.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let subscriber = policy_service(node, fleet)?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a subscriber on {:?} failed: {e:?}",
                    services.policy()
                )
            })?;
        let listener = listener(node, &services.broadcast_wake())?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// The newest policy received since the last call, if any (older pending ones are skipped).
    pub fn latest(&mut self) -> Result<Option<PolicySample>> {
        let mut newest = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    drop(newest.take());
                    newest = Some(sample);
                }
                Ok(None) => break,
                Err(e) => return Err(anyhow!("receiving a policy failed: {e:?}")),
            }
        }
        match newest {
            Some(s) => {
                s.user_header().check(s.payload().len())?;
                Ok(Some(PolicySample(s)))
            }
            None => Ok(None),
        }
    }

    /// The `F/broadcast/wake` listener (policy and control), for a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

/// Learner side of `F/control`.
pub struct ControlPublisher {
    service: PubSubFactory<Ipc, Control, ()>,
    publisher: Publisher<Ipc, Control, ()>,
    wake: Notifier<Ipc>,
    wake_name: String,
    subscribers_seen: usize,
}

impl ControlPublisher {
    /// A control publisher for fleet `fleet`.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let service = control_service(node, fleet)?;
        let publisher = service.publisher_builder().create().map_err(|e| {
            anyhow!(
                "creating a publisher on {:?} failed: {e:?}",
                services.control()
            )
        })?;
        let wake_name = services.broadcast_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            service,
            publisher,
            wake,
            wake_name,
            subscribers_seen: 0,
        })
    }

    /// Publishes `stop` (true: the run is over) and wakes everyone.
    pub fn send(&mut self, stop: bool) -> Result<()> {
        let msg = Control {
            header: MsgHeader::current(),
            stop: stop as u32,
            _pad: 0,
        };
        self.publisher
            .send_copy(msg)
            .map_err(|e| anyhow!("sending control failed: {e:?}"))?;
        self.subscribers_seen = self.service.dynamic_config().number_of_subscribers();
        notify(&self.wake, &self.wake_name)
    }

    /// Like [`PolicyPublisher::maintain`]: late subscribers get the last control message.
    pub fn maintain(&mut self) -> Result<()> {
        let n = self.service.dynamic_config().number_of_subscribers();
        if n != self.subscribers_seen {
            self.publisher
                .update_connections()
                .map_err(|e| anyhow!("updating control connections failed: {e:?}"))?;
            if n > self.subscribers_seen {
                notify(&self.wake, &self.wake_name)?;
            }
            self.subscribers_seen = n;
        }
        Ok(())
    }
}

/// Actor/prior side of `F/control` (plus a `F/broadcast/wake` listener).
pub struct ControlSubscriber {
    subscriber: Subscriber<Ipc, Control, ()>,
    listener: Listener<Ipc>,
    stopped: bool,
}

impl ControlSubscriber {
    /// Subscribes to fleet `fleet`'s control messages.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let subscriber = control_service(node, fleet)?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a subscriber on {:?} failed: {e:?}",
                    services.control()
                )
            })?;
        let listener = listener(node, &services.broadcast_wake())?;
        Ok(Self {
            subscriber,
            listener,
            stopped: false,
        })
    }

    /// Reads pending control messages; returns true once a stop was received (sticky).
    pub fn stop_requested(&mut self) -> Result<bool> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let c = *sample.payload();
                    c.header.check("control message")?;
                    if c.stop != 0 {
                        self.stopped = true;
                    }
                }
                Ok(None) => return Ok(self.stopped),
                Err(e) => return Err(anyhow!("receiving control failed: {e:?}")),
            }
        }
    }

    /// The `F/broadcast/wake` listener, for a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

/// Opens or creates `F/credit` (slice of [`Credit`] with [`CreditHeader`], history 1, safe
/// overflow: each table supersedes the last, so a missed one costs nothing).
pub fn credit_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<PubSubFactory<Ipc, [Credit], CreditHeader>> {
    let name = Services::new(fleet)?.credit();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[Credit]>()
        .user_header::<CreditHeader>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Learner side of `F/credit` (wakes everyone on `F/broadcast/wake`).
pub struct CreditPublisher {
    service: PubSubFactory<Ipc, [Credit], CreditHeader>,
    publisher: Publisher<Ipc, [Credit], CreditHeader>,
    wake: Notifier<Ipc>,
    wake_name: String,
    subscribers_seen: usize,
}

impl CreditPublisher {
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let service = credit_service(node, fleet)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(MAX_ACTORS)
            .create()
            .map_err(|e| {
                anyhow!(
                    "creating a publisher on {:?} failed: {e:?}",
                    services.credit()
                )
            })?;
        let wake_name = services.broadcast_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            service,
            publisher,
            wake,
            wake_name,
            subscribers_seen: 0,
        })
    }

    /// Publishes the whole table (at most [`MAX_ACTORS`] entries) and wakes everyone.
    pub fn publish(&mut self, epoch: u32, updates: u64, table: &[Credit]) -> Result<()> {
        if table.len() > MAX_ACTORS {
            bail!("credit for {} actors: at most {MAX_ACTORS}", table.len());
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(table.len())
            .map_err(|e| anyhow!("loaning a credit sample failed: {e:?}"))?;
        *sample.user_header_mut() = CreditHeader {
            header: MsgHeader::current(),
            epoch,
            count: table.len() as u32,
            updates,
        };
        sample
            .write_from_slice(table)
            .send()
            .map_err(|e| anyhow!("sending credit failed: {e:?}"))?;
        self.subscribers_seen = self.service.dynamic_config().number_of_subscribers();
        notify(&self.wake, &self.wake_name)
    }

    /// Like [`PolicyPublisher::maintain`]: late subscribers get the last table.
    pub fn maintain(&mut self) -> Result<()> {
        let n = self.service.dynamic_config().number_of_subscribers();
        if n != self.subscribers_seen {
            self.publisher
                .update_connections()
                .map_err(|e| anyhow!("updating credit connections failed: {e:?}"))?;
            if n > self.subscribers_seen {
                notify(&self.wake, &self.wake_name)?;
            }
            self.subscribers_seen = n;
        }
        Ok(())
    }
}

/// Actor side of `F/credit`: this incarnation's latest line (woken by `F/broadcast/wake`, the
/// policy listener).
pub struct CreditSubscriber {
    subscriber: Subscriber<Ipc, [Credit], CreditHeader>,
    actor: u32,
    incarnation: u32,
    mine: Option<Credit>,
}

impl CreditSubscriber {
    pub fn new(node: &Node<Ipc>, fleet: &str, actor: u32, incarnation: u32) -> Result<Self> {
        let name = Services::new(fleet)?.credit();
        let subscriber = credit_service(node, fleet)?
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| anyhow!("creating a subscriber on {name:?} failed: {e:?}"))?;
        Ok(Self {
            subscriber,
            actor,
            incarnation,
            mine: None,
        })
    }

    /// Reads the newest table; returns this incarnation's line (the last one seen if the new
    /// table has none, e.g. from a learner that has not heard of it yet: then `None`).
    pub fn refresh(&mut self) -> Result<Option<Credit>> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let h = *sample.user_header();
                    h.header.check("credit from the learner")?;
                    if h.count as usize != sample.payload().len() {
                        bail!(
                            "credit from the learner: header says {} entries, the message carries {}",
                            h.count,
                            sample.payload().len()
                        );
                    }
                    // A new learner's table replaces the old one, even without this actor.
                    self.mine = sample
                        .payload()
                        .iter()
                        .find(|c| c.actor == self.actor && c.incarnation == self.incarnation)
                        .copied();
                }
                Ok(None) => return Ok(self.mine),
                Err(e) => return Err(anyhow!("receiving credit failed: {e:?}")),
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Prior (actors <-> prior)
// ---------------------------------------------------------------------------------------------

/// Actor side of `F/prior`: batched requests with a timeout.
pub struct PriorClient {
    client: Client<Ipc, PriorRequest, (), PriorResponse, ()>,
    wake: Notifier<Ipc>,
    wake_name: String,
    listener: Listener<Ipc>,
    actor: u32,
    next_request_id: u64,
    spin: Duration,
    /// Recent round trips (exponential average, seconds): how long to keep spinning.
    recent_s: f64,
    expect_domain: Option<u64>,
    actions: Vec<[f32; ACTION_DIM]>,
}

/// Longest a [`PriorClient`] spins (yielding its core) for an answer it expects soon.
pub const MAX_PRIOR_SPIN: Duration = Duration::from_micros(500);

impl PriorClient {
    /// The client of actor `actor` (its id routes the prior's wake-up to `F/actor/{actor}/wake`).
    pub fn new(node: &Node<Ipc>, fleet: &str, actor: u32) -> Result<Self> {
        let services = Services::new(fleet)?;
        let client = prior_service(node, fleet)?
            .client_builder()
            .create()
            .map_err(|e| anyhow!("creating a client on {:?} failed: {e:?}", services.prior()))?;
        let wake_name = services.prior_wake();
        let wake = notifier(node, &wake_name)?;
        let listener = listener(node, &services.actor_wake(actor))?;
        Ok(Self {
            client,
            wake,
            wake_name,
            listener,
            actor,
            next_request_id: 0,
            spin: DEFAULT_SPIN,
            recent_s: 0.0,
            expect_domain: None,
            actions: Vec::with_capacity(MAX_PRIOR_BATCH),
        })
    }

    /// Changes the shortest busy-wait before sleeping (default [`DEFAULT_SPIN`]). The client
    /// spins (yielding its core) longer, up to twice its recent round trips (at most
    /// [`MAX_PRIOR_SPIN`]): a waiting actor has nothing else to do, and sleeping costs a
    /// wake-up (`prior bench` at 64 states per request: 0.69x-0.77x of in-process when
    /// sleeping after 20 µs, 0.82x-0.95x with this spin).
    pub fn set_spin(&mut self, spin: Duration) {
        self.spin = spin;
    }

    /// Refuse answers of a prior whose model was trained for another domain than the one with
    /// this `Domain::fingerprint`.
    pub fn expect_domain(&mut self, fingerprint: u64) {
        self.expect_domain = Some(fingerprint);
    }

    /// Asks the prior for one action per raw state with its seed. Returns the actions in
    /// order, or `Ok(None)` when no prior is connected, the timeout passes, or termination was
    /// requested (check [`termination_requested`]): fall back and count it. A response with a
    /// mismatching header, or from a model of another domain than [`PriorClient::expect_domain`]'s,
    /// is an error.
    pub fn request(
        &mut self,
        states: &[[f64; STATE_DIM]],
        seeds: &[u64],
        timeout: Duration,
    ) -> Result<Option<&[[f32; ACTION_DIM]]>> {
        let n = states.len();
        if n == 0 || n > MAX_PRIOR_BATCH || seeds.len() != n {
            bail!(
                "a prior request takes 1 to {MAX_PRIOR_BATCH} states and as many seeds, got {} states and {} seeds",
                n,
                seeds.len()
            );
        }
        let start = Instant::now();
        let request_id = self.next_request_id;
        self.next_request_id += 1;
        let mut request = self
            .client
            .loan_uninit()
            .map_err(|e| anyhow!("loaning a prior request failed: {e:?}"))?;
        let msg = zero(request.payload_mut());
        msg.header = MsgHeader::current();
        msg.actor = self.actor;
        msg.count = n as u32;
        msg.request_id = request_id;
        msg.states[..n].copy_from_slice(states);
        msg.seeds[..n].copy_from_slice(seeds);
        // SAFETY: zero() initialised the whole payload.
        let request = unsafe { request.assume_init() };
        let pending = request
            .send()
            .map_err(|e| anyhow!("sending prior request {request_id} failed: {e:?}"))?;
        if pending.number_of_server_connections() == 0 {
            return Ok(None);
        }
        notify(&self.wake, &self.wake_name)?;
        let spin = self
            .spin
            .max(Duration::from_secs_f64(2.0 * self.recent_s).min(MAX_PRIOR_SPIN));

        loop {
            // Read the connection state before receiving: the server sends, then drops the
            // request, so "disconnected" seen first means any response is already readable.
            let disconnected = !pending.is_connected();
            match pending.receive() {
                Ok(Some(response)) => {
                    let r = response.payload();
                    r.header.check("prior response")?;
                    if r.request_id != request_id || r.count as usize != n {
                        bail!(
                            "prior response {} with {} actions does not answer request {request_id} of {n} states",
                            r.request_id,
                            r.count
                        );
                    }
                    if let Some(want) = self.expect_domain {
                        if r.domain_fingerprint != want {
                            bail!(
                                "the prior serves a model trained for another domain (domain fingerprint {:016x}, this actor's is {want:016x}): give `prior serve` a model trained for this domain, or run the actors with the model's domain",
                                r.domain_fingerprint
                            );
                        }
                    }
                    let took = start.elapsed().as_secs_f64();
                    self.recent_s = if self.recent_s == 0.0 {
                        took
                    } else {
                        0.8 * self.recent_s + 0.2 * took
                    };
                    self.actions.clear();
                    self.actions.extend_from_slice(&r.actions[..n]);
                    return Ok(Some(&self.actions));
                }
                Ok(None) => {}
                Err(e) => bail!("receiving prior response {request_id} failed: {e:?}"),
            }
            let elapsed = start.elapsed();
            if disconnected || elapsed >= timeout || termination_requested() {
                return Ok(None);
            }
            if elapsed < spin {
                // yield, never a pure spin: the prior may need this very core (a pure spin
                // measured 520 us round trips instead of 6 us on the shared 2 cores)
                std::thread::yield_now();
                continue;
            }
            // Sleep until the prior notifies `F/actor/{id}/wake` (a stale notification from an
            // earlier, timed-out request only causes one more loop).
            match self.listener.timed_wait(|_| {}, timeout - elapsed) {
                Ok(_) => {}
                Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
                Err(e) => bail!("waiting for prior response {request_id} failed: {e:?}"),
            }
        }
    }
}

/// A drained request, answered by [`PriorServer::respond_all`].
type PriorActive = ActiveRequest<Ipc, PriorRequest, (), PriorResponse, ()>;

/// Prior side of `F/prior` + `F/prior/wake`, notifying `F/actor/{id}/wake` after responding.
pub struct PriorServer {
    server: Server<Ipc, PriorRequest, (), PriorResponse, ()>,
    listener: Listener<Ipc>,
    services: Services,
    pending: Vec<PriorActive>,
    notifiers: HashMap<u32, Notifier<Ipc>>,
    domain_fingerprint: u64,
}

impl PriorServer {
    /// The server of fleet `fleet` for a model trained for the domain with this
    /// `Domain::fingerprint` (every response carries it).
    pub fn new(node: &Node<Ipc>, fleet: &str, domain_fingerprint: u64) -> Result<Self> {
        let services = Services::new(fleet)?;
        let server = prior_service(node, fleet)?
            .server_builder()
            .create()
            .map_err(|e| anyhow!("creating a server on {:?} failed: {e:?}", services.prior()))?;
        let listener = listener(node, &services.prior_wake())?;
        Ok(Self {
            server,
            listener,
            services,
            pending: Vec::new(),
            notifiers: HashMap::new(),
            domain_fingerprint,
        })
    }

    /// Receives every pending request (validated). Returns how many are now held; they stay
    /// held until [`PriorServer::respond_all`]. A request with a mismatching header or a bad
    /// count is dropped and reported as an error.
    pub fn drain(&mut self) -> Result<usize> {
        loop {
            match self.server.receive() {
                Ok(Some(active)) => {
                    let r = active.payload();
                    // named only on the error paths (a format per request showed in profiles)
                    let what = || format!("prior request {} from actor {}", r.request_id, r.actor);
                    if r.header != MsgHeader::current() {
                        r.header.check(&what())?;
                    }
                    if r.count == 0 || r.count as usize > MAX_PRIOR_BATCH {
                        bail!(
                            "{}: count {} is not in 1..={MAX_PRIOR_BATCH}",
                            what(),
                            r.count
                        );
                    }
                    self.pending.push(active);
                }
                Ok(None) => return Ok(self.pending.len()),
                Err(e) => bail!("receiving prior requests failed: {e:?}"),
            }
        }
    }

    /// The held requests, in arrival order.
    pub fn requests(&self) -> impl Iterator<Item = &PriorRequest> {
        self.pending.iter().map(|a| a.payload())
    }

    /// Answers every held request: `fill(i, request, actions)` writes `request.count` actions
    /// for the i-th request (same order as [`PriorServer::requests`]). Then notifies each
    /// requesting actor's `F/actor/{id}/wake` (notifiers are opened on `node` at first use).
    /// Returns how many responses were sent (requests whose client already gave up are skipped).
    pub fn respond_all(
        &mut self,
        node: &Node<Ipc>,
        mut fill: impl FnMut(usize, &PriorRequest, &mut [[f32; ACTION_DIM]]),
    ) -> Result<usize> {
        let mut sent = 0;
        let mut woken: Vec<u32> = Vec::new();
        for (i, active) in std::mem::take(&mut self.pending).into_iter().enumerate() {
            let req = *active.payload();
            let n = req.count as usize;
            if !active.is_connected() {
                continue;
            }
            let mut response = active
                .loan_uninit()
                .map_err(|e| anyhow!("loaning a prior response failed: {e:?}"))?;
            let msg = zero(response.payload_mut());
            msg.header = MsgHeader::current();
            msg.count = req.count;
            msg.request_id = req.request_id;
            msg.domain_fingerprint = self.domain_fingerprint;
            fill(i, &req, &mut msg.actions[..n]);
            // SAFETY: zero() initialised the whole payload.
            let response = unsafe { response.assume_init() };
            match response.send() {
                Ok(()) => {
                    sent += 1;
                    if !woken.contains(&req.actor) {
                        woken.push(req.actor);
                    }
                }
                Err(e) => tracing::warn!(
                    "prior response {} to actor {} not delivered: {e:?}",
                    req.request_id,
                    req.actor
                ),
            }
        }
        for actor in woken {
            let name = self.services.actor_wake(actor);
            let notifier = match self.notifiers.entry(actor) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(notifier(node, &name)?),
            };
            notify(notifier, &name)?;
        }
        Ok(sent)
    }

    /// The `F/prior/wake` listener, to combine with a [`ControlSubscriber`]'s in a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

// ---------------------------------------------------------------------------------------------
// A prior server child (benchmarks)
// ---------------------------------------------------------------------------------------------

/// A `prior serve` child process on its own fleet, for benchmarks: stopped (SIGTERM, SIGKILL after 5 s) on
/// [`PriorServeChild::stop`]; killed if dropped before.
pub struct PriorServeChild {
    child: std::process::Child,
}

impl PriorServeChild {
    pub fn spawn(bin: &std::path::Path, model: &std::path::Path, fleet: &str) -> Result<Self> {
        let ready = std::env::temp_dir().join(format!("{fleet}.prior.ready"));
        let _ = std::fs::remove_file(&ready);
        let child = std::process::Command::new(bin)
            .args(["serve", "--model"])
            .arg(model)
            .args(["--fleet", fleet, "--ready-file"])
            .arg(&ready)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .with_context(|| format!("spawning {} serve", bin.display()))?;
        let mut me = PriorServeChild { child };
        let deadline = Instant::now() + Duration::from_secs(60);
        while !ready.exists() {
            if let Some(status) = me.child.try_wait()? {
                bail!("`prior serve` exited before it was ready: {status}");
            }
            if Instant::now() > deadline {
                bail!("`prior serve` not ready after 60 s");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = std::fs::remove_file(&ready);
        Ok(me)
    }

    pub fn stop(&mut self) {
        // SIGTERM: iceoryx2's handler makes the serve loop end cleanly (the control channel
        // would need the learner's late-subscriber handshake).
        let _ = std::process::Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        tracing::warn!("`prior serve` did not stop on the control message: killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for PriorServeChild {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
