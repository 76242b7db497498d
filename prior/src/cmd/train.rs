//! Train the mixture density prior on expert data (prints train and test NLL).

use crate::cli::*;
use crate::train;
use anyhow::Result;
use common::domain::Domain;
use std::path::PathBuf;

/// The flags of `prior train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Expert data CSVs (task,sx,sy,ax,ay), comma-separated: trained on their concatenation.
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
    /// Mixture components K (the method: 2 for cross, 4 for pothole).
    #[arg(long)]
    pub components: usize,
    /// Output model path; the per-epoch NLLs go to <out>.nll.csv beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Maximum number of epochs.
    #[arg(long, default_value_t = 400)]
    pub epochs: usize,
    /// Early stopping: epochs without a better test NLL before stopping.
    #[arg(long, default_value_t = 20)]
    pub patience: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = 128)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Hidden ReLU layers.
    #[arg(long, default_value_t = 6)]
    pub layers: usize,
    /// Width of each hidden layer.
    #[arg(long, default_value_t = 64)]
    pub width: usize,
    /// Fraction of the pairs held out as the test set.
    #[arg(long, default_value_t = 0.1)]
    pub test_fraction: f64,
    /// Seed of the split, the initialisation and the minibatch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Independent trainings (own initialisation and minibatch order, same split); the
    /// one with the best test NLL is kept. Guards against the mixture's local optima
    /// (e.g. one component covering both modes of a corridor).
    #[arg(long, default_value_t = 3)]
    pub restarts: usize,
    /// Screen restarts: train each for this many epochs, then continue only the one with
    /// the best test NLL (0: train every restart to the end).
    #[arg(long, default_value_t = 10)]
    pub screen_epochs: usize,
    /// Learning-rate schedule: multiply the rate by --lr-factor after this many epochs
    /// without progress of the test NLL (0: constant rate).
    #[arg(long, default_value_t = 5)]
    pub lr_patience: usize,
    /// Factor of each learning-rate reduction.
    #[arg(long, default_value_t = 0.5)]
    pub lr_factor: f64,
    /// Stop (converged) when a reduction would take the rate below this (0: never).
    #[arg(long, default_value_t = 2e-5)]
    pub min_lr: f64,
    /// Progress (for --patience and --lr-patience) = the test NLL beats its best by more
    /// than this.
    #[arg(long, default_value_t = 0.01)]
    pub min_delta: f64,
    /// Initialisation: the output layer's weights are multiplied by this (1: the fan-in
    /// initialisation), so the initial mixture barely depends on the state.
    #[arg(long, default_value_t = 0.1)]
    pub init_shrink: f64,
    /// Initialisation: every component's initial standard deviation along each axis (0:
    /// as drawn, about 1).
    #[arg(long, default_value_t = 0.3)]
    pub init_sd: f64,
    /// Mean warm-up: the first this many epochs train only the means (weights and
    /// covariances stay at their initial values).
    #[arg(long, default_value_t = 5)]
    pub warmup_epochs: usize,
}

pub fn run(args: &TrainArgs) -> Result<()> {
    let out = args.out.clone();
    let bar = progress_bar(args.epochs as u64, "training");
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
