//! The mixture density network (MDN) action prior: a K-component full-covariance Gaussian
//! mixture over an action `y ∈ R^n`, conditioned on the scaled state `x`.
//!
//! # Network output layout
//! The body is an [`Mlp`] (ReLU hidden layers, identity output) with `K * P` outputs,
//! `P = 1 + 2n + n(n-1)/2`, one contiguous block of `P` rows per component `k`
//! (rows `k*P .. (k+1)*P`):
//! ```text
//! [ logit_k | mu_k[0..n] | diag_log_k[0..n] | offdiag_k[0..n(n-1)/2] ]
//! ```
//! - mixing weights `pi = softmax(logits)`;
//! - means `mu_k` unconstrained;
//! - precision `Σ_k⁻¹ = A_kᵀ A_k`, `A_k` upper triangular with
//!   `A_ii = exp(clamp(diag_log_i, LOG_DIAG_MIN, LOG_DIAG_MAX))` and the entries above the
//!   diagonal taken raw, row by row: `(0,1), (0,2), ..., (0,n-1), (1,2), ...` (the order of the
//!   reference file `common/nn/testdata/mdn_nll_reference.json`).
//!
//! `log N(y; mu, Σ) = -n/2 log(2π) + Σ_i log A_ii - ½ ||A (y - mu)||²` and
//! `NLL = -log Σ_k pi_k N_k`, computed entirely in log space (log-softmax + log-sum-exp), so no
//! density is ever formed and nothing underflows.
//!
//! # The clamp
//! Each diagonal logit is clamped to `[LOG_DIAG_MIN, LOG_DIAG_MAX] = [-7, 7]` before `exp`:
//! the standard deviation along each triangular factor stays within `[e^-7, e^7] ≈ [9e-4, 1100]`
//! (actions live in `[-1, 1]`). This bounds the density (`log N ≤ -n/2 log 2π + 7n`), so the
//! NLL cannot run off to `-∞` on data with exact duplicates (the scripted experts give exactly
//! repeated actions). The gradient through the clamp is that of `clamp`: zero when the raw
//! logit is strictly outside the range, identity inside (and at the bounds).
//!
//! # Sampling
//! A sample is a pure function of (model, state, seed): a fresh `StdRng::seed_from_u64(seed)`,
//! one uniform to pick the component by `pi`, then `n` standard normals `z` and
//! `a = mu + A⁻¹ z` by back substitution on the upper-triangular `A` (`Cov(A⁻¹ z) = (AᵀA)⁻¹`).
//! The network is evaluated with [`crate::colwise::forward`] (the numbers of
//! [`Mlp::predict_colwise`], as blocked matrix products over the batch), whose per-column result
//! does not depend on the batch, so [`Mdn::sample_batch`] is bitwise identical to
//! [`Mdn::sample`] per state. The mixture maths of sampling runs in `f64`, the network in `f32`.

use crate::colwise;
use crate::{Activation, AdamConfig, Mlp, MlpTape};
use anyhow::{ensure, Result};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

mod fit;
mod mixture;

pub use fit::Fitter;
pub use mixture::*;

/// Architecture and training defaults of the prior.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MdnConfig {
    /// Mixture components K. Default 2 (the `cross` prior's K).
    pub components: usize,
    /// Number of hidden ReLU layers. Default 6.
    pub hidden_layers: usize,
    /// Width of each hidden layer. Default 64.
    pub hidden_width: usize,
    /// Optimiser. Default Adam, lr 1e-3, betas (0.9, 0.999), eps 1e-8.
    pub adam: AdamConfig,
    /// Minibatch size. Default 128.
    pub batch_size: usize,
    /// Maximum number of epochs. Default 200.
    pub epochs: usize,
    /// Early-stopping patience: stop after this many epochs without a new best test NLL. Default 20.
    pub patience: usize,
}

impl Default for MdnConfig {
    fn default() -> Self {
        MdnConfig {
            components: 2,
            hidden_layers: 6,
            hidden_width: 64,
            adam: AdamConfig::default(),
            batch_size: 128,
            epochs: 200,
            patience: 20,
        }
    }
}

impl MdnConfig {
    pub fn fit_config(&self) -> FitConfig {
        FitConfig {
            epochs: self.epochs,
            batch_size: self.batch_size,
            patience: self.patience,
            adam: self.adam,
            lr_patience: 0,
            lr_factor: 0.5,
            min_lr: 0.0,
            min_delta: 0.0,
            warmup_epochs: 0,
        }
    }
}

/// Training settings for [`Mdn::fit`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// Maximum number of epochs (passes over the training set).
    pub epochs: usize,
    /// Minibatch size (the last minibatch of an epoch may be smaller).
    pub batch_size: usize,
    /// Stop after this many consecutive epochs without a test NLL better than the best so far
    /// by more than `min_delta`.
    pub patience: usize,
    /// The base learning rate and Adam's constants.
    pub adam: AdamConfig,
    /// Reduce-on-plateau schedule: after this many consecutive epochs without a test NLL
    /// better than the best by more than `min_delta`, the learning rate is multiplied by
    /// `lr_factor` (the count then restarts). 0: constant learning rate.
    pub lr_patience: usize,
    /// Factor of each learning-rate reduction (in `(0, 1]`).
    pub lr_factor: f64,
    /// Convergence: when a reduction would take the rate below this, the training stops
    /// instead (the test NLL has stalled at every rate down to `min_lr`). 0: never.
    pub min_lr: f64,
    /// The test NLL must improve by more than this to count as progress for `patience` and
    /// `lr_patience` (the best weights are kept on any strict improvement).
    pub min_delta: f64,
    /// Mean warm-up: during the first this many epochs only the means are trained (the
    /// gradient w.r.t. every logit and precision output is zeroed before the backward pass),
    /// so the mixture keeps its initial weights and covariances while the means learn where
    /// the data's modes are; neither patience nor the schedule counts these epochs. 0: none.
    pub warmup_epochs: usize,
}

impl Default for FitConfig {
    fn default() -> Self {
        MdnConfig::default().fit_config()
    }
}

/// What [`Mdn::fit`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Epochs actually run.
    pub epochs_run: usize,
    /// Epoch (1-based) whose weights were kept (the best test NLL; the last epoch if there is
    /// no test set).
    pub best_epoch: usize,
    /// Test NLL of the kept weights (NaN without a test set).
    pub best_test_nll: f64,
    /// Per epoch: mean minibatch NLL during the epoch (before each step's update).
    pub train_nll: Vec<f64>,
    /// Per epoch: test NLL after the epoch (NaN without a test set).
    pub test_nll: Vec<f64>,
    /// Whether patience ran out before `epochs`.
    pub stopped_early: bool,
    /// Minibatch steps skipped because the loss or a gradient was not finite (expected 0).
    pub skipped_steps: usize,
    /// Per epoch: the learning rate the epoch ran with.
    pub lr: Vec<f64>,
}

/// The MDN prior: body network plus the mixture's dimensions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MdnUnchecked")]
pub struct Mdn {
    pub body: Mlp<f32>,
    pub input_dim: usize,
    pub components: usize,
    pub action_dim: usize,
}

#[derive(Deserialize)]
struct MdnUnchecked {
    body: Mlp<f32>,
    input_dim: usize,
    components: usize,
    action_dim: usize,
}

impl TryFrom<MdnUnchecked> for Mdn {
    type Error = anyhow::Error;
    fn try_from(u: MdnUnchecked) -> Result<Mdn> {
        let m = Mdn {
            body: u.body,
            input_dim: u.input_dim,
            components: u.components,
            action_dim: u.action_dim,
        };
        m.validate()?;
        Ok(m)
    }
}

impl Mdn {
    /// A freshly initialised MDN (`U(±1/sqrt(fan_in))` in every layer, PyTorch's default).
    pub fn new(input_dim: usize, action_dim: usize, cfg: &MdnConfig, rng: &mut impl Rng) -> Self {
        assert!(cfg.components >= 1 && action_dim >= 1 && input_dim >= 1);
        let mut sizes = vec![input_dim];
        sizes.extend(std::iter::repeat_n(cfg.hidden_width, cfg.hidden_layers));
        sizes.push(output_dim(cfg.components, action_dim));
        let mut body = Mlp::new(&sizes, Activation::Relu, Activation::Identity);
        body.init_fan_in(rng);
        Mdn {
            body,
            input_dim,
            components: cfg.components,
            action_dim,
        }
    }

    /// Checks that the body matches the dimensions (used when loading).
    pub fn validate(&self) -> Result<()> {
        ensure!(self.components >= 1, "MDN needs at least one component");
        ensure!(self.action_dim >= 1, "MDN action dimension must be >= 1");
        ensure!(
            self.body.input_dim() == self.input_dim,
            "MDN body takes {} inputs, header says {}",
            self.body.input_dim(),
            self.input_dim
        );
        // Checked first: a corrupt file's dimensions must be refused, not overflow.
        let (k, n) = (self.components, self.action_dim);
        let per_component = n
            .checked_mul(n - 1)
            .and_then(|off| (2 * n as u128 + 1 + (off / 2) as u128).try_into().ok());
        ensure!(
            per_component
                .and_then(|p: usize| p.checked_mul(k))
                .is_some_and(|outputs| outputs == self.body.output_dim()),
            "MDN body has {} outputs, which K={k} components over n={n} action dimensions do not give",
            self.body.output_dim()
        );
        ensure!(
            self.body.output_dim() == output_dim(self.components, self.action_dim),
            "MDN body has {} outputs, K={} n={} needs {}",
            self.body.output_dim(),
            self.components,
            self.action_dim,
            output_dim(self.components, self.action_dim)
        );
        ensure!(
            self.body.output == Activation::Identity,
            "MDN body output activation must be Identity"
        );
        Ok(())
    }

    pub fn num_params(&self) -> usize {
        self.body.num_params()
    }

    /// Mean NLL over the batch and its gradient w.r.t. the body parameters (flat order).
    /// Network in f32, mixture maths in f64.
    pub fn nll_and_grad(&self, x: &DMatrix<f32>, y: &DMatrix<f32>) -> (f64, Vec<f32>) {
        let mut tape = MlpTape::new();
        let mut grads = vec![0.0; self.num_params()];
        let nll = self.nll_and_grad_masked_into(x, y, &mut tape, &mut grads, false);
        (nll, grads)
    }

    /// [`Mdn::nll_and_grad`] into reusable buffers; with `means_only` the gradient w.r.t. every
    /// output other than the means (logits, precision entries) is zeroed before the backward
    /// pass.
    pub fn nll_and_grad_masked_into(
        &self,
        x: &DMatrix<f32>,
        y: &DMatrix<f32>,
        tape: &mut MlpTape<f32>,
        grads: &mut [f32],
        means_only: bool,
    ) -> f64 {
        self.body.forward_into(x, tape);
        let out64 = tape.output().map(|v| v as f64);
        let y64 = y.map(|v| v as f64);
        let (nll, g) = mixture_nll_and_grad(&out64, &y64, self.components, self.action_dim);
        let p = params_per_component(self.action_dim);
        let n = self.action_dim;
        let g32 = DMatrix::from_fn(g.nrows(), g.ncols(), |r, c| {
            let o = r % p;
            if means_only && !(1..=n).contains(&o) {
                0.0
            } else {
                g[(r, c)] as f32
            }
        });
        self.body.backward_into(tape, &g32, grads);
        nll
    }

    /// Mean NLL of `y` (`(n, batch)`) given `x` (`(in, batch)`), evaluated in chunks.
    pub fn nll(&self, x: &DMatrix<f32>, y: &DMatrix<f32>) -> f64 {
        assert_eq!(x.ncols(), y.ncols());
        let total = x.ncols();
        if total == 0 {
            return f64::NAN;
        }
        const CHUNK: usize = 2048;
        let mut sum = 0.0;
        let mut start = 0;
        while start < total {
            let len = CHUNK.min(total - start);
            let out = self
                .body
                .predict(&x.columns(start, len).into_owned())
                .map(|v| v as f64);
            let yc = y.columns(start, len).map(|v| v as f64);
            sum += mixture_nll(&out, &yc, self.components, self.action_dim) * len as f64;
            start += len;
        }
        sum / total as f64
    }

    /// The raw network outputs for one state (batch-independent evaluation: the same numbers
    /// as that state's column of any batch, see [`crate::colwise`]).
    fn outputs_f32(&self, x_scaled: &[f32]) -> Vec<f32> {
        assert_eq!(
            x_scaled.len(),
            self.input_dim,
            "state dimension != MDN input dimension"
        );
        let mut ws = colwise::Workspace::default();
        colwise::forward(&self.body, x_scaled, 1, &mut ws).to_vec()
    }

    /// [`Mdn::outputs_f32`] widened to f64.
    fn outputs_for(&self, x_scaled: &[f32]) -> Vec<f64> {
        self.outputs_f32(x_scaled)
            .iter()
            .map(|&v| v as f64)
            .collect()
    }

    /// The mixture at a state: `(weights, means, covariances)`, covariances `(AᵀA)⁻¹`.
    pub fn mixture(&self, x_scaled: &[f32]) -> (Vec<f64>, Vec<Vec<f64>>, Vec<DMatrix<f64>>) {
        let out = self.outputs_for(x_scaled);
        let (w, m, a) = decode_mixture(&out, self.components, self.action_dim);
        let n = self.action_dim;
        let covs = a
            .iter()
            .map(|a| {
                let ainv = a
                    .solve_upper_triangular(&DMatrix::identity(n, n))
                    .expect("A has a positive diagonal");
                &ainv * ainv.transpose()
            })
            .collect();
        (w, m, covs)
    }

    /// `log p(y | x)`.
    pub fn log_density(&self, x_scaled: &[f32], y: &[f32]) -> f64 {
        assert_eq!(y.len(), self.action_dim);
        let out = self.outputs_for(x_scaled);
        let y64: Vec<f64> = y.iter().map(|&v| v as f64).collect();
        mixture_log_density(&out, &y64, self.components, self.action_dim)
    }

    /// `log p(y_j | x)` for every column `y_j` of `ys` (`(n, m)`), one forward pass (density plots).
    pub fn log_density_many(&self, x_scaled: &[f32], ys: &DMatrix<f32>) -> Vec<f64> {
        assert_eq!(ys.nrows(), self.action_dim);
        let out = self.outputs_for(x_scaled);
        let mut w = Work::new(self.components, self.action_dim);
        let mut y64 = vec![0.0; self.action_dim];
        ys.column_iter()
            .map(|col| {
                for (d, &s) in y64.iter_mut().zip(col.iter()) {
                    *d = s as f64;
                }
                -column_nll(&out, &y64, self.components, self.action_dim, &mut w, None)
            })
            .collect()
    }

    /// One sample at a state: a pure function of (model, `x_scaled`, `seed`). Callers that
    /// sample many states should give each its own seed (equal seeds give correlated noise).
    pub fn sample(&self, x_scaled: &[f32], seed: u64) -> Vec<f32> {
        let out = self.outputs_f32(x_scaled);
        let mut a = vec![0.0f32; self.action_dim];
        let mut z = vec![0.0f64; self.action_dim];
        draw(
            &out,
            self.components,
            self.action_dim,
            &mut StdRng::seed_from_u64(seed),
            &mut z,
            &mut a,
        );
        a
    }

    /// `count` samples at one state from one RNG stream seeded with `seed` (column `i` is draw
    /// `i`; column 0 equals `sample(x_scaled, seed)`). Returns `(n, count)`.
    pub fn sample_n(&self, x_scaled: &[f32], count: usize, seed: u64) -> DMatrix<f32> {
        let out = self.outputs_f32(x_scaled);
        let mut rng = StdRng::seed_from_u64(seed);
        let mut res = DMatrix::<f32>::zeros(self.action_dim, count);
        let mut z = vec![0.0f64; self.action_dim];
        for col in res.as_mut_slice().chunks_exact_mut(self.action_dim) {
            draw(
                &out,
                self.components,
                self.action_dim,
                &mut rng,
                &mut z,
                col,
            );
        }
        res
    }

    /// One sample per column of `xs` (`(in, batch)`) with `seeds[j]` for column `j`, from ONE
    /// batched forward pass; bitwise identical to `sample(xs.column(j), seeds[j])`.
    pub fn sample_batch(&self, xs: &DMatrix<f32>, seeds: &[u64]) -> DMatrix<f32> {
        let mut res = DMatrix::<f32>::zeros(self.action_dim, xs.ncols());
        self.sample_batch_into(
            xs.as_slice(),
            seeds,
            res.as_mut_slice(),
            &mut SampleWorkspace::default(),
        );
        res
    }

    /// [`Mdn::sample_batch`] on column-major slices (`xs` is `(in, batch)`, `out` is
    /// `(n, batch)`) with reusable buffers: the forward pass is one blocked matrix product per
    /// layer over the whole batch, and nothing is allocated per sample.
    pub fn sample_batch_into(
        &self,
        xs: &[f32],
        seeds: &[u64],
        out: &mut [f32],
        ws: &mut SampleWorkspace,
    ) {
        let batch = seeds.len();
        assert_eq!(
            xs.len(),
            self.input_dim * batch,
            "one state of the MDN's input dimension per seed"
        );
        assert_eq!(out.len(), self.action_dim * batch, "one action per seed");
        if batch == 0 {
            return;
        }
        let SampleWorkspace { net, z } = ws;
        z.clear();
        z.resize(self.action_dim, 0.0);
        let o = colwise::forward(&self.body, xs, batch, net);
        let p = output_dim(self.components, self.action_dim);
        for ((oc, rc), &seed) in o
            .chunks_exact(p)
            .zip(out.chunks_exact_mut(self.action_dim))
            .zip(seeds)
        {
            draw(
                oc,
                self.components,
                self.action_dim,
                &mut StdRng::seed_from_u64(seed),
                z,
                rc,
            );
        }
    }

    /// Minibatch Adam on the mean NLL with per-epoch shuffling (from `rng`) and early stopping
    /// on the test NLL (patience; the best weights are kept), with the learning-rate schedule
    /// of `cfg` ([`Fitter`]). `progress(epoch (1-based), train_nll, test_nll)` is called after
    /// every epoch. Without a test set (0 columns) there is no early stopping and no schedule,
    /// and the final weights are kept.
    #[allow(clippy::too_many_arguments)]
    pub fn fit(
        &mut self,
        train_x: &DMatrix<f32>,
        train_y: &DMatrix<f32>,
        test_x: &DMatrix<f32>,
        test_y: &DMatrix<f32>,
        cfg: &FitConfig,
        rng: &mut impl Rng,
        mut progress: impl FnMut(usize, f64, f64),
    ) -> FitReport {
        let mut fitter = Fitter::new(self, train_x, train_y, test_x, test_y, cfg);
        while !fitter.done() {
            let (tr, te) = fitter.epoch(self, train_x, train_y, test_x, test_y, rng);
            progress(fitter.report().epochs_run, tr, te);
        }
        fitter.finish(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{self, numeric_grad, rel_err};
    use nalgebra::DVector;
    use rand_distr::StandardNormal;

    // ---------- helpers ----------

    /// [`gradcheck::assert_grads_close`], and most entries clearly nonzero.
    fn assert_grads_close(name: &str, a: &[f64], n: &[f64], tol: f64) {
        assert!(
            a.iter().filter(|v| v.abs() > 1e-3).count() > a.len() / 2,
            "{name}: mostly ~0 gradients, vacuous check"
        );
        gradcheck::assert_grads_close(name, a, n, tol);
    }

    /// Fit settings with these epochs, minibatch size, patience and learning rate (the rest
    /// the defaults).
    fn fit_with(epochs: usize, batch_size: usize, patience: usize, lr: f64) -> FitConfig {
        FitConfig {
            epochs,
            batch_size,
            patience,
            adam: AdamConfig::with_lr(lr),
            ..FitConfig::default()
        }
    }

    fn small_cfg(k: usize, layers: usize, width: usize, lr: f64) -> MdnConfig {
        MdnConfig {
            components: k,
            hidden_layers: layers,
            hidden_width: width,
            adam: AdamConfig::with_lr(lr),
            ..Default::default()
        }
    }

    fn reference_path() -> std::path::PathBuf {
        if let Ok(p) = std::env::var("MDN_NLL_REFERENCE") {
            return p.into();
        }
        std::path::PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/testdata/mdn_nll_reference.json"
        ))
    }

    /// Builds a one-column output vector in the documented layout.
    fn pack(
        k: usize,
        n: usize,
        logits: &[f64],
        mu: &[Vec<f64>],
        dl: &[Vec<f64>],
        off: &[Vec<f64>],
    ) -> Vec<f64> {
        let mut o = Vec::with_capacity(output_dim(k, n));
        for ci in 0..k {
            o.push(logits[ci]);
            o.extend_from_slice(&mu[ci]);
            o.extend_from_slice(&dl[ci]);
            o.extend_from_slice(&off[ci]);
        }
        assert_eq!(o.len(), output_dim(k, n));
        o
    }

    // ---------- reference and layout ----------

    #[test]
    fn offdiag_order_is_row_by_row() {
        let n = 4;
        let pairs: Vec<(usize, usize)> = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .collect();
        for (idx, &(i, j)) in pairs.iter().enumerate() {
            assert_eq!(offdiag_index(i, j, n), idx);
        }
        assert_eq!(params_per_component(2), 6);
        assert_eq!(params_per_component(1), 3);
        assert_eq!(params_per_component(3), 10);
    }

    #[test]
    fn nll_matches_pytorch_reference() {
        let path = reference_path();
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
            panic!(
                "MDN reference file {} is missing or unreadable ({e}); it is part of the repository, \
                 at common/nn/testdata/mdn_nll_reference.json (or set MDN_NLL_REFERENCE to its path)",
                path.display()
            )
        });
        let v: serde_json::Value = serde_json::from_str(&text).expect("reference file is not JSON");
        let cases = v["cases"]
            .as_array()
            .expect("reference file has no \"cases\" array");
        assert!(!cases.is_empty());
        let f = |x: &serde_json::Value| x.as_f64().unwrap();
        let vec1 =
            |x: &serde_json::Value| x.as_array().unwrap().iter().map(f).collect::<Vec<f64>>();
        let vec2 = |x: &serde_json::Value| {
            x.as_array()
                .unwrap()
                .iter()
                .map(vec1)
                .collect::<Vec<Vec<f64>>>()
        };
        let mut worst = 0.0f64;
        for (ci, case) in cases.iter().enumerate() {
            let k = case["K"].as_u64().unwrap() as usize;
            let n = case["n"].as_u64().unwrap() as usize;
            let o = pack(
                k,
                n,
                &vec1(&case["logits"]),
                &vec2(&case["mu"]),
                &vec2(&case["diag_log"]),
                &vec2(&case["offdiag"]),
            );
            let y = vec1(&case["y"]);
            let expected = f(&case["nll"]);
            let om = DMatrix::from_column_slice(o.len(), 1, &o);
            let ym = DMatrix::from_column_slice(n, 1, &y);
            let got = mixture_nll(&om, &ym, k, n);
            let (got2, _) = mixture_nll_and_grad(&om, &ym, k, n);
            let got3 = -mixture_log_density(&o, &y, k, n);
            for g in [got, got2, got3] {
                assert!(
                    (g - expected).abs() < 1e-9,
                    "case {ci} (K={k}, n={n}): nll {g} vs reference {expected}"
                );
            }
            worst = worst.max((got - expected).abs());
        }
        eprintln!("reference: {} cases, worst abs diff {worst:e}", cases.len());
    }

    // ---------- gradient checks (f64) ----------

    /// Random K=3, n=2 outputs with diagonal logits well inside the clamp range.
    fn random_outputs(
        k: usize,
        n: usize,
        batch: usize,
        rng: &mut StdRng,
    ) -> (DMatrix<f64>, DMatrix<f64>) {
        let p = params_per_component(n);
        let o = DMatrix::from_fn(k * p, batch, |r, _| {
            let within = r % p;
            if within == 0 {
                rng.random_range(-1.5..1.5)
            } else if within <= n {
                rng.random_range(-1.0..1.0)
            } else if within <= 2 * n {
                rng.random_range(-0.8..0.8)
            } else {
                rng.random_range(-0.7..0.7)
            }
        });
        let y = DMatrix::from_fn(n, batch, |_, _| rng.random_range(-1.2..1.2));
        (o, y)
    }

    /// The mixture NLL's gradient for every output of `batch` random columns (`k` components,
    /// `n` action dimensions) against central differences.
    fn check_mixture_grads(name: &str, (k, n): (usize, usize), batch: usize, seed: u64) {
        let mut rng = StdRng::seed_from_u64(seed);
        let (o, y) = random_outputs(k, n, batch, &mut rng);
        let (_, g) = mixture_nll_and_grad(&o, &y, k, n);
        let (rows, cols) = o.shape();
        let num = numeric_grad(o.as_slice(), 1e-5, |q| {
            mixture_nll(&DMatrix::from_column_slice(rows, cols, q), &y, k, n)
        });
        assert_grads_close(name, g.as_slice(), &num, 1e-6);
    }

    #[test]
    fn mixture_grad_check_every_output_k3_n2() {
        check_mixture_grads("mixture outputs", (3, 2), 5, 21);
    }

    #[test]
    fn mixture_grad_check_n3() {
        check_mixture_grads("mixture outputs n=3", (2, 3), 4, 22);
    }

    #[test]
    fn clamp_bounds_nll_and_zeroes_gradient_outside() {
        let (k, n) = (2, 2);
        let mut rng = StdRng::seed_from_u64(23);
        let (mut o, y) = random_outputs(k, n, 1, &mut rng);
        let p = params_per_component(n);
        let d_above = 1 + n; // comp 0, diag 0
        let d_below = p + 1 + n + 1; // comp 1, diag 1
        o[(d_above, 0)] = 9.0;
        o[(d_below, 0)] = -8.0;
        let (nll, g) = mixture_nll_and_grad(&o, &y, k, n);
        assert_eq!(g[(d_above, 0)], 0.0);
        assert_eq!(g[(d_below, 0)], 0.0);
        let mut at_bound = o.clone();
        at_bound[(d_above, 0)] = LOG_DIAG_MAX;
        at_bound[(d_below, 0)] = LOG_DIAG_MIN;
        assert_eq!(
            nll,
            mixture_nll(&at_bound, &y, k, n),
            "beyond the clamp the NLL must equal its value at the bound"
        );
        // the rest still matches finite differences
        let num = numeric_grad(o.as_slice(), 1e-5, |q| {
            mixture_nll(&DMatrix::from_column_slice(o.nrows(), 1, q), &y, k, n)
        });
        for (i, (&a, &b)) in g.as_slice().iter().zip(&num).enumerate() {
            assert!(rel_err(a, b) < 1e-6, "[{i}] {a} vs {b}");
        }
        // the density is bounded by the clamp: log N <= -n/2 log 2π + n * LOG_DIAG_MAX
        let mut peak = DMatrix::<f64>::zeros(output_dim(1, n), 1);
        for i in 0..n {
            peak[(1 + n + i, 0)] = 50.0;
        }
        let nll_peak = mixture_nll(&peak, &DMatrix::zeros(n, 1), 1, n);
        let bound = 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln() - n as f64 * LOG_DIAG_MAX;
        assert!((nll_peak - bound).abs() < 1e-12);
    }

    #[test]
    fn nll_far_tails_stay_finite() {
        // y very far from every mean: densities would underflow to 0 if formed directly.
        let (k, n) = (3, 2);
        let mut rng = StdRng::seed_from_u64(24);
        let (o, _) = random_outputs(k, n, 1, &mut rng);
        let y = DMatrix::from_column_slice(2, 1, &[300.0, -250.0]);
        let (nll, g) = mixture_nll_and_grad(&o, &y, k, n);
        assert!(nll.is_finite() && nll > 1e3);
        assert!(g.iter().all(|v| v.is_finite()));
    }

    /// A small f64 body whose ReLU pre-activations are all > 1e-3 from 0 on `x` (asserted), so
    /// central differences with step 1e-5 never cross a kink.
    fn kink_free_body(k: usize, n: usize) -> (Mlp<f64>, DMatrix<f64>, DMatrix<f64>) {
        let mut rng = StdRng::seed_from_u64(31);
        let mdn = Mdn::new(2, n, &small_cfg(k, 2, 8, 1e-3), &mut rng);
        let body = mdn.body.cast::<f64>();
        let x = DMatrix::from_fn(2, 6, |_, _| rng.random_range(-1.0..1.0));
        let y = DMatrix::from_fn(n, 6, |_, _| rng.random_range(-1.0..1.0));
        gradcheck::assert_kink_free(&body, &x);
        (body, x, y)
    }

    #[test]
    fn mdn_grad_check_body_params_k3_n2() {
        let (k, n) = (3, 2);
        let (body, x, y) = kink_free_body(k, n);
        let (_, grads) = body_nll_and_grad(&body, &x, &y, k, n);
        let mut probe = body.clone();
        let num = numeric_grad(&body.flat_params(), 1e-5, |q| {
            probe.load_flat(q).unwrap();
            mixture_nll(&probe.predict(&x), &y, k, n)
        });
        assert_grads_close("mdn body params", &grads, &num, 1e-6);
    }

    #[test]
    fn mdn_f32_gradient_agrees_with_f64() {
        let (k, n) = (3, 2);
        let mut rng = StdRng::seed_from_u64(32);
        let mdn = Mdn::new(2, n, &small_cfg(k, 2, 16, 1e-3), &mut rng);
        let x = DMatrix::<f32>::from_fn(2, 32, |_, _| rng.random_range(-1.0..1.0));
        let y = DMatrix::<f32>::from_fn(n, 32, |_, _| rng.random_range(-1.0..1.0));
        let (nll32, g32) = mdn.nll_and_grad(&x, &y);
        let (nll64, g64) = body_nll_and_grad(
            &mdn.body.cast::<f64>(),
            &x.map(|v| v as f64),
            &y.map(|v| v as f64),
            k,
            n,
        );
        assert!((nll32 - nll64).abs() < 1e-5 * nll64.abs().max(1.0));
        assert!((mdn.nll(&x, &y) - nll64).abs() < 1e-5 * nll64.abs().max(1.0));
        let num: f64 = g32
            .iter()
            .zip(&g64)
            .map(|(&a, &b)| (a as f64 - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let den: f64 = g64.iter().map(|b| b * b).sum::<f64>().sqrt();
        assert!(
            num / den < 1e-4,
            "f32 grads differ from f64 by {}",
            num / den
        );
    }

    // ---------- sampling ----------

    /// An MDN whose outputs do not depend on the state: the last layer's weights are zero and its
    /// bias holds the mixture parameters `o`.
    fn constant_mdn(k: usize, n: usize, o: &[f64]) -> Mdn {
        let mut rng = StdRng::seed_from_u64(41);
        let mut mdn = Mdn::new(2, n, &small_cfg(k, 1, 4, 1e-3), &mut rng);
        let last = mdn.body.layers.last_mut().unwrap();
        last.w.fill(0.0);
        last.b = DVector::from_iterator(o.len(), o.iter().map(|&v| v as f32));
        mdn
    }

    fn two_component_outputs() -> Vec<f64> {
        pack(
            2,
            2,
            &[0.3, -0.5],
            &[vec![-0.6, 0.4], vec![0.5, -0.2]],
            &[vec![1.2, 1.6], vec![1.9, 0.9]],
            &[vec![0.8], vec![-1.5]],
        )
    }

    #[test]
    fn mixture_decodes_and_log_density_matches_direct_formula() {
        let o = two_component_outputs();
        let mdn = constant_mdn(2, 2, &o);
        let (w, m, covs) = mdn.mixture(&[0.1, -0.3]);
        // weights = softmax(0.3, -0.5)
        let e = [(0.3f64).exp(), (-0.5f64).exp()];
        assert!((w[0] - e[0] / (e[0] + e[1])).abs() < 1e-7);
        assert!((m[1][0] - 0.5).abs() < 1e-7 && (m[0][1] - 0.4).abs() < 1e-7);
        // covariance = inverse of AᵀA, A = [[e^1.2, 0.8], [0, e^1.6]]
        let a = DMatrix::from_row_slice(2, 2, &[(1.2f64).exp(), 0.8, 0.0, (1.6f64).exp()]);
        let cov0 = (a.transpose() * &a).try_inverse().unwrap();
        assert!((&covs[0] - &cov0).abs().max() < 1e-6);
        // log density vs. the textbook density with those covariances
        let y = [0.2f32, -0.1];
        let yv = nalgebra::DVector::from_vec(vec![0.2f32 as f64, -0.1f32 as f64]);
        let mut dens = 0.0;
        for c in 0..2 {
            let mu = nalgebra::DVector::from_vec(m[c].clone());
            let d = &yv - &mu;
            let q = (d.transpose() * covs[c].clone().try_inverse().unwrap() * &d)[(0, 0)];
            dens += w[c] * (-0.5 * q).exp()
                / (2.0 * std::f64::consts::PI * covs[c].determinant().sqrt());
        }
        let ld = mdn.log_density(&[0.1, -0.3], &y);
        assert!((ld - dens.ln()).abs() < 1e-5, "{ld} vs {}", dens.ln());
        let many = mdn.log_density_many(
            &[0.1, -0.3],
            &DMatrix::from_column_slice(2, 2, &[0.2, -0.1, 5.0, 5.0]),
        );
        assert_eq!(many[0], ld);
        assert!(many[1] < ld);
    }

    #[test]
    fn samples_match_model_moments() {
        let o = two_component_outputs();
        let mdn = constant_mdn(2, 2, &o);
        let x = [0.4f32, 0.7];
        let (w, m, covs) = mdn.mixture(&x);
        // mixture moments
        let mut mean = DVector::<f64>::zeros(2);
        let mut second = DMatrix::<f64>::zeros(2, 2);
        for c in 0..2 {
            let mu = DVector::from_vec(m[c].clone());
            mean += &mu * w[c];
            second += (&covs[c] + &mu * mu.transpose()) * w[c];
        }
        let cov = &second - &mean * mean.transpose();
        let count = 10_000;
        let s = mdn.sample_n(&x, count, 99).map(|v| v as f64);
        let smean: DVector<f64> = s.column_mean();
        let centred = DMatrix::from_fn(2, count, |i, j| s[(i, j)] - smean[i]);
        let scov = &centred * centred.transpose() / (count as f64 - 1.0);
        // standard errors: mean ~ sqrt(var/N), covariance ~ sqrt(2/N) * var (≈ 1.4% of var)
        for i in 0..2 {
            let se = (cov[(i, i)] / count as f64).sqrt();
            assert!(
                (smean[i] - mean[i]).abs() < 5.0 * se,
                "mean[{i}] {} vs {} (se {se})",
                smean[i],
                mean[i]
            );
            for j in 0..2 {
                let tol = 0.08 * (cov[(i, i)] * cov[(j, j)]).sqrt();
                assert!(
                    (scov[(i, j)] - cov[(i, j)]).abs() < tol,
                    "cov[{i},{j}] {} vs {}",
                    scov[(i, j)],
                    cov[(i, j)]
                );
            }
        }
        // the component weights too: fraction of samples nearer component 0's mean region
        // (check via the first coordinate sign, the means are well apart in x).
        // (weak check, the moment checks above are the main one)
        let frac0 = (0..count).filter(|&j| s[(0, j)] < 0.0).count() as f64 / count as f64;
        assert!(
            (frac0 - w[0]).abs() < 0.05,
            "component-0 fraction {frac0} vs weight {}",
            w[0]
        );
    }

    #[test]
    fn sample_is_deterministic_and_batch_is_bitwise_identical() {
        let mut rng = StdRng::seed_from_u64(51);
        let mdn = Mdn::new(
            2,
            2,
            &MdnConfig {
                components: 3,
                ..Default::default()
            },
            &mut rng,
        );
        let batch = 37; // above nalgebra's small-matrix threshold
        let xs = DMatrix::<f32>::from_fn(2, batch, |_, _| rng.random_range(-1.0..1.0));
        let seeds: Vec<u64> = (0..batch as u64).map(|i| i * 7919 + 3).collect();
        let b = mdn.sample_batch(&xs, &seeds);
        #[allow(clippy::needless_range_loop)]
        for j in 0..batch {
            let x: Vec<f32> = xs.column(j).iter().copied().collect();
            let s = mdn.sample(&x, seeds[j]);
            assert_eq!(s.as_slice(), b.column(j).as_slice(), "column {j}");
            assert_eq!(
                s.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.column(j).iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(
                mdn.sample(&x, seeds[j]),
                s,
                "same (state, seed) must give the same sample"
            );
            assert_eq!(
                mdn.sample_n(&x, 3, seeds[j]).column(0).as_slice(),
                s.as_slice()
            );
        }
        // the batch composition does not matter either
        let sub = mdn.sample_batch(&xs.columns(5, 3).into_owned(), &seeds[5..8]);
        assert_eq!(sub.as_slice(), b.columns(5, 3).into_owned().as_slice());
        // different seeds give different samples
        let x0: Vec<f32> = xs.column(0).iter().copied().collect();
        assert_ne!(mdn.sample(&x0, 1), mdn.sample(&x0, 2));
        // and a serde round trip keeps samples identical
        let bytes = bincode::serde::encode_to_vec(&mdn, bincode::config::standard()).unwrap();
        let (back, _): (Mdn, usize) =
            bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).unwrap();
        assert_eq!(back.sample_batch(&xs, &seeds), b);
    }

    #[test]
    fn serde_refuses_inconsistent_model() {
        let mut rng = StdRng::seed_from_u64(52);
        let mdn = Mdn::new(2, 2, &small_cfg(2, 1, 4, 1e-3), &mut rng);
        let js = serde_json::to_string(&mdn).unwrap();
        let back: Mdn = serde_json::from_str(&js).unwrap();
        assert_eq!(back, mdn);
        let bad = js.replace("\"components\":2", "\"components\":3");
        assert!(serde_json::from_str::<Mdn>(&bad).is_err());
    }

    // ---------- training ----------

    fn gaussian(mean: [f64; 2], cov: [[f64; 2]; 2], rng: &mut StdRng) -> [f64; 2] {
        // Cholesky of a 2x2 SPD matrix
        let l00 = cov[0][0].sqrt();
        let l10 = cov[1][0] / l00;
        let l11 = (cov[1][1] - l10 * l10).sqrt();
        let z0: f64 = rng.sample(StandardNormal);
        let z1: f64 = rng.sample(StandardNormal);
        [mean[0] + l00 * z0, mean[1] + l10 * z0 + l11 * z1]
    }

    #[test]
    fn recovers_known_two_component_mixture() {
        let mut rng = StdRng::seed_from_u64(61);
        let w_true = [0.3, 0.7];
        let mu_true = [[-0.5, 0.4], [0.6, -0.3]];
        let cov_true = [
            [[0.02, 0.012], [0.012, 0.03]],
            [[0.04, -0.01], [-0.01, 0.01]],
        ];
        let gen = |count: usize, rng: &mut StdRng| {
            let mut y = DMatrix::<f32>::zeros(2, count);
            for j in 0..count {
                let c = if rng.random::<f64>() < w_true[0] {
                    0
                } else {
                    1
                };
                let s = gaussian(mu_true[c], cov_true[c], rng);
                y[(0, j)] = s[0] as f32;
                y[(1, j)] = s[1] as f32;
            }
            (DMatrix::<f32>::zeros(2, count), y)
        };
        let (xtr, ytr) = gen(3000, &mut rng);
        let (xte, yte) = gen(1000, &mut rng);
        let fit = fit_with(120, 100, 1000, 1e-2);
        let mut mdn2 = Mdn::new(2, 2, &small_cfg(2, 1, 16, 1e-2), &mut rng);
        let r2 = mdn2.fit(&xtr, &ytr, &xte, &yte, &fit, &mut rng, |_, _, _| {});
        assert_eq!(r2.skipped_steps, 0);
        let (w, m, covs) = mdn2.mixture(&[0.0, 0.0]);
        // match learned components to true ones by the sign of the first mean coordinate
        let order: Vec<usize> = if m[0][0] < m[1][0] {
            vec![0, 1]
        } else {
            vec![1, 0]
        };
        for (t, &c) in order.iter().enumerate() {
            assert!(
                (w[c] - w_true[t]).abs() < 0.04,
                "weight {t}: {} vs {}",
                w[c],
                w_true[t]
            );
            for i in 0..2 {
                assert!(
                    (m[c][i] - mu_true[t][i]).abs() < 0.03,
                    "mean {t}[{i}]: {} vs {}",
                    m[c][i],
                    mu_true[t][i]
                );
                for j in 0..2 {
                    assert!(
                        (covs[c][(i, j)] - cov_true[t][i][j]).abs() < 0.006,
                        "cov {t}[{i},{j}]: {} vs {}",
                        covs[c][(i, j)],
                        cov_true[t][i][j]
                    );
                }
            }
        }
        let mut mdn1 = Mdn::new(2, 2, &small_cfg(1, 1, 16, 1e-2), &mut rng);
        let r1 = mdn1.fit(&xtr, &ytr, &xte, &yte, &fit, &mut rng, |_, _, _| {});
        eprintln!(
            "held-out NLL: K=2 {} K=1 {}",
            r2.best_test_nll, r1.best_test_nll
        );
        assert!(
            r2.best_test_nll < r1.best_test_nll - 0.5,
            "K=2 {} vs K=1 {}",
            r2.best_test_nll,
            r1.best_test_nll
        );
    }

    /// Bishop's inverse problem (this variant): y ~ U(-10.5, 10.5), x = 7 sin(0.75 y) + 0.5 y + ε,
    /// ε ~ N(0, 1); predict y from x, both scaled by 1/10. The conditional is multi-modal.
    #[test]
    fn bishop_inverse_problem_multimodal_beats_unimodal() {
        let mut rng = StdRng::seed_from_u64(71);
        let gen = |count: usize, rng: &mut StdRng| {
            let mut x = DMatrix::<f32>::zeros(1, count);
            let mut y = DMatrix::<f32>::zeros(1, count);
            for j in 0..count {
                let yv: f64 = rng.random_range(-10.5..10.5);
                let e: f64 = rng.sample(StandardNormal);
                x[(0, j)] = ((7.0 * (0.75 * yv).sin() + 0.5 * yv + e) / 10.0) as f32;
                y[(0, j)] = (yv / 10.0) as f32;
            }
            (x, y)
        };
        let (xtr, ytr) = gen(2500, &mut rng);
        let (xte, yte) = gen(800, &mut rng);
        let fit = fit_with(80, 64, 15, 3e-3);
        let mut m3 = Mdn::new(1, 1, &small_cfg(3, 2, 32, 3e-3), &mut rng);
        let r3 = m3.fit(&xtr, &ytr, &xte, &yte, &fit, &mut rng, |_, _, _| {});
        let mut m1 = Mdn::new(1, 1, &small_cfg(1, 2, 32, 3e-3), &mut rng);
        let r1 = m1.fit(&xtr, &ytr, &xte, &yte, &fit, &mut rng, |_, _, _| {});
        eprintln!(
            "bishop held-out NLL: K=3 {} (epochs {}), K=1 {} (epochs {})",
            r3.best_test_nll, r3.epochs_run, r1.best_test_nll, r1.epochs_run
        );
        assert!(
            r3.best_test_nll < r1.best_test_nll - 0.3,
            "K=3 {} vs K=1 {}",
            r3.best_test_nll,
            r1.best_test_nll
        );
        // the kept weights are the best epoch's
        assert!((m3.nll(&xte, &yte) - r3.best_test_nll).abs() < 1e-12);
        let min_hist = r3.test_nll.iter().cloned().fold(f64::INFINITY, f64::min);
        assert_eq!(min_hist, r3.best_test_nll);
        assert_eq!(r3.test_nll[r3.best_epoch - 1], r3.best_test_nll);
    }

    #[test]
    fn plateau_schedule_halves_the_rate_and_stops_on_patience() {
        let mut rng = StdRng::seed_from_u64(3);
        let x = DMatrix::<f32>::from_fn(1, 64, |_, j| j as f32 / 64.0);
        let y = DMatrix::<f32>::from_fn(1, 64, |_, j| (j % 2) as f32);
        // No epoch after the first can beat the best by more than min_delta.
        let fit = FitConfig {
            lr_patience: 2,
            lr_factor: 0.5,
            min_lr: 0.0,
            min_delta: 1e9,
            warmup_epochs: 0,
            ..fit_with(50, 16, 5, 1e-3)
        };
        let mut mdn = Mdn::new(1, 1, &small_cfg(2, 1, 8, 1e-3), &mut rng);
        let rep = mdn.fit(&x, &y, &x, &y, &fit, &mut rng, |_, _, _| {});
        assert_eq!(rep.epochs_run, 6, "{rep:?}");
        assert!(rep.stopped_early);
        assert_eq!(rep.lr, vec![1e-3, 1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4]);
        // Without a schedule the rate stays and only patience stops.
        let constant = FitConfig {
            lr_patience: 0,
            ..fit
        };
        let rep = mdn.fit(&x, &y, &x, &y, &constant, &mut rng, |_, _, _| {});
        assert_eq!(rep.lr, vec![1e-3; 6]);
        // A floor on the rate: the second reduction would go below it, so it stops there.
        let floor = FitConfig {
            min_lr: 4e-4,
            ..fit
        };
        let rep = mdn.fit(&x, &y, &x, &y, &floor, &mut rng, |_, _, _| {});
        assert_eq!(rep.lr, vec![1e-3, 1e-3, 1e-3, 5e-4, 5e-4], "{rep:?}");
        assert!(rep.stopped_early);
    }

    #[test]
    fn duplicate_data_training_stays_finite() {
        // The scripted experts' situation: every state has only exact copies of two actions.
        let mut rng = StdRng::seed_from_u64(81);
        let count = 512;
        let states = [[-0.5f32, 0.0], [0.5, 0.0], [0.0, 0.5], [0.0, -0.5]];
        let mut x = DMatrix::<f32>::zeros(2, count);
        let mut y = DMatrix::<f32>::zeros(2, count);
        for j in 0..count {
            let s = states[j % 4];
            x[(0, j)] = s[0];
            x[(1, j)] = s[1];
            y[(0, j)] = if (j / 4) % 2 == 0 { 1.0 } else { -1.0 };
        }
        let fit = fit_with(250, 64, 1000, 1e-2);
        let mut mdn = Mdn::new(2, 2, &small_cfg(2, 2, 16, 1e-2), &mut rng);
        let rep = mdn.fit(&x, &y, &x, &y, &fit, &mut rng, |_, _, _| {});
        let nll = mdn.nll(&x, &y);
        eprintln!("duplicates: final nll {nll}, best {}", rep.best_test_nll);
        assert_eq!(rep.skipped_steps, 0, "non-finite steps during training");
        assert!(rep.train_nll.iter().all(|v| v.is_finite()));
        assert!(mdn.body.flat_params().iter().all(|v| v.is_finite()));
        assert!(nll.is_finite());
        // bounded below by the clamp (two equal point masses: + log 2) ...
        let bound = (2.0 * std::f64::consts::PI).ln() - 2.0 * LOG_DIAG_MAX;
        assert!(
            nll >= bound - 1e-6,
            "nll {nll} below the clamp's bound {bound}"
        );
        // ... and the test genuinely drove the variances towards collapse (a fit with unit
        // variances scores about +3; -2.5 needs standard deviations below ~0.1)
        assert!(
            nll < -2.5,
            "training did not concentrate on the duplicates (nll {nll})"
        );
        for s in &states {
            let a = mdn.sample(s, 5);
            assert!(a.iter().all(|v| v.is_finite()));
        }

        // Start inside the collapsed regime: means exactly on the two actions, diagonal logits
        // far beyond the clamp. Training must stay finite and at the clamp's bound.
        let o = pack(
            2,
            2,
            &[0.0, 0.0],
            &[vec![1.0, 0.0], vec![-1.0, 0.0]],
            &[vec![12.0, 12.0], vec![12.0, 12.0]],
            &[vec![0.0], vec![0.0]],
        );
        let mut collapsed = constant_mdn(2, 2, &o);
        let start = collapsed.nll(&x, &y);
        assert!((start - (bound + 2f64.ln())).abs() < 1e-4, "start {start}");
        let fit = fit_with(30, 64, 1000, 1e-2);
        let rep = collapsed.fit(&x, &y, &x, &y, &fit, &mut rng, |_, _, _| {});
        assert_eq!(rep.skipped_steps, 0);
        let end = collapsed.nll(&x, &y);
        assert!(end.is_finite() && end >= bound - 1e-6, "end {end}");
        assert!(collapsed.body.flat_params().iter().all(|v| v.is_finite()));
    }
}
