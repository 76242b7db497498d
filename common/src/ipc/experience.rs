//! `F/experience`: actors publish transitions and episodes (lossless, backpressure, optional
//! acknowledged delivery), the learner subscribes.

use std::collections::VecDeque;
use std::fmt::Debug;
use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, SendError};
use iceoryx2::prelude::{BackpressureStrategy, PortFactory};
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::*;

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
pub(crate) const RESEND_CHUNK: usize = 4;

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
    pub fn send_episode(&mut self, stats: &Episode, progress: Progress) -> Result<Delivery> {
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

pub(crate) fn zeroed_experience() -> Experience {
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
