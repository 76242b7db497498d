//! Learner-to-everyone ports: policy, control, credit and acks. All four are one shape, a
//! [`Broadcaster`] (a publisher, the `F/broadcast/wake` notifier and the late-subscriber
//! handshake) and a subscriber that drains its port when `F/broadcast/wake` fires; the types
//! below only add what their message needs.

use std::fmt::Debug;

use anyhow::{anyhow, bail, Result};
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{IceoryxSend, PortFactory, ZeroCopySend};
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::*;

/// The publishing half every learner-to-everyone service shares: send, then wake everyone on
/// `F/broadcast/wake`; and [`Broadcaster::maintain`], because iceoryx2 hands a history-1 sample
/// to a late subscriber only when the *publisher* updates its connections.
pub struct Broadcaster<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend> {
    service: PubSubFactory<Ipc, P, H>,
    publisher: Publisher<Ipc, P, H>,
    wake: Notifier<Ipc>,
    wake_name: String,
    name: String,
    subscribers_seen: usize,
}

impl<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend> Broadcaster<P, H> {
    /// A publisher on `service` (named `name`), made by `create` (which sets the port's options).
    pub fn new(
        node: &Node<Ipc>,
        fleet: &str,
        service: PubSubFactory<Ipc, P, H>,
        name: String,
        create: impl FnOnce(
            &PubSubFactory<Ipc, P, H>,
        ) -> Result<Publisher<Ipc, P, H>, PublisherCreateError>,
    ) -> Result<Self> {
        let publisher = create(&service).map_err(port_error("publisher", &name))?;
        let wake_name = Services::new(fleet)?.broadcast_wake();
        let wake = notifier(node, &wake_name)?;
        Ok(Self {
            service,
            publisher,
            wake,
            wake_name,
            name,
            subscribers_seen: 0,
        })
    }

    /// [`Broadcaster::new`] with the publisher's default options.
    pub fn with_defaults(
        node: &Node<Ipc>,
        fleet: &str,
        service: PubSubFactory<Ipc, P, H>,
        name: String,
    ) -> Result<Self> {
        Self::new(node, fleet, service, name, |s| {
            s.publisher_builder().create()
        })
    }

    /// The port, to loan and send a sample; call [`Broadcaster::sent`] afterwards.
    pub fn publisher(&self) -> &Publisher<Ipc, P, H> {
        &self.publisher
    }

    /// After sending: everyone subscribed now has the sample; wake them.
    pub fn sent(&mut self) -> Result<()> {
        self.subscribers_seen = self.service.dynamic_config().number_of_subscribers();
        notify(&self.wake, &self.wake_name)
    }

    /// Call regularly (every loop iteration is fine: cheap when nothing changed): hands the
    /// last sample to subscribers that joined since the last send and wakes them.
    pub fn maintain(&mut self) -> Result<()> {
        let n = self.service.dynamic_config().number_of_subscribers();
        if n != self.subscribers_seen {
            self.publisher.update_connections().map_err(|e| {
                anyhow!("updating the connections of {:?} failed: {e:?}", self.name)
            })?;
            if n > self.subscribers_seen {
                notify(&self.wake, &self.wake_name)?;
            }
            self.subscribers_seen = n;
        }
        Ok(())
    }
}

/// A subscriber of buffer 1 (only the newest sample matters) on `service` named `name`.
fn newest_only<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend>(
    service: &PubSubFactory<Ipc, P, H>,
    name: &str,
) -> Result<Subscriber<Ipc, P, H>> {
    service
        .subscriber_builder()
        .buffer_size(1)
        .create()
        .map_err(port_error::<SubscriberCreateError>("subscriber", name))
}

/// The subscribing half of a learner-to-everyone service that wakes on `F/broadcast/wake`
/// (policy, control): a [`newest_only`] subscriber and the listener the learner notifies after
/// it publishes.
struct BroadcastSubscriber<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend> {
    subscriber: Subscriber<Ipc, P, H>,
    listener: Listener<Ipc>,
}

impl<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend> BroadcastSubscriber<P, H> {
    /// Subscribes to `service`, fleet `fleet`'s service `which`.
    fn new(
        node: &Node<Ipc>,
        fleet: &str,
        service: &PubSubFactory<Ipc, P, H>,
        which: fn(&Services) -> String,
    ) -> Result<Self> {
        let services = Services::new(fleet)?;
        let subscriber = newest_only(service, &which(&services))?;
        let listener = listener(node, &services.broadcast_wake())?;
        Ok(Self {
            subscriber,
            listener,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Acks (learner -> actors that send with FLAG_ACKED)
// ---------------------------------------------------------------------------------------------

/// One actor incarnation's ack ([`Ack`]'s fields).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AckLine {
    pub actor: u32,
    pub incarnation: u32,
    pub next_seq: u64,
    pub durable_seq: u64,
}

/// Learner side of `F/acks`; the actors' side is inside [`ExperiencePublisher`].
pub struct AckPublisher(Broadcaster<Ack, ()>);

impl AckPublisher {
    /// The learner's ack port of fleet `fleet`.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let name = Services::new(fleet)?.acks();
        Broadcaster::with_defaults(node, fleet, acks_service(node, fleet)?, name).map(Self)
    }

    /// Publishes one ack per line, from the learner of `epoch`, then wakes everyone once.
    pub fn send(&mut self, epoch: u32, acks: &[AckLine]) -> Result<()> {
        if acks.is_empty() {
            return Ok(());
        }
        for &AckLine {
            actor,
            incarnation,
            next_seq,
            durable_seq,
        } in acks
        {
            let mut sample = self
                .0
                .publisher()
                .loan_uninit()
                .map_err(|e| anyhow!("loaning an ack failed: {e:?}"))?;
            *zero(sample.payload_mut()) = Ack {
                header: MsgHeader::current(),
                actor,
                incarnation,
                next_seq,
                durable_seq,
                epoch,
                _pad: 0,
            };
            // SAFETY: the whole payload was written.
            let sample = unsafe { sample.assume_init() };
            sample
                .send()
                .map_err(|e| anyhow!("sending an ack to actor {actor} failed: {e:?}"))?;
        }
        self.0.sent()
    }
}

// ---------------------------------------------------------------------------------------------
// Policy
// ---------------------------------------------------------------------------------------------

/// Learner side of `F/policy`.
pub struct PolicyPublisher {
    port: Broadcaster<[f32], PolicyHeader>,
    param_count: usize,
}

impl PolicyPublisher {
    /// A publisher of `param_count` parameters per message.
    pub fn new(node: &Node<Ipc>, fleet: &str, param_count: usize) -> Result<Self> {
        if param_count == 0 || param_count > u32::MAX as usize {
            bail!("a policy needs 1..=u32::MAX parameters, got {param_count}");
        }
        let name = Services::new(fleet)?.policy();
        let service = latest_only_slices(node, fleet, Services::policy)?;
        let port = Broadcaster::new(node, fleet, service, name, |s| {
            s.publisher_builder()
                .initial_max_slice_len(param_count)
                .create()
        })?;
        Ok(Self { port, param_count })
    }

    /// Publishes `params` with `header` (its `header`, `param_count` and `published_unix_ns`
    /// fields are set here) and wakes everyone.
    pub fn publish(&mut self, header: PolicyHeader, params: &[f32]) -> Result<()> {
        if params.len() != self.param_count {
            bail!(
                "publishing a policy of {} parameters on a publisher made for {}",
                params.len(),
                self.param_count
            );
        }
        let mut sample = self
            .port
            .publisher()
            .loan_slice_uninit(params.len())
            .map_err(|e| anyhow!("loaning a policy sample failed: {e:?}"))?;
        let h = sample.user_header_mut();
        *h = header;
        h.header = MsgHeader::current();
        h.param_count = params.len() as u32;
        h.published_unix_ns = unix_ns();
        sample.write_from_slice(params).send().map_err(|e| {
            anyhow!(
                "sending the policy of {} updates failed: {e:?}",
                header.updates
            )
        })?;
        self.port.sent()
    }

    /// See [`Broadcaster::maintain`].
    pub fn maintain(&mut self) -> Result<()> {
        self.port.maintain()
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

/// Actor side of `F/policy` (plus the `F/broadcast/wake` listener shared with control and
/// credit).
pub struct PolicySubscriber(BroadcastSubscriber<[f32], PolicyHeader>);

impl PolicySubscriber {
    /// Subscribes to fleet `fleet`'s policy.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let service = latest_only_slices(node, fleet, Services::policy)?;
        BroadcastSubscriber::new(node, fleet, &service, Services::policy).map(Self)
    }

    /// The newest policy received since the last call, if any (older pending ones are skipped).
    pub fn latest(&mut self) -> Result<Option<PolicySample>> {
        let mut newest = None;
        while let Some(s) = receive_admitted(
            MsgKind::Policy,
            "a policy",
            || self.0.subscriber.receive(),
            |s| check_policy(s.user_header(), s.payload()),
        )? {
            newest = Some(s);
        }
        Ok(newest.map(PolicySample))
    }

    /// The `F/broadcast/wake` listener, for a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.0.listener
    }
}

// ---------------------------------------------------------------------------------------------
// Control
// ---------------------------------------------------------------------------------------------

/// Learner side of `F/control`.
pub struct ControlPublisher(Broadcaster<Control, ()>);

impl ControlPublisher {
    /// A control publisher for fleet `fleet`.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let name = Services::new(fleet)?.control();
        Broadcaster::with_defaults(node, fleet, control_service(node, fleet)?, name).map(Self)
    }

    /// Publishes `stop` (true: the run is over) and wakes everyone.
    pub fn send(&mut self, stop: bool) -> Result<()> {
        let msg = Control {
            header: MsgHeader::current(),
            stop: stop as u32,
            _pad: 0,
        };
        self.0
            .publisher()
            .send_copy(msg)
            .map_err(|e| anyhow!("sending control failed: {e:?}"))?;
        self.0.sent()
    }

    /// See [`Broadcaster::maintain`]: late subscribers get the last control message.
    pub fn maintain(&mut self) -> Result<()> {
        self.0.maintain()
    }
}

/// Actor/prior side of `F/control` (plus a `F/broadcast/wake` listener).
pub struct ControlSubscriber {
    port: BroadcastSubscriber<Control, ()>,
    stopped: bool,
}

impl ControlSubscriber {
    /// Subscribes to fleet `fleet`'s control messages.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let service = control_service(node, fleet)?;
        let port = BroadcastSubscriber::new(node, fleet, &service, Services::control)?;
        Ok(Self {
            port,
            stopped: false,
        })
    }

    /// Reads pending control messages; returns true once a stop was received (sticky).
    pub fn stop_requested(&mut self) -> Result<bool> {
        while let Some(sample) = receive_admitted(
            MsgKind::Control,
            "control",
            || self.port.subscriber.receive(),
            |s| check_control(s.payload()),
        )? {
            if sample.payload().stop != 0 {
                self.stopped = true;
            }
        }
        Ok(self.stopped)
    }

    /// The `F/broadcast/wake` listener, for a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.port.listener
    }
}

// ---------------------------------------------------------------------------------------------
// Credit (the rate limiter's table: common/core/src/limiter.rs)
// ---------------------------------------------------------------------------------------------

/// Learner side of `F/credit`.
pub struct CreditPublisher(Broadcaster<[Credit], CreditHeader>);

impl CreditPublisher {
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let name = Services::new(fleet)?.credit();
        let service = latest_only_slices(node, fleet, Services::credit)?;
        Broadcaster::new(node, fleet, service, name, |s| {
            s.publisher_builder()
                .initial_max_slice_len(MAX_ACTORS)
                .create()
        })
        .map(Self)
    }

    /// Publishes the whole table (at most [`MAX_ACTORS`] entries) and wakes everyone.
    pub fn publish(&mut self, epoch: u32, updates: u64, table: &[Credit]) -> Result<()> {
        if table.len() > MAX_ACTORS {
            bail!("credit for {} actors: at most {MAX_ACTORS}", table.len());
        }
        let mut sample = self
            .0
            .publisher()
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
        self.0.sent()
    }

    /// See [`Broadcaster::maintain`]: late subscribers get the last table.
    pub fn maintain(&mut self) -> Result<()> {
        self.0.maintain()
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
        let subscriber = newest_only(&latest_only_slices(node, fleet, Services::credit)?, &name)?;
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
        while let Some(sample) = receive_admitted(
            MsgKind::Credit,
            "credit",
            || self.subscriber.receive(),
            |s| check_credit(s.user_header(), s.payload()),
        )? {
            // A new learner's table replaces the old one, even without this actor.
            self.mine = sample
                .payload()
                .iter()
                .find(|c| c.actor == self.actor && c.incarnation == self.incarnation)
                .copied();
        }
        Ok(self.mine)
    }
}
