//! Train the mixture density prior on expert data (prints train and test NLL).

use crate::cli::*;
use crate::train;
use anyhow::Result;

pub use crate::train::TrainArgs;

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
