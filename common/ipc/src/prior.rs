//! `F/prior`: the actors' batched request-response with the prior server.

use std::collections::HashMap;
use std::fmt::Debug;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::Node;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::ZeroCopySend;

use super::*;
use crate::domain::{Action, Point};
use crate::train::{InFlightPrior, PriorSource};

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
    /// How long a request as the actor core's [`PriorSource`] waits for its answer.
    timeout: Duration,
    /// `PriorResponse::model_version` of the last answer (0 before the first).
    answered_version: u64,
    /// The prior's promise from its last response (`PriorResponse::polls_until_ns`).
    server_polls_until_ns: u64,
    /// The goal every request carries (a goal-conditioned prior's run), or none.
    goal: Option<Point>,
    /// The next request's chunk, loaned while the last one waited for its answer (the loan is
    /// then off the next round trip's path).
    spare: Option<PriorLoan>,
    /// Off while the core is contended (contention.rs).
    backoff: super::SpinBackoff,
    /// Requests sent as an [`InFlightPrior`], oldest first.
    in_flight: Vec<Sent>,
}

/// A loaned, not yet written request.
type PriorLoan = iceoryx2::request_mut_uninit::RequestMutUninit<
    Ipc,
    std::mem::MaybeUninit<PriorRequest>,
    (),
    PriorResponse,
    (),
>;

/// How long an actor waits for a prior answer before falling back (`actor --prior-timeout-ms`).
pub const DEFAULT_PRIOR_TIMEOUT: Duration = Duration::from_millis(200);

/// Requests a [`PriorClient`] holds as an [`InFlightPrior`] (the actor core keeps two; the
/// service allows each client four active requests, common/ipc/src/fleet.rs).
const MAX_IN_FLIGHT: usize = 2;

/// Longest a [`PriorClient`] spins (yielding its core) for an answer it expects soon.
pub const MAX_PRIOR_SPIN: Duration = Duration::from_micros(500);

/// A request-response client, the notifier that wakes its server, and that notifier's name.
pub(crate) type ClientAndWake<Req, Res> = (Client<Ipc, Req, (), Res, ()>, Notifier<Ipc>, String);

/// A client on fleet `fleet`'s request-response service `which` (`F/prior`, `F/prior/swap`),
/// with the notifier that wakes the prior (`F/prior/wake`) and that notifier's name.
pub(crate) fn prior_client<Req: Debug + ZeroCopySend, Res: Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    fleet: &str,
    which: fn(&Services) -> String,
) -> Result<ClientAndWake<Req, Res>> {
    let services = Services::new(fleet)?;
    let client = request_response_service(node, fleet, which)?
        .client_builder()
        .create()
        .map_err(port_error("client", &which(&services)))?;
    let wake_name = services.prior_wake();
    let wake = notifier(node, &wake_name)?;
    Ok((client, wake, wake_name))
}

impl PriorClient {
    /// The client of actor `actor` (its id routes the prior's wake-up to `F/actor/{actor}/wake`).
    pub fn new(node: &Node<Ipc>, fleet: &str, actor: u32) -> Result<Self> {
        let (client, wake, wake_name) = prior_client(node, fleet, Services::prior)?;
        let services = Services::new(fleet)?;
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
            timeout: DEFAULT_PRIOR_TIMEOUT,
            answered_version: 0,
            server_polls_until_ns: 0,
            goal: None,
            spare: None,
            backoff: super::SpinBackoff::default(),
            in_flight: Vec::with_capacity(MAX_IN_FLIGHT),
        })
    }

    /// How long a request made as a [`PriorSource`] waits (default [`DEFAULT_PRIOR_TIMEOUT`]).
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Ask toward `goal` (the run's target goal, for a goal-conditioned prior) or without one:
    /// an answer from a prior of the other kind is refused.
    pub fn set_goal(&mut self, goal: Option<Point>) {
        self.goal = goal;
    }

    /// The model version of the last answer (`PriorResponse::model_version`; 0 before one).
    pub fn answered_version(&self) -> u64 {
        self.answered_version
    }

    /// Refuse answers of a prior whose model was trained for another environment than the one
    /// with this `Domain::environment_fingerprint`.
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
        match self.send(states, seeds)? {
            Some(sent) => self.wait(sent, timeout),
            None => Ok(None),
        }
    }

    /// The first half of [`PriorClient::request`]: sends the request (`None`: no prior is
    /// connected). [`PriorClient::wait`] takes its answer.
    fn send(&mut self, states: &[[f64; STATE_DIM]], seeds: &[u64]) -> Result<Option<Sent>> {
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
        let spin = if self.backoff.may_spin() {
            self.spin
                .max(Duration::from_secs_f64(2.0 * self.recent_s).min(MAX_PRIOR_SPIN))
        } else {
            // a contended core: promise no polling, sleep until the prior notifies
            Duration::ZERO
        };
        // The promise this request carries: poll until then before sleeping (the wait reads
        // the clock before each receive, so its last receive comes after this time).
        let polls_until_ns = monotonic_ns() + spin.as_nanos() as u64;
        let mut request = match self.spare.take() {
            Some(loan) => loan,
            None => self
                .client
                .loan_uninit()
                .map_err(|e| anyhow!("loaning a prior request failed: {e:?}"))?,
        };
        let msg = zero_head(
            request.payload_mut(),
            std::mem::offset_of!(PriorRequest, states),
        );
        msg.header = MsgHeader::current();
        msg.actor = self.actor;
        msg.count = n as u32;
        msg.request_id = request_id;
        msg.polls_until_ns = polls_until_ns;
        msg.has_goal = self.goal.is_some() as u32;
        msg.goal = self.goal.unwrap_or_default();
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
        if !peer_still_polls(self.server_polls_until_ns) {
            notify(&self.wake, &self.wake_name)?;
        }
        Ok(Some(Sent {
            pending,
            request_id,
            n,
            start,
            polls_until_ns,
        }))
    }

    /// The second half of [`PriorClient::request`]: the answer to `sent`, or `Ok(None)` when
    /// the timeout (counted from the send) passes, the prior goes, or termination was requested.
    fn wait(&mut self, sent: Sent, timeout: Duration) -> Result<Option<&[[f32; ACTION_DIM]]>> {
        let Sent {
            pending,
            request_id,
            n,
            start,
            polls_until_ns,
        } = sent;
        loop {
            let polling = monotonic_ns() < polls_until_ns;
            // Read the connection state before receiving: the server sends, then drops the
            // request, so "disconnected" seen first means any response is already readable.
            let disconnected = !pending.is_connected();
            if let Some(response) = receive_response(&pending, request_id)? {
                return self.accept(response.payload(), request_id, n, start);
            }
            let elapsed = start.elapsed();
            if disconnected || elapsed >= timeout || termination_requested() {
                return Ok(None);
            }
            if polling {
                if self.spare.is_none() {
                    // (a failed loan is retried, and reported, by the next request)
                    self.spare = self.client.loan_uninit().ok();
                }
                // Look again a few times, then yield, never a pure spin: the prior may need
                // this very core (a pure spin measured 520 us round trips instead of 6 us on
                // the shared 2 cores).
                for _ in 0..POLLS_PER_YIELD {
                    std::hint::spin_loop();
                    if let Some(response) = receive_response(&pending, request_id)? {
                        return self.accept(response.payload(), request_id, n, start);
                    }
                }
                self.backoff.yield_now();
                continue;
            }
            // Sleep until the prior notifies `F/actor/{id}/wake`: it does for a response sent
            // later than shortly before `polls_until_ns` (a stale notification from an earlier,
            // timed-out request only causes one more loop).
            match self.listener.timed_wait(|_| {}, timeout - elapsed) {
                Ok(_) => {}
                Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
                Err(e) => bail!("waiting for prior response {request_id} failed: {e:?}"),
            }
        }
    }

    /// Checks the answer `r` to request `request_id` of `n` states (sent at `start`) and
    /// keeps its actions and the prior's promise.
    fn accept(
        &mut self,
        r: &PriorResponse,
        request_id: u64,
        n: usize,
        start: Instant,
    ) -> Result<Option<&[[f32; ACTION_DIM]]>> {
        // A refused answer is as good as none: the caller falls back (a prior_fallback).
        if !admit(
            MsgKind::PriorResponse,
            check_prior_response(r, request_id, n),
        ) {
            return Ok(None);
        }
        if let Some(want) = self.expect_domain {
            if r.domain_fingerprint != want {
                bail!(
                    "the prior serves a model trained for another domain (domain fingerprint {:016x}, this actor's is {want:016x}): give `prior serve` a model trained for this domain, or run the actors with the model's domain",
                    r.domain_fingerprint
                );
            }
        }
        match (r.goal_conditioned != 0, self.goal.is_some()) {
            (true, false) => bail!(
                "the prior serves a goal-conditioned model and this actor gives it no goal: run the learner with --prior-goal (arm cap-goal), or give `prior serve` a model trained without --goal-conditioned"
            ),
            (false, true) => bail!(
                "this actor asks toward its task's goal (--prior-goal) but the prior serves a model that is not goal-conditioned: give `prior serve` a model trained with --goal-conditioned"
            ),
            _ => {}
        }
        self.server_polls_until_ns = r.polls_until_ns;
        let took = start.elapsed().as_secs_f64();
        self.recent_s = if self.recent_s == 0.0 {
            took
        } else {
            0.8 * self.recent_s + 0.2 * took
        };
        self.answered_version = r.model_version;
        self.actions.clear();
        self.actions.extend_from_slice(&r.actions[..n]);
        Ok(Some(&self.actions))
    }
}

/// The response to request `request_id`, if it has arrived.
fn receive_response(
    pending: &PendingPrior,
    request_id: u64,
) -> Result<Option<iceoryx2::response::Response<Ipc, PriorResponse, ()>>> {
    pending
        .receive()
        .map_err(|e| anyhow!("receiving prior response {request_id} failed: {e:?}"))
}

/// A sent request, waiting for its response.
type PendingPrior =
    iceoryx2::pending_response::PendingResponse<Ipc, PriorRequest, (), PriorResponse, ()>;

/// A request [`PriorClient::send`] sent, for [`PriorClient::wait`].
struct Sent {
    pending: PendingPrior,
    request_id: u64,
    n: usize,
    start: Instant,
    polls_until_ns: u64,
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
    /// Whether the served model takes a goal (every response says it).
    goal_conditioned: bool,
    model_version: u64,
    notifications_sent: u64,
    /// [`PriorServer::respond_all`]'s list of actors to notify, kept for its capacity.
    woken: Vec<(u32, u64)>,
    /// States of an admitted request lie in it (when set).
    bounds: Option<StateBox>,
}

impl PriorServer {
    /// The server of fleet `fleet` for a model trained for the domain with this
    /// `Domain::fingerprint` (every response carries it).
    pub fn new(node: &Node<Ipc>, fleet: &str, domain_fingerprint: u64) -> Result<Self> {
        let services = Services::new(fleet)?;
        let server = prior_service(node, fleet)?
            .server_builder()
            .create()
            .map_err(port_error("server", &services.prior()))?;
        let listener = listener(node, &services.prior_wake())?;
        Ok(Self {
            server,
            listener,
            services,
            pending: Vec::new(),
            notifiers: HashMap::new(),
            domain_fingerprint,
            goal_conditioned: false,
            model_version: 0,
            notifications_sent: 0,
            woken: Vec::new(),
            bounds: None,
        })
    }

    /// From now on a request with a state (or goal) outside `bounds` is dropped.
    pub fn set_state_box(&mut self, bounds: StateBox) {
        self.bounds = Some(bounds);
    }

    /// Tell the actors (every response) whether the served model is goal-conditioned
    /// (default: not).
    pub fn set_goal_conditioned(&mut self, conditioned: bool) {
        self.goal_conditioned = conditioned;
    }

    /// The model version every later response carries (`PriorResponse::model_version`).
    pub fn set_model_version(&mut self, version: u64) {
        self.model_version = version;
    }

    /// Receives every pending request. Returns how many are now held; they stay held until
    /// [`PriorServer::respond_all`]. A request that fails [`check_prior_request`] is dropped
    /// and counted ([`admit`]).
    pub fn drain(&mut self) -> Result<usize> {
        // A refused request is dropped unanswered: its client times out and falls back to
        // uniform exploration (a counted prior_fallback).
        while let Some(active) = receive_admitted(
            MsgKind::PriorRequest,
            "prior requests",
            || self.server.receive(),
            |a| check_prior_request(a.payload(), self.bounds),
        )? {
            self.pending.push(active);
        }
        Ok(self.pending.len())
    }

    /// The held requests, in arrival order.
    pub fn requests(&self) -> impl Iterator<Item = &PriorRequest> {
        self.pending.iter().map(|a| a.payload())
    }

    /// Answers every held request: `fill(i, request, actions)` writes `request.count` actions
    /// for the i-th request (same order as [`PriorServer::requests`]); every response carries
    /// `polls_until_ns`, this server's promise to poll its request port at or after that
    /// [`monotonic_ns`] time before it sleeps. Then notifies `F/actor/{id}/wake` of each
    /// requesting actor that is not still polling for its answer (`PriorRequest::polls_until_ns`;
    /// notifiers are opened on `node` at first use). Returns how many responses were sent
    /// (requests whose client already gave up are skipped).
    pub fn respond_all(
        &mut self,
        node: &Node<Ipc>,
        polls_until_ns: u64,
        mut fill: impl FnMut(usize, &PriorRequest, &mut [[f32; ACTION_DIM]]),
    ) -> Result<usize> {
        let mut sent = 0;
        // (actor, the earliest promise among its answered requests); both vectors keep their
        // capacity from one batch to the next
        let mut woken = std::mem::take(&mut self.woken);
        woken.clear();
        let mut pending = std::mem::take(&mut self.pending);
        for (i, active) in pending.drain(..).enumerate() {
            if !active.is_connected() {
                continue;
            }
            let req = active.payload();
            let (n, actor, promise) = (req.count as usize, req.actor, req.polls_until_ns);
            let mut response = active
                .loan_uninit()
                .map_err(|e| anyhow!("loaning a prior response failed: {e:?}"))?;
            let msg = zero_head(
                response.payload_mut(),
                std::mem::offset_of!(PriorResponse, actions),
            );
            msg.header = MsgHeader::current();
            msg.count = req.count;
            msg.request_id = req.request_id;
            msg.domain_fingerprint = self.domain_fingerprint;
            msg.model_version = self.model_version;
            msg.polls_until_ns = polls_until_ns;
            msg.goal_conditioned = self.goal_conditioned as u32;
            fill(i, req, &mut msg.actions[..n]);
            // SAFETY: zero() initialised the whole payload.
            let response = unsafe { response.assume_init() };
            match response.send() {
                Ok(()) => {
                    sent += 1;
                    match woken.iter_mut().find(|(a, _)| *a == actor) {
                        Some((_, p)) => *p = (*p).min(promise),
                        None => woken.push((actor, promise)),
                    }
                }
                Err(e) => tracing::warn!(
                    "prior response {} to actor {actor} not delivered: {e:?}",
                    req.request_id
                ),
            }
        }
        self.pending = pending;
        for &(actor, promise) in &woken {
            // read the clock after every send: a skipped notification needs the response
            // visible before the actor's last promised poll
            if peer_still_polls(promise) {
                continue;
            }
            let name = self.services.actor_wake(actor);
            let notifier = match self.notifiers.entry(actor) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(notifier(node, &name)?),
            };
            notify(notifier, &name)?;
            self.notifications_sent += 1;
        }
        self.woken = woken;
        Ok(sent)
    }

    /// How many wake-up notifications [`PriorServer::respond_all`] has sent to actors.
    pub fn notifications_sent(&self) -> u64 {
        self.notifications_sent
    }

    /// The `F/prior/wake` listener, to combine with a [`ControlSubscriber`]'s in a [`Waker`].
    pub fn listener(&self) -> &Listener<Ipc> {
        &self.listener
    }
}

/// The prior over iceoryx2, as the actor core asks it: one batched request per step; no answer
/// within the timeout (or no prior at all) is a fallback, not an error.
impl PriorSource for PriorClient {
    fn sample_into(&mut self, states: &[Point], seeds: &[u64], out: &mut [Action]) -> Result<bool> {
        self.sample_overlapped(states, seeds, out, &mut || {})
    }

    /// Runs `meanwhile` between sending the request and waiting for its answer (always, also
    /// when no prior is connected), so the actor's own work overlaps the prior's.
    fn sample_overlapped(
        &mut self,
        states: &[Point],
        seeds: &[u64],
        out: &mut [Action],
        meanwhile: &mut dyn FnMut(),
    ) -> Result<bool> {
        let sent = self.send(states, seeds);
        meanwhile();
        let timeout = self.timeout;
        let answer = match sent? {
            Some(sent) => self.wait(sent, timeout)?,
            None => None,
        };
        match answer {
            Some(answer) => {
                copy_actions(answer, out);
                Ok(true)
            }
            None => Ok(false),
        }
    }

    fn answered_version(&self) -> u64 {
        self.answered_version
    }

    fn in_flight(&mut self) -> Option<&mut dyn InFlightPrior> {
        Some(self)
    }
}

/// Two requests in flight (the actor core's halves); the ticket is the request id.
impl InFlightPrior for PriorClient {
    fn send(&mut self, states: &[Point], seeds: &[u64]) -> Result<Option<u64>> {
        let Some(sent) = PriorClient::send(self, states, seeds)? else {
            return Ok(None);
        };
        if self.in_flight.len() == MAX_IN_FLIGHT {
            // one no caller waits for any more (its actor core is gone): its slot is needed
            self.in_flight.remove(0);
        }
        let ticket = sent.request_id;
        self.in_flight.push(sent);
        Ok(Some(ticket))
    }

    fn receive(&mut self, ticket: u64, out: &mut [Action]) -> Result<Option<u64>> {
        let Some(k) = self.in_flight.iter().position(|s| s.request_id == ticket) else {
            bail!("prior request {ticket} is not in flight on this client");
        };
        let sent = self.in_flight.remove(k);
        let timeout = self.timeout;
        // The spin follows how long a wait takes, not send to answer: that time includes the
        // actor's own work between the two (docs/performance.md, two requests in flight).
        let (before, waited_from) = (self.recent_s, Instant::now());
        let Some(answer) = self.wait(sent, timeout)? else {
            return Ok(None);
        };
        copy_actions(answer, out);
        let waited = waited_from.elapsed().as_secs_f64();
        self.recent_s = if before == 0.0 {
            waited
        } else {
            0.8 * before + 0.2 * waited
        };
        Ok(Some(self.answered_version))
    }
}

/// The answer's f32 actions as the actor's.
fn copy_actions(answer: &[[f32; ACTION_DIM]], out: &mut [Action]) {
    for (a, r) in out.iter_mut().zip(answer) {
        // exact: the server sends PriorModel's clipped samples as f32
        *a = [r[0] as f64, r[1] as f64];
    }
}
