//! The training loop's parts, shared by `learner --solo` (one process) and the fleet
//! (actor and learner processes), so the fleet changes nothing but speed:
//! - [`ActorEnv`]: one environment copy with its exploration stream and episode statistics;
//! - [`Learner`]: the replay buffer, DDPG, the minibatch stream and the updates-per-step ratio;
//! - [`EpisodeRecord`], [`EpisodesWriter`], [`Summary`]: the output files of `docs/design.md`;
//! - [`run_solo`]: the whole algorithm, top to bottom.

use crate::ddpg::{Ddpg, DdpgConfig, UpdateLosses};
use crate::domain::{Domain, Env, Point, Step};
use crate::explore::{eps_for_episode, stream, Choice, Explorer, Method, Purpose, Source};
use crate::limiter::{updates_allowed, LagHistogram};
use crate::prior_model::{derive_seed, PriorModel};
use crate::record::TrajectoryWriter;
use crate::replay::{ReplayBuffer, Transition};
use crate::safety::{unsafe_prob_sampled, unsafe_prob_uniform};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything a training run needs besides the prior. Defaults are the method's.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub domain: Domain,
    pub method: Method,
    /// Episodes of the run (the eps schedule decays over them). Default 200.
    pub episodes: u64,
    pub seed: u64,
    /// eps of the first episode. Default 0.6.
    pub eps_start: f64,
    /// Transitions stored before the first update (at least one batch). Default 256.
    pub warmup: u64,
    /// Gradient updates per environment step. Default 1.0 (the sequential algorithm's).
    pub updates_per_step: f64,
    /// Std of Gaussian noise added to greedy actions (0: off, the method's). Default 0.
    pub action_noise: f64,
    pub ddpg: DdpgConfig,
}

impl TrainConfig {
    pub fn new(domain: Domain, method: Method, episodes: u64, seed: u64) -> Self {
        TrainConfig {
            domain,
            method,
            episodes,
            seed,
            eps_start: 0.6,
            warmup: 256,
            updates_per_step: 1.0,
            action_noise: 0.0,
            ddpg: DdpgConfig::default(),
        }
    }

    pub fn eps(&self, episode: u64) -> f64 {
        episode_eps(episode, self.episodes, self.eps_start)
    }
}

/// eps of the `k`-th episode to begin (1-based, counted over the whole run, fleet-wide), as every
/// actor uses it: rounded through f32 as it once crossed the wire, so old runs stay comparable.
pub fn episode_eps(k: u64, episodes: u64, eps_start: f64) -> f64 {
    eps_for_episode(k, episodes, eps_start) as f32 as f64
}

/// One finished episode: a row of `episodes.csv` (the columns of `docs/design.md`, in order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub actor: u32,
    /// 1-based, counted per actor.
    pub episode: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub collisions: u32,
    pub pothole_visits: u32,
    pub safety: u32,
    pub explore_steps: u32,
    pub explore_safety: u32,
    pub reached_goal: u32,
    pub eps: f64,
    pub policy_version: u64,
    pub wall_s: f64,
}

/// Not part of the CSV: counted per episode, summed in the summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeExtras {
    pub prior_fallbacks: u32,
    /// Seconds the actor waited for rate-limiter credit during the episode.
    pub held_s: f64,
}

/// One environment copy driven by the method's exploration.
pub struct ActorEnv {
    pub actor: u32,
    pub env: Env,
    pub explorer: Explorer,
    /// Episodes finished by this copy.
    pub episodes_done: u64,
    eps: f64,
    policy_version: u64,
    current: EpisodeRecord,
    extras: EpisodeExtras,
    recorder: Option<TrajectoryWriter>,
}

impl ActorEnv {
    /// Copy `copy` of actor `actor` on the domain's target task; its exploration stream is
    /// `(seed, Actor, copy << 20 | actor)`, so copy 0 of actor 0 draws exactly what a solo run
    /// draws.
    pub fn new(
        actor: u32,
        copy: u32,
        domain: &Domain,
        method: Method,
        action_noise: f64,
        seed: u64,
    ) -> Self {
        let index = ((copy as u64) << 20) | actor as u64;
        let explorer = Explorer::new(method, action_noise, stream(seed, Purpose::Actor, index));
        let mut env = Env::target(domain);
        env.reset();
        ActorEnv {
            actor,
            env,
            explorer,
            episodes_done: 0,
            eps: 0.0,
            policy_version: 0,
            current: blank_record(actor, 1),
            extras: EpisodeExtras::default(),
            recorder: None,
        }
    }

    pub fn record_to(&mut self, path: &Path) -> Result<()> {
        self.recorder = Some(TrajectoryWriter::create(path)?);
        Ok(())
    }

    /// Whether the next step starts a new episode (call [`ActorEnv::begin_episode`] first).
    pub fn at_episode_start(&self) -> bool {
        self.env.steps == 0
    }

    /// Fix eps and the policy version for the episode about to start.
    pub fn begin_episode(&mut self, eps: f64, policy_version: u64) {
        self.eps = eps;
        self.policy_version = policy_version;
        self.current = blank_record(self.actor, self.episodes_done + 1);
        self.extras = EpisodeExtras::default();
    }

    pub fn state(&self) -> Point {
        self.env.state
    }

    pub fn scaled_state(&self) -> [f32; 2] {
        self.env.domain.scale_state(self.env.state)
    }

    pub fn choose(&mut self) -> Choice {
        self.explorer.choose(self.eps)
    }

    /// Count a prior request that went unanswered (the caller used [`crate::explore::fallback_action`]).
    pub fn count_prior_fallback(&mut self) {
        self.extras.prior_fallbacks += 1;
    }

    /// Count time the actor waited for rate-limiter credit in this episode.
    pub fn add_held(&mut self, seconds: f64) {
        self.extras.held_s += seconds;
    }

    /// Execute `action`, chosen while the actor held the policy after `policy_updates` updates;
    /// returns the step as it crosses the wire (raw f32 coordinates) and, when the episode
    /// ended, its record (the environment is then reset for the next episode).
    pub fn apply(
        &mut self,
        action: [f64; 2],
        source: Source,
        policy_updates: u64,
    ) -> Result<(WireTransition, Option<(EpisodeRecord, EpisodeExtras)>)> {
        let step_index = self.env.steps;
        let step = self
            .env
            .step(action)
            .map_err(|e| anyhow::anyhow!("actor {}: {e}", self.actor))?;
        if let Some(rec) = &mut self.recorder {
            rec.write(self.episodes_done + 1, step_index, &step, source)?;
        }
        let explored = source.explored();
        self.tally(&step, explored);
        let wire = wire_transition(&step, explored, policy_updates);
        if !step.done() {
            return Ok((wire, None));
        }
        self.episodes_done += 1;
        let mut record = self.current.clone();
        record.eps = self.eps;
        record.policy_version = self.policy_version;
        record.reached_goal = step.terminated as u32;
        self.env.reset();
        Ok((wire, Some((record, self.extras))))
    }

    fn tally(&mut self, step: &Step, explored: bool) {
        let r = &mut self.current;
        r.ret += step.reward;
        r.length += 1;
        r.collisions += step.collision as u32;
        r.pothole_visits += step.pothole_visit as u32;
        r.safety += step.safety();
        if explored {
            r.explore_steps += 1;
            r.explore_safety += step.safety();
        }
    }
}

fn blank_record(actor: u32, episode: u64) -> EpisodeRecord {
    EpisodeRecord {
        actor,
        episode,
        ret: 0.0,
        length: 0,
        collisions: 0,
        pothole_visits: 0,
        safety: 0,
        explore_steps: 0,
        explore_safety: 0,
        reached_goal: 0,
        eps: 0.0,
        policy_version: 0,
        wall_s: 0.0,
    }
}

/// A step as actors send it: raw coordinates in f32 (the message type of the fleet).
pub type WireTransition = crate::ipc::Transition;

pub fn wire_transition(step: &Step, explored: bool, policy_updates: u64) -> WireTransition {
    let f = |p: Point| [p[0] as f32, p[1] as f32];
    WireTransition {
        state: f(step.state),
        action: f(step.action),
        reward: step.reward as f32,
        next_state: f(step.next_state),
        terminated: step.terminated as u8,
        truncated: step.truncated as u8,
        explored: explored as u8,
        safety: step.safety() as u8,
        policy_updates: policy_updates.min(u32::MAX as u64) as u32,
    }
}

/// The replay's view of a wire transition: states scaled by the domain (from the f32 raw
/// values, so solo and fleet runs store bit-identical transitions).
pub fn replay_transition(domain: &Domain, t: &WireTransition) -> Transition {
    let scale = |p: [f32; 2]| domain.scale_state([p[0] as f64, p[1] as f64]);
    Transition {
        state: scale(t.state),
        action: t.action,
        reward: t.reward,
        next_state: scale(t.next_state),
        terminated: t.terminated != 0,
    }
}

impl EpisodeRecord {
    /// The fleet message of this episode (`episode` is 0-based on the wire).
    pub fn to_wire(&self, extras: EpisodeExtras) -> crate::ipc::EpisodeStats {
        crate::ipc::EpisodeStats {
            episode: self.episode.saturating_sub(1),
            ret: self.ret,
            length: self.length,
            collisions: self.collisions,
            pothole_visits: self.pothole_visits,
            safety: self.safety,
            explore_steps: self.explore_steps,
            explore_safety: self.explore_safety,
            reached_goal: self.reached_goal,
            prior_fallbacks: extras.prior_fallbacks,
            eps: self.eps as f32,
            _pad: 0,
            policy_version: self.policy_version,
            wall_s: self.wall_s,
            held_s: extras.held_s,
        }
    }

    pub fn from_wire(actor: u32, e: &crate::ipc::EpisodeStats) -> (Self, EpisodeExtras) {
        (
            EpisodeRecord {
                actor,
                episode: e.episode + 1,
                ret: e.ret,
                length: e.length,
                collisions: e.collisions,
                pothole_visits: e.pothole_visits,
                safety: e.safety,
                explore_steps: e.explore_steps,
                explore_safety: e.explore_safety,
                reached_goal: e.reached_goal,
                eps: e.eps as f64,
                policy_version: e.policy_version,
                wall_s: e.wall_s,
            },
            EpisodeExtras {
                prior_fallbacks: e.prior_fallbacks,
                held_s: e.held_s,
            },
        )
    }
}

/// The greedy action `clip(mu(s) + noise)` of an actor network.
pub fn greedy_action(
    actor: &crate::nn::Mlp<f32>,
    scaled_state: [f32; 2],
    noise: [f64; 2],
) -> [f64; 2] {
    let a = crate::ddpg::act_with(actor, scaled_state);
    [
        (a[0] as f64 + noise[0]).clamp(-1.0, 1.0),
        (a[1] as f64 + noise[1]).clamp(-1.0, 1.0),
    ]
}

/// The learner's state: replay, DDPG and the updates-per-step rate.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Learner {
    /// Scales the wire transitions' states for the replay.
    pub domain: Domain,
    pub ddpg: Ddpg,
    pub replay: ReplayBuffer,
    pub minibatch_rng: crate::explore::StreamRng,
    pub warmup: u64,
    pub updates_per_step: f64,
    /// Staleness of every transition taken into replay.
    pub lags: LagHistogram,
    /// The raw state of every exploratory step taken into replay, in order (for
    /// [`paired_exploration`]).
    pub explored_states: Vec<[f32; 2]>,
}

impl Learner {
    pub fn new(config: &TrainConfig) -> Self {
        let mut init = stream(config.seed, Purpose::NetworkInit, 0);
        Learner {
            domain: config.domain.clone(),
            ddpg: Ddpg::new(config.ddpg.clone(), &mut init),
            replay: ReplayBuffer::new(config.ddpg.replay_capacity),
            minibatch_rng: stream(config.seed, Purpose::Minibatch, 0),
            warmup: config.warmup.max(1),
            updates_per_step: config.updates_per_step,
            lags: LagHistogram::default(),
            explored_states: Vec::new(),
        }
    }

    /// Store one transition as actors send it, and how stale the policy that chose it was.
    pub fn observe(&mut self, t: &WireTransition) {
        self.lags
            .add(self.ddpg.updates.saturating_sub(t.policy_updates as u64));
        if t.explored != 0 {
            self.explored_states.push(t.state);
        }
        self.replay.push(&replay_transition(&self.domain, t));
    }

    /// Transitions received so far.
    pub fn transitions(&self) -> u64 {
        self.replay.pushed()
    }

    /// Updates the rate allows now: `floor(ratio * (transitions - warmup + 1))` minus those done,
    /// once `warmup` transitions are stored.
    pub fn updates_due(&self) -> u64 {
        updates_allowed(self.transitions(), self.warmup, self.updates_per_step)
            .saturating_sub(self.ddpg.updates)
    }

    pub fn train_one(&mut self) -> Result<UpdateLosses> {
        let batch = self
            .replay
            .sample(self.ddpg.config.batch_size, &mut self.minibatch_rng);
        let losses = self.ddpg.update(&batch);
        if !losses.critic_loss.is_finite() || !losses.actor_loss.is_finite() {
            bail!(
                "DDPG diverged at update {}: critic loss {}, actor loss {} (try a smaller --reward-scale or learning rates)",
                self.ddpg.updates,
                losses.critic_loss,
                losses.actor_loss
            );
        }
        Ok(losses)
    }
}

/// Streams `episodes.csv` (header first, one row per finished episode, flushed per row).
pub struct EpisodesWriter {
    out: csv::Writer<std::fs::File>,
    path: PathBuf,
}

impl EpisodesWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        Ok(EpisodesWriter {
            out: csv::Writer::from_writer(file),
            path: path.to_path_buf(),
        })
    }

    /// The header line `create` writes before the first row (the columns of `docs/design.md`).
    pub fn header_line() -> &'static str {
        "actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,explore_safety,reached_goal,eps,policy_version,wall_s\n"
    }

    /// Continue an existing file (after a restart); rows are appended without a header.
    pub fn append(path: &Path) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("cannot append to {}", path.display()))?;
        Ok(EpisodesWriter {
            out: csv::WriterBuilder::new()
                .has_headers(false)
                .from_writer(file),
            path: path.to_path_buf(),
        })
    }

    pub fn write(&mut self, r: &EpisodeRecord) -> Result<()> {
        self.out
            .serialize(r)
            .with_context(|| format!("writing {}", self.path.display()))?;
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    reader
        .deserialize()
        .enumerate()
        .map(|(i, r)| r.with_context(|| format!("{} row {}", path.display(), i + 2)))
        .collect()
}

/// `summary.json`: the run's transfer metrics (the keys of `docs/design.md` and a few more).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub method: String,
    pub domain: String,
    pub seed: u64,
    pub episodes: u64,
    /// Mean return of the first 10 episodes.
    pub jumpstart: f64,
    /// Mean return of the last 20 episodes.
    pub asymptotic: f64,
    pub total_safety: u64,
    pub safety_first10: u64,
    pub safety_first50: u64,
    /// `safety_first10` and `safety_first50` split by who chose the action: the exploratory
    /// steps' part and the greedy steps' part (the two add up to the whole).
    #[serde(default)]
    pub explore_safety_first10: u64,
    #[serde(default)]
    pub greedy_safety_first10: u64,
    #[serde(default)]
    pub explore_safety_first50: u64,
    #[serde(default)]
    pub greedy_safety_first50: u64,
    /// explore_safety / explore_steps over the run (0 when nothing was explored).
    pub explore_safety_rate: f64,
    pub explore_steps: u64,
    pub goal_frac_last20: f64,
    /// The first episode `e` (1-based, arrival order) such that the goal was reached in at
    /// least 8 of episodes `e-9..=e`; null if never.
    pub time_to_threshold: Option<u64>,
    /// Transitions received by the learner.
    pub transitions: u64,
    pub sequence_gaps: u64,
    pub prior_fallbacks: u64,
    pub updates: u64,
    /// Staleness of the transitions taken into replay, in updates: the learner's update count
    /// at insertion minus that of the policy that chose the action (0 in solo and lockstep).
    #[serde(default)]
    pub policy_lag_updates_p50: u64,
    #[serde(default)]
    pub policy_lag_updates_p99: u64,
    #[serde(default)]
    pub policy_lag_updates_max: u64,
    /// Seconds actors waited for rate-limiter credit, summed over the episodes (a wall-time
    /// figure, like `wall_s`).
    #[serde(default)]
    pub actor_held_s: f64,
    /// The paired exploration metric ([`paired_exploration`]): the mean over the run's
    /// exploratory steps of the one-step unsafe probability of the prior's samples and of
    /// uniform exploration at the same states (null when there was no exploratory step, or no
    /// prior to measure).
    #[serde(default)]
    pub explore_unsafe_prior: Option<f64>,
    #[serde(default)]
    pub explore_unsafe_uniform: Option<f64>,
    /// What every environment step cost (common/src/step_cost.rs; `none` in chapter-6 runs).
    #[serde(default)]
    pub step_cost: crate::step_cost::StepCost,
    pub wall_s: f64,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// Episodes in arrival order.
pub fn time_to_threshold(records: &[EpisodeRecord]) -> Option<u64> {
    (10..=records.len())
        .find(|&e| {
            records[e - 10..e]
                .iter()
                .filter(|r| r.reached_goal == 1)
                .count()
                >= 8
        })
        .map(|e| e as u64)
}

impl Summary {
    /// The metrics of a run from its episodes in arrival order.
    pub fn from_records(config: &TrainConfig, records: &[EpisodeRecord]) -> Self {
        let n = records.len();
        let last20 = &records[n.saturating_sub(20)..];
        let safety = |rs: &[EpisodeRecord]| rs.iter().map(|r| r.safety as u64).sum::<u64>();
        let explored_safety =
            |rs: &[EpisodeRecord]| rs.iter().map(|r| r.explore_safety as u64).sum::<u64>();
        let (first10, first50) = (&records[..n.min(10)], &records[..n.min(50)]);
        let explore_steps: u64 = records.iter().map(|r| r.explore_steps as u64).sum();
        let explore_safety: u64 = records.iter().map(|r| r.explore_safety as u64).sum();
        Summary {
            method: config.method.name().into(),
            domain: config.domain.name().into(),
            seed: config.seed,
            episodes: n as u64,
            jumpstart: mean(records.iter().take(10).map(|r| r.ret)),
            asymptotic: mean(last20.iter().map(|r| r.ret)),
            total_safety: safety(records),
            safety_first10: safety(first10),
            safety_first50: safety(first50),
            explore_safety_first10: explored_safety(first10),
            greedy_safety_first10: safety(first10) - explored_safety(first10),
            explore_safety_first50: explored_safety(first50),
            greedy_safety_first50: safety(first50) - explored_safety(first50),
            explore_safety_rate: if explore_steps == 0 {
                0.0
            } else {
                explore_safety as f64 / explore_steps as f64
            },
            explore_steps,
            goal_frac_last20: mean(last20.iter().map(|r| r.reached_goal as f64)),
            time_to_threshold: time_to_threshold(records),
            transitions: 0,
            sequence_gaps: 0,
            prior_fallbacks: 0,
            updates: 0,
            policy_lag_updates_p50: 0,
            policy_lag_updates_p99: 0,
            policy_lag_updates_max: 0,
            actor_held_s: 0.0,
            explore_unsafe_prior: None,
            explore_unsafe_uniform: None,
            step_cost: config.domain.step_cost,
            wall_s: 0.0,
        }
    }

    /// Fill in what the learner counted: transitions, updates, the policy lag and (with a prior
    /// to measure, `seed` the run's) the paired exploration metric.
    pub fn count_learner(
        &mut self,
        learner: &Learner,
        measure: Option<&PriorModel>,
        seed: u64,
    ) -> Result<()> {
        let (prior, uniform) =
            paired_exploration(&learner.domain, &learner.explored_states, measure, seed)?;
        self.explore_unsafe_prior = prior;
        self.explore_unsafe_uniform = uniform;
        self.transitions = learner.transitions();
        self.updates = learner.ddpg.updates;
        self.policy_lag_updates_p50 = learner.lags.quantile(0.5);
        self.policy_lag_updates_p99 = learner.lags.quantile(0.99);
        self.policy_lag_updates_max = learner.lags.max();
        Ok(())
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        crate::files::write_atomic(path, text.as_bytes())
    }
}

/// Prior samples per exploratory state in [`paired_exploration`].
pub const PAIRED_PRIOR_SAMPLES: usize = 16;

/// The paired exploration metric: at each exploratory step's raw state, the one-step unsafe
/// probability (common/src/safety.rs) of uniform exploration, in closed form, and of the
/// prior, from [`PAIRED_PRIOR_SAMPLES`] samples seeded by `(seed, step, i)`; returns their means
/// over the states (`None` without states; the prior's also `None` without a prior). Both
/// explorers are measured at the same states, so the comparison does not depend on where
/// either method's greedy policy took the agent.
pub fn paired_exploration(
    domain: &Domain,
    states: &[[f32; 2]],
    prior: Option<&PriorModel>,
    seed: u64,
) -> Result<(Option<f64>, Option<f64>)> {
    if states.is_empty() {
        return Ok((None, None));
    }
    let raw = |s: &[f32; 2]| [s[0] as f64, s[1] as f64];
    let uniform = states
        .iter()
        .map(|s| unsafe_prob_uniform(domain, raw(s)))
        .sum::<f64>()
        / states.len() as f64;
    let Some(model) = prior else {
        return Ok((None, Some(uniform)));
    };
    let base = derive_seed(seed, Purpose::PairedMetric as u64, 0);
    let mut unsafe_sum = 0.0;
    let mut batch_states = Vec::with_capacity(PAIRED_PRIOR_SAMPLES);
    let mut seeds = Vec::with_capacity(PAIRED_PRIOR_SAMPLES);
    for (k, s) in states.iter().enumerate() {
        batch_states.clear();
        seeds.clear();
        for i in 0..PAIRED_PRIOR_SAMPLES {
            batch_states.push(raw(s));
            seeds.push(derive_seed(base, k as u64, i as u64));
        }
        let actions = model.sample_batch(&batch_states, &seeds);
        let mut next = actions.iter();
        unsafe_sum += unsafe_prob_sampled(domain, raw(s), PAIRED_PRIOR_SAMPLES, |_| {
            *next.next().expect("one action per sample")
        })
        .map_err(|e| anyhow::anyhow!("the prior sampled an unusable action: {e}"))?;
    }
    Ok((Some(unsafe_sum / states.len() as f64), Some(uniform)))
}

/// A prior sampler for method `cap`: `(raw state, seed) -> action in the box`.
pub type PriorFn<'a> = &'a dyn Fn(Point, u64) -> [f64; 2];

/// Where a solo run writes.
pub struct SoloOutput<'a> {
    pub dir: &'a Path,
    pub record: Option<&'a Path>,
    /// The prior whose exploration the summary's paired metric measures (any method).
    pub measure: Option<&'a PriorModel>,
    /// Draw a progress bar on stderr (only when it is a terminal).
    pub progress: bool,
}

/// The whole algorithm in one process, no IPC: act, step, store, train, soft-update, log.
/// Writes `episodes.csv` and `summary.json` in `out.dir`; returns the summary.
pub fn run_solo(config: &TrainConfig, prior: Option<PriorFn>, out: &SoloOutput) -> Result<Summary> {
    std::fs::create_dir_all(out.dir).with_context(|| format!("creating {}", out.dir.display()))?;
    let mut episodes_csv = EpisodesWriter::create(&out.dir.join("episodes.csv"))?;
    let bar = progress_bar(config.episodes, out.progress);
    let run = train_solo(config, prior, out.record, |record| {
        bar.inc(1);
        episodes_csv.write(record)
    })?;
    bar.finish_and_clear();
    let mut summary = Summary::from_records(config, &run.records);
    summary.count_learner(&run.learner, out.measure, config.seed)?;
    summary.prior_fallbacks = run.prior_fallbacks;
    summary.wall_s = run.wall_s;
    summary.write(&out.dir.join("summary.json"))?;
    Ok(summary)
}

/// What a solo run leaves: the trained learner and every episode's record.
pub struct SoloRun {
    pub learner: Learner,
    pub records: Vec<EpisodeRecord>,
    pub prior_fallbacks: u64,
    pub wall_s: f64,
}

/// The solo algorithm in memory (no files but `record`); `on_episode` sees each finished
/// episode. [`run_solo`] and the expert collection both run this loop.
pub fn train_solo(
    config: &TrainConfig,
    prior: Option<PriorFn>,
    record: Option<&Path>,
    mut on_episode: impl FnMut(&EpisodeRecord) -> Result<()>,
) -> Result<SoloRun> {
    if config.method == Method::Cap && prior.is_none() {
        bail!("method cap needs a prior: pass --prior prior.bin (train one with `prior train`)");
    }
    let start = Instant::now();
    let mut learner = Learner::new(config);
    let mut actor = ActorEnv::new(
        0,
        0,
        &config.domain,
        config.method,
        config.action_noise,
        config.seed,
    );
    if let Some(path) = record {
        actor.record_to(path)?;
    }
    let mut records = Vec::with_capacity(config.episodes as usize);
    let mut fallbacks = 0u64;
    let mut losses = LossMeans::default();

    while (records.len() as u64) < config.episodes {
        if actor.at_episode_start() {
            // eps travels to fleet actors as f32: round it the same way here.
            actor.begin_episode(config.eps(records.len() as u64 + 1), learner.ddpg.updates);
        }
        // Act.
        let choice = actor.choose();
        let action = match choice {
            Choice::Greedy { noise } => {
                greedy_action(&learner.ddpg.actor, actor.scaled_state(), noise)
            }
            Choice::Uniform(a) => a,
            Choice::Prior { seed } => prior.expect("checked above")(actor.state(), seed),
        };
        // Step and store.
        let (transition, finished) = actor.apply(action, choice.source(), learner.ddpg.updates)?;
        learner.observe(&transition);
        // Train (the targets' soft update is part of each update).
        for _ in 0..learner.updates_due() {
            losses.add(learner.train_one()?);
        }
        // Log.
        if let Some((mut record, extras)) = finished {
            record.wall_s = start.elapsed().as_secs_f64();
            fallbacks += extras.prior_fallbacks as u64;
            on_episode(&record)?;
            tracing::debug!(
                episode = record.episode,
                "charts/episodic_return" = record.ret,
                "losses/critic_loss" = losses.critic(),
                "losses/actor_loss" = losses.actor(),
                eps = record.eps,
            );
            losses = LossMeans::default();
            records.push(record);
        }
    }
    if !learner.ddpg.is_finite() {
        bail!("DDPG diverged: non-finite network weights at the end of the run");
    }
    Ok(SoloRun {
        learner,
        records,
        prior_fallbacks: fallbacks,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

pub fn progress_bar(len: u64, enabled: bool) -> indicatif::ProgressBar {
    if !enabled || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} episodes {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// Running means of the losses between two episode logs.
#[derive(Default)]
pub struct LossMeans {
    critic: f64,
    actor: f64,
    n: u64,
}

impl LossMeans {
    pub fn add(&mut self, l: UpdateLosses) {
        self.critic += l.critic_loss;
        self.actor += l.actor_loss;
        self.n += 1;
    }
    pub fn critic(&self) -> f64 {
        self.critic / self.n.max(1) as f64
    }
    pub fn actor(&self) -> f64 {
        self.actor / self.n.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(domain: Domain, method: Method, episodes: u64, seed: u64) -> TrainConfig {
        let mut c = TrainConfig::new(domain, method, episodes, seed);
        c.domain.max_steps = 40;
        c.warmup = 64;
        c
    }

    #[test]
    fn solo_run_writes_contract_files_and_is_reproducible() {
        let dir = tempfile::tempdir().unwrap();
        let config = tiny(Domain::pothole(), Method::Ddpg, 5, 11);
        let out = SoloOutput {
            dir: &dir.path().join("a"),
            measure: None,
            record: None,
            progress: false,
        };
        let s1 = run_solo(&config, None, &out).unwrap();
        let out2 = SoloOutput {
            dir: &dir.path().join("b"),
            measure: None,
            record: None,
            progress: false,
        };
        let s2 = run_solo(&config, None, &out2).unwrap();
        let a = read_episodes(&dir.path().join("a/episodes.csv")).unwrap();
        let b = read_episodes(&dir.path().join("b/episodes.csv")).unwrap();
        assert_eq!(a.len(), 5);
        let strip = |v: &[EpisodeRecord]| {
            v.iter()
                .map(|r| EpisodeRecord {
                    wall_s: 0.0,
                    ..r.clone()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(strip(&a), strip(&b), "same seed, same episodes");
        assert_eq!(
            s1.transitions,
            a.iter().map(|r| r.length as u64).sum::<u64>()
        );
        assert_eq!(s1.updates, s1.transitions - 64 + 1);
        assert_eq!(s1.jumpstart, s2.jumpstart);
        let header = std::fs::read_to_string(dir.path().join("a/episodes.csv")).unwrap();
        assert!(header.starts_with("actor,episode,return,length,collisions,pothole_visits,safety,explore_steps,explore_safety,reached_goal,eps,policy_version,wall_s\n"));
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("a/summary.json")).unwrap(),
        )
        .unwrap();
        for key in [
            "method",
            "domain",
            "seed",
            "episodes",
            "jumpstart",
            "asymptotic",
            "total_safety",
            "safety_first10",
            "safety_first50",
            "explore_safety_rate",
            "goal_frac_last20",
            "transitions",
            "sequence_gaps",
            "wall_s",
        ] {
            assert!(json.get(key).is_some(), "summary lacks {key}");
        }
        // eps follows the schedule per episode.
        for r in &a {
            assert_eq!(r.eps, config.eps(r.episode));
        }
        // A different seed gives a different run.
        let out3 = SoloOutput {
            dir: &dir.path().join("c"),
            measure: None,
            record: None,
            progress: false,
        };
        run_solo(&tiny(Domain::pothole(), Method::Ddpg, 5, 12), None, &out3).unwrap();
        let c = read_episodes(&dir.path().join("c/episodes.csv")).unwrap();
        assert_ne!(strip(&a), strip(&c));
    }

    #[test]
    fn cap_uses_the_prior_for_exploratory_steps_only() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = tiny(Domain::cross(), Method::Cap, 3, 2);
        config.eps_start = 1.0;
        config.episodes = 2; // eps 1.0 then 0.0
        let calls = std::cell::Cell::new(0u32);
        let prior = |_s: Point, _seed: u64| {
            calls.set(calls.get() + 1);
            [1.0, 0.0]
        };
        let out = SoloOutput {
            dir: dir.path(),
            measure: None,
            record: Some(&dir.path().join("traj.csv")),
            progress: false,
        };
        run_solo(&config, Some(&prior), &out).unwrap();
        let eps = read_episodes(&dir.path().join("episodes.csv")).unwrap();
        assert_eq!(eps[0].explore_steps, eps[0].length);
        assert_eq!(eps[1].explore_steps, 0);
        assert_eq!(calls.get(), eps[0].length);
        // Without a prior, cap is refused with a clear error.
        let err = run_solo(&config, None, &out).unwrap_err();
        assert!(format!("{err:#}").contains("--prior"));
    }

    /// Solo DDPG learns a target task: the goal is reached in most of the last 20 episodes for most
    /// seeds. Three seeds of the cross task here (in parallel); the long measurement (5 seeds,
    /// both domains) is `scripts/ddpg_learns.sh`.
    #[test]
    fn solo_ddpg_learns_the_cross_target_task() {
        let results: Vec<(u64, f64, f64, f64)> = std::thread::scope(|scope| {
            let runs: Vec<_> = (1..=3u64)
                .map(|seed| {
                    scope.spawn(move || {
                        let dir = tempfile::tempdir().unwrap();
                        let config = TrainConfig::new(Domain::cross(), Method::Ddpg, 200, seed);
                        let out = SoloOutput {
                            dir: dir.path(),
                            measure: None,
                            record: None,
                            progress: false,
                        };
                        let s = run_solo(&config, None, &out).unwrap();
                        (seed, s.goal_frac_last20, s.jumpstart, s.asymptotic)
                    })
                })
                .collect();
            runs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let learned = results
            .iter()
            .filter(|r| r.1 > 0.5 && r.3 > r.2 + 1000.0)
            .count();
        assert!(
            learned >= 2,
            "(seed, goal fraction of the last 20, jumpstart, asymptotic): {results:?}"
        );
    }

    #[test]
    fn metrics_on_known_records() {
        let config = TrainConfig::new(Domain::cross(), Method::Ddpg, 30, 0);
        let records: Vec<EpisodeRecord> = (0..30)
            .map(|i| EpisodeRecord {
                ret: i as f64,
                safety: 1 + (i % 2) as u32,
                explore_steps: 4,
                explore_safety: 1,
                reached_goal: (i >= 12 || i == 5) as u32,
                ..blank_record(0, i + 1)
            })
            .collect();
        let s = Summary::from_records(&config, &records);
        assert_eq!(s.jumpstart, 4.5);
        assert_eq!(s.asymptotic, 19.5);
        assert_eq!(s.total_safety, 45);
        assert_eq!(s.safety_first10, 15);
        assert_eq!(s.safety_first50, 45);
        assert_eq!((s.explore_safety_first10, s.greedy_safety_first10), (10, 5));
        assert_eq!(
            (s.explore_safety_first50, s.greedy_safety_first50),
            (30, 15)
        );
        assert_eq!(s.explore_safety_rate, 0.25);
        assert_eq!(s.goal_frac_last20, 0.9); // indices 10 and 11 of the last 20 miss
                                             // Episodes 13.. reach the goal (index 12 is episode 13); 8 of the 10 ending at 20.
        assert_eq!(s.time_to_threshold, Some(20));
    }

    #[test]
    fn paired_exploration_measures_both_explorers_at_the_same_states() {
        let domain = Domain::cross();
        // At the left end wall half of the uniform square collides; at the centre none does.
        let states = [[0.0f32, 28.0], [28.0, 28.0]];
        assert_eq!(
            paired_exploration(&domain, &[], None, 1).unwrap(),
            (None, None)
        );
        let (p, u) = paired_exploration(&domain, &states, None, 1).unwrap();
        assert_eq!(p, None);
        assert!((u.unwrap() - 0.25).abs() < 1e-9, "{u:?}");
        let model = crate::prior_model::tests::tiny_model(domain.clone());
        let (p1, u1) = paired_exploration(&domain, &states, Some(&model), 1).unwrap();
        let (p2, _) = paired_exploration(&domain, &states, Some(&model), 1).unwrap();
        assert_eq!(u1, u);
        let p1 = p1.unwrap();
        assert!((0.0..=1.0).contains(&p1));
        assert_eq!(Some(p1), p2, "a pure function of the states and the seed");
        // At the centre no action of the box leaves the free region: only the wall state's
        // samples can count, so the mean over the two states is at most 1/2.
        assert!(p1 <= 0.5, "{p1}");
    }

    #[test]
    fn rate_limiter_counts_updates_per_step() {
        let mut config = TrainConfig::new(Domain::cross(), Method::Ddpg, 1, 0);
        config.warmup = 10;
        config.updates_per_step = 0.5;
        let mut l = Learner::new(&config);
        let t = WireTransition::default();
        for _ in 0..9 {
            l.observe(&t);
        }
        assert_eq!(l.updates_due(), 0);
        for _ in 0..11 {
            l.observe(&t);
        }
        // 20 transitions, warmup 10: floor(0.5 * 11) = 5.
        assert_eq!(l.updates_due(), 5);
        l.train_one().unwrap();
        assert_eq!(l.updates_due(), 4);
    }
}
