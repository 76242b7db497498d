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
    /// [`FLAG_LAST`] once the incarnation is stopping.
    last_flag: u32,
}

/// Acknowledged delivery: every message is kept until an [`Ack`] says a checkpoint of the
/// learner holds it, at most `window` of them not yet taken by the learner; what the learner did
/// not take is resent (go-back-N): after `resend_after` without ack progress (a message dropped
/// by a Zenoh tunnel, whose receiving side drops what it cannot buffer), or at once when acks
/// come from a new learner epoch (a learner restarted from its checkpoint takes again from the
/// checkpoint's position).
struct AckedSends {
    window: usize,
    resend_after: Duration,
    acks: Subscriber<Ipc, Ack, ()>,
    /// Sent and not yet in a checkpoint, in sequence order (contiguous sequence numbers).
    kept: VecDeque<Pending>,
    /// The next sequence number the current learner takes: later ones are in flight.
    taken: u64,
    /// The epoch of the learner whose acks count (`None`: none seen yet).
    epoch: Option<u32>,
    /// Resending: no new message goes out until every marked one went again.
    recovering: bool,
    /// Send-to-take round trips of messages taken without a resend, in microseconds.
    round_trips_us: Vec<u32>,
    /// When the oldest message in flight was sent or acknowledgements last progressed.
    last_progress: Instant,
    resent: u64,
    /// Most messages kept; beyond it the oldest copy is forgotten (and counted).
    keep_limit: usize,
    forgotten: u64,
}

/// One sent message kept for resending.
struct Pending {
    msg: Box<Experience>,
    /// When it was first sent; `None` once taken or resent (its round trip would be ambiguous).
    first_sent: Option<Instant>,
    /// Marked for resending (recovery after a stall or a learner restart).
    resend: bool,
}

impl AckedSends {
    fn front_seq(&self, next: u64) -> u64 {
        self.kept.front().map_or(next, |p| p.msg.seq)
    }

    /// Marks every kept message from `from` on for resending.
    fn resend_from(&mut self, from: u64) {
        for p in self.kept.iter_mut().filter(|p| p.msg.seq >= from) {
            p.resend = true;
            p.first_sent = None;
        }
        self.recovering = self.kept.iter().any(|p| p.resend);
        self.last_progress = Instant::now();
    }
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
            .map_err(port_error("publisher", &services.experience()))?;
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
            last_flag: 0,
        })
    }

    /// Switches to acknowledged delivery (see [`FLAG_ACKED`]): at most `window` messages in
    /// flight, resent after `resend_after` without ack progress, each kept until a checkpoint
    /// holds it (at most `keep_limit`). Acks arrive with a `F/broadcast/wake` notification, so
    /// wait on the policy listener while [`Delivery::WindowFull`].
    pub fn enable_acks(
        &mut self,
        node: &Node<Ipc>,
        fleet: &str,
        window: usize,
        resend_after: Duration,
        keep_limit: usize,
    ) -> Result<()> {
        if window == 0 {
            bail!("the ack window must be at least 1 message");
        }
        let name = Services::new(fleet)?.acks();
        let acks = acks_service(node, fleet)?
            .subscriber_builder()
            .create()
            .map_err(port_error("subscriber", &name))?;
        self.acked = Some(AckedSends {
            window,
            resend_after,
            acks,
            kept: VecDeque::new(),
            taken: self.seq,
            epoch: None,
            recovering: false,
            round_trips_us: Vec::new(),
            last_progress: Instant::now(),
            resent: 0,
            keep_limit: keep_limit.max(window),
            forgotten: 0,
        });
        Ok(())
    }

    /// Back to plain delivery (a lockstep fleet, which writes no checkpoints to wait for).
    pub fn disable_acks(&mut self) {
        self.acked = None;
    }

    /// Whether acknowledged delivery is on.
    pub fn acks_enabled(&self) -> bool {
        self.acked.is_some()
    }

    /// The learner epoch this actor has seen (its first policy's): acks of another epoch come
    /// from a restarted learner.
    pub fn expect_learner_epoch(&mut self, epoch: u32) {
        if let Some(acked) = &mut self.acked {
            acked.epoch.get_or_insert(epoch);
        }
    }

    /// The incarnation is stopping: its next messages carry [`FLAG_LAST`], so the learner
    /// saves a checkpoint soon and [`Self::kept`] drains.
    pub fn set_stopping(&mut self) {
        self.last_flag = FLAG_LAST;
    }

    /// Sequence number the next delivered message gets.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Messages sent but not yet taken by the learner (0 without acks).
    pub fn unacked(&self) -> usize {
        self.acked
            .as_ref()
            .map_or(0, |a| self.seq.saturating_sub(a.taken) as usize)
    }

    /// Messages kept until a checkpoint holds them (0 without acks).
    pub fn kept(&self) -> usize {
        self.acked.as_ref().map_or(0, |a| a.kept.len())
    }

    /// Kept copies forgotten because more than the keep limit waited for a checkpoint.
    pub fn forgotten(&self) -> u64 {
        self.acked.as_ref().map_or(0, |a| a.forgotten)
    }

    /// Messages resent (0 without acks).
    pub fn resent(&self) -> u64 {
        self.acked.as_ref().map_or(0, |a| a.resent)
    }

    /// Send-to-take round trips (µs) of the messages taken without a resend.
    pub fn round_trips_us(&self) -> &[u32] {
        self.acked.as_ref().map_or(&[], |a| &a.round_trips_us)
    }

    /// Reads every pending ack: forgets what a checkpoint holds, starts resending when acks
    /// come from a new learner or stalled for `resend_after`, a few messages at a time. Called
    /// by every send; call it while waiting.
    pub fn service_acks(&mut self) -> Result<()> {
        let next = self.seq;
        let Some(acked) = &mut self.acked else {
            return Ok(());
        };
        let mut progressed = false;
        let mut restarted_at = None;
        while let Some(sample) = acked
            .acks
            .receive()
            .map_err(|e| anyhow!("receiving acks failed: {e:?}"))?
        {
            let ack = sample.payload();
            if !admit(MsgKind::Ack, check_ack(ack)) {
                continue;
            }
            if ack.actor != self.actor || ack.incarnation != self.incarnation {
                continue;
            }
            while acked
                .kept
                .front()
                .is_some_and(|p| p.msg.seq < ack.durable_seq)
            {
                acked.kept.pop_front();
            }
            if acked.epoch != Some(ack.epoch) {
                // A new learner: it takes from its checkpoint's position on.
                acked.epoch = Some(ack.epoch);
                acked.taken = ack.next_seq;
                restarted_at = Some(ack.next_seq);
                continue;
            }
            if ack.next_seq > acked.taken {
                let front = acked.front_seq(next);
                let from = acked.taken.max(front);
                for seq in from..ack.next_seq.min(next) {
                    if let Some(p) = acked.kept.get_mut((seq - front) as usize) {
                        if let Some(sent) = p.first_sent.take() {
                            let us = sent.elapsed().as_micros().min(u32::MAX as u128) as u32;
                            acked.round_trips_us.push(us);
                        }
                        p.resend = false;
                    }
                }
                acked.taken = ack.next_seq;
                progressed = true;
            }
        }
        if let Some(from) = restarted_at {
            tracing::info!(
                "actor {}: a restarted learner takes from seq {from}: resending {} message(s)",
                self.actor,
                next.saturating_sub(from)
            );
            acked.resend_from(from);
        }
        if progressed {
            acked.last_progress = Instant::now();
            acked.recovering = acked.kept.iter().any(|p| p.resend);
        }
        if acked.taken >= next {
            acked.recovering = false;
            return Ok(());
        }
        if restarted_at.is_none() && acked.last_progress.elapsed() >= acked.resend_after {
            // Go-back-N: the learner takes only the next expected message, so everything not
            // taken goes again. Paced: a burst of a whole window from every actor at once can
            // overflow the tunnel again and never recover.
            tracing::warn!(
                "actor {}: no ack for {:?}: resending {} message(s) from seq {}",
                self.actor,
                acked.resend_after,
                next - acked.taken,
                acked.taken
            );
            let from = acked.taken;
            acked.resend_from(from);
        } else if !(acked.recovering && (progressed || restarted_at.is_some())) {
            return Ok(());
        }
        self.resend_next()
    }

    /// Resends the next [`RESEND_CHUNK`] messages marked for resending.
    fn resend_next(&mut self) -> Result<()> {
        let next = self.seq;
        let Some(acked) = &mut self.acked else {
            return Ok(());
        };
        let mut kept = std::mem::take(&mut acked.kept);
        let resend_from = kept.front().map_or(next, |p| p.msg.seq);
        let mut sent = 0u64;
        for p in kept.iter_mut().filter(|p| p.resend).take(RESEND_CHUNK) {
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
        acked.recovering = kept.iter().any(|p| p.resend);
        acked.kept = kept;
        acked.resent += sent;
        Ok(())
    }

    fn send_with(&mut self, fill: &dyn Fn(&mut Experience)) -> Result<Delivery> {
        self.service_acks()?;
        let (flags, resend_from) = match &self.acked {
            None => (0, 0),
            Some(a) if a.recovering || self.seq.saturating_sub(a.taken) >= a.window as u64 => {
                return Ok(Delivery::WindowFull)
            }
            Some(a) => (FLAG_ACKED | self.last_flag, a.front_seq(self.seq)),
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
            let acked = self.acked.as_mut().expect("acked sends are enabled");
            if acked.taken >= self.seq {
                acked.last_progress = Instant::now();
            }
            self.seq += 1;
            if acked.kept.len() >= acked.keep_limit {
                acked.kept.pop_front();
                acked.forgotten += 1;
                if acked.forgotten == 1 || acked.forgotten.is_multiple_of(1000) {
                    tracing::warn!(
                        "actor {}: {} messages wait for a checkpoint: forgot the oldest copy ({} so far; a learner killed now loses them)",
                        self.actor,
                        acked.keep_limit,
                        acked.forgotten
                    );
                }
            }
            acked.kept.push_back(Pending {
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
    /// States of an admitted message lie in it (when set).
    bounds: Option<StateBox>,
}

impl ExperienceSubscriber {
    /// Subscribes to fleet `fleet`'s experience.
    pub fn new(node: &Node<Ipc>, fleet: &str) -> Result<Self> {
        let services = Services::new(fleet)?;
        let subscriber = experience_service(node, fleet)?
            .subscriber_builder()
            .buffer_size(EXPERIENCE_BUFFER)
            .create()
            .map_err(port_error("subscriber", &services.experience()))?;
        let listener = listener(node, &services.learner_wake())?;
        Ok(Self {
            subscriber,
            listener,
            bounds: None,
        })
    }

    /// From now on a message with a state outside `bounds` (the domain's box) is dropped.
    pub fn set_state_box(&mut self, bounds: StateBox) {
        self.bounds = Some(bounds);
    }

    /// The next admitted message, if any: one that fails [`check_experience`] is dropped and
    /// counted ([`admit`]).
    pub fn receive(&mut self) -> Result<Option<ExperienceSample>> {
        let sample = receive_admitted(
            MsgKind::Experience,
            "experience",
            || self.subscriber.receive(),
            |s| check_experience(s.payload(), self.bounds),
        )?;
        Ok(sample.map(ExperienceSample))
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
