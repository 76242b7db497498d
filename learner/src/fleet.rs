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
    let mut learner = LearnerService::open(config, opts)?;
    learner.announce()?;
    if !learner.core.done() {
        loop {
            match learner.round()? {
                Round::Continue => {}
                Round::Finished => break,
                Round::Terminated => return learner.stop(),
            }
        }
    }
    learner.finish()
}

/// The learner's state: the checkpoint's (`--resume`: its records rewritten to
/// `episodes.csv`) or a fresh one (an old checkpoint removed).
fn resume_or_start(
    config: &TrainConfig,
    opts: &FleetOptions,
    resumed: Option<(LearnerCheckpoint, ReplayLog, PathBuf)>,
    stats: &mut LearnerStats,
) -> Result<(LearnerCore, SeqTracker, f64, EpisodesWriter, ReplayLog)> {
    let ckpt_path = opts.out.join("learner.ckpt");
    let episodes_path = opts.out.join("episodes.csv");
    Ok(match resumed {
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
    })
}

/// How a round of the learner's loop ended.
enum Round {
    Continue,
    /// The run is complete: the updates its last steps are due, then the results.
    Finished,
    /// A termination request: save and exit, leaving the fleet running.
    Terminated,
}

/// The learner process: the training core, its ports and what the loop keeps between rounds.
/// A round drains the experience queue, acknowledges it, trains what is due, republishes the
/// policy, hands out credit and checkpoints; an idle round waits.
struct LearnerService<'a> {
    config: &'a TrainConfig,
    opts: &'a FleetOptions,
    core: LearnerCore,
    seq: SeqTracker,
    /// What the last checkpoint holds of each actor incarnation (acked actors forget it).
    durable: HashMap<u32, (u32, u64)>,
    /// The highest episode number held from each actor id (restarted actors continue after it).
    episode_high: HashMap<u32, u64>,
    experience: ExperienceSubscriber,
    policy: PolicyPublisher,
    control: ControlPublisher,
    acks: ipc::AckPublisher,
    credit: CreditPublisher,
    limiter: RateLimiter,
    waker: Waker,
    run_over: ipc::RunOverMarker,
    episodes_csv: EpisodesWriter,
    replay_log: ReplayLog,
    ckpt_path: PathBuf,
    stats: LearnerStats,
    params: Vec<f32>,
    /// This process's policy epoch (see PolicyHeader::epoch).
    epoch: u32,
    start: Instant,
    clock0: f64,
    last_checkpoint: u64,
    last_published: u64,
    inbox: Vec<ipc::Experience>,
    /// Messages the last drain took (the start of `inbox`).
    took: usize,
    acked_actors: Vec<u32>,
    idle_republished: Instant,
    /// Acked actors were seen (actors beyond a tunnel).
    remote_actors: bool,
    terminated: bool,
    /// An actor restarted (its predecessor's messages can no longer be resent) or is
    /// stopping: checkpoint now, so what they sent is held.
    checkpoint_due: bool,
    /// When this process's first update began: the start of the round that did it (the last
    /// round's, if no earlier one did).
    updates_at_start: u64,
    first_update_at: Option<Instant>,
    round_start: Instant,
    /// Last: the ports above need it alive.
    _node: ipc::IpcNode,
}

impl<'a> LearnerService<'a> {
    /// The run folder, the checkpoint (with `--resume`), the fleet claim and every port.
    fn open(config: &'a TrainConfig, opts: &'a FleetOptions) -> Result<Self> {
        std::fs::create_dir_all(&opts.out)
            .with_context(|| format!("creating {}", opts.out.display()))?;
        let ckpt_path = opts.out.join("learner.ckpt");
        if opts.resume && opts.lockstep {
            bail!("--resume does not combine with --lockstep (a lockstep run cannot be continued bit for bit)");
        }
        // Load the checkpoint before touching IPC or files: a bad one is refused with nothing
        // changed.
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
        let (core, seq, clock0, episodes_csv, replay_log) =
            resume_or_start(config, opts, resumed, &mut stats)?;
        stats.write()?;
        let durable = durable_positions(&seq);
        let mut episode_high: HashMap<u32, u64> = HashMap::new();
        for e in &core.episodes {
            let high = episode_high.entry(e.actor).or_default();
            *high = (*high).max(e.episode);
        }
        let param_count = core.learner.ddpg.actor.num_params();
        let policy = PolicyPublisher::new(&node, &opts.fleet, param_count)?;
        let mut control = ControlPublisher::new(&node, &opts.fleet)?;
        let acks = ipc::AckPublisher::new(&node, &opts.fleet)?;
        let credit = CreditPublisher::new(&node, &opts.fleet)?;
        let limiter = RateLimiter::new(
            core.learner.warmup,
            core.learner.updates_per_step,
            opts.rate_tolerance,
        );
        control.send(false)?;
        let waker = Waker::new(Duration::ZERO)?;
        let start = Instant::now();
        let updates = core.learner.ddpg.updates;
        let epoch = (std::process::id()
            ^ std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.subsec_nanos()))
            | 1;
        Ok(Self {
            config,
            opts,
            core,
            seq,
            durable,
            episode_high,
            experience,
            policy,
            control,
            acks,
            credit,
            limiter,
            waker,
            run_over,
            episodes_csv,
            replay_log,
            ckpt_path,
            stats,
            params: vec![0.0f32; param_count],
            epoch,
            start,
            clock0,
            last_checkpoint: updates,
            last_published: updates,
            inbox: Vec::new(),
            took: 0,
            acked_actors: Vec::new(),
            idle_republished: Instant::now(),
            remote_actors: false,
            terminated: false,
            checkpoint_due: false,
            updates_at_start: updates,
            first_update_at: None,
            round_start: Instant::now(),
            _node: node,
        })
    }

    /// Seconds since the run started (a resumed run continues its checkpoint's clock).
    fn wall(&self) -> f64 {
        self.clock0 + self.start.elapsed().as_secs_f64()
    }

    /// The first policy, every actor's acks (a resumed learner's, of a new epoch, make them
    /// resend what its checkpoint does not hold), the ready file.
    fn announce(&mut self) -> Result<()> {
        self.publish(false)?;
        self.send_all_acks()?;
        common::cli::write_ready_file(self.opts.ready_file.as_deref())?;
        tracing::info!(fleet = %self.opts.fleet, lockstep = self.opts.lockstep, "learner ready: {} episodes to run", self.config.episodes);
        Ok(())
    }

    /// One round: drain, acknowledge, train, publish, credit, checkpoint; wait when idle.
    fn round(&mut self) -> Result<Round> {
        self.round_start = Instant::now();
        // A busy learner may never wait: look for a termination request every round too. Then
        // take what is already queued (one last drain, no training) before saving, so only
        // messages sent after it are lost with this learner.
        if ipc::termination_requested() {
            self.terminated = true;
        }
        self.policy.maintain()?;
        self.control.maintain()?;
        self.credit.maintain()?;
        if self.drain()? {
            return Ok(Round::Finished);
        }
        self.ack_taken()?;
        if self.terminated {
            return Ok(Round::Terminated);
        }
        // Train what is due, a chunk at a time; republish every `publish_every` updates, then
        // hand out the credit the updates freed (policy first: a held actor woken by its
        // credit acts with the newest policy).
        let mut trained = 0;
        if !self.opts.lockstep {
            trained = self.train_due()?;
            self.maybe_publish(trained)?;
            self.grant_credit()?;
        }
        self.maybe_checkpoint()?;
        if self.first_update_at.is_none() && self.core.learner.ddpg.updates > self.updates_at_start
        {
            self.first_update_at = Some(self.round_start);
        }
        if self.took == 0 && trained == 0 {
            self.idle()?;
        }
        Ok(Round::Continue)
    }

    /// Takes every queued message (the limiter's credit, not a full queue, holds actors back)
    /// into the replay buffer, the episodes and the limiter; true when the run is complete.
    fn drain(&mut self) -> Result<bool> {
        let mut inbox = std::mem::take(&mut self.inbox);
        inbox.clear();
        self.took = self.experience.drain(|m| inbox.push(*m))?;
        let now = Instant::now();
        self.acked_actors.clear();
        let mut finished = Ok(false);
        for msg in &inbox[..self.took] {
            finished = self.take(msg, now);
            if !matches!(finished, Ok(false)) {
                break;
            }
        }
        self.inbox = inbox;
        finished
    }

    /// One message: its sequence number, credit, transitions and episode; true when it
    /// completes the run.
    fn take(&mut self, msg: &ipc::Experience, now: Instant) -> Result<bool> {
        if msg.flags & ipc::FLAG_LAST != 0 {
            self.checkpoint_due = true;
        }
        if self
            .seq
            .expected(msg.actor)
            .is_some_and(|(inc, _)| inc != msg.incarnation)
        {
            self.checkpoint_due = true;
        }
        let status = if msg.flags & ipc::FLAG_ACKED != 0 {
            self.remote_actors = true;
            if !self.acked_actors.contains(&msg.actor) {
                self.acked_actors.push(msg.actor);
            }
            self.seq
                .observe_acked(msg.actor, msg.incarnation, msg.seq, msg.resend_from)
        } else {
            self.seq.observe(msg.actor, msg.incarnation, msg.seq)
        };
        if matches!(status, ipc::SeqStatus::Duplicate | ipc::SeqStatus::Early) {
            return Ok(false);
        }
        self.limiter.observe(
            msg.actor,
            msg.incarnation,
            msg.steps_produced,
            msg.episodes_begun,
            now,
        );
        for t in msg.transitions() {
            self.core.observe(t);
            if self.opts.lockstep {
                self.core.update(u64::MAX)?;
            }
        }
        if let Some(&e) = msg.episode() {
            let e = Episode {
                actor: msg.actor,
                incarnation: msg.incarnation,
                wall_s: self.wall(),
                ..e
            };
            let high = self.episode_high.entry(e.actor).or_default();
            *high = (*high).max(e.episode);
            self.episodes_csv.write(self.core.observe_episode(e))?;
        }
        if self.opts.lockstep && msg.kind == ipc::KIND_TRANSITIONS {
            self.publish(false)?;
            self.last_published = self.core.learner.ddpg.updates;
        }
        // Lockstep actors send an episode's statistics before its last transition: end
        // after that transition too, as the solo run does.
        let last_step_in = !self.opts.lockstep || msg.kind == ipc::KIND_TRANSITIONS;
        if self.core.done() && last_step_in {
            // The run is complete (even if a termination request came meanwhile).
            self.terminated = false;
            return Ok(true);
        }
        Ok(false)
    }

    /// Acknowledges what was taken (a duplicate or early message is re-acknowledged too, so a
    /// lost ack costs one resend at most).
    fn ack_taken(&mut self) -> Result<()> {
        let ack_list: Vec<ipc::AckLine> = self
            .acked_actors
            .iter()
            .filter_map(|&a| ack_line(a, &self.seq, &self.durable))
            .collect();
        self.acks.send(self.epoch, &ack_list)
    }

    /// Every actor's ack line, of this epoch.
    fn send_all_acks(&mut self) -> Result<()> {
        let all: Vec<ipc::AckLine> = self
            .seq
            .positions()
            .iter()
            .filter_map(|&(actor, _, _)| ack_line(actor, &self.seq, &self.durable))
            .collect();
        self.acks.send(self.epoch, &all)
    }

    /// The updates due, a chunk at a time; how many ran.
    fn train_due(&mut self) -> Result<u64> {
        self.core.update(TRAIN_CHUNK)
    }

    /// Republishes the policy when this round trained and `publish_every` updates passed.
    fn maybe_publish(&mut self, trained: u64) -> Result<()> {
        let updates = self.core.learner.ddpg.updates;
        let stale = updates >= self.last_published + self.opts.publish_every.max(1);
        if trained > 0 && stale {
            self.publish(false)?;
            self.last_published = self.core.learner.ddpg.updates;
        }
        Ok(())
    }

    /// Hands out the credit the updates freed; also when an actor announced itself (it waits
    /// for credit it may have been given in a table it never saw, e.g. one lost with a
    /// restarted tunnel).
    fn grant_credit(&mut self) -> Result<()> {
        let announced = self.inbox[..self.took]
            .iter()
            .any(|m| m.kind == ipc::KIND_TRANSITIONS && m.count == 0);
        let updates = self.core.learner.ddpg.updates;
        let granted = self
            .limiter
            .grant(self.core.learner.transitions(), updates, Instant::now());
        if granted || announced {
            self.publish_credit()?;
        }
        Ok(())
    }

    fn publish_credit(&mut self) -> Result<()> {
        let updates = self.core.learner.ddpg.updates;
        publish_credit(
            &mut self.credit,
            self.epoch,
            &self.limiter,
            updates,
            &self.episode_high,
        )
    }

    /// Every `--checkpoint-every` updates, or when an actor restarted or stops (not in
    /// lockstep runs).
    fn maybe_checkpoint(&mut self) -> Result<()> {
        let periodic = self.opts.checkpoint_every > 0
            && self.core.learner.ddpg.updates >= self.last_checkpoint + self.opts.checkpoint_every;
        if !self.opts.lockstep && (periodic || self.checkpoint_due) {
            if let Some(d) = self.save()? {
                self.durable = d;
                self.send_all_acks()?;
            }
            self.last_checkpoint = self.core.learner.ddpg.updates;
            self.checkpoint_due = false;
        }
        Ok(())
    }

    /// Waits for experience; idle, republishes now and then.
    fn idle(&mut self) -> Result<()> {
        // Through a tunnel the wake and the experience travel separately and the wake may
        // come first: with remote actors, look again soon.
        let patience = if self.remote_actors {
            Duration::from_millis(2)
        } else {
            Duration::from_millis(200)
        };
        match self.waker.wait(&[self.experience.listener()], patience)? {
            // The next round drains what is queued, then stops.
            Wake::Terminate => self.terminated = true,
            Wake::Notified(_) => {}
            // Idle: republish now and then. Within a site the policy's history reaches a
            // late actor; across a Zenoh tunnel only new samples do, so a site that joins
            // (or whose tunnel restarts) while the learner waits for experience needs this.
            Wake::Timeout => {
                if self.idle_republished.elapsed() >= IDLE_REPUBLISH {
                    self.publish(false)?;
                    self.publish_credit()?;
                    self.idle_republished = Instant::now();
                }
            }
        }
        Ok(())
    }

    /// Saves a checkpoint (the run's file, its replay log, this process's counters).
    fn save(&mut self) -> Result<Option<HashMap<u32, (u32, u64)>>> {
        let wall_s = self.wall();
        checkpoint(
            &self.ckpt_path,
            &mut self.replay_log,
            self.config,
            &mut self.core,
            &self.seq,
            wall_s,
            &mut self.stats,
        )
    }

    /// Publishes the actor network (refused when it diverged).
    fn publish(&mut self, stop: bool) -> Result<()> {
        let (config, learner) = (self.config, &self.core.learner);
        if !learner.ddpg.is_finite() {
            bail!(
                "DDPG diverged after {} updates: refusing to publish non-finite weights (try a smaller --reward-scale or learning rates)",
                learner.ddpg.updates
            );
        }
        learner.ddpg.actor.write_flat(&mut self.params);
        let header = PolicyHeader {
            stop: stop as u32,
            arch_hash: learner.ddpg.actor.arch_hash(),
            updates: learner.ddpg.updates,
            env_steps: learner.transitions(),
            seed: config.seed,
            domain_fingerprint: config.domain.fingerprint(),
            method: ipc::MethodCode {
                method: config.method,
                shield: config.shield,
                prior_goal: config.prior_goal,
            }
            .encode(),
            lockstep: self.opts.lockstep as u32,
            epoch: self.epoch,
            episodes: config.episodes,
            eps_start: config.eps_start,
            action_noise: config.action_noise,
            ..Default::default()
        };
        self.policy.publish(header, &self.params)
    }

    /// Stopped, not finished: save, and leave the fleet running (the actors keep their
    /// experience in their outboxes until a learner resumes). No summary.json.
    fn stop(mut self) -> Result<()> {
        if self.opts.lockstep {
            tracing::info!("termination requested: lockstep run stopped (no checkpoint)");
        } else {
            tracing::info!("termination requested: saving a checkpoint and exiting");
            if self.save()?.is_none() {
                bail!("stopped without a new checkpoint (see the line above): --resume continues from the last one saved");
            }
        }
        Ok(())
    }

    /// The end of the run: the updates its last steps are due (as the solo run does them),
    /// then tell everyone and write the results.
    fn finish(mut self) -> Result<()> {
        let (config, opts) = (self.config, self.opts);
        self.core.update(u64::MAX)?;
        let training_done = Instant::now();
        self.publish(true)?;
        self.control.send(true)?;
        let mut summary = self.core.summary(config, opts.measure.as_ref())?;
        summary.sequence_gaps = self.seq.gaps;
        summary.wall_s = self.wall();
        summary.write(&opts.out.join("summary.json"))?;
        self.core
            .final_policy(config)
            .save(&opts.out.join(common::final_policy::POLICY_FILE))?;
        self.stats.run_over = Some(CheckpointFigures::of(&self.core));
        if self.core.learner.ddpg.updates > self.updates_at_start {
            let first = self.first_update_at.unwrap_or(self.round_start);
            self.stats.training_s = Some((training_done - first).as_secs_f64());
            self.stats.training_updates =
                Some(self.core.learner.ddpg.updates - self.updates_at_start);
        }
        self.stats.write()?;
        self.run_over.set()?;
        tracing::info!(
            "run over: {} episodes, {} transitions, {} updates, {} sequence gaps, {:.1}s",
            summary.episodes,
            summary.transitions,
            summary.updates,
            summary.sequence_gaps,
            summary.wall_s
        );
        println!("{}", serde_json::to_string(&summary)?);
        if self.remote_actors {
            // Actors beyond a tunnel get the stop only if the tunnel reads it before this process
            // (and its ports) is gone, and a tunnel forwards new samples only: repeat it a while.
            let until = Instant::now() + STOP_LINGER;
            while Instant::now() < until && !ipc::termination_requested() {
                let _ = self
                    .waker
                    .wait(&[self.experience.listener()], Duration::from_millis(200))?;
                self.experience.drain(|_| {})?;
                self.publish(true)?;
                self.control.send(true)?;
            }
        }
        Ok(())
    }
}
