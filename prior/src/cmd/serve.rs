//! Serve the prior to a fleet's actors over iceoryx2 request-response.

use crate::serve;
use anyhow::Result;
use common::domain::Domain;
use common::prior_model::PriorModel;
use std::path::PathBuf;

/// The flags of `prior serve`.
#[derive(clap::Args, Clone, Debug)]
pub struct ServeArgs {
    /// The trained prior.
    #[arg(long)]
    pub model: PathBuf,
    /// The fleet to serve (every service name starts with it).
    #[arg(long)]
    pub fleet: String,
    /// Write this file once the server port is open (scripts wait for it).
    #[arg(long)]
    pub ready_file: Option<PathBuf>,
    /// The fleet's domain (cross, pothole or a TOML domain file): a model trained for
    /// another domain is refused. fleet.sh passes it.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Option<Domain>,
    /// Write `samples_served` here as JSON when serving ends (fleet.sh passes
    /// `runs/NAME/prior.stats.json`).
    #[arg(long)]
    pub stats_file: Option<PathBuf>,
    /// Keep serving when a learner ends its run (stop on SIGTERM only): one prior serves the
    /// fleet's successive runs (`fleet.sh up --keep-prior`, `fleet.sh rerun`).
    #[arg(long)]
    pub keep_serving: bool,
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let ServeArgs {
        model,
        fleet,
        ready_file,
        domain,
        stats_file,
        keep_serving,
    } = args.clone();
    let mut m = PriorModel::load(&model)?;
    if let Some(d) = &domain {
        serve::check_domain(&mut m, &model, d)?;
    }
    serve::run(
        m,
        &fleet,
        ready_file.as_deref(),
        keep_serving,
        stats_file.as_deref(),
    )
}
