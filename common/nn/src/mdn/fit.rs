//! Training an [`Mdn`] by epochs: Adam, mini-batches, early stopping on the test NLL and a
//! plateau schedule of the learning rate.

use crate::Adam;
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::Rng;

use super::*;

/// The state of one [`Mdn::fit`] between epochs, so that a caller can interleave several
/// trainings (e.g. screen restarts for a few epochs, then continue the best one) without
/// losing the optimiser's moments or the schedule.
#[derive(Clone, Debug)]
pub struct Fitter {
    cfg: FitConfig,
    adam: Adam,
    grads: Vec<f32>,
    order: Vec<usize>,
    has_test: bool,
    report: FitReport,
    /// Best test NLL so far (weights kept) and the reference for "progress" (`min_delta`).
    best: f64,
    reference: f64,
    best_params: Vec<f32>,
    since_progress: usize,
    since_lr: usize,
    done: bool,
}

impl Fitter {
    /// A fresh training of `mdn` on these sets (shapes are checked here).
    pub fn new(
        mdn: &Mdn,
        train_x: &DMatrix<f32>,
        train_y: &DMatrix<f32>,
        test_x: &DMatrix<f32>,
        test_y: &DMatrix<f32>,
        cfg: &FitConfig,
    ) -> Self {
        assert_eq!(train_x.nrows(), mdn.input_dim);
        assert_eq!(train_y.nrows(), mdn.action_dim);
        assert_eq!(train_x.ncols(), train_y.ncols());
        assert_eq!(test_x.ncols(), test_y.ncols());
        assert!(cfg.batch_size >= 1);
        Fitter {
            cfg: *cfg,
            adam: Adam::new(mdn.num_params(), cfg.adam),
            grads: vec![0.0f32; mdn.num_params()],
            order: (0..train_x.ncols()).collect(),
            has_test: test_x.ncols() > 0,
            report: FitReport {
                epochs_run: 0,
                best_epoch: 0,
                best_test_nll: f64::NAN,
                train_nll: Vec::new(),
                test_nll: Vec::new(),
                stopped_early: false,
                skipped_steps: 0,
                lr: Vec::new(),
            },
            best: f64::INFINITY,
            reference: f64::INFINITY,
            best_params: mdn.body.flat_params(),
            since_progress: 0,
            since_lr: 0,
            done: cfg.epochs == 0,
        }
    }

    /// Whether the training has ended (patience ran out or `epochs` were run).
    pub fn done(&self) -> bool {
        self.done
    }

    /// The report so far (`best_test_nll` is the best test NLL seen so far).
    pub fn report(&self) -> &FitReport {
        &self.report
    }

    /// The best test NLL so far (infinite before the first epoch or without a test set).
    pub fn best_test_nll(&self) -> f64 {
        self.best
    }

    /// The learning rate of the next epoch.
    pub fn lr(&self) -> f64 {
        self.adam.config.lr
    }

    /// One epoch (shuffle, minibatch Adam steps, test NLL, schedule); returns
    /// `(train_nll, test_nll)`. Does nothing useful once [`Fitter::done`].
    pub fn epoch(
        &mut self,
        mdn: &mut Mdn,
        train_x: &DMatrix<f32>,
        train_y: &DMatrix<f32>,
        test_x: &DMatrix<f32>,
        test_y: &DMatrix<f32>,
        rng: &mut impl Rng,
    ) -> (f64, f64) {
        let (din, dout) = (mdn.input_dim, mdn.action_dim);
        let mut tape = MlpTape::new();
        let mut xb = DMatrix::<f32>::zeros(din, 0);
        let mut yb = DMatrix::<f32>::zeros(dout, 0);
        self.order.shuffle(rng);
        let lr = self.adam.config.lr;
        let warming = self.report.epochs_run < self.cfg.warmup_epochs;
        let mut sum = 0.0;
        let mut count = 0usize;
        for chunk in self.order.chunks(self.cfg.batch_size) {
            let b = chunk.len();
            if xb.ncols() != b {
                xb = DMatrix::zeros(din, b);
                yb = DMatrix::zeros(dout, b);
            }
            for (j, &idx) in chunk.iter().enumerate() {
                xb.column_mut(j).copy_from(&train_x.column(idx));
                yb.column_mut(j).copy_from(&train_y.column(idx));
            }
            let nll = mdn.nll_and_grad_masked_into(&xb, &yb, &mut tape, &mut self.grads, warming);
            if !nll.is_finite() || self.grads.iter().any(|g| !g.is_finite()) {
                self.report.skipped_steps += 1;
                continue;
            }
            sum += nll * b as f64;
            count += b;
            self.adam.step_mlp(&mut mdn.body, &self.grads);
        }
        let train_nll = if count > 0 {
            sum / count as f64
        } else {
            f64::NAN
        };
        let test_nll = if self.has_test {
            mdn.nll(test_x, test_y)
        } else {
            f64::NAN
        };
        let r = &mut self.report;
        r.epochs_run += 1;
        let epoch = r.epochs_run;
        r.train_nll.push(train_nll);
        r.test_nll.push(test_nll);
        r.lr.push(lr);
        if self.has_test {
            if test_nll < self.best {
                self.best = test_nll;
                r.best_epoch = epoch;
                r.best_test_nll = test_nll;
                mdn.body.write_flat(&mut self.best_params);
            }
            if warming {
                // Warm-up epochs neither count as progress nor as stagnation.
            } else if test_nll < self.reference - self.cfg.min_delta {
                self.reference = test_nll;
                self.since_progress = 0;
                self.since_lr = 0;
            } else {
                self.since_progress += 1;
                self.since_lr += 1;
                let mut converged = false;
                if self.cfg.lr_patience > 0 && self.since_lr >= self.cfg.lr_patience {
                    let next = self.adam.config.lr * self.cfg.lr_factor;
                    if next < self.cfg.min_lr {
                        converged = true;
                    } else {
                        self.adam.config.lr = next;
                    }
                    self.since_lr = 0;
                }
                if converged || self.since_progress >= self.cfg.patience {
                    r.stopped_early = epoch < self.cfg.epochs;
                    self.done = true;
                }
            }
        } else {
            r.best_epoch = epoch;
        }
        if epoch >= self.cfg.epochs {
            self.done = true;
        }
        (train_nll, test_nll)
    }

    /// End the training: load the best weights (with a test set) into `mdn` and return the report.
    pub fn finish(self, mdn: &mut Mdn) -> FitReport {
        let mut report = self.report;
        if self.has_test && report.best_epoch > 0 {
            mdn.body
                .load_flat(&self.best_params)
                .expect("best parameters are finite and sized");
            report.best_test_nll = self.best;
        }
        report
    }
}
