//! Service names of a fleet and the factories that open them (one place for every
//! service's quality-of-service settings), plus the event helpers.

use std::fmt::Debug;
use std::mem::MaybeUninit;

use anyhow::{anyhow, Result};
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::ServiceName;
use iceoryx2::service::builder::Builder as ServiceBuilder;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use super::*;
use iceoryx2::prelude::{IceoryxSend, ZeroCopySend};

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
    /// `F/actor/{id}/wake`: event, the prior notifies after answering actor `id`.
    pub fn actor_wake(&self, id: u32) -> String {
        format!("{}/actor/{id}/wake", self.fleet)
    }
}

/// The [`Services`] methods that name a fleet's service `F/suffix`: `method => "suffix";`.
macro_rules! service_names {
    ($($(#[$doc:meta])* $method:ident => $suffix:literal;)*) => {
        impl Services {
            $(
                $(#[$doc])*
                pub fn $method(&self) -> String {
                    format!("{}/{}", self.fleet, $suffix)
                }
            )*
        }
    };
}

service_names! {
    /// `F/prior`: request-response, actors -> prior.
    prior => "prior";
    /// `F/prior/wake`: event, actors notify after sending a request.
    prior_wake => "prior/wake";
    /// `F/prior/swap`: request-response, `prior swap` -> prior (the model to serve next).
    prior_swap => "prior/swap";
    /// `F/experience`: pub/sub, actors -> learner, lossless.
    experience => "experience";
    /// `F/learner/wake`: event, actors notify after sending experience.
    learner_wake => "learner/wake";
    /// `F/policy`: pub/sub `[f32]` + [`PolicyHeader`], history 1.
    policy => "policy";
    /// `F/control`: pub/sub [`Control`], history 1.
    control => "control";
    /// `F/broadcast/wake`: event, the learner notifies after publishing policy, control or acks.
    broadcast_wake => "broadcast/wake";
    /// `F/acks`: pub/sub [`Ack`], learner -> actors with [`FLAG_ACKED`].
    acks => "acks";
    /// `F/credit`: pub/sub `[Credit]` + [`CreditHeader`], history 1, learner -> actors.
    credit => "credit";
}

pub(crate) fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("service name {name:?} rejected: {e:?}"))
}

pub(crate) const REBUILD_HINT: &str =
    "(an incompatible type or setting means components were built from different commits: rebuild all)";

/// Opens or creates an event service.
pub fn event_service(node: &Node<Ipc>, name: &str) -> Result<EventFactory<Ipc>> {
    node.service_builder(&service_name(name)?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("opening event service {name:?} failed: {e:?}"))
}

/// The settings of a learner-to-everyone service whose newest sample supersedes the others
/// (policy, control, credit): history 1 for late subscribers, safe overflow with a buffer of 1,
/// two samples borrowed while a subscriber takes the newest, and a second publisher for the
/// overlap of a restarted learner with its predecessor.
trait LatestOnly {
    fn latest_only(self) -> Self;
}

impl<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend> LatestOnly
    for iceoryx2::service::builder::publish_subscribe::Builder<P, H, Ipc>
{
    fn latest_only(self) -> Self {
        self.enable_safe_overflow(true)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(2)
    }
}

/// Opens or creates fleet `fleet`'s service `which` (a [`Services`] name) with `open`, which
/// sets the service's messaging pattern and settings on the builder; a failure names the service.
pub(crate) fn open_service<F, E: Debug>(
    node: &Node<Ipc>,
    fleet: &str,
    which: fn(&Services) -> String,
    open: impl FnOnce(ServiceBuilder<Ipc>) -> Result<F, E>,
) -> Result<F> {
    let name = which(&Services::new(fleet)?);
    open(node.service_builder(&service_name(&name)?))
        .map_err(|e| anyhow!("opening service {name:?} failed: {e:?} {REBUILD_HINT}"))
}

/// Opens or creates `F/experience` (no safe overflow: backpressure instead of loss).
pub fn experience_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<PubSubFactory<Ipc, Experience, ()>> {
    open_service(node, fleet, Services::experience, |b| {
        b.publish_subscribe::<Experience>()
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(EXPERIENCE_MAX_BUFFER)
            .max_subscribers(EXPERIENCE_SUBSCRIBERS)
            .history_size(0)
            .open_or_create()
    })
}

/// Opens or creates fleet `fleet`'s learner-to-everyone service `which` of slices of `P` with
/// user header `H`, whose newest sample supersedes the others ([`LatestOnly`]: history 1, safe
/// overflow): `F/policy` (slices of f32 with [`PolicyHeader`]) and `F/credit` (slices of
/// [`Credit`] with [`CreditHeader`]: each table supersedes the last, so a missed one costs
/// nothing).
pub fn latest_only_slices<P: Debug + IceoryxSend + ZeroCopySend, H: Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    fleet: &str,
    which: fn(&Services) -> String,
) -> Result<PubSubFactory<Ipc, [P], H>> {
    open_service(node, fleet, which, |b| {
        b.publish_subscribe::<[P]>()
            .user_header::<H>()
            .latest_only()
            .open_or_create()
    })
}

/// Opens or creates `F/control` (history 1, safe overflow).
pub fn control_service(node: &Node<Ipc>, fleet: &str) -> Result<PubSubFactory<Ipc, Control, ()>> {
    open_service(node, fleet, Services::control, |b| {
        b.publish_subscribe::<Control>()
            .latest_only()
            .open_or_create()
    })
}

/// Opens or creates `F/acks` (no history: acks are cumulative; safe overflow: a newer ack
/// replaces an older one nobody read).
pub fn acks_service(node: &Node<Ipc>, fleet: &str) -> Result<PubSubFactory<Ipc, Ack, ()>> {
    open_service(node, fleet, Services::acks, |b| {
        b.publish_subscribe::<Ack>()
            .enable_safe_overflow(true)
            .history_size(0)
            .subscriber_max_buffer_size(ACK_BUFFER)
            .max_publishers(4)
            .open_or_create()
    })
}

/// Opens or creates fleet `fleet`'s request-response service `which` (`F/prior`, `F/prior/swap`)
/// with default settings.
pub fn request_response_service<Req: Debug + ZeroCopySend, Res: Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    fleet: &str,
    which: fn(&Services) -> String,
) -> Result<ReqResFactory<Ipc, Req, (), Res, ()>> {
    open_service(node, fleet, which, |b| {
        b.request_response::<Req, Res>().open_or_create()
    })
}

/// Opens or creates `F/prior` (request-response).
pub fn prior_service(
    node: &Node<Ipc>,
    fleet: &str,
) -> Result<ReqResFactory<Ipc, PriorRequest, (), PriorResponse, ()>> {
    request_response_service(node, fleet, Services::prior)
}

/// The error of creating a `port` (publisher, subscriber, client, notifier, ...) on the service
/// named `name`, for `map_err`.
pub(crate) fn port_error<'a, E: Debug>(
    port: &'a str,
    name: &'a str,
) -> impl FnOnce(E) -> anyhow::Error + 'a {
    move |e| anyhow!("creating a {port} on {name:?} failed: {e:?}")
}

pub(crate) fn notifier(node: &Node<Ipc>, name: &str) -> Result<Notifier<Ipc>> {
    event_service(node, name)?
        .notifier_builder()
        .create()
        .map_err(port_error("notifier", name))
}

/// A listener on event service `name` (for [`Waker::wait`]).
pub fn listener(node: &Node<Ipc>, name: &str) -> Result<Listener<Ipc>> {
    event_service(node, name)?
        .listener_builder()
        .create()
        .map_err(port_error("listener", name))
}

pub(crate) fn notify(notifier: &Notifier<Ipc>, name: &str) -> Result<()> {
    notifier
        .notify()
        .map(|_| ())
        .map_err(|e| anyhow!("notifying {name:?} failed: {e:?}"))
}

/// Loans an uninitialised payload and zeroes it (every message type here is valid all-zero, and
/// zeroing also clears the padding that goes over the wire).
/// Like [`zero`] for the first `head_bytes` bytes only, for a loaned payload of which the
/// receiver reads a prefix (a prior request's `count` states, a response's `count` actions):
/// zeroing all of a 6 KB request for a few states made every request take the whole chunk's
/// cache lines from the core that read it last.
///
/// Only for payloads loaned from iceoryx2's shared memory: its bytes come from the OS
/// zero-filled and are only ever overwritten with message values, so the bytes past
/// `head_bytes` hold zeros or an earlier message's values (valid for these all-integer/float
/// types, and never read: the header's count bounds what the receiver reads).
pub(crate) fn zero_head<T>(slot: &mut MaybeUninit<T>, head_bytes: usize) -> &mut T {
    assert!(head_bytes <= std::mem::size_of::<T>());
    // SAFETY: see above: the slot's bytes are initialised shared memory, and every message
    // type is a repr(C) struct of integers/floats/arrays for which any bytes are valid.
    unsafe {
        std::ptr::write_bytes(slot.as_mut_ptr() as *mut u8, 0, head_bytes);
        slot.assume_init_mut()
    }
}

pub(crate) fn zero<T>(slot: &mut MaybeUninit<T>) -> &mut T {
    // SAFETY: all message types are repr(C) structs of integers/floats/arrays: all-zero is valid.
    unsafe {
        std::ptr::write_bytes(slot.as_mut_ptr(), 0, 1);
        slot.assume_init_mut()
    }
}
