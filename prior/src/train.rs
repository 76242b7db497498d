//! `prior train`: fit the mixture density prior to expert data.
//!
//! Seeded train/test split, minibatch Adam with early stopping on the test NLL
//! (`common::mdn::Mdn::fit`), per-epoch NLLs to `<model>.nll.csv`, the model with its domain,
//! dimensions, architecture and a hash of the data to the framed model file.

use anyhow::{bail, Context, Result};
use common::domain::Domain;
use common::mdn::{Mdn, MdnConfig};
use common::nn::AdamConfig;
use common::prior_model::{ExpertData, PriorModel, TrainInfo};
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct TrainArgs {
    pub data: PathBuf,
    pub domain: Domain,
    pub components: usize,
    pub out: PathBuf,
    pub epochs: usize,
    pub patience: usize,
    pub batch: usize,
    pub lr: f64,
    pub layers: usize,
    pub width: usize,
    pub test_fraction: f64,
    pub seed: u64,
    pub restarts: usize,
}

/// The per-epoch log's path: beside the model, `<model>.nll.csv`.
pub fn nll_log_path(model: &Path) -> PathBuf {
    let mut name = model
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".nll.csv");
    model.with_file_name(name)
}

/// With several restarts, every restart's curve: `<model>.nll_restarts.csv`.
pub fn restarts_log_path(model: &Path) -> PathBuf {
    let mut name = model
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".nll_restarts.csv");
    model.with_file_name(name)
}

/// Refuse data whose states are not in the domain's free region (wrong `--domain`).
fn check_states(data: &ExpertData, domain: &Domain, path: &Path) -> Result<()> {
    for (i, s) in data.states.iter().enumerate() {
        let (q, _) = domain.project(*s);
        if (q[0] - s[0]).hypot(q[1] - s[1]) > 1e-6 {
            bail!(
                "{}: line {}: state ({}, {}) is outside the {} domain's free region; is --domain the data's domain?",
                path.display(),
                i + 2,
                s[0],
                s[1],
                domain.name()
            );
        }
    }
    Ok(())
}

fn matrices(data: &ExpertData, domain: &Domain, idx: &[usize]) -> (DMatrix<f32>, DMatrix<f32>) {
    let mut x = DMatrix::<f32>::zeros(2, idx.len());
    let mut y = DMatrix::<f32>::zeros(2, idx.len());
    for (j, &i) in idx.iter().enumerate() {
        let z = domain.scale_state(data.states[i]);
        x[(0, j)] = z[0];
        x[(1, j)] = z[1];
        y[(0, j)] = data.actions[i][0] as f32;
        y[(1, j)] = data.actions[i][1] as f32;
    }
    (x, y)
}

/// Start every component's mean at its own point of a circle of radius 0.5, at angles
/// `pi/4 + 2 pi k / K`, nearly independent of the state (the mean rows' weights shrunk 10x).
///
/// Why: with the default initialisation all means start near 0, and on the cross data the
/// two components typically split along x first; in the vertical corridor the modes `(0, ±1)`
/// are then equidistant from both components, one component takes both (a single Gaussian
/// with sd ~1 along y, half its samples between the modes) and the other starves with zero
/// weight. Starting on the diagonal breaks that tie the same way in both corridors
/// (component 0 takes `-x` and `-y`, component 1 `+x` and `+y`).
pub fn spread_means(mdn: &mut Mdn) {
    let (k, n) = (mdn.components, mdn.action_dim);
    let p = common::mdn::params_per_component(n);
    let last = mdn.body.layers.last_mut().expect("an MDN has layers");
    for c in 0..k {
        let angle = std::f64::consts::FRAC_PI_4 + std::f64::consts::TAU * c as f64 / k as f64;
        for d in 0..n.min(2) {
            let row = c * p + 1 + d;
            let target = 0.5 * if d == 0 { angle.cos() } else { angle.sin() };
            last.b[row] = target as f32;
            for j in 0..last.w.ncols() {
                last.w[(row, j)] *= 1.0;
            }
        }
    }
}

pub fn train(a: TrainArgs, bar: &indicatif::ProgressBar) -> Result<PriorModel> {
    if a.components == 0 {
        bail!("--components must be at least 1");
    }
    if !(0.0..1.0).contains(&a.test_fraction) {
        bail!("--test-fraction {} must be in [0, 1)", a.test_fraction);
    }
    if a.restarts == 0 {
        bail!("--restarts must be at least 1");
    }
    if a.batch == 0 || a.epochs == 0 || a.layers == 0 || a.width == 0 {
        bail!("--batch, --epochs, --layers and --width must be at least 1");
    }
    if !(a.lr > 0.0 && a.lr.is_finite()) {
        bail!("--lr {} must be positive", a.lr);
    }
    let t0 = Instant::now();
    let data = ExpertData::read_csv(&a.data)?;
    check_states(&data, &a.domain, &a.data)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let mut idx: Vec<usize> = (0..data.len()).collect();
    idx.shuffle(&mut rng);
    let n_test = ((data.len() as f64) * a.test_fraction).round() as usize;
    let n_test = if a.test_fraction > 0.0 {
        n_test.max(1).min(data.len() - 1)
    } else {
        0
    };
    let (test_idx, train_idx) = idx.split_at(n_test);
    let (train_x, train_y) = matrices(&data, &a.domain, train_idx);
    let (test_x, test_y) = matrices(&data, &a.domain, test_idx);
    let cfg = MdnConfig {
        components: a.components,
        hidden_layers: a.layers,
        hidden_width: a.width,
        adam: AdamConfig::with_lr(a.lr),
        batch_size: a.batch,
        epochs: a.epochs,
        patience: a.patience,
    };
    let mut best: Option<(Mdn, common::mdn::FitReport, usize, f64)> = None;
    let mut all_log = String::from("restart,epoch,train_nll,test_nll\n");
    let mut skipped = 0;
    bar.set_length((a.epochs * a.restarts) as u64);
    for r in 0..a.restarts {
        // The split is shared; each restart has its own initialisation and minibatch order.
        let mut rng = rand::rngs::StdRng::seed_from_u64(common::prior_model::derive_seed(
            a.seed,
            1 + r as u64,
            0,
        ));
        let mut mdn = Mdn::new(2, 2, &cfg, &mut rng);
        spread_means(&mut mdn);
        if r == 0 {
            tracing::info!(
                "training K={} ({}x{} ReLU, {} params) on {} pairs ({} train, {} test), batch {}, lr {}, up to {} epochs, patience {}, {} restart(s)",
                a.components,
                a.layers,
                a.width,
                mdn.num_params(),
                data.len(),
                train_idx.len(),
                test_idx.len(),
                a.batch,
                a.lr,
                a.epochs,
                a.patience,
                a.restarts
            );
        }
        let base = (r * a.epochs) as u64;
        let report = mdn.fit(
            &train_x,
            &train_y,
            &test_x,
            &test_y,
            &cfg.fit_config(),
            &mut rng,
            |epoch, tr, te| {
                bar.set_position(base + epoch as u64);
                bar.set_message(format!("restart {} train {tr:.4} test {te:.4}", r + 1));
                tracing::debug!("restart {r} epoch {epoch}: train NLL {tr:.5}, test NLL {te:.5}");
            },
        );
        for (e, (tr, te)) in report.train_nll.iter().zip(&report.test_nll).enumerate() {
            all_log.push_str(&format!("{r},{},{tr},{te}\n", e + 1));
        }
        skipped += report.skipped_steps;
        // Select by test NLL (by train NLL without a test set).
        let score = if test_idx.is_empty() {
            mdn.nll(&train_x, &train_y)
        } else {
            report.best_test_nll
        };
        tracing::info!(
            "restart {}: {} epochs, best epoch {}, selection NLL {score:.4}",
            r + 1,
            report.epochs_run,
            report.best_epoch
        );
        let score = if score.is_nan() { f64::INFINITY } else { score };
        let better = best.as_ref().is_none_or(|(_, _, _, bs)| score < *bs);
        if better {
            best = Some((mdn, report, r, score));
        }
    }
    bar.finish_and_clear();
    if skipped > 0 {
        tracing::warn!("{skipped} minibatch steps were skipped (non-finite loss or gradient)");
    }
    let (mdn, report, kept, _) = best.context("no restart produced a model")?;
    if a.restarts > 1 {
        tracing::info!("kept restart {} of {}", kept + 1, a.restarts);
    }
    let train_nll = mdn.nll(&train_x, &train_y);
    let test_nll = if test_idx.is_empty() {
        f64::NAN
    } else {
        mdn.nll(&test_x, &test_y)
    };
    if !train_nll.is_finite() {
        bail!("training diverged: the train NLL is {train_nll}");
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let arch_hash = mdn.body.arch_hash();
    let model = PriorModel {
        domain: a.domain.clone(),
        mdn,
        state_dim: 2,
        action_dim: 2,
        data_hash: data.hash(),
        data_pairs: data.len(),
        arch_hash,
        train: TrainInfo {
            config: cfg,
            seed: a.seed,
            test_fraction: a.test_fraction,
            train_pairs: train_idx.len(),
            test_pairs: test_idx.len(),
            epochs_run: report.epochs_run,
            best_epoch: report.best_epoch,
            train_nll,
            test_nll,
            wall_s,
        },
    };
    let mut log = String::from("epoch,train_nll,test_nll\n");
    for (e, (tr, te)) in report.train_nll.iter().zip(&report.test_nll).enumerate() {
        log.push_str(&format!("{},{tr},{te}\n", e + 1));
    }
    let log_path = nll_log_path(&a.out);
    common::files::write_atomic(&log_path, log.as_bytes())
        .with_context(|| format!("writing {}", log_path.display()))?;
    if a.restarts > 1 {
        let all = restarts_log_path(&a.out);
        common::files::write_atomic(&all, all_log.as_bytes())
            .with_context(|| format!("writing {}", all.display()))?;
    }
    model.save(&a.out)?;
    Ok(model)
}
