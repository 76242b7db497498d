//! `learner claim` and `learner purge`: a fleet name's ownership and its shared memory
//! (common/ipc/src/claim.rs).

use clap::Args;

#[derive(Args, Debug)]
pub struct ClaimArgs {
    /// The fleet name.
    #[arg(long)]
    fleet: String,
    /// The fleet's run folder.
    #[arg(long)]
    dir: std::path::PathBuf,
    /// The claiming process (fleet.sh passes its own; the learner claims again).
    #[arg(long)]
    pid: Option<u32>,
    /// Only check that the name is free: print and write nothing.
    #[arg(long)]
    check: bool,
}

#[derive(Args, Debug)]
pub struct PurgeArgs {
    /// The fleet whose resources to remove.
    #[arg(long)]
    fleet: String,
}

pub fn claim(args: &ClaimArgs) -> anyhow::Result<()> {
    if args.check {
        common::ipc::check_fleet_free(&args.fleet, &args.dir)?;
    } else {
        let pid = args.pid.unwrap_or_else(std::process::id);
        let id = common::ipc::claim_fleet(&args.fleet, &args.dir, pid, true)?;
        println!("{}", common::ipc::format_instance(id));
    }
    Ok(())
}

pub fn purge(args: &PurgeArgs) -> anyhow::Result<()> {
    let removed = common::ipc::purge_fleet(&args.fleet)?;
    tracing::info!(
        "fleet {}: removed {removed} shared-memory files",
        args.fleet
    );
    Ok(())
}
