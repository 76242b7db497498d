//! Train the mixture density prior on expert data (prints train and test NLL).

use crate::cli::*;
use crate::train;
use anyhow::Result;
use common::domain::Domain;
use std::path::PathBuf;

/// The flags of `prior train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Expert data CSVs (task,sx,sy,ax,ay, optionally gx,gy), comma-separated: trained on their concatenation.
    #[arg(long, value_delimiter = ',', required = true)]
    pub data: Vec<PathBuf>,
    /// Continue training this model (same K, layers and width; its environment) instead of a
    /// fresh initialisation: one run from its weights, no restarts or mean warm-up; the new
    /// model's version is one higher.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Domain of the data: gives the state scaling and is recorded in the model.
    #[arg(long, value_parser = common::cli::parse_domain)]
    pub domain: Domain,
    /// The domain of each --data file, comma-separated, in the same order (a portable prior,
    /// `--perception`, trained on several layouts); default: --domain for every file.
    #[arg(long, value_delimiter = ',', value_parser = common::cli::parse_domain)]
    pub data_domains: Vec<Domain>,
    /// Output model path; the per-epoch NLLs go to <out>.nll.csv beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// How to train.
    #[command(flatten)]
    pub options: common::prior_train::TrainOptions,
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let out = args.out.clone();
    let bar = progress_bar(args.options.epochs as u64, "training");
    let m = train::train(args.clone(), &bar)?;
    let t = &m.train;
    println!(
        "trained version {} K={} on {} pairs ({} train, {} test): {} epochs{}, best epoch {}",
        m.version,
        m.mdn.components,
        m.data_pairs,
        t.train_pairs,
        t.test_pairs,
        t.epochs_run,
        if t.epochs_run < t.config.epochs {
            " (early stop)"
        } else {
            ""
        },
        t.best_epoch
    );
    println!(
        "train NLL {:.4}  test NLL {:.4}  wall {:.1} s",
        t.train_nll, t.test_nll, t.wall_s
    );
    println!(
        "wrote {} and {}",
        out.display(),
        train::nll_log_path(&out).display()
    );
    println!(
        "{}",
        serde_json::json!({
            "version": m.version, "data_hash": format!("{:016x}", m.data_hash),
            "components": m.mdn.components, "pairs": m.data_pairs, "epochs_run": t.epochs_run,
            "best_epoch": t.best_epoch, "train_nll": t.train_nll, "test_nll": t.test_nll, "wall_s": t.wall_s,
        })
    );
    Ok(())
}
