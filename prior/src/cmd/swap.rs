//! Make a running `prior serve` serve another model (it loads and checks the file first; a
//! refused file leaves the old model serving). `scripts/fleet.sh swap-prior` calls this.

use anyhow::{bail, Context, Result};
use common::ipc::{self, SwapOutcome};
use std::path::PathBuf;
use std::time::Duration;

/// The flags of `prior swap`.
#[derive(clap::Args, Clone, Debug)]
pub struct SwapArgs {
    /// The fleet whose prior to swap.
    #[arg(long)]
    pub fleet: String,
    /// The new model (a `prior train` output for the fleet's environment).
    #[arg(long)]
    pub model: PathBuf,
    /// How long to wait for the prior's answer.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
}

pub fn run(args: &SwapArgs) -> Result<()> {
    let path = std::path::absolute(&args.model)
        .with_context(|| format!("cannot resolve {}", args.model.display()))?;
    let text = path
        .to_str()
        .with_context(|| format!("{} is not a UTF-8 path", path.display()))?;
    let node = ipc::open_node(&args.fleet, 0, "prior-swap")?;
    let outcome = ipc::request_swap(
        &node,
        &args.fleet,
        text,
        Duration::from_secs(args.timeout_s),
    )?;
    match outcome {
        SwapOutcome::Accepted { version } => {
            tracing::info!("fleet {}: the prior serves {text} (version {version})", args.fleet);
            println!(
                "{}",
                serde_json::json!({"accepted": true, "version": version, "model": text})
            );
            Ok(())
        }
        SwapOutcome::Refused {
            reason,
            serving_version,
        } => bail!(
            "the prior of fleet {} refused the model ({reason}); version {serving_version} keeps serving",
            args.fleet
        ),
    }
}
