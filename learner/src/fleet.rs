//! `learner --fleet NAME`: the fleet's learner. Receives experience from every actor into the
//! replay buffer, trains DDPG with the solo trainer's code ([`Learner`]), republishes the actor
//! network, owns the eps schedule (by global episode count) and the end of the run.
//!
//! Rate limiting (in the spirit of Reverb's samples-per-insert): the learner stops draining
//! experience while more than `--rate-tolerance` updates are due, so a fast fleet is held back
//! by backpressure on its lossless experience channel instead of outrunning the learner.
//! `--lockstep` (one actor): the policy is republished after every transition's updates and the
//! actor waits for it, which reproduces a solo run bit for bit.

use anyhow::{bail, Context, Result};
use common::explore::Method;
use common::ipc::{
    self, ControlPublisher, ExperienceSubscriber, PolicyHeader, PolicyPublisher, SeqTracker, Wake,
    Waker,
};
use common::train::{EpisodeRecord, EpisodesWriter, Learner, LossMeans, Summary, TrainConfig};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct FleetOptions {
    pub fleet: String,
    pub out: PathBuf,
    pub lockstep: bool,
    /// Republish the policy every this many updates.
    pub publish_every: u64,
    /// Updates allowed to be due before the learner stops taking experience.
    pub rate_tolerance: u64,
    pub ready_file: Option<PathBuf>,
}

/// Everything the learner counts besides the networks.
struct RunState {
    records: Vec<EpisodeRecord>,
    prior_fallbacks: u64,
    seq: SeqTracker,
}

pub fn method_code(m: Method) -> u32 {
    match m {
        Method::Ddpg => 0,
        Method::Cap => 1,
    }
}

pub fn write_ready(path: Option<&Path>) -> Result<()> {
    if let Some(p) = path {
        std::fs::write(p, std::process::id().to_string())
            .with_context(|| format!("writing ready file {}", p.display()))?;
    }
    Ok(())
}

pub fn run(config: &TrainConfig, opts: &FleetOptions) -> Result<()> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let node = ipc::open_node(&opts.fleet, 0, "learner")?;
    let mut experience = ExperienceSubscriber::new(&node, &opts.fleet)?;
    let mut learner = Learner::new(config);
    let param_count = learner.ddpg.actor.num_params();
    let mut policy = PolicyPublisher::new(&node, &opts.fleet, param_count)?;
    let mut control = ControlPublisher::new(&node, &opts.fleet)?;
    control.send(false)?;
    let waker = Waker::new(Duration::ZERO)?;
    let mut episodes_csv = EpisodesWriter::create(&opts.out.join("episodes.csv"))?;
    let mut state = RunState {
        records: Vec::new(),
        prior_fallbacks: 0,
        seq: SeqTracker::new(),
    };
    let mut params = vec![0.0f32; param_count];
    let start = Instant::now();
    let mut last_published = 0u64;
    let mut losses = LossMeans::default();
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
            eps: config.eps(records as u64 + 1) as f32,
            stop: stop as u32,
            arch_hash: learner.ddpg.actor.arch_hash(),
            updates: learner.ddpg.updates,
            env_steps: learner.transitions(),
            seed: config.seed,
            domain_fingerprint: config.domain.fingerprint(),
            method: method_code(config.method),
            lockstep: opts.lockstep as u32,
            ..Default::default()
        };
        policy.publish(header, &params)
    };
    publish(&learner, 0, false, &mut policy)?;
    write_ready(opts.ready_file.as_deref())?;
    tracing::info!(fleet = %opts.fleet, lockstep = opts.lockstep, "learner ready: {} episodes to run", config.episodes);

    let mut inbox: Vec<ipc::Experience> = Vec::new();
    'run: loop {
        policy.maintain()?;
        control.maintain()?;
        // Take experience unless the learner is too far behind (then actors are held back).
        let mut took = 0;
        if opts.lockstep || learner.updates_due() <= opts.rate_tolerance {
            inbox.clear();
            took = experience.drain(|m| inbox.push(*m))?;
        }
        for msg in &inbox[..took] {
            if state.seq.observe(msg.actor, msg.incarnation, msg.seq) == ipc::SeqStatus::Duplicate {
                continue;
            }
            for t in msg.transitions() {
                learner.observe(t);
                if opts.lockstep {
                    for _ in 0..learner.updates_due() {
                        losses.add(learner.train_one()?);
                    }
                }
            }
            if let Some(e) = msg.episode() {
                let (mut record, extras) = EpisodeRecord::from_wire(msg.actor, e);
                record.wall_s = start.elapsed().as_secs_f64();
                state.prior_fallbacks += extras.prior_fallbacks as u64;
                episodes_csv.write(&record)?;
                tracing::debug!(
                    actor = record.actor,
                    episode = record.episode,
                    "charts/episodic_return" = record.ret,
                    "losses/critic_loss" = losses.critic(),
                    "losses/actor_loss" = losses.actor(),
                );
                losses = LossMeans::default();
                state.records.push(record);
            }
            if opts.lockstep && msg.kind == ipc::KIND_TRANSITIONS {
                publish(&learner, state.records.len(), false, &mut policy)?;
                last_published = learner.ddpg.updates;
            }
            // Lockstep actors send an episode's statistics before its last transition: end
            // after that transition too, as the solo run does.
            let last_step_in = !opts.lockstep || msg.kind == ipc::KIND_TRANSITIONS;
            if state.records.len() as u64 >= config.episodes && last_step_in {
                break 'run;
            }
        }
        // Train at the rate limit; republish every `publish_every` updates, and whenever an
        // episode ended (actors need the next episode's eps).
        let mut trained = 0;
        if !opts.lockstep {
            // Bounded chunks keep the loop responsive to experience and signals.
            for _ in 0..learner.updates_due().min(256) {
                losses.add(learner.train_one()?);
                trained += 1;
            }
            let episode_ended = inbox[..took].iter().any(|m| m.kind == ipc::KIND_EPISODE);
            let stale = learner.ddpg.updates >= last_published + opts.publish_every.max(1);
            if episode_ended || (trained > 0 && stale) {
                publish(&learner, state.records.len(), false, &mut policy)?;
                last_published = learner.ddpg.updates;
            }
        }
        if took == 0 && trained == 0 {
            match waker.wait(&[experience.listener()], Duration::from_millis(200))? {
                Wake::Terminate => {
                    tracing::info!("termination requested: stopping the fleet's run early");
                    break 'run;
                }
                Wake::Notified(_) | Wake::Timeout => {}
            }
        }
    }

    // The end of the run: tell everyone, then write the results.
    publish(&learner, state.records.len(), true, &mut policy)?;
    control.send(true)?;
    let mut summary = Summary::from_records(config, &state.records);
    summary.transitions = learner.transitions();
    summary.sequence_gaps = state.seq.gaps;
    summary.prior_fallbacks = state.prior_fallbacks;
    summary.updates = learner.ddpg.updates;
    summary.wall_s = start.elapsed().as_secs_f64();
    summary.write(&opts.out.join("summary.json"))?;
    tracing::info!(
        "run over: {} episodes, {} transitions, {} updates, {} sequence gaps, {:.1}s",
        summary.episodes,
        summary.transitions,
        summary.updates,
        summary.sequence_gaps,
        summary.wall_s
    );
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
