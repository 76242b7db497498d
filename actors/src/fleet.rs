//! The actor in a fleet: the actor core (common/core/src/train/actor.rs) wired to the learner's
//! policy, control and credit broadcasts, the prior server and the experience channel.
//! Per round: wait for credit if out of it (async fleets), select actions, step, queue the
//! experience, send it (backpressure stops the stepping), take the newest policy; a lockstep
//! actor waits for the policy trained on every step.

use crate::outbox::{Outbox, Outgoing};
use crate::Args;
use anyhow::{bail, Result};
use common::ddpg::{new_actor, DdpgConfig};
use common::domain::{Action, Domain, Point};
use common::explore::Method;
use common::ipc::{
    self, ControlSubscriber, CreditSubscriber, Delivery, ExperiencePublisher, PolicyHeader,
    PolicySubscriber, PriorClient, Progress, Wake, Waker,
};
use common::nn::Mlp;
use common::train::{Acted, ActorCore, ActorRun, PriorSource};
use std::time::{Duration, Instant};

/// Messages in flight (sent, not yet taken) of an actor next to its learner.
const DEFAULT_ACK_WINDOW: usize = 64;

/// How long an actor stopped by SIGTERM waits for a checkpoint to hold what it sent.
const STOP_PATIENCE: Duration = Duration::from_secs(5);

/// How often an actor held back without credit reminds the learner that it exists.
const REANNOUNCE: Duration = Duration::from_secs(1);

/// How long a lockstep actor waits for one prior answer before it fails.
const LOCKSTEP_PRIOR_PATIENCE: Duration = Duration::from_secs(120);

/// A lockstep actor's prior: it asks again (the same states and seeds, so the same answer)
/// until the prior answers, and fails after `patience` instead of falling back.
struct PatientPrior<'a> {
    client: &'a mut PriorClient,
    patience: Duration,
}

// (Its default `sample_overlapped` overlaps nothing: a lockstep actor has one copy, so a
// step asks the prior or acts greedily, never both.)
impl PriorSource for PatientPrior<'_> {
    fn sample_into(&mut self, states: &[Point], seeds: &[u64], out: &mut [Action]) -> Result<bool> {
        let deadline = Instant::now() + self.patience;
        while !self.client.sample_into(states, seeds, out)? {
            if ipc::termination_requested() {
                return Ok(false);
            }
            if Instant::now() >= deadline {
                bail!(
                    "the prior did not answer for {} s, and a lockstep run never falls back (that would change its numbers): see the prior's log",
                    self.patience.as_secs()
                );
            }
            // No prior connected answers at once: do not spin on it.
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(true)
    }

    fn answered_version(&self) -> u64 {
        self.client.answered_version()
    }
}

/// The latest policy: network, version and the learner's counts.
struct Policy {
    net: Mlp<f32>,
    version: u64,
    /// The publishing learner's epoch (a resumed learner reuses version numbers).
    epoch: u32,
    /// Gradient updates behind this policy (stamped on every transition it chooses).
    updates: u64,
    env_steps: u64,
    stop: bool,
    /// Publication-to-arrival delay of every new version taken, in microseconds.
    latencies_us: Vec<u32>,
}

pub fn run(args: &Args) -> Result<()> {
    let (fleet, id) = check_args(args)?;
    let ports = Ports::open(args, fleet, id)?;
    let Some(mut actor) = ActorService::join(args, fleet, id, ports)? else {
        return Ok(());
    };
    actor.announce()?;
    loop {
        if actor.stop_requested()? {
            break;
        }
        // Rate limit: once this incarnation has produced what its credit allows, send what it
        // holds and wait for more.
        if !actor.lockstep && actor.wait_for_credit()? {
            break;
        }
        actor.act()?;
        actor.queue();
        actor.send()?;
        actor.await_policy()?;
    }
    actor.finish()
}

/// The flags an actor checks before it opens a port: (fleet, id).
fn check_args(args: &Args) -> Result<(&str, u32)> {
    let (Some(fleet), Some(id)) = (args.fleet.as_deref(), args.id) else {
        bail!("an actor needs --fleet NAME and --id N");
    };
    if args.envs == 0 || args.batch == 0 || args.batch > ipc::MAX_TRANSITIONS_PER_MSG {
        bail!(
            "--envs must be >= 1 and --batch in 1..={}",
            ipc::MAX_TRANSITIONS_PER_MSG
        );
    }
    if args.envs as usize > ipc::MAX_PRIOR_BATCH {
        bail!(
            "--envs must be at most {} (one prior request per step)",
            ipc::MAX_PRIOR_BATCH
        );
    }
    // Checked before waiting for a learner, not when its first policy comes.
    if args.outbox == 0 || args.prior_timeout_ms == 0 || args.learner_timeout_s == 0 {
        bail!("--outbox, --prior-timeout-ms and --learner-timeout-s must be at least 1");
    }
    if let Some(path) = args.record.as_deref().filter(|p| p.is_dir()) {
        bail!(
            "--record {} is a folder: give the trajectory CSV's file name",
            path.display()
        );
    }
    Ok((fleet, id))
}

/// An actor's ports, all opened before the first policy: on an actor site the tunnel starts
/// only once every bridged service exists here (`F/acks` and `F/credit` among them).
struct Ports {
    policy_sub: PolicySubscriber,
    control: ControlSubscriber,
    publisher: ExperiencePublisher,
    prior: PriorClient,
    /// The rate limiter's credit (async fleets; a lockstep actor waits for every step's policy).
    credit: CreditSubscriber,
    waker: Waker,
    incarnation: u32,
    ack_window: usize,
    /// Last: the ports above need it alive.
    _node: ipc::IpcNode,
}

impl Ports {
    fn open(args: &Args, fleet: &str, id: u32) -> Result<Self> {
        let node = ipc::open_node(fleet, 0, &format!("actor-{id}"))?;
        let policy_sub = PolicySubscriber::new(&node, fleet)?;
        let control = ControlSubscriber::new(&node, fleet)?;
        // A restarted actor gets a new incarnation, so the learner tells its messages apart.
        let incarnation = (std::process::id()
            ^ (std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)?
                .subsec_nanos()))
            | 1;
        let mut publisher =
            ExperiencePublisher::new(&node, fleet, id, incarnation, Duration::from_secs(2))?;
        let ack_window = args.ack_window.unwrap_or(DEFAULT_ACK_WINDOW);
        if ack_window > 0 {
            publisher.enable_acks(
                &node,
                fleet,
                ack_window,
                Duration::from_millis(args.resend_after_ms.max(1)),
                args.outbox,
            )?;
        }
        let mut prior = PriorClient::new(&node, fleet, id)?;
        prior.expect_domain(args.domain.environment_fingerprint());
        prior.set_timeout(Duration::from_millis(args.prior_timeout_ms));
        let credit = CreditSubscriber::new(&node, fleet, id, incarnation)?;
        let waker = Waker::new(Duration::ZERO)?;
        Ok(Self {
            policy_sub,
            control,
            publisher,
            prior,
            credit,
            waker,
            incarnation,
            ack_window,
            _node: node,
        })
    }
}

/// The actor process: its environment copies (`ActorCore`), its ports, the policy it acts
/// with and what the loop keeps between steps. A round waits for credit, acts and steps every
/// copy, queues the experience, sends it and takes the newest policy.
struct ActorService<'a> {
    args: &'a Args,
    id: u32,
    lockstep: bool,
    ports: Ports,
    policy: Policy,
    core: ActorCore,
    domain: Domain,
    granted: u64,
    begun_elsewhere: u64,
    progress: Progress,
    outbox: Outbox,
    announced: Instant,
    announce_due: bool,
    held_total: Duration,
    pending: Vec<ipc::Transition>,
    acted: Vec<Acted>,
    waited_for_learner: u64,
    start: Instant,
    /// The same instant on the wall clock: a fleet's actors' windows line up
    /// (scripts/scaling.sh).
    start_unix_s: f64,
}

impl<'a> ActorService<'a> {
    /// Waits for the learner's first policy, which tells the run's seed, method and mode, and
    /// checks this actor against it; `None` when there is nothing to do.
    fn join(args: &'a Args, fleet: &str, id: u32, mut ports: Ports) -> Result<Option<Self>> {
        let mut policy = Policy {
            net: new_actor(&DdpgConfig::default()),
            version: u64::MAX,
            epoch: 0,
            updates: 0,
            env_steps: 0,
            stop: false,
            latencies_us: Vec::new(),
        };
        let Some(first) = first_policy(
            args,
            fleet,
            &ports.waker,
            &mut ports.policy_sub,
            &mut policy,
        )?
        else {
            return Ok(None);
        };
        let Some(ipc::MethodCode {
            method,
            shield,
            prior_goal,
        }) = ipc::MethodCode::decode(first.method)
        else {
            bail!(
                "the learner announced an unknown method code {}",
                first.method
            );
        };
        if method == Method::Cap && args.no_prior {
            bail!("the learner of fleet {fleet:?} runs method cap, and this site has no prior replica (--no-prior): join with --prior prior.bin");
        }
        // A goal-conditioned prior's run: every request carries the target task's goal.
        if prior_goal {
            ports.prior.set_goal(Some(args.domain.task.goal));
        }
        let lockstep = first.lockstep != 0;
        if lockstep && args.ack_window.is_some_and(|w| w > 0) {
            bail!("--ack-window is for actors beyond a tunnel, and a --lockstep fleet is one actor next to its learner: drop --ack-window");
        }
        if lockstep {
            // No checkpoints to wait for (a lockstep run cannot be resumed).
            ports.publisher.disable_acks();
        } else {
            ports.publisher.expect_learner_epoch(first.epoch);
        }
        if lockstep && (id != 0 || args.envs != 1) {
            bail!("--lockstep fleets have exactly one actor (id 0) with one environment copy");
        }
        let domain = args.domain.clone().with_step_cost(args.step_cost);
        let run = ActorRun {
            domain: &domain,
            method,
            seed: first.seed,
            episodes: first.episodes,
            eps_start: first.eps_start,
            action_noise: first.action_noise,
            shield,
        };
        let asked = args.envs as usize * run.prior_candidates();
        if method == Method::Cap && asked > ipc::MAX_PRIOR_BATCH {
            bail!(
                "--envs {} with a shielded prior asks {asked} samples per step, more than a prior request holds ({}): use at most {} copies",
                args.envs,
                ipc::MAX_PRIOR_BATCH,
                ipc::MAX_PRIOR_BATCH / run.prior_candidates()
            );
        }
        let mut core = ActorCore::new(id, args.envs, &run);
        if let Some(path) = &args.record {
            core.record_to(path)?;
        }
        tracing::info!(fleet = %fleet, id, envs = args.envs, %method, lockstep, "actor running");
        Ok(Some(Self {
            args,
            id,
            lockstep,
            ports,
            policy,
            core,
            domain,
            granted: 0,
            begun_elsewhere: 0,
            progress: Progress::default(),
            outbox: Outbox::new(args.outbox),
            announced: Instant::now(),
            announce_due: false,
            held_total: Duration::ZERO,
            pending: Vec::with_capacity(ipc::MAX_TRANSITIONS_PER_MSG),
            acted: Vec::with_capacity(args.envs as usize),
            waited_for_learner: 0,
            start: Instant::now(),
            start_unix_s: ipc::unix_ns() as f64 * 1e-9,
        }))
    }

    /// Announces this incarnation (the learner gives credit only to actors it has heard of)
    /// and writes the ready file.
    fn announce(&mut self) -> Result<()> {
        if !self.lockstep {
            self.outbox
                .push(Outgoing::Transitions(Vec::new(), self.progress));
        }
        self.announced = Instant::now();
        self.start = Instant::now();
        self.start_unix_s = ipc::unix_ns() as f64 * 1e-9;
        common::cli::write_ready_file(self.args.ready_file.as_deref())
    }

    /// The run is over, the learner said stop, or a termination was requested.
    fn stop_requested(&mut self) -> Result<bool> {
        Ok(
            self.policy.stop
                || self.ports.control.stop_requested()?
                || ipc::termination_requested(),
        )
    }

    fn take_credit(&mut self, line: ipc::Credit) {
        self.granted = line.granted_steps;
        self.begun_elsewhere = line.episodes_begun_elsewhere;
        self.core.set_episode_base(line.episode_base);
    }

    /// Once this incarnation has produced what its credit allows, sends what it holds (so a
    /// small tolerance cannot deadlock on the batching) and waits for more; true when the run
    /// ends meanwhile.
    fn wait_for_credit(&mut self) -> Result<bool> {
        if let Some(line) = self.ports.credit.refresh()? {
            self.take_credit(line);
        }
        if self.progress.steps_produced < self.granted {
            return Ok(false);
        }
        if !self.pending.is_empty() {
            self.outbox.push(Outgoing::Transitions(
                std::mem::take(&mut self.pending),
                self.progress,
            ));
        }
        let held_from = Instant::now();
        while self.progress.steps_produced >= self.granted {
            // Queued messages go out first (they may be what the learner waits for).
            if self.outbox.flush(&mut self.ports.publisher)?.is_none()
                && (self.announce_due || self.announced.elapsed() >= REANNOUNCE)
            {
                // A learner that restarted or missed us hears of this actor again.
                self.outbox
                    .push(Outgoing::Transitions(Vec::new(), self.progress));
                self.announced = Instant::now();
                self.announce_due = false;
                continue;
            }
            let woken = self.ports.waker.wait(
                &[
                    self.ports.policy_sub.listener(),
                    self.ports.control.listener(),
                ],
                Duration::from_millis(50),
            )?;
            refresh_policy(&mut self.ports.policy_sub, &mut self.policy)?;
            if woken == Wake::Terminate
                || self.policy.stop
                || self.ports.control.stop_requested()?
            {
                self.held_total += held_from.elapsed();
                return Ok(true);
            }
            match self.ports.credit.refresh()? {
                Some(line) => self.take_credit(line),
                // A new learner that has not heard of this actor yet.
                None => self.announce_due = true,
            }
        }
        let held = held_from.elapsed();
        self.held_total += held;
        self.core.add_held(held.as_secs_f64());
        self.announced = Instant::now();
        Ok(false)
    }

    /// Acts (the prior answers the exploratory copies: `ActorCore::act`) and steps.
    fn act(&mut self) -> Result<()> {
        let (net, version, updates) = (&self.policy.net, self.policy.version, self.policy.updates);
        self.acted.clear();
        let fell_back = if self.lockstep {
            // A lockstep run never falls back to uniform: that would make its numbers depend
            // on the machine's load (a prior answer later than --prior-timeout-ms under a
            // heavy load did).
            let mut patient = PatientPrior {
                client: &mut self.ports.prior,
                patience: LOCKSTEP_PRIOR_PATIENCE,
            };
            let elsewhere = self.begun_elsewhere;
            self.core.act(
                net,
                version,
                elsewhere,
                updates,
                &mut patient,
                &mut self.acted,
            )?
        } else {
            let prior = &mut self.ports.prior;
            self.core.act(
                net,
                version,
                self.begun_elsewhere,
                updates,
                prior,
                &mut self.acted,
            )?
        };
        if fell_back > 0 {
            let total = self.core.prior_fallbacks();
            if total == fell_back as u64 || total / 1000 != (total - fell_back as u64) / 1000 {
                tracing::warn!(
                    "prior did not answer: {total} exploratory steps fell back to uniform"
                );
            }
        }
        self.progress.episodes_begun = self.core.episodes_begun();
        Ok(())
    }

    /// Queues the steps. An episode follows its last transition; in lockstep it goes just
    /// before it, so the learner knows the next episode's eps when it publishes the policy
    /// trained on that step.
    fn queue(&mut self) {
        for a in &self.acted {
            self.progress.steps_produced += 1;
            let episode = a.episode.map(|mut e| {
                e.wall_s = self.start.elapsed().as_secs_f64();
                e
            });
            if self.lockstep {
                if let Some(e) = episode {
                    self.outbox.push(Outgoing::Episode(e, self.progress));
                }
                self.outbox
                    .push(Outgoing::Transitions(vec![a.transition], self.progress));
                continue;
            }
            self.pending.push(a.transition);
            if self.pending.len() >= self.args.batch || episode.is_some() {
                self.outbox.push(Outgoing::Transitions(
                    std::mem::take(&mut self.pending),
                    self.progress,
                ));
            }
            if let Some(e) = episode {
                self.outbox.push(Outgoing::Episode(e, self.progress));
            }
        }
    }

    /// Sends what is queued. Backpressure reaches the environment loop: while the learner
    /// does not take it (it is behind, or gone), stop stepping and retry; the outbox keeps
    /// everything. (With acks, a full window is the normal way the learner paces a remote
    /// actor.)
    fn send(&mut self) -> Result<()> {
        while let Some(blocked) = self.outbox.flush(&mut self.ports.publisher)? {
            if self.stop_requested()? {
                break;
            }
            if blocked != Delivery::WindowFull {
                self.waited_for_learner += 1;
                if self.waited_for_learner == 1 || self.waited_for_learner.is_multiple_of(30) {
                    tracing::warn!(
                        "the learner is not taking experience: {} messages wait in the outbox",
                        self.outbox.len()
                    );
                }
            }
            // Acks come with a broadcast wake, but through a tunnel the wake and the ack travel
            // separately and the wake may come first: look again soon rather than in 50 ms.
            let patience = if blocked == Delivery::WindowFull {
                Duration::from_millis(1)
            } else {
                Duration::from_millis(50)
            };
            let _ = self
                .ports
                .waker
                .wait(&[self.ports.policy_sub.listener()], patience)?;
            refresh_policy(&mut self.ports.policy_sub, &mut self.policy)?;
        }
        Ok(())
    }

    /// Takes the newest policy; in lockstep, waits for the one trained on every step sent so
    /// far.
    fn await_policy(&mut self) -> Result<()> {
        if !self.lockstep {
            return refresh_policy(&mut self.ports.policy_sub, &mut self.policy);
        }
        while self.policy.env_steps < self.progress.steps_produced && !self.policy.stop {
            if !self.outbox.is_empty() {
                self.outbox.flush(&mut self.ports.publisher)?;
            }
            if self.ports.waker.wait(
                &[
                    self.ports.policy_sub.listener(),
                    self.ports.control.listener(),
                ],
                Duration::from_millis(200),
            )? == Wake::Terminate
            {
                break;
            }
            refresh_policy(&mut self.ports.policy_sub, &mut self.policy)?;
            if self.ports.control.stop_requested()? {
                self.policy.stop = true;
            }
        }
        Ok(())
    }

    /// Delivers what is left (the learner may already be gone at the end of a run), waits for
    /// a checkpoint when stopped by a signal, writes the stats file.
    fn finish(mut self) -> Result<()> {
        if !self.pending.is_empty() {
            self.outbox.push(Outgoing::Transitions(
                std::mem::take(&mut self.pending),
                self.progress,
            ));
        }
        let Ports {
            publisher, control, ..
        } = &mut self.ports;
        if !self.policy.stop {
            let _ = self.outbox.flush(publisher);
        }
        // (Only when stopped by a signal: at the run's end, the learner is gone.)
        let run_ended = self.policy.stop || control.stop_requested().unwrap_or(true);
        if ipc::termination_requested() && !run_ended && publisher.acks_enabled() {
            stop_when_held(publisher, &mut self.outbox, self.progress)?;
        }
        tracing::info!(
            "actor {} done: {} steps, {} prior fallbacks, {} messages undelivered, {} dropped, {} resent, {} not in a checkpoint",
            self.id,
            self.progress.steps_produced,
            self.core.prior_fallbacks(),
            self.outbox.len(),
            self.outbox.dropped(),
            publisher.resent(),
            publisher.kept()
        );
        if let Some(path) = &self.args.stats_file {
            self.write_stats(path)?;
        }
        Ok(())
    }

    fn write_stats(&self, path: &std::path::Path) -> Result<()> {
        let publisher = &self.ports.publisher;
        let steps = self.progress.steps_produced;
        let wall_s = self.start.elapsed().as_secs_f64();
        let stats = serde_json::json!({
            "actor": self.id,
            "incarnation": self.ports.incarnation,
            "steps": steps,
            "wall_s": wall_s,
            "steps_per_s": steps as f64 / wall_s.max(1e-9),
            "held_s": self.held_total.as_secs_f64(),
            "ack_window": if publisher.acks_enabled() { self.ports.ack_window } else { 0 },
            "kept_at_exit": publisher.kept(),
            "forgotten": publisher.forgotten(),
            "outbox_dropped": self.outbox.dropped(),
            "step_cost": self.domain.step_cost,
            "start_unix_s": self.start_unix_s,
            "resent": publisher.resent(),
            "prior_fallbacks": self.core.prior_fallbacks(),
            "ack_round_trip_us": percentiles(publisher.round_trips_us()),
            "policy_latency_us": percentiles(&self.policy.latencies_us),
            "dropped_messages": common::ipc::dropped_messages(),
        });
        common::files::write_atomic(path, serde_json::to_string_pretty(&stats)?.as_bytes())
    }
}

/// A stopping incarnation (SIGTERM, scale down) with acknowledged delivery: says so (the
/// learner then saves a checkpoint) and waits, at most [`STOP_PATIENCE`], until a checkpoint
/// holds everything it sent, so a learner killed later loses none of it.
fn stop_when_held(
    publisher: &mut ExperiencePublisher,
    outbox: &mut Outbox,
    progress: Progress,
) -> Result<()> {
    publisher.set_stopping();
    outbox.push(Outgoing::Transitions(Vec::new(), progress));
    let deadline = Instant::now() + STOP_PATIENCE;
    while Instant::now() < deadline {
        let unsent = outbox.flush(publisher)?.is_some();
        publisher.service_acks()?;
        if !unsent && publisher.kept() == 0 {
            break;
        }
        // Termination was requested, so a WaitSet would return at once: poll.
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Waits for the learner's first policy and checks its domain; `None` when termination was
/// requested meanwhile.
fn first_policy(
    args: &Args,
    fleet: &str,
    waker: &Waker,
    policy_sub: &mut PolicySubscriber,
    policy: &mut Policy,
) -> Result<Option<PolicyHeader>> {
    let deadline = Instant::now() + Duration::from_secs(args.learner_timeout_s);
    let run_over = ipc::RunOverMarker::of(fleet)?;
    let first = loop {
        if let Some(sample) = policy_sub.latest()? {
            let header = *sample.header();
            take_policy(&sample, policy)?;
            break header;
        }
        if run_over.is_set() {
            // Started after the learner finished the run: nothing to do.
            tracing::info!("the run of fleet {fleet:?} is over (its learner finished it): exiting");
            return Ok(None);
        }
        if Instant::now() >= deadline {
            bail!(
                "no learner in fleet {fleet:?} after {}s: start `learner --fleet {fleet}` first",
                args.learner_timeout_s
            );
        }
        if waker.wait(&[policy_sub.listener()], Duration::from_millis(200))? == Wake::Terminate {
            return Ok(None);
        }
    };
    if first.domain_fingerprint != args.domain.fingerprint() {
        bail!("the learner of fleet {fleet:?} runs another domain than --domain {}: give both the same domain", args.domain.name());
    }
    Ok(Some(first))
}

/// Count, p50, p90 and p99 of `samples` (nulls when empty).
fn percentiles(samples: &[u32]) -> serde_json::Value {
    let mut sorted = samples.to_vec();
    let mut at = |q: f64| common::stats::percentile(&mut sorted, q);
    serde_json::json!({ "n": samples.len(), "p50": at(0.5), "p90": at(0.9), "p99": at(0.99) })
}

/// Take the newest policy if there is one.
fn refresh_policy(sub: &mut PolicySubscriber, policy: &mut Policy) -> Result<()> {
    match sub.latest()? {
        Some(sample) => take_policy(&sample, policy),
        None => Ok(()),
    }
}

/// Load a policy sample; non-finite weights are never executed (the old policy stays).
fn take_policy(sample: &ipc::PolicySample, policy: &mut Policy) -> Result<()> {
    let h = *sample.header();
    if h.arch_hash != policy.net.arch_hash() {
        bail!("the learner published an actor network of another architecture: rebuild all components from one commit");
    }
    if (h.epoch, h.updates) != (policy.epoch, policy.version) {
        // (The first policy an actor takes was published before it started: not a delay.)
        if h.published_unix_ns > 0 && policy.version != u64::MAX {
            let delay = ipc::unix_ns().saturating_sub(h.published_unix_ns) / 1000;
            policy.latencies_us.push(delay.min(u32::MAX as u64) as u32);
        }
        if let Err(e) = policy.net.load_flat(sample.params()) {
            tracing::warn!(
                "policy version {} refused ({e:#}); keeping version {}",
                h.updates,
                policy.version
            );
            return Ok(());
        }
    }
    policy.version = h.updates;
    policy.epoch = h.epoch;
    policy.updates = h.updates;
    policy.env_steps = h.env_steps;
    policy.stop = h.stop != 0;
    Ok(())
}
