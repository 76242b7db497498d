//! `actor --fleet F --id I --domain D`: steps `--envs M` environment copies (exploration:
//! common/core/src/train/actor.rs), sends their experience to the learner, whose policy messages
//! give the run's seed, method, eps schedule and policy. `actor bench`: the step-rate benchmark.

mod bench;
mod fleet;
mod outbox;

use clap::{Parser, Subcommand};
use common::domain::Domain;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "actor",
    version,
    about = "Step environments for a fleet's learner",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: Args,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Environment steps per second of one actor (policy only; prior in-process vs IPC).
    Bench(bench::BenchArgs),
}

/// The flags of an actor in a fleet.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The fleet to join (every service name starts with it).
    #[arg(long, required = true)]
    fleet: Option<String>,
    /// This actor's id (0, 1, ...), unique in the fleet.
    #[arg(long, required = true)]
    id: Option<u32>,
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
    /// This site runs no prior replica: refuse a learner of method cap at once (one error line)
    /// rather than explore uniformly for the whole run. `fleet.sh join` passes it without --prior.
    #[arg(long)]
    no_prior: bool,
    /// Write this file once the actor has its first policy (scripts wait for it).
    #[arg(long)]
    ready_file: Option<PathBuf>,
    /// Acknowledged delivery with at most this many messages in flight not yet taken by the
    /// learner; every message is kept until a learner checkpoint holds it, so nothing is lost
    /// with a killed learner. 0: off (nothing kept; a lockstep fleet, which writes no
    /// checkpoints, always runs without). Default 64 on one host; beyond a Zenoh tunnel, which
    /// drops what it cannot buffer, keep (remote actors x window) <= 32 (`fleet.sh join` sets 8).
    #[arg(long)]
    ack_window: Option<usize>,
    /// With acknowledged delivery: milliseconds without ack progress before resending.
    #[arg(long, default_value_t = 2000)]
    resend_after_ms: u64,
    /// Write the actor's delivery figures here as JSON at exit (steps/s, resends, ack round
    /// trips and policy latencies as percentiles).
    #[arg(long)]
    stats_file: Option<PathBuf>,
}

fn main() -> ExitCode {
    common::cli::run(|| {
        let cli = common::cli::parse::<Cli>();
        match &cli.command {
            Some(Command::Bench(args)) => bench::run(args),
            None => fleet::run(&cli.run),
        }
    })
}
