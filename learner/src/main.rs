//! `learner`: trains DDPG. `--solo` runs the whole algorithm in one process (the embedded
//! reference); with `--fleet NAME` it is the fleet's learner; `learner bench` times updates.

mod bench;
mod claim;
mod continual;
mod experiment;
mod export;
mod fleet;
mod report;
mod run;
mod scaling;
mod tunnel;
mod watch;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "learner",
    version,
    about = "Train DDPG (solo, or as a fleet's learner); benchmark updates"
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: run::RunArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Time DDPG updates on one thread with a full replay buffer; last stdout line is JSON.
    Bench(bench::BenchArgs),
    /// The continual experiment's task plan and its report (scripts/continual.sh runs both).
    Continual(continual::ContinualArgs),
    /// The chapter-6 protocol's plan and stages.json (scripts/experiment.sh runs both).
    Experiment(experiment::ExperimentArgs),
    /// Write the greedy trajectory of a finished run's final policy as expert data when it
    /// reaches the goal with safety 0 (the method's expert criterion); last stdout line: JSON.
    ExportExpert(export::ExportArgs),
    /// Aggregate finished runs into summary.json, summary.md and PNG figures.
    Report(report::ReportArgs),
    /// The scaling measurement's cells (`plan`) and its report, model and figure (`report`);
    /// scripts/scaling.sh runs both.
    Scaling(scaling::ScalingArgs),
    /// Show an experiment's progress over its runs (episodes written, time left) until every
    /// run has finished: a bar on a terminal, else a line per tenth (experiment.sh runs it).
    Watch(watch::WatchArgs),
    /// Claim a fleet name for a run folder (`fleet.sh up` does, before it launches anything):
    /// refused with one line while a fleet of that name runs from another folder on this
    /// machine; else prints the new fleet instance (16 hex digits) and records it in
    /// DIR/instance and the machine-wide owner record (common/ipc/src/claim.rs).
    Claim(claim::ClaimArgs),
    /// Remove every shared-memory resource of a fleet (only when none of its processes runs).
    Purge(claim::PurgeArgs),
    /// Prepare a Zenoh tunnel of this site (MDNP_SITE) to other sites: write its config files
    /// into DIR, wait until the fleet's bridged services exist here, then print the tunnel's
    /// arguments, one per line, or (--run) run and supervise it (`scripts/fleet.sh` does).
    TunnelConfig(tunnel::TunnelConfigArgs),
}
fn main() -> ExitCode {
    common::cli::run(|| {
        let cli = common::cli::parse::<Cli>();
        match cli.command {
            Some(Command::Bench(args)) => bench::run(&args),
            Some(Command::Continual(args)) => continual::run(&args),
            Some(Command::Experiment(args)) => experiment::run(&args),
            Some(Command::ExportExpert(args)) => export::run(&args),
            Some(Command::Report(args)) => report::run(&args),
            Some(Command::Scaling(args)) => scaling::run(&args),
            Some(Command::Watch(args)) => watch::run(&args),
            Some(Command::Claim(args)) => claim::claim(&args),
            Some(Command::Purge(args)) => claim::purge(&args),
            Some(Command::TunnelConfig(args)) => tunnel::run(&args),
            None => run::run(&cli.run),
        }
    })
}
