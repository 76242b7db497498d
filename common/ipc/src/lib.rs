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
//! F/prior/swap           request-response   (`prior swap` client)    -                       PriorSwapServer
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
//! * Every receive validates the message first (admit.rs: [`MsgHeader`]'s schema, dimensions
//!   and fleet instance, lengths, finite floats, states in the domain's box): a bad one is
//!   dropped, counted ([`dropped_messages`]) and logged once per kind, never used.
//! * One fleet name is one fleet machine-wide: claim.rs.
//! * The learner owns sequence-gap accounting: [`SeqTracker`].

/// The iceoryx2 service flavour used by every fleet process (inter-process, ports not `Send`).
pub type Ipc = iceoryx2::service::ipc::Service;

/// A fleet process's iceoryx2 node ([`open_node`]); its ports need it alive.
pub type IpcNode = iceoryx2::node::Node<Ipc>;

mod admit;
mod broadcast;
mod claim;
mod contention;
mod experience;
mod fleet;
mod messages;
mod prior;
mod services;
mod swap;
mod waker;

pub mod tunnel;

// The core modules under the names the files use (`crate::domain`, `crate::train`, ...).
use mdnp_core::{domain, explore, files, train};

pub use admit::*;
pub use broadcast::*;
pub use claim::*;
pub use contention::*;
pub use experience::*;
pub use fleet::*;
pub use mdnp_core::seq::*;
pub use messages::*;
pub use prior::*;
pub use services::*;
pub use swap::*;
pub use waker::*;
