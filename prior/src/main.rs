//! `prior`: collect expert data, train / sample / plot / evaluate the mixture density prior.

mod bench;
mod cli;
mod cmd;
mod collect;
mod evaluate;
mod planner;
mod plot;
mod serve;
mod train;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "prior",
    version,
    about = "The mixture density network exploration prior: expert data, training, sampling, figures"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Time prior samples in-process and through a live `prior serve`; last stdout line is JSON.
    Bench(bench::BenchArgs),
    /// Serve the prior to a fleet's actors over iceoryx2 request-response.
    Serve(cmd::serve::ServeArgs),
    /// Make a fleet's running `prior serve` load, check and serve another model (a bad file is
    /// refused with one line and the old model keeps serving); last stdout line: JSON.
    Swap(cmd::swap::SwapArgs),
    /// Collect expert state-action pairs into the expert CSV (task,sx,sy,ax,ay; docs/design.md).
    Collect(cmd::collect::CollectArgs),
    /// Train the mixture density prior on expert data (prints train and test NLL).
    Train(cmd::train::TrainArgs),
    /// Sample actions from a trained prior: CSV sx,sy,ax,ay on stdout, N rows per state.
    Sample(cmd::sample::SampleArgs),
    /// The prior's log-density of state-action pairs: CSV sx,sy,ax,ay,log_prob on stdout.
    Logprob(cmd::logprob::LogprobArgs),
    /// Measure the prior: sample modes at states, and prior-only (eps = 1) rollouts from the
    /// target task's start against uniform random actions. Last stdout line: JSON.
    Evaluate(cmd::evaluate::EvaluateArgs),
    /// Draw a figure as PNG: the expert data, the prior's samples, or its density.
    Plot(cmd::plot::PlotArgs),
}

fn main() -> ExitCode {
    common::cli::run(|| match common::cli::parse::<Cli>().command {
        Command::Bench(args) => bench::run(&args),
        Command::Serve(args) => cmd::serve::run(&args),
        Command::Swap(args) => cmd::swap::run(&args),
        Command::Collect(args) => cmd::collect::run(&args),
        Command::Train(args) => cmd::train::run(&args),
        Command::Sample(args) => cmd::sample::run(&args),
        Command::Logprob(args) => cmd::logprob::run(&args),
        Command::Evaluate(args) => cmd::evaluate::run(&args),
        Command::Plot(args) => cmd::plot::run(&args),
    })
}
