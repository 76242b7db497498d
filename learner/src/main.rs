//! `learner`: trains DDPG. `--solo` runs the whole algorithm in one process (the embedded
//! reference); with `--fleet NAME` it is the fleet's learner; `learner bench` times updates.

mod bench;
mod fleet;
mod report;
mod scaling;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use common::ddpg::DdpgConfig;
use common::domain::Domain;
use common::explore::Method;
use common::train::{run_solo, SoloOutput, TrainConfig};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "learner",
    about = "Train DDPG (solo, or as a fleet's learner); benchmark updates"
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Time DDPG updates on one thread with a full replay buffer; last stdout line is JSON.
    Bench(bench::BenchArgs),
    /// Aggregate finished runs into summary.json, summary.md and PNG figures.
    Report(report::ReportArgs),
    /// The scaling measurement's cells (`plan`) and its report, model and figure (`report`);
    /// scripts/scaling.sh runs both.
    Scaling(scaling::ScalingArgs),
    /// Remove every shared-memory resource of a fleet (only when none of its processes runs).
    Purge {
        /// The fleet whose resources to remove.
        #[arg(long)]
        fleet: String,
    },
    /// Prepare a Zenoh tunnel of this site (MDNP_SITE) to other sites: write its config files
    /// into DIR, wait until the fleet's bridged services exist here, then print the tunnel's
    /// arguments, one per line, or (--run) run and supervise it (`scripts/fleet.sh` does).
    TunnelConfig(TunnelConfigArgs),
}

#[derive(Args, Debug)]
struct TunnelConfigArgs {
    /// The fleet to bridge.
    #[arg(long)]
    fleet: String,
    /// Folder for the tunnel's files (config/iceoryx2.toml, zenoh.json5); start the tunnel in it.
    #[arg(long)]
    dir: PathBuf,
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of another site's tunnel (repeatable), e.g. tcp/learner-host:7447.
    #[arg(long)]
    connect: Vec<String>,
    /// Seconds to wait for the local learner or actors to create the bridged services.
    #[arg(long, default_value_t = 60)]
    wait_s: u64,
    /// The tunnel's polling period in milliseconds (a safety net: it wakes on every send).
    #[arg(long, default_value_t = 100)]
    poll_ms: u64,
    /// Run the tunnel (this executable) as a child instead of printing its arguments; stop it
    /// on SIGTERM, and never leave it running after this process dies.
    #[arg(long)]
    run: Option<PathBuf>,
    /// With --run, on an actor site: restart the tunnel when this site's acked actors get no
    /// ack for this many seconds (0: never; the learner's site).
    #[arg(long, default_value_t = 0)]
    restart_after_s: u64,
    /// With --run: write this file once the tunnel is started.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Run the whole algorithm in this process, with no IPC.
    #[arg(long)]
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
    /// The trained prior: solo method cap samples it; any run (solo or fleet, either method)
    /// measures the paired exploration metric with it (summary's `explore_unsafe_prior`).
    #[arg(long)]
    prior: Option<PathBuf>,
    /// Load a prior trained for another domain anyway.
    #[arg(long)]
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
    /// Record every step of the run in this trajectory CSV.
    #[arg(long)]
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
    #[arg(long)]
    lockstep: bool,
    /// Fleet: republish the policy every this many updates.
    #[arg(long, default_value_t = 50)]
    publish_every: u64,
    /// Fleet: environment steps the fleet may run ahead of the learner's updates (the rate
    /// limiter's error buffer, shared by all actors; common/src/limiter.rs). At least 1.
    #[arg(long, default_value_t = common::limiter::DEFAULT_TOLERANCE_STEPS)]
    rate_tolerance: u64,
    /// Fleet: write the checkpoint DIR/learner.ckpt every this many updates (0: only when a
    /// SIGTERM/SIGINT stops the learner, which always saves one).
    #[arg(long, default_value_t = 5000)]
    checkpoint_every: u64,
    /// Fleet: continue the run from DIR/learner.ckpt (rewrites DIR/episodes.csv to its records).
    #[arg(long)]
    resume: bool,
    /// Write this file once the learner's ports are open (scripts wait for it).
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

impl RunArgs {
    fn train_config(&self) -> Result<TrainConfig> {
        anyhow::ensure!(self.episodes > 0, "--episodes must be at least 1");
        anyhow::ensure!(self.batch > 0, "--batch must be at least 1");
        anyhow::ensure!(
            self.replay_capacity > 0,
            "--replay-capacity must be at least 1"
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

fn main() -> ExitCode {
    common::cli::run(|| {
        let cli = common::cli::parse::<Cli>();
        match cli.command {
            Some(Command::Bench(args)) => bench::run(&args),
            Some(Command::Report(args)) => report::run(&args),
            Some(Command::Scaling(args)) => scaling::run(&args),
            Some(Command::Purge { fleet }) => {
                let removed = common::ipc::purge_fleet(&fleet)?;
                tracing::info!("fleet {fleet}: removed {removed} shared-memory files");
                Ok(())
            }
            Some(Command::TunnelConfig(args)) => tunnel_config(&args),
            None if cli.run.solo => solo(&cli.run),
            None => fleet_learner(&cli.run),
        }
    })
}

fn tunnel_config(args: &TunnelConfigArgs) -> Result<()> {
    use common::tunnel;
    let endpoints = tunnel::ZenohEndpoints {
        listen: args.listen.clone(),
        connect: args.connect.clone(),
    };
    let files = tunnel::write_tunnel_files(&args.fleet, &args.dir, &endpoints)?;
    tunnel::wait_for_services(&args.fleet, std::time::Duration::from_secs(args.wait_s))?;
    let tunnel_args = tunnel::tunnel_args(&args.fleet, &files, args.poll_ms)?;
    let Some(program) = &args.run else {
        for arg in tunnel_args {
            println!("{arg}");
        }
        return Ok(());
    };
    let mut command = vec![program.to_string_lossy().into_owned()];
    command.extend(tunnel_args);
    let supervision = tunnel::Supervision {
        command,
        dir: files.dir.clone(),
        ready_file: args.ready_file.clone(),
        stall: (args.restart_after_s > 0)
            .then(|| std::time::Duration::from_secs(args.restart_after_s)),
    };
    tunnel::supervise(&args.fleet, &supervision)
}

/// The `--prior` model, checked against the run's domain.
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
            .with_context(|| format!("loading the prior {}", path.display()))
        })
        .transpose()
}

fn solo(args: &RunArgs) -> Result<()> {
    anyhow::ensure!(
        !args.resume,
        "--resume continues a fleet learner (--fleet NAME) from DIR/learner.ckpt; a solo run has no checkpoint"
    );
    let config = args.train_config()?;
    let prior = load_prior(args, &config)?;
    if prior.is_none() && config.method == Method::Cap {
        anyhow::bail!("--method cap needs --prior prior.bin (train one with `prior train`)");
    }
    let sampler = prior
        .as_ref()
        .map(|p| move |s: [f64; 2], seed: u64| p.sample(s, seed));
    let out = SoloOutput {
        dir: &args.out,
        record: args.record.as_deref(),
        measure: prior.as_ref(),
        progress: true,
    };
    let summary = run_solo(
        &config,
        sampler.as_ref().map(|f| f as common::train::PriorFn),
        &out,
    )?;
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
