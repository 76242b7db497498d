//! `actor --fleet F --id I --domain D`: steps `--envs M` environment copies with the method's
//! exploration (a prior request for `cap`, uniform noise for `ddpg`, the latest policy
//! otherwise) and sends transitions and episode statistics to the learner in batches.
//! The run's seed, method, eps and policy come from the learner's policy messages.

mod bench;

use anyhow::{bail, Result};
use clap::Parser;
use common::ddpg::{new_actor, DdpgConfig};
use common::domain::Domain;
use common::explore::{fallback_action, Choice, Method, Source};
use common::ipc::{
    self, ControlSubscriber, CreditSubscriber, Delivery, ExperiencePublisher, PolicySubscriber,
    PriorClient, Progress, Wake, Waker,
};
use common::nn::Mlp;
use common::train::{episode_eps, greedy_action, ActorEnv, WireTransition};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(
    name = "actor",
    about = "Step environments for a fleet's learner (`actor bench --help`: the step-rate benchmark)"
)]
struct Args {
    /// The fleet to join (every service name starts with it).
    #[arg(long)]
    fleet: String,
    /// This actor's id (0, 1, ...), unique in the fleet.
    #[arg(long)]
    id: u32,
    /// `cross`, `pothole`, or the path of a TOML domain file (must equal the learner's).
    #[arg(long, value_parser = common::cli::parse_domain, default_value = "cross")]
    domain: Domain,
    /// What every environment step costs, replacing the domain file's `step_cost`: `none`,
    /// `busy:100us` (CPU work), `wait:1ms` (sleeping). For scaling measurements only.
    #[arg(long, value_parser = common::step_cost::parse_step_cost)]
    step_cost: Option<common::step_cost::StepCost>,
    /// Environment copies stepped together (their prior requests share one batch).
    #[arg(long, default_value_t = 1)]
    envs: u32,
    /// Record every step of environment copy 0 in this trajectory CSV.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Transitions per experience message (at most 64); lockstep sends every step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Milliseconds to wait for a prior answer before falling back to uniform exploration.
    #[arg(long, default_value_t = 200)]
    prior_timeout_ms: u64,
    /// Seconds to wait for the learner's first policy.
    #[arg(long, default_value_t = 60)]
    learner_timeout_s: u64,
    /// Messages kept while no learner takes them; beyond this the oldest are dropped and counted.
    #[arg(long, default_value_t = 100_000)]
    outbox: usize,
    /// Write this file once the actor has its first policy (scripts wait for it).
    #[arg(long)]
    ready_file: Option<PathBuf>,
    /// Acknowledged delivery with at most this many messages in flight (0: off). For actors
    /// whose experience crosses a Zenoh tunnel, which drops what it cannot buffer: keep
    /// (remote actors x window) <= 32. `fleet.sh join` sets it.
    #[arg(long, default_value_t = 0)]
    ack_window: usize,
    /// With --ack-window: milliseconds without ack progress before resending.
    #[arg(long, default_value_t = 2000)]
    resend_after_ms: u64,
    /// Write the actor's delivery figures here as JSON at exit (steps/s, resends, ack round
    /// trips and policy latencies as percentiles).
    #[arg(long)]
    stats_file: Option<PathBuf>,
}

fn main() -> ExitCode {
    // `actor bench ...`: the step-rate benchmark (bench.rs), a subcommand beside the flags.
    if std::env::args_os().nth(1).is_some_and(|a| a == "bench") {
        return common::cli::run(|| {
            bench::run(&bench::BenchArgs::parse_from(std::env::args_os().skip(1)))
        });
    }
    common::cli::run(|| run(&common::cli::parse::<Args>()))
}

/// What waits to be sent, in order: episode statistics and transition batches, each with the
/// actor's counts as of when it was made.
enum Outgoing {
    Transitions(Vec<WireTransition>, Progress),
    Episode(ipc::EpisodeStats, Progress),
}

/// The bounded outbox: messages wait here while no learner takes them.
struct Outbox {
    queue: VecDeque<Outgoing>,
    capacity: usize,
    dropped: u64,
}

impl Outbox {
    fn push(&mut self, m: Outgoing) {
        if self.queue.len() >= self.capacity {
            self.queue.pop_front();
            self.dropped += 1;
            tracing::warn!(
                "outbox full: dropped the oldest message ({} dropped so far)",
                self.dropped
            );
        }
        self.queue.push_back(m);
    }

    /// Send in order until the learner stops taking; returns `None` when everything went out,
    /// else why the front message did not.
    fn flush(&mut self, publisher: &mut ExperiencePublisher) -> Result<Option<Delivery>> {
        while let Some(front) = self.queue.front() {
            let delivery = match front {
                Outgoing::Transitions(ts, p) => publisher.send_transitions(ts, *p)?,
                Outgoing::Episode(e, p) => publisher.send_episode(e, *p)?,
            };
            match delivery {
                Delivery::Delivered => {
                    self.queue.pop_front();
                }
                Delivery::NoSubscriber | Delivery::TimedOut | Delivery::WindowFull => {
                    return Ok(Some(delivery))
                }
            }
        }
        Ok(None)
    }
}

/// The latest policy: network, version, eps and the run's parameters.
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

fn run(args: &Args) -> Result<()> {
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
    let fleet = &args.fleet;
    let node = ipc::open_node(fleet, 0, &format!("actor-{}", args.id))?;
    let mut policy_sub = PolicySubscriber::new(&node, fleet)?;
    let mut control = ControlSubscriber::new(&node, fleet)?;
    // A restarted actor gets a new incarnation, so the learner tells its messages apart.
    let incarnation = (std::process::id()
        ^ (std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .subsec_nanos()))
        | 1;
    let mut publisher =
        ExperiencePublisher::new(&node, fleet, args.id, incarnation, Duration::from_secs(2))?;
    if args.ack_window > 0 {
        publisher.enable_acks(
            &node,
            fleet,
            args.ack_window,
            Duration::from_millis(args.resend_after_ms.max(1)),
        )?;
    }
    let mut prior = PriorClient::new(&node, fleet, args.id)?;
    // The rate limiter's credit (async fleets; a lockstep actor waits for every step's policy).
    // Opened with the other ports, before the first policy: on an actor site the tunnel starts
    // only once every bridged service exists here.
    let mut credit = CreditSubscriber::new(&node, fleet, args.id, incarnation)?;
    prior.expect_domain(args.domain.fingerprint());
    let waker = Waker::new(Duration::ZERO)?;

    // The learner's first policy tells the run's seed, method and mode.
    let deadline = Instant::now() + Duration::from_secs(args.learner_timeout_s);
    let mut policy = Policy {
        net: new_actor(&DdpgConfig::default()),
        version: u64::MAX,
        epoch: 0,
        updates: 0,
        env_steps: 0,
        stop: false,
        latencies_us: Vec::new(),
    };
    let first = loop {
        if let Some(sample) = policy_sub.latest()? {
            let header = *sample.header();
            take_policy(&sample, &mut policy)?;
            break header;
        }
        if Instant::now() >= deadline {
            bail!(
                "no learner in fleet {fleet:?} after {}s: start `learner --fleet {fleet}` first",
                args.learner_timeout_s
            );
        }
        if waker.wait(&[policy_sub.listener()], Duration::from_millis(200))? == Wake::Terminate {
            return Ok(());
        }
    };
    if first.domain_fingerprint != args.domain.fingerprint() {
        bail!("the learner of fleet {fleet:?} runs another domain than --domain {}: give both the same domain", args.domain.name());
    }
    let method = match first.method {
        0 => Method::Ddpg,
        1 => Method::Cap,
        m => bail!("the learner announced an unknown method code {m}"),
    };
    let lockstep = first.lockstep != 0;
    if lockstep && args.ack_window > 0 {
        bail!("--ack-window is for actors beyond a tunnel, and a --lockstep fleet is one actor next to its learner: drop --ack-window");
    }
    if lockstep && (args.id != 0 || args.envs != 1) {
        bail!("--lockstep fleets have exactly one actor (id 0) with one environment copy");
    }
    let domain = args.domain.clone().with_step_cost(args.step_cost);
    let mut envs: Vec<ActorEnv> = (0..args.envs)
        .map(|copy| {
            ActorEnv::new(
                args.id,
                copy,
                &domain,
                method,
                first.action_noise,
                first.seed,
            )
        })
        .collect();
    let mut granted = 0u64;
    let mut begun_elsewhere = 0u64;
    let mut progress = Progress::default();
    if let Some(path) = &args.record {
        envs[0].record_to(path)?;
    }
    let mut outbox = Outbox {
        queue: VecDeque::new(),
        capacity: args.outbox.max(1),
        dropped: 0,
    };
    if !lockstep {
        // Announce this incarnation: the learner gives credit only to actors it has heard of.
        outbox.push(Outgoing::Transitions(Vec::new(), progress));
    }
    let mut announced = Instant::now();
    let mut announce_due = false;
    let mut held_total = Duration::ZERO;
    let mut pending: Vec<WireTransition> = Vec::with_capacity(ipc::MAX_TRANSITIONS_PER_MSG);
    let mut sent_steps = 0u64;
    let mut fallbacks_total = 0u64;
    let mut waited_for_learner = 0u64;
    let prior_timeout = Duration::from_millis(args.prior_timeout_ms);
    let start = Instant::now();
    // The same instant on the wall clock: a fleet's actors' windows line up (scripts/scaling.sh).
    let start_unix_s = ipc::unix_ns() as f64 * 1e-9;
    common::cli::write_ready_file(args.ready_file.as_deref())?;
    tracing::info!(fleet = %fleet, id = args.id, envs = args.envs, %method, lockstep, "actor running");

    let mut prior_states = Vec::with_capacity(envs.len());
    let mut prior_seeds = Vec::with_capacity(envs.len());
    let mut prior_slots = Vec::with_capacity(envs.len());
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
                        }
                        // A new learner that has not heard of this actor yet.
                        None => announce_due = true,
                    }
                }
                let held = held_from.elapsed();
                held_total += held;
                let share = held.as_secs_f64() / envs.len() as f64;
                for env in envs.iter_mut() {
                    env.add_held(share);
                }
                announced = Instant::now();
            }
        }
        // Act: every copy chooses; the prior answers all exploratory copies in one request.
        // eps follows the fleet-wide count of begun episodes, as in a sequential run.
        for env in envs.iter_mut().filter(|e| e.at_episode_start()) {
            let k = begun_elsewhere + progress.episodes_begun + 1;
            env.begin_episode(
                episode_eps(k, first.episodes, first.eps_start),
                policy.version,
            );
            progress.episodes_begun += 1;
        }
        let choices: Vec<Choice> = envs.iter_mut().map(|e| e.choose()).collect();
        let mut sources: Vec<Source> = choices.iter().map(Choice::source).collect();
        prior_states.clear();
        prior_seeds.clear();
        prior_slots.clear();
        for (i, c) in choices.iter().enumerate() {
            if let Choice::Prior { seed } = c {
                prior_states.push(envs[i].state());
                prior_seeds.push(*seed);
                prior_slots.push(i);
            }
        }
        let mut actions: Vec<[f64; 2]> = choices
            .iter()
            .zip(&envs)
            .map(|(c, e)| match *c {
                Choice::Greedy { noise } => greedy_action(&policy.net, e.scaled_state(), noise),
                Choice::Uniform(a) => a,
                Choice::Prior { seed } => fallback_action(seed),
            })
            .collect();
        if !prior_slots.is_empty() {
            match prior.request(&prior_states, &prior_seeds, prior_timeout)? {
                Some(answer) => {
                    for (k, &i) in prior_slots.iter().enumerate() {
                        let a = answer[k];
                        if !(a[0].is_finite() && a[1].is_finite()) {
                            bail!(
                                "the prior answered a non-finite action {a:?}: its model is broken"
                            );
                        }
                        // already PriorModel::sample's clipped action
                        actions[i] = [a[0] as f64, a[1] as f64];
                    }
                }
                None => {
                    // No prior answered in time: the baseline's action for these steps.
                    for &i in &prior_slots {
                        envs[i].count_prior_fallback();
                        sources[i] = Source::Fallback;
                    }
                    fallbacks_total += prior_slots.len() as u64;
                    if fallbacks_total == prior_slots.len() as u64
                        || fallbacks_total.is_multiple_of(1000)
                    {
                        tracing::warn!("prior did not answer: {fallbacks_total} exploratory steps fell back to uniform");
                    }
                }
            }
        }
        // Step and queue. An episode's statistics follow its last transition; in lockstep
        // they go just before it, so the learner knows the next episode's eps when it
        // publishes the policy trained on that step.
        for (env, (action, source)) in envs.iter_mut().zip(actions.iter().zip(&sources)) {
            let (wire, finished) = env.apply(*action, *source, policy.updates)?;
            sent_steps += 1;
            progress.steps_produced += 1;
            let episode = finished.map(|(mut record, extras)| {
                record.wall_s = start.elapsed().as_secs_f64();
                record.to_wire(extras)
            });
            if lockstep {
                if let Some(e) = episode {
                    outbox.push(Outgoing::Episode(e, progress));
                }
                outbox.push(Outgoing::Transitions(vec![wire], progress));
                continue;
            }
            pending.push(wire);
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
            }
            if blocked != Delivery::WindowFull
                && (waited_for_learner == 1 || waited_for_learner.is_multiple_of(30))
            {
                tracing::warn!(
                    "the learner is not taking experience: {} messages wait in the outbox",
                    outbox.queue.len()
                );
            }
            // Acks come with a broadcast wake, but through a tunnel the wake and the ack travel
            // separately and the wake may come first: look again soon rather than in 50 ms.
            let patience = if blocked == Delivery::WindowFull {
                Duration::from_millis(1)
            } else {
                Duration::from_millis(50)
            };
            wait_a_little(&waker, &policy_sub, patience)?;
            refresh_policy(&mut policy_sub, &mut policy)?;
        }
        // Lockstep: wait for the policy trained on every step sent so far.
        if lockstep {
            while policy.env_steps < sent_steps && !policy.stop {
                if !outbox.queue.is_empty() {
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
    tracing::info!(
        "actor {} done: {} steps, {} prior fallbacks, {} messages undelivered, {} dropped, {} resent",
        args.id,
        sent_steps,
        fallbacks_total,
        outbox.queue.len(),
        outbox.dropped,
        publisher.resent()
    );
    if let Some(path) = &args.stats_file {
        let wall_s = start.elapsed().as_secs_f64();
        let stats = serde_json::json!({
            "actor": args.id,
            "steps": sent_steps,
            "wall_s": wall_s,
            "steps_per_s": sent_steps as f64 / wall_s.max(1e-9),
            "held_s": held_total.as_secs_f64(),
            "ack_window": args.ack_window,
            "step_cost": domain.step_cost,
            "start_unix_s": start_unix_s,
            "resent": publisher.resent(),
            "prior_fallbacks": fallbacks_total,
            "ack_round_trip_us": percentiles(publisher.round_trips_us()),
            "policy_latency_us": percentiles(&policy.latencies_us),
        });
        common::files::write_atomic(path, serde_json::to_string_pretty(&stats)?.as_bytes())?;
    }
    Ok(())
}

/// Count, p50, p90 and p99 of `samples` (nulls when empty).
fn percentiles(samples: &[u32]) -> serde_json::Value {
    if samples.is_empty() {
        return serde_json::json!({ "n": 0, "p50": null, "p90": null, "p99": null });
    }
    let mut sorted = samples.to_vec();
    sorted.sort_unstable();
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    serde_json::json!({ "n": sorted.len(), "p50": at(0.5), "p90": at(0.9), "p99": at(0.99) })
}

/// How often an actor held back without credit reminds the learner that it exists.
const REANNOUNCE: Duration = Duration::from_secs(1);

fn wait_a_little(waker: &Waker, policy_sub: &PolicySubscriber, timeout: Duration) -> Result<()> {
    let _ = waker.wait(&[policy_sub.listener()], timeout)?;
    Ok(())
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
