//! `learner --solo` and `learner --fleet NAME`: one training run's flags, checked into a
//! [`TrainConfig`], and the two wirings of the algorithm's cores.

use crate::fleet;
use anyhow::{Context, Result};
use clap::Args;
use common::ddpg::DdpgConfig;
use common::domain::Domain;
use common::explore::Method;
use common::train::{run_solo, PriorSource, SoloOutput, TrainConfig};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Run the whole algorithm in this process, with no IPC. (clap takes a flag's `requires`
    /// as met when an argument conflicting with the required one is given, so the fleet-only
    /// flags are listed here too.)
    #[arg(long, conflicts_with_all = [
        "fleet", "lockstep", "publish_every", "rate_tolerance", "checkpoint_every", "resume",
        "ready_file",
    ])]
    solo: bool,
    /// The fleet to serve as learner (every service name starts with it).
    #[arg(long)]
    fleet: Option<String>,
    /// `cross`, `pothole`, or the path of a TOML domain file.
    #[arg(long, value_parser = common::cli::parse_domain, default_value = "cross")]
    domain: Domain,
    /// What every environment step costs, replacing the domain file's `step_cost` (`none`,
    /// `busy:100us`, `wait:1ms`): solo runs pay it; a fleet learner records in summary.json
    /// what its actors were given. For scaling measurements only.
    #[arg(long, value_parser = common::step_cost::parse_step_cost)]
    step_cost: Option<common::step_cost::StepCost>,
    /// Exploration: `ddpg` (uniform) or `cap` (samples of the prior).
    #[arg(long, default_value = "ddpg")]
    method: Method,
    /// Shield the exploration (a reference beyond the method): an exploratory action whose
    /// one-step look-ahead is unsafe is redrawn, at most 16 times (common/core/src/explore.rs).
    #[arg(long)]
    shield: bool,
    /// Ask the prior toward the target task's goal: a goal-conditioned prior p(a | s, g)
    /// (`prior train --goal-conditioned`; beyond the method, whose prior is task-agnostic).
    /// A conditioned prior without this flag, or this flag with an unconditioned prior, is
    /// refused.
    #[arg(long, requires = "prior")]
    prior_goal: bool,
    /// The experiment arm written in summary.json (`learner report` groups by it); default:
    /// the method, with `-shield` when shielded.
    #[arg(long)]
    arm: Option<String>,
    /// The trained prior: solo method cap samples it; any run (solo or fleet, either method)
    /// measures the paired exploration metric with it (summary's `explore_unsafe_prior`).
    #[arg(long)]
    prior: Option<PathBuf>,
    /// Load a prior trained for another domain anyway.
    #[arg(long, requires = "prior")]
    allow_domain_mismatch: bool,
    /// Episodes of the run; eps decays linearly to 0 over them.
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    /// Seed of every random stream of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder for episodes.csv and summary.json.
    #[arg(long, default_value = "runs/solo")]
    out: PathBuf,
    /// Record every step of the run in this trajectory CSV (solo; a fleet's actors record
    /// with `actor --record`).
    #[arg(long, conflicts_with = "fleet")]
    record: Option<PathBuf>,
    /// eps of the first episode.
    #[arg(long, default_value_t = 0.6)]
    eps_start: f64,
    /// Transitions stored before the first gradient update.
    #[arg(long, default_value_t = 256)]
    warmup: u64,
    /// Gradient updates per environment step (the sequential algorithm's 1.0).
    #[arg(long, default_value_t = 1.0)]
    updates_per_step: f64,
    /// Std of Gaussian noise added to greedy actions (0: off, the method's).
    #[arg(long, default_value_t = 0.0)]
    action_noise: f64,
    /// Rewards are multiplied by this in the TD target.
    #[arg(long, default_value_t = 1.0)]
    reward_scale: f64,
    /// Actor learning rate.
    #[arg(long, default_value_t = 1e-4)]
    actor_lr: f64,
    /// Critic learning rate.
    #[arg(long, default_value_t = 1e-3)]
    critic_lr: f64,
    /// Minibatch size.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Replay buffer capacity.
    #[arg(long, default_value_t = 1_000_000)]
    replay_capacity: usize,
    /// Fleet: every step of the (single) actor waits for its updates and policy, so the run
    /// equals `--solo` with the same seed and method, bit for bit.
    #[arg(long, requires = "fleet")]
    lockstep: bool,
    /// Fleet: republish the policy every this many updates.
    #[arg(long, default_value_t = 50, requires = "fleet")]
    publish_every: u64,
    /// Fleet: environment steps the fleet may run ahead of the learner's updates (the rate
    /// limiter's error buffer, shared by all actors; common/core/src/limiter.rs). At least 1.
    #[arg(long, default_value_t = common::limiter::DEFAULT_TOLERANCE_STEPS, requires = "fleet")]
    rate_tolerance: u64,
    /// Fleet: write the checkpoint DIR/learner.ckpt every this many updates (0: only when a
    /// SIGTERM/SIGINT stops the learner, which always saves one).
    #[arg(
        long,
        default_value_t = 5000,
        requires = "fleet",
        conflicts_with = "lockstep"
    )]
    checkpoint_every: u64,
    /// Fleet: continue the run from DIR/learner.ckpt (rewrites DIR/episodes.csv to its records).
    #[arg(long, requires = "fleet", conflicts_with = "lockstep")]
    resume: bool,
    /// Write this file once the learner's ports are open (scripts wait for it).
    #[arg(long, requires = "fleet")]
    ready_file: Option<PathBuf>,
}

impl RunArgs {
    pub fn train_config(&self) -> Result<TrainConfig> {
        anyhow::ensure!(self.episodes > 0, "--episodes must be at least 1");
        if let Some(arm) = &self.arm {
            // `learner report` groups runs by it and names it in tables and figure legends
            anyhow::ensure!(
                !arm.is_empty()
                    && arm.len() <= 64
                    && arm
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)),
                "--arm {arm:?} must be 1 to 64 characters of [A-Za-z0-9._-] (e.g. cap-dagger)"
            );
        }
        anyhow::ensure!(self.batch > 0, "--batch must be at least 1");
        anyhow::ensure!(
            self.replay_capacity > 0,
            "--replay-capacity must be at least 1"
        );
        anyhow::ensure!(
            self.batch <= self.replay_capacity,
            "--batch {} is larger than --replay-capacity {}: the buffer could never fill a minibatch and the run would never train; give a smaller --batch or a larger --replay-capacity",
            self.batch,
            self.replay_capacity
        );
        anyhow::ensure!(
            self.updates_per_step.is_finite() && self.updates_per_step >= 0.0,
            "--updates-per-step must be a non-negative number"
        );
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.eps_start),
            "--eps-start must be in [0, 1]"
        );
        anyhow::ensure!(
            self.action_noise.is_finite() && self.action_noise >= 0.0,
            "--action-noise must be >= 0"
        );
        for (name, v) in [
            ("--reward-scale", self.reward_scale),
            ("--actor-lr", self.actor_lr),
            ("--critic-lr", self.critic_lr),
        ] {
            anyhow::ensure!(v.is_finite() && v > 0.0, "{name} must be a positive number");
        }
        let domain = self.domain.clone().with_step_cost(self.step_cost);
        let mut c = TrainConfig::new(domain, self.method, self.episodes, self.seed);
        c.eps_start = self.eps_start;
        c.warmup = self.warmup.max(self.batch as u64);
        c.updates_per_step = self.updates_per_step;
        c.action_noise = self.action_noise;
        c.shield = self.shield;
        c.arm = self.arm.clone();
        c.prior_goal = self.prior_goal;
        c.ddpg = DdpgConfig {
            reward_scale: self.reward_scale,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            batch_size: self.batch,
            replay_capacity: self.replay_capacity,
            ..DdpgConfig::default()
        };
        Ok(c)
    }
}

/// The `--prior` model, checked against the run's domain and asked toward the run's goal
/// (`--prior-goal`; a mismatch with the model's kind is refused).
fn load_prior(
    args: &RunArgs,
    config: &TrainConfig,
) -> Result<Option<common::prior_model::PriorModel>> {
    args.prior
        .as_ref()
        .map(|path| {
            common::prior_model::PriorModel::load_for(
                path,
                &config.domain,
                args.allow_domain_mismatch,
            )
            .and_then(|m| m.toward(config.prior_goal_point(), &path.display().to_string()))
            .with_context(|| format!("loading the prior {}", path.display()))
        })
        .transpose()
}

/// A solo run with `--solo`, else the fleet's learner.
pub fn run(args: &RunArgs) -> Result<()> {
    if args.solo {
        solo(args)
    } else {
        fleet_learner(args)
    }
}

fn solo(args: &RunArgs) -> Result<()> {
    let config = args.train_config()?;
    let prior = load_prior(args, &config)?;
    if prior.is_none() && config.method == Method::Cap {
        anyhow::bail!("--method cap needs --prior prior.bin (train one with `prior train`)");
    }
    anyhow::ensure!(
        !config.prior_goal || prior.is_some(),
        "--prior-goal asks a goal-conditioned prior toward the target goal: give it with --prior"
    );
    let mut sampler = prior.as_ref();
    let template = "{elapsed_precise} [{bar:40}] {pos}/{len} episodes {msg}";
    let bar = crate::watch::progress_bar(config.episodes, template);
    let out = SoloOutput {
        dir: &args.out,
        record: args.record.as_deref(),
        measure: prior.as_ref(),
        progress: Some(&|| bar.inc(1)),
    };
    let summary = run_solo(
        &config,
        sampler.as_mut().map(|p| p as &mut dyn PriorSource),
        &out,
    )?;
    bar.finish_and_clear();
    tracing::info!(
        "{} {} seed {}: jumpstart {:.1}, asymptotic {:.1}, goal in last 20 {:.0}%, total safety {}, {:.1}s",
        summary.domain,
        summary.method,
        summary.seed,
        summary.jumpstart,
        summary.asymptotic,
        100.0 * summary.goal_frac_last20,
        summary.total_safety,
        summary.wall_s
    );
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn fleet_learner(args: &RunArgs) -> Result<()> {
    let Some(fleet) = &args.fleet else {
        anyhow::bail!(
            "pass --solo to train in this process, or --fleet NAME to serve a fleet's actors"
        );
    };
    let config = args.train_config()?;
    // In a fleet the prior process (`prior serve`) samples for the actors; here the model only
    // measures the paired exploration metric.
    let measure = load_prior(args, &config)?;
    anyhow::ensure!(
        args.rate_tolerance >= 1,
        "--rate-tolerance must be at least 1 step (the fleet could never step)"
    );
    let opts = fleet::FleetOptions {
        fleet: fleet.clone(),
        out: args.out.clone(),
        lockstep: args.lockstep,
        publish_every: args.publish_every.max(1),
        rate_tolerance: args.rate_tolerance,
        ready_file: args.ready_file.clone(),
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        measure,
    };
    fleet::run(&config, &opts)
}
