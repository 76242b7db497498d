//! `learner --fleet NAME`: the fleet's learner. Receives experience from every actor into the
//! replay buffer, trains DDPG with the solo trainer's code ([`Learner`]), republishes the actor
//! network, owns the eps schedule (by global episode count) and the end of the run.
//!
//! Rate limiting (Reverb's samples-per-insert, common/core/src/limiter.rs): the learner takes every
//! message as it comes and hands actors credit, so the fleet's steps never run more than
//! `--rate-tolerance` steps ahead of what its updates have consumed; actors that used their
//! credit wait. The learner measures every transition's policy lag and reports it.
//! `--lockstep` (one actor): the policy is republished after every transition's updates and the
//! actor waits for it, which reproduces a solo run bit for bit.
//!
//! Checkpoints: every `--checkpoint-every` updates, when a termination request (SIGTERM,
//! SIGINT) stops it, when an actor restarts or says it stops, the learner writes
//! `DIR/learner.ckpt` ([`LearnerCheckpoint`], its replay as incremental segments in
//! `DIR/replay/`). Acked actors (every free-running one by default) keep each message until the
//! learner's ack says a checkpoint holds it, so a learner killed with `kill -9` loses nothing:
//! `learner ... --resume` continues from the checkpoint (`episodes.csv` rewritten to exactly its
//! records), and its acks, of a new epoch, make the actors resend the rest. A stopped learner
//! exits 0 *without* a `summary.json` (the run is not finished) and without telling the fleet
//! to stop. Lockstep runs write no checkpoints. `DIR/learner.stats.json` holds the counters the
//! tests and scripts read (checkpoints saved, their sizes and save times, the resumed one).

use anyhow::{bail, Context, Result};
use common::checkpoint::{
    replay_dir, save_checkpoint, CheckpointState, LearnerCheckpoint, ReplayLog, RunIdentity,
};
use common::ipc::{
    self, ControlPublisher, CreditPublisher, Episode, ExperienceSubscriber, PolicyHeader,
    PolicyPublisher, SeqTracker, Wake, Waker,
};
use common::limiter::RateLimiter;
use common::train::{EpisodesWriter, Learner, LearnerCore, TrainConfig};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct FleetOptions {
    pub fleet: String,
    pub out: PathBuf,
    pub lockstep: bool,
    /// Republish the policy every this many updates.
    pub publish_every: u64,
    /// Steps the fleet may run ahead of the learner's updates (the limiter's error buffer).
    pub rate_tolerance: u64,
    pub ready_file: Option<PathBuf>,
    /// Write `out/learner.ckpt` every this many updates (0: only when stopped by a signal).
    pub checkpoint_every: u64,
    /// Continue from `out/learner.ckpt`.
    pub resume: bool,
    /// The prior whose exploration the summary's paired metric measures (any method).
    pub measure: Option<common::prior_model::PriorModel>,
}

/// Updates trained between two looks at experience and credit: small, so credit flows to
/// held actors while the learner works through what is due.
const TRAIN_CHUNK: u64 = 32;

/// How long a learner with actors beyond a tunnel keeps repeating the stop after its run.
const STOP_LINGER: Duration = Duration::from_secs(3);
/// How often an idle learner (no experience coming) republishes its policy.
const IDLE_REPUBLISH: Duration = Duration::from_secs(1);

/// FNV-1a of the actor network's flat weights (little-endian f32): logged when a checkpoint is
/// saved and when a learner resumes from one, so a restart can be checked from the logs.
pub fn actor_fingerprint(learner: &Learner) -> u64 {
    let mut params = vec![0.0f32; learner.ddpg.actor.num_params()];
    learner.ddpg.actor.write_flat(&mut params);
    let bytes: Vec<u8> = params.iter().flat_map(|p| p.to_le_bytes()).collect();
    common::files::fnv1a(&bytes)
}

/// `DIR/learner.stats.json`: this learner process's checkpoint counters (rewritten at start
/// and after every save).
#[derive(Debug, Default, serde::Serialize)]
struct LearnerStats {
    /// Where it is written (the run folder).
    #[serde(skip)]
    out: PathBuf,
    /// The checkpoint this process resumed from (`None`: a fresh run).
    resumed_from: Option<CheckpointFigures>,
    /// Its file: `learner.ckpt`, or `learner.prev.ckpt` when the newest was damaged.
    resumed_file: Option<PathBuf>,
    /// Saves that failed (a full disk, a write error): each logged as one line; the run went
    /// on and the last checkpoint saved stayed the one to resume from.
    checkpoint_failures: u64,
    checkpoints_saved: u64,
    last_checkpoint: Option<CheckpointFigures>,
    /// Seconds spent saving checkpoints (segments included).
    checkpoint_s: f64,
    /// Bytes written by those saves.
    checkpoint_bytes: u64,
    /// Saves that wrote the whole replay buffer (a new segment chain).
    replay_bases: u64,
    /// Updates and transitions when the run ended (`None` while it runs or when stopped).
    run_over: Option<CheckpointFigures>,
    /// Wall seconds from the start of this process's first update to the end of the run's
    /// last one (`None` while it runs or when stopped): the run's `wall_s` also holds the start
    /// (actors connecting, the warmup steps) and the end (the summary's metrics, the files).
    training_s: Option<f64>,
    /// The updates this process did in `training_s`.
    training_updates: Option<u64>,
    /// Messages this process dropped at the door (common/ipc/src/admit.rs), per reason and
    /// kind: of another fleet instance, or malformed.
    dropped_messages: ipc::DroppedMessages,
}

/// Where a learner stood at a checkpoint.
#[derive(Debug, Clone, serde::Serialize)]
struct CheckpointFigures {
    updates: u64,
    episodes: usize,
    transitions: u64,
    /// FNV-1a of the actor network's weights ([`actor_fingerprint`]).
    actor_fnv: String,
}

impl CheckpointFigures {
    fn of(core: &LearnerCore) -> Self {
        Self {
            updates: core.learner.ddpg.updates,
            episodes: core.episodes.len(),
            transitions: core.learner.transitions(),
            actor_fnv: format!("{:016x}", actor_fingerprint(&core.learner)),
        }
    }
}

impl LearnerStats {
    fn write(&mut self) -> Result<()> {
        self.dropped_messages = ipc::dropped_messages();
        let path = self.out.join("learner.stats.json");
        common::files::write_atomic(&path, serde_json::to_string_pretty(self)?.as_bytes())
    }
}

/// Saves the checkpoint; returns the durable positions (what it holds of every actor), or
/// `None` when the save failed (logged and counted: training goes on, the last checkpoint
/// saved stays the one to resume from and the actors keep what it does not hold).
fn checkpoint(
    path: &Path,
    log: &mut ReplayLog,
    config: &TrainConfig,
    core: &mut LearnerCore,
    seq: &SeqTracker,
    wall_s: f64,
    stats: &mut LearnerStats,
) -> Result<Option<HashMap<u32, (u32, u64)>>> {
    let started = Instant::now();
    let saved = save_checkpoint(
        path,
        log,
        CheckpointState {
            run: RunIdentity::of(config),
            learner: &mut core.learner,
            records: &core.episodes,
            prior_fallbacks: core.prior_fallbacks,
            actor_held_s: core.actor_held_s,
            seq,
            wall_s,
        },
    );
    let figures = match saved {
        Ok(f) => f,
        Err(e) => {
            stats.checkpoint_failures += 1;
            tracing::error!("checkpoint not saved, training goes on: {e:#}");
            stats.write()?;
            return Ok(None);
        }
    };
    let at = CheckpointFigures::of(core);
    stats.checkpoints_saved += 1;
    stats.checkpoint_s += started.elapsed().as_secs_f64();
    stats.checkpoint_bytes += figures.checkpoint_bytes + figures.segment.bytes;
    stats.replay_bases += figures.segment.base as u64;
    tracing::info!(
        "checkpoint saved: {} updates, {} episodes, {} transitions, {} + {} bytes, actor weights fnv {}",
        at.updates,
        at.episodes,
        at.transitions,
        figures.checkpoint_bytes,
        figures.segment.bytes,
        at.actor_fnv
    );
    stats.last_checkpoint = Some(at);
    stats.write()?;
    Ok(Some(durable_positions(seq)))
}

fn durable_positions(seq: &SeqTracker) -> HashMap<u32, (u32, u64)> {
    seq.positions()
        .into_iter()
        .map(|(actor, inc, next)| (actor, (inc, next)))
        .collect()
}

/// The ack of one actor: what this learner took, and what its last checkpoint holds.
fn ack_line(
    actor: u32,
    seq: &SeqTracker,
    durable: &HashMap<u32, (u32, u64)>,
) -> Option<ipc::AckLine> {
    let (incarnation, next_seq) = seq.expected(actor)?;
    let durable_seq = match durable.get(&actor) {
        Some(&(inc, d)) if inc == incarnation => d,
        _ => 0,
    };
    Some(ipc::AckLine {
        actor,
        incarnation,
        next_seq,
        durable_seq,
    })
}

/// Publishes every actor's credit line (with the highest episode number held from its id,
/// `episode_high`, so a restarted actor continues the numbering).
fn publish_credit(
    credit: &mut CreditPublisher,
    epoch: u32,
    limiter: &RateLimiter,
    updates: u64,
    episode_high: &HashMap<u32, u64>,
) -> Result<()> {
    let table: Vec<ipc::Credit> = limiter
        .lines()
        .into_iter()
        .map(|l| ipc::Credit {
            actor: l.actor,
            incarnation: l.incarnation,
            granted_steps: l.granted_steps,
            episodes_begun_elsewhere: l.episodes_begun_elsewhere,
            episode_base: episode_high.get(&l.actor).copied().unwrap_or(0),
        })
        .collect();
    credit.publish(epoch, updates, &table)
}

pub fn run(config: &TrainConfig, opts: &FleetOptions) -> Result<()> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let ckpt_path = opts.out.join("learner.ckpt");
    let episodes_path = opts.out.join("episodes.csv");
    if opts.resume && opts.lockstep {
        bail!("--resume does not combine with --lockstep (a lockstep run cannot be continued bit for bit)");
    }
    // Load the checkpoint before touching IPC or files: a bad one is refused with nothing changed.
    let resumed = if opts.resume {
        Some(LearnerCheckpoint::load_latest_for(&ckpt_path, config).context("--resume")?)
    } else {
        None
    };
    // One fleet name, one fleet: refused while another run folder's fleet of this name lives.
    let instance = ipc::claim_fleet(&opts.fleet, &opts.out, std::process::id(), false)?;
    tracing::info!(
        "fleet {} instance {}",
        opts.fleet,
        ipc::format_instance(instance)
    );
    let node = ipc::open_node(&opts.fleet, 0, "learner")?;
    let run_over = ipc::RunOverMarker::of(&opts.fleet)?;
    run_over.clear()?;
    let mut experience = ExperienceSubscriber::new(&node, &opts.fleet)?;
    experience.set_state_box(ipc::StateBox::of(&config.domain));
    let mut stats = LearnerStats {
        out: opts.out.clone(),
        ..LearnerStats::default()
    };
    let (mut core, mut seq, clock0, mut episodes_csv, mut replay_log) = match resumed {
        Some((c, log, file)) => {
            stats.resumed_file = Some(file);
            let _ = std::fs::remove_file(opts.out.join("summary.json"));
            let csv = EpisodesWriter::rewrite(&episodes_path, &c.records)?;
            tracing::info!(
                "resumed from {}: {} updates, {} episodes, {} transitions, {} sequence gaps so far, actor weights fnv {:016x}",
                ckpt_path.display(),
                c.learner.ddpg.updates,
                c.records.len(),
                c.learner.transitions(),
                c.seq.gaps,
                actor_fingerprint(&c.learner)
            );
            let core = LearnerCore::resume(
                config,
                c.learner,
                c.records,
                c.prior_fallbacks,
                c.actor_held_s,
            );
            stats.resumed_from = Some(CheckpointFigures::of(&core));
            (core, c.seq, c.wall_s, csv, log)
        }
        None => {
            // A fresh run: an old checkpoint would be resumed by a later restart, so remove it.
            let _ = std::fs::remove_file(&ckpt_path);
            let _ = std::fs::remove_file(common::checkpoint::previous_path(&ckpt_path));
            (
                LearnerCore::new(config),
                SeqTracker::new(),
                0.0,
                EpisodesWriter::rewrite(&episodes_path, &[])?,
                ReplayLog::create(&replay_dir(&ckpt_path))?,
            )
        }
    };
    stats.write()?;
    // What the last checkpoint holds of each actor incarnation (acked actors forget it).
    let mut durable = durable_positions(&seq);
    // The highest episode number held from each actor id (restarted actors continue after it).
    let mut episode_high: HashMap<u32, u64> = HashMap::new();
    for e in &core.episodes {
        let high = episode_high.entry(e.actor).or_default();
        *high = (*high).max(e.episode);
    }
    let param_count = core.learner.ddpg.actor.num_params();
    let mut policy = PolicyPublisher::new(&node, &opts.fleet, param_count)?;
    let mut control = ControlPublisher::new(&node, &opts.fleet)?;
    let mut acks = ipc::AckPublisher::new(&node, &opts.fleet)?;
    let mut credit = CreditPublisher::new(&node, &opts.fleet)?;
    let mut limiter = RateLimiter::new(
        core.learner.warmup,
        core.learner.updates_per_step,
        opts.rate_tolerance,
    );
    control.send(false)?;
    let waker = Waker::new(Duration::ZERO)?;
    let mut params = vec![0.0f32; param_count];
    let start = Instant::now();
    let wall = |start: &Instant| clock0 + start.elapsed().as_secs_f64();
    // Saves a checkpoint (the run's file, its replay log, this process's counters).
    let mut save = |core: &mut LearnerCore, seq: &SeqTracker, wall_s: f64| {
        checkpoint(
            &ckpt_path,
            &mut replay_log,
            config,
            core,
            seq,
            wall_s,
            &mut stats,
        )
    };
    let mut last_checkpoint = core.learner.ddpg.updates;
    let mut last_published = core.learner.ddpg.updates;
    // This process's policy epoch (see PolicyHeader::epoch).
    let epoch = (std::process::id()
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos()))
        | 1;
    let mut publish = |learner: &Learner,
                       records: usize,
                       stop: bool,
                       policy: &mut PolicyPublisher|
     -> Result<()> {
        if !learner.ddpg.is_finite() {
            bail!(
                "DDPG diverged after {} updates: refusing to publish non-finite weights (try a smaller --reward-scale or learning rates)",
                learner.ddpg.updates
            );
        }
        learner.ddpg.actor.write_flat(&mut params);
        let header = PolicyHeader {
            version: learner.ddpg.updates,
            // Informational: actors compute their episodes' eps from the schedule below.
            eps: config.eps(records as u64 + 1) as f32,
            stop: stop as u32,
            arch_hash: learner.ddpg.actor.arch_hash(),
            updates: learner.ddpg.updates,
            env_steps: learner.transitions(),
            seed: config.seed,
            domain_fingerprint: config.domain.fingerprint(),
            method: common::explore::method_code(config.method, config.shield)
                | if config.prior_goal {
                    common::explore::PRIOR_GOAL_CODE_BIT
                } else {
                    0
                },
            lockstep: opts.lockstep as u32,
            epoch,
            episodes: config.episodes,
            eps_start: config.eps_start,
            action_noise: config.action_noise,
            ..Default::default()
        };
        policy.publish(header, &params)
    };
    publish(&core.learner, 0, false, &mut policy)?;
    // A resumed learner tells every actor where it stands at once: acks of a new epoch make
    // them resend what its checkpoint does not hold.
    let all_acks = |seq: &SeqTracker, durable: &HashMap<u32, (u32, u64)>| -> Vec<ipc::AckLine> {
        seq.positions()
            .iter()
            .filter_map(|&(actor, _, _)| ack_line(actor, seq, durable))
            .collect()
    };
    acks.send(epoch, &all_acks(&seq, &durable))?;
    common::cli::write_ready_file(opts.ready_file.as_deref())?;
    tracing::info!(fleet = %opts.fleet, lockstep = opts.lockstep, "learner ready: {} episodes to run", config.episodes);

    let mut inbox: Vec<ipc::Experience> = Vec::new();
    let mut acked_actors: Vec<u32> = Vec::new();
    let mut idle_republished = Instant::now();
    // Acked actors were seen (actors beyond a tunnel).
    let mut remote_actors = false;
    let finished_already = core.done();
    let mut terminated = false;
    // An actor restarted (its predecessor's messages can no longer be resent) or is stopping:
    // checkpoint now, so what they sent is held.
    let mut checkpoint_due = false;
    // When this process's first update began: the start of the round that did it (the last
    // round's, if no earlier one did).
    let updates_at_start = core.learner.ddpg.updates;
    let mut first_update_at: Option<Instant> = None;
    let mut round_start = Instant::now();
    'run: loop {
        if finished_already {
            break 'run;
        }
        round_start = Instant::now();
        // A busy learner may never wait: look for a termination request every round too. Then
        // take what is already queued (one last drain, no training) before saving, so only
        // messages sent after it are lost with this learner.
        if ipc::termination_requested() {
            terminated = true;
        }
        policy.maintain()?;
        control.maintain()?;
        credit.maintain()?;
        // Take everything: the limiter's credit, not a full queue, holds actors back.
        inbox.clear();
        let took = experience.drain(|m| inbox.push(*m))?;
        let now = Instant::now();
        acked_actors.clear();
        for msg in &inbox[..took] {
            if msg.flags & ipc::FLAG_LAST != 0 {
                checkpoint_due = true;
            }
            if seq
                .expected(msg.actor)
                .is_some_and(|(inc, _)| inc != msg.incarnation)
            {
                checkpoint_due = true;
            }
            let status = if msg.flags & ipc::FLAG_ACKED != 0 {
                remote_actors = true;
                if !acked_actors.contains(&msg.actor) {
                    acked_actors.push(msg.actor);
                }
                seq.observe_acked(msg.actor, msg.incarnation, msg.seq, msg.resend_from)
            } else {
                seq.observe(msg.actor, msg.incarnation, msg.seq)
            };
            if matches!(status, ipc::SeqStatus::Duplicate | ipc::SeqStatus::Early) {
                continue;
            }
            limiter.observe(
                msg.actor,
                msg.incarnation,
                msg.steps_produced,
                msg.episodes_begun,
                now,
            );
            for t in msg.transitions() {
                core.observe(t);
                if opts.lockstep {
                    core.update(u64::MAX)?;
                }
            }
            if let Some(&e) = msg.episode() {
                let e = Episode {
                    actor: msg.actor,
                    incarnation: msg.incarnation,
                    wall_s: wall(&start),
                    ..e
                };
                let high = episode_high.entry(e.actor).or_default();
                *high = (*high).max(e.episode);
                episodes_csv.write(core.observe_episode(e))?;
            }
            if opts.lockstep && msg.kind == ipc::KIND_TRANSITIONS {
                publish(&core.learner, core.episodes.len(), false, &mut policy)?;
                last_published = core.learner.ddpg.updates;
            }
            // Lockstep actors send an episode's statistics before its last transition: end
            // after that transition too, as the solo run does.
            let last_step_in = !opts.lockstep || msg.kind == ipc::KIND_TRANSITIONS;
            if core.done() && last_step_in {
                // The run is complete (even if a termination request came meanwhile).
                terminated = false;
                break 'run;
            }
        }
        // Acknowledge what was taken (a duplicate or early message is re-acknowledged too, so a
        // lost ack costs one resend at most).
        let ack_list: Vec<ipc::AckLine> = acked_actors
            .iter()
            .filter_map(|&a| ack_line(a, &seq, &durable))
            .collect();
        acks.send(epoch, &ack_list)?;
        if terminated {
            break 'run;
        }
        // Train what is due, a chunk at a time; republish every `publish_every` updates, then
        // hand out the credit the updates freed (policy first: a held actor woken by its
        // credit acts with the newest policy).
        let mut trained = 0;
        if !opts.lockstep {
            trained = core.update(TRAIN_CHUNK)?;
            let stale = core.learner.ddpg.updates >= last_published + opts.publish_every.max(1);
            if trained > 0 && stale {
                publish(&core.learner, core.episodes.len(), false, &mut policy)?;
                last_published = core.learner.ddpg.updates;
            }
            // Also when an actor announced itself (it waits for credit it may have been given
            // in a table it never saw, e.g. one lost with a restarted tunnel).
            let announced = inbox[..took]
                .iter()
                .any(|m| m.kind == ipc::KIND_TRANSITIONS && m.count == 0);
            let updates = core.learner.ddpg.updates;
            if limiter.grant(core.learner.transitions(), updates, Instant::now()) || announced {
                publish_credit(&mut credit, epoch, &limiter, updates, &episode_high)?;
            }
        }
        let periodic = opts.checkpoint_every > 0
            && core.learner.ddpg.updates >= last_checkpoint + opts.checkpoint_every;
        if !opts.lockstep && (periodic || checkpoint_due) {
            if let Some(d) = save(&mut core, &seq, wall(&start))? {
                durable = d;
                acks.send(epoch, &all_acks(&seq, &durable))?;
            }
            last_checkpoint = core.learner.ddpg.updates;
            checkpoint_due = false;
        }
        if first_update_at.is_none() && core.learner.ddpg.updates > updates_at_start {
            first_update_at = Some(round_start);
        }
        if took == 0 && trained == 0 {
            // Through a tunnel the wake and the experience travel separately and the wake may
            // come first: with remote actors, look again soon.
            let patience = if remote_actors {
                Duration::from_millis(2)
            } else {
                Duration::from_millis(200)
            };
            match waker.wait(&[experience.listener()], patience)? {
                // The next round drains what is queued, then stops.
                Wake::Terminate => terminated = true,
                Wake::Notified(_) => {}
                // Idle: republish now and then. Within a site the policy's history reaches a
                // late actor; across a Zenoh tunnel only new samples do, so a site that joins
                // (or whose tunnel restarts) while the learner waits for experience needs this.
                Wake::Timeout => {
                    if idle_republished.elapsed() >= IDLE_REPUBLISH {
                        publish(&core.learner, core.episodes.len(), false, &mut policy)?;
                        publish_credit(
                            &mut credit,
                            epoch,
                            &limiter,
                            core.learner.ddpg.updates,
                            &episode_high,
                        )?;
                        idle_republished = Instant::now();
                    }
                }
            }
        }
    }

    if terminated {
        // Stopped, not finished: save, and leave the fleet running (the actors keep their
        // experience in their outboxes until a learner resumes). No summary.json.
        if opts.lockstep {
            tracing::info!("termination requested: lockstep run stopped (no checkpoint)");
        } else {
            tracing::info!("termination requested: saving a checkpoint and exiting");
            if save(&mut core, &seq, wall(&start))?.is_none() {
                bail!("stopped without a new checkpoint (see the line above): --resume continues from the last one saved");
            }
        }
        return Ok(());
    }
    // The end of the run: the updates its last steps are due (as the solo run does them), then
    // tell everyone and write the results.
    core.update(u64::MAX)?;
    let training_done = Instant::now();
    publish(&core.learner, core.episodes.len(), true, &mut policy)?;
    control.send(true)?;
    let mut summary = core.summary(config, opts.measure.as_ref())?;
    summary.sequence_gaps = seq.gaps;
    summary.wall_s = wall(&start);
    summary.write(&opts.out.join("summary.json"))?;
    core.final_policy(config)
        .save(&opts.out.join(common::final_policy::POLICY_FILE))?;
    stats.run_over = Some(CheckpointFigures::of(&core));
    if core.learner.ddpg.updates > updates_at_start {
        let first = first_update_at.unwrap_or(round_start);
        stats.training_s = Some((training_done - first).as_secs_f64());
        stats.training_updates = Some(core.learner.ddpg.updates - updates_at_start);
    }
    stats.write()?;
    run_over.set()?;
    tracing::info!(
        "run over: {} episodes, {} transitions, {} updates, {} sequence gaps, {:.1}s",
        summary.episodes,
        summary.transitions,
        summary.updates,
        summary.sequence_gaps,
        summary.wall_s
    );
    println!("{}", serde_json::to_string(&summary)?);
    if remote_actors {
        // Actors beyond a tunnel get the stop only if the tunnel reads it before this process
        // (and its ports) is gone, and a tunnel forwards new samples only: repeat it a while.
        let until = Instant::now() + STOP_LINGER;
        while Instant::now() < until && !ipc::termination_requested() {
            let _ = waker.wait(&[experience.listener()], Duration::from_millis(200))?;
            experience.drain(|_| {})?;
            publish(&core.learner, core.episodes.len(), true, &mut policy)?;
            control.send(true)?;
        }
    }
    Ok(())
}
