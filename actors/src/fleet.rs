//! The actor in a fleet: the actor core (common/core/src/train/actor.rs) wired to the learner's
//! policy, control and credit broadcasts, the prior server and the experience channel.
//! Per round: wait for credit if out of it (async fleets), select actions, step, queue the
//! experience, send it (backpressure stops the stepping), take the newest policy; a lockstep
//! actor waits for the policy trained on every step.

use crate::outbox::{Outbox, Outgoing};
use crate::Args;
use anyhow::{bail, Result};
use common::ddpg::{new_actor, DdpgConfig};
use common::domain::{Action, Point};
use common::explore::Method;
use common::ipc::{
    self, ControlSubscriber, CreditSubscriber, Delivery, ExperiencePublisher, PolicyHeader,
    PolicySubscriber, PriorClient, Progress, Wake, Waker,
};
use common::nn::Mlp;
use common::train::{ActorCore, ActorRun, PriorSource};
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
    let node = ipc::open_node(fleet, 0, &format!("actor-{id}"))?;
    let mut policy_sub = PolicySubscriber::new(&node, fleet)?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    // A restarted actor gets a new incarnation, so the learner tells its messages apart.
    let incarnation = (std::process::id()
        ^ (std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .subsec_nanos()))
        | 1;
    let mut publisher =
        ExperiencePublisher::new(&node, fleet, id, incarnation, Duration::from_secs(2))?;
    // (Before the first policy: on an actor site the tunnel starts only once every bridged
    // service exists here, `F/acks` among them.)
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
    // The rate limiter's credit (async fleets; a lockstep actor waits for every step's policy).
    // Opened with the other ports, before the first policy: on an actor site the tunnel starts
    // only once every bridged service exists here.
    let mut credit = CreditSubscriber::new(&node, fleet, id, incarnation)?;
    let waker = Waker::new(Duration::ZERO)?;

    // The learner's first policy tells the run's seed, method and mode.
    let mut policy = Policy {
        net: new_actor(&DdpgConfig::default()),
        version: u64::MAX,
        epoch: 0,
        updates: 0,
        env_steps: 0,
        stop: false,
        latencies_us: Vec::new(),
    };
    let Some(first) = first_policy(args, fleet, &waker, &mut policy_sub, &mut policy)? else {
        return Ok(());
    };
    let Some((method, shield)) = common::explore::decode_method_code(first.method) else {
        bail!(
            "the learner announced an unknown method code {}",
            first.method
        );
    };
    if method == Method::Cap && args.no_prior {
        bail!("the learner of fleet {fleet:?} runs method cap, and this site has no prior replica (--no-prior): join with --prior prior.bin");
    }
    // A goal-conditioned prior's run: every request carries the target task's goal.
    if common::explore::prior_goal_in_code(first.method) {
        prior.set_goal(Some(args.domain.task.goal));
    }
    let lockstep = first.lockstep != 0;
    if lockstep && args.ack_window.is_some_and(|w| w > 0) {
        bail!("--ack-window is for actors beyond a tunnel, and a --lockstep fleet is one actor next to its learner: drop --ack-window");
    }
    if lockstep {
        // No checkpoints to wait for (a lockstep run cannot be resumed).
        publisher.disable_acks();
    } else {
        publisher.expect_learner_epoch(first.epoch);
    }
    if lockstep && (id != 0 || args.envs != 1) {
        bail!("--lockstep fleets have exactly one actor (id 0) with one environment copy");
    }
    // A lockstep run never falls back to uniform: that would make its numbers depend on the
    // machine's load (a prior answer later than --prior-timeout-ms under a heavy load did).
    let mut patient = PatientPrior {
        client: &mut prior,
        patience: LOCKSTEP_PRIOR_PATIENCE,
    };
    let prior: &mut dyn PriorSource = if lockstep { &mut patient } else { &mut prior };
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
    let mut granted = 0u64;
    let mut begun_elsewhere = 0u64;
    let mut progress = Progress::default();
    let mut outbox = Outbox::new(args.outbox);
    if !lockstep {
        // Announce this incarnation: the learner gives credit only to actors it has heard of.
        outbox.push(Outgoing::Transitions(Vec::new(), progress));
    }
    let mut announced = Instant::now();
    let mut announce_due = false;
    let mut held_total = Duration::ZERO;
    let mut pending = Vec::with_capacity(ipc::MAX_TRANSITIONS_PER_MSG);
    let mut acted = Vec::with_capacity(args.envs as usize);
    let mut waited_for_learner = 0u64;
    let start = Instant::now();
    // The same instant on the wall clock: a fleet's actors' windows line up (scripts/scaling.sh).
    let start_unix_s = ipc::unix_ns() as f64 * 1e-9;
    common::cli::write_ready_file(args.ready_file.as_deref())?;
    tracing::info!(fleet = %fleet, id, envs = args.envs, %method, lockstep, "actor running");

    'run: loop {
        if policy.stop || control.stop_requested()? || ipc::termination_requested() {
            break;
        }
        // Rate limit: once this incarnation has produced what its credit allows, send what it
        // holds (so a small tolerance cannot deadlock on the batching) and wait for more.
        if !lockstep {
            if let Some(line) = credit.refresh()? {
                granted = line.granted_steps;
                begun_elsewhere = line.episodes_begun_elsewhere;
                core.set_episode_base(line.episode_base);
            }
            if progress.steps_produced >= granted {
                if !pending.is_empty() {
                    outbox.push(Outgoing::Transitions(
                        std::mem::take(&mut pending),
                        progress,
                    ));
                }
                let held_from = Instant::now();
                while progress.steps_produced >= granted {
                    // Queued messages go out first (they may be what the learner waits for).
                    if outbox.flush(&mut publisher)?.is_none()
                        && (announce_due || announced.elapsed() >= REANNOUNCE)
                    {
                        // A learner that restarted or missed us hears of this actor again.
                        outbox.push(Outgoing::Transitions(Vec::new(), progress));
                        announced = Instant::now();
                        announce_due = false;
                        continue;
                    }
                    let woken = waker.wait(
                        &[policy_sub.listener(), control.listener()],
                        Duration::from_millis(50),
                    )?;
                    refresh_policy(&mut policy_sub, &mut policy)?;
                    if woken == Wake::Terminate || policy.stop || control.stop_requested()? {
                        held_total += held_from.elapsed();
                        break 'run;
                    }
                    match credit.refresh()? {
                        Some(line) => {
                            granted = line.granted_steps;
                            begun_elsewhere = line.episodes_begun_elsewhere;
                            core.set_episode_base(line.episode_base);
                        }
                        // A new learner that has not heard of this actor yet.
                        None => announce_due = true,
                    }
                }
                let held = held_from.elapsed();
                held_total += held;
                core.add_held(held.as_secs_f64());
                announced = Instant::now();
            }
        }
        // Act (the prior answers all exploratory copies in one request) and step.
        let fell_back = core.select_actions(&policy.net, policy.version, begun_elsewhere, prior)?;
        if fell_back > 0 {
            let total = core.prior_fallbacks();
            if total == fell_back as u64 || total / 1000 != (total - fell_back as u64) / 1000 {
                tracing::warn!(
                    "prior did not answer: {total} exploratory steps fell back to uniform"
                );
            }
        }
        acted.clear();
        core.step(policy.updates, &mut acted)?;
        progress.episodes_begun = core.episodes_begun();
        // Queue. An episode follows its last transition; in lockstep it goes just before it,
        // so the learner knows the next episode's eps when it publishes the policy trained on
        // that step.
        for a in &acted {
            progress.steps_produced += 1;
            let episode = a.episode.map(|mut e| {
                e.wall_s = start.elapsed().as_secs_f64();
                e
            });
            if lockstep {
                if let Some(e) = episode {
                    outbox.push(Outgoing::Episode(e, progress));
                }
                outbox.push(Outgoing::Transitions(vec![a.transition], progress));
                continue;
            }
            pending.push(a.transition);
            if pending.len() >= args.batch || episode.is_some() {
                outbox.push(Outgoing::Transitions(
                    std::mem::take(&mut pending),
                    progress,
                ));
            }
            if let Some(e) = episode {
                outbox.push(Outgoing::Episode(e, progress));
            }
        }
        // Backpressure reaches the environment loop: while the learner does not take what is
        // queued (it is behind, or gone), stop stepping and retry; the outbox keeps everything.
        // (With acks, a full window is the normal way the learner paces a remote actor.)
        while let Some(blocked) = outbox.flush(&mut publisher)? {
            if policy.stop || control.stop_requested()? || ipc::termination_requested() {
                break;
            }
            if blocked != Delivery::WindowFull {
                waited_for_learner += 1;
                if waited_for_learner == 1 || waited_for_learner.is_multiple_of(30) {
                    tracing::warn!(
                        "the learner is not taking experience: {} messages wait in the outbox",
                        outbox.len()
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
            let _ = waker.wait(&[policy_sub.listener()], patience)?;
            refresh_policy(&mut policy_sub, &mut policy)?;
        }
        // Lockstep: wait for the policy trained on every step sent so far.
        if lockstep {
            while policy.env_steps < progress.steps_produced && !policy.stop {
                if !outbox.is_empty() {
                    outbox.flush(&mut publisher)?;
                }
                if waker.wait(
                    &[policy_sub.listener(), control.listener()],
                    Duration::from_millis(200),
                )? == Wake::Terminate
                {
                    break;
                }
                refresh_policy(&mut policy_sub, &mut policy)?;
                if control.stop_requested()? {
                    policy.stop = true;
                }
            }
        } else {
            refresh_policy(&mut policy_sub, &mut policy)?;
        }
    }
    // Deliver what is left (the learner may already be gone at the end of a run).
    if !pending.is_empty() {
        outbox.push(Outgoing::Transitions(
            std::mem::take(&mut pending),
            progress,
        ));
    }
    if !policy.stop {
        let _ = outbox.flush(&mut publisher);
    }
    // (Only when stopped by a signal: at the run's end, the learner is gone.)
    let run_ended = policy.stop || control.stop_requested().unwrap_or(true);
    if ipc::termination_requested() && !run_ended && publisher.acks_enabled() {
        stop_when_held(&mut publisher, &mut outbox, progress)?;
    }
    tracing::info!(
        "actor {id} done: {} steps, {} prior fallbacks, {} messages undelivered, {} dropped, {} resent, {} not in a checkpoint",
        progress.steps_produced,
        core.prior_fallbacks(),
        outbox.len(),
        outbox.dropped(),
        publisher.resent(),
        publisher.kept()
    );
    if let Some(path) = &args.stats_file {
        let wall_s = start.elapsed().as_secs_f64();
        let stats = serde_json::json!({
            "actor": id,
            "incarnation": incarnation,
            "steps": progress.steps_produced,
            "wall_s": wall_s,
            "steps_per_s": progress.steps_produced as f64 / wall_s.max(1e-9),
            "held_s": held_total.as_secs_f64(),
            "ack_window": if publisher.acks_enabled() { ack_window } else { 0 },
            "kept_at_exit": publisher.kept(),
            "forgotten": publisher.forgotten(),
            "outbox_dropped": outbox.dropped(),
            "step_cost": domain.step_cost,
            "start_unix_s": start_unix_s,
            "resent": publisher.resent(),
            "prior_fallbacks": core.prior_fallbacks(),
            "ack_round_trip_us": percentiles(publisher.round_trips_us()),
            "policy_latency_us": percentiles(&policy.latencies_us),
            "dropped_messages": common::ipc::dropped_messages(),
        });
        common::files::write_atomic(path, serde_json::to_string_pretty(&stats)?.as_bytes())?;
    }
    Ok(())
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
    if (h.epoch, h.version) != (policy.epoch, policy.version) {
        // (The first policy an actor takes was published before it started: not a delay.)
        if h.published_unix_ns > 0 && policy.version != u64::MAX {
            let delay = ipc::unix_ns().saturating_sub(h.published_unix_ns) / 1000;
            policy.latencies_us.push(delay.min(u32::MAX as u64) as u32);
        }
        if let Err(e) = policy.net.load_flat(sample.params()) {
            tracing::warn!(
                "policy version {} refused ({e:#}); keeping version {}",
                h.version,
                policy.version
            );
            return Ok(());
        }
    }
    policy.version = h.version;
    policy.epoch = h.epoch;
    policy.updates = h.updates;
    policy.env_steps = h.env_steps;
    policy.stop = h.stop != 0;
    Ok(())
}
