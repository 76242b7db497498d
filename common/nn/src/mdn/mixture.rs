//! The mixture maths of one network output column: the NLL and its gradient, the density,
//! the decoded mixture and one draw (the layout and the clamp: common/nn/src/mdn/mod.rs).

use crate::{Mlp, Scalar};
use nalgebra::DMatrix;
use rand::rngs::StdRng;
use rand::Rng;
use rand_distr::StandardNormal;

use super::*;

/// Lower bound of the diagonal log-entries of `A` (before `exp`).
pub const LOG_DIAG_MIN: f64 = -7.0;
/// Upper bound of the diagonal log-entries of `A` (before `exp`).
pub const LOG_DIAG_MAX: f64 = 7.0;

/// Network outputs per component for an `n`-dimensional action: `1 + 2n + n(n-1)/2`.
pub fn params_per_component(n: usize) -> usize {
    1 + 2 * n + n * n.saturating_sub(1) / 2
}

/// Total network outputs for `k` components over `R^n`.
pub fn output_dim(k: usize, n: usize) -> usize {
    k * params_per_component(n)
}

/// Position of the entry `(i, j)`, `i < j`, of `A` in the off-diagonal block (row by row).
#[inline]
pub fn offdiag_index(i: usize, j: usize, n: usize) -> usize {
    debug_assert!(i < j && j < n);
    i * n - i * (i + 1) / 2 + (j - i - 1)
}

#[inline]
pub(super) fn c<T: Scalar>(x: f64) -> T {
    T::of_f64(x)
}

#[inline]
pub(super) fn clamp_diag<T: Scalar>(d: T) -> T {
    let lo: T = c(LOG_DIAG_MIN);
    let hi: T = c(LOG_DIAG_MAX);
    if d < lo {
        lo
    } else if d > hi {
        hi
    } else {
        d
    }
}

#[inline]
pub(super) fn in_clamp_range<T: Scalar>(d: T) -> bool {
    d >= c(LOG_DIAG_MIN) && d <= c(LOG_DIAG_MAX)
}

/// Scratch space for one column.
pub(super) struct Work<T> {
    logq: Vec<T>,
    r: Vec<T>,
    u: Vec<T>,
}

impl<T: Scalar> Work<T> {
    pub(super) fn new(k: usize, n: usize) -> Self {
        Work {
            logq: vec![T::zero(); k],
            r: vec![T::zero(); k * n],
            u: vec![T::zero(); k * n],
        }
    }
}

/// NLL of one sample `y` under the mixture given by one output column `o`; if `grad` is given,
/// writes `scale * dNLL/do` into it.
pub(super) fn column_nll<T: Scalar>(
    o: &[T],
    y: &[T],
    k: usize,
    n: usize,
    w: &mut Work<T>,
    grad: Option<(&mut [T], T)>,
) -> T {
    let p = params_per_component(n);
    debug_assert_eq!(o.len(), k * p);
    debug_assert_eq!(y.len(), n);
    // log-softmax of the logits
    let mut lmax = o[0];
    for ci in 1..k {
        if o[ci * p] > lmax {
            lmax = o[ci * p];
        }
    }
    let mut s = T::zero();
    for ci in 0..k {
        s += (o[ci * p] - lmax).exp();
    }
    let lse_l = lmax + s.ln();
    let const_term: T = c(-0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln());
    let half: T = c(0.5);
    for ci in 0..k {
        let b = &o[ci * p..(ci + 1) * p];
        let (mu, dl, off) = (&b[1..1 + n], &b[1 + n..1 + 2 * n], &b[1 + 2 * n..]);
        let r = &mut w.r[ci * n..(ci + 1) * n];
        let u = &mut w.u[ci * n..(ci + 1) * n];
        for i in 0..n {
            r[i] = y[i] - mu[i];
        }
        let mut sum_log_diag = T::zero();
        let mut sq = T::zero();
        for i in 0..n {
            let d = clamp_diag(dl[i]);
            sum_log_diag += d;
            let mut ui = d.exp() * r[i];
            for j in i + 1..n {
                ui += off[offdiag_index(i, j, n)] * r[j];
            }
            u[i] = ui;
            sq += ui * ui;
        }
        w.logq[ci] = (b[0] - lse_l) + const_term + sum_log_diag - half * sq;
    }
    let mut qmax = w.logq[0];
    for &q in &w.logq[1..] {
        if q > qmax {
            qmax = q;
        }
    }
    let mut sq = T::zero();
    for &q in &w.logq {
        sq += (q - qmax).exp();
    }
    let logp = qmax + sq.ln();

    if let Some((g, scale)) = grad {
        debug_assert_eq!(g.len(), k * p);
        for ci in 0..k {
            let b = &o[ci * p..(ci + 1) * p];
            let (dl, off) = (&b[1 + n..1 + 2 * n], &b[1 + 2 * n..]);
            let r = &w.r[ci * n..(ci + 1) * n];
            let u = &w.u[ci * n..(ci + 1) * n];
            let gamma = (w.logq[ci] - logp).exp(); // responsibility
            let pi = (b[0] - lse_l).exp();
            let gb = &mut g[ci * p..(ci + 1) * p];
            let sg = scale * gamma;
            gb[0] = scale * (pi - gamma);
            for i in 0..n {
                let aii = clamp_diag(dl[i]).exp();
                // (Aᵀ u)_i = A_ii u_i + Σ_{j<i} A_ji u_j
                let mut atu = aii * u[i];
                for j in 0..i {
                    atu += off[offdiag_index(j, i, n)] * u[j];
                }
                gb[1 + i] = -sg * atu;
                gb[1 + n + i] = if in_clamp_range(dl[i]) {
                    -sg * (T::one() - u[i] * r[i] * aii)
                } else {
                    T::zero()
                };
                for j in i + 1..n {
                    gb[1 + 2 * n + offdiag_index(i, j, n)] = sg * u[i] * r[j];
                }
            }
        }
    }
    -logp
}

pub(super) fn check_shapes<T: Scalar>(outputs: &DMatrix<T>, y: &DMatrix<T>, k: usize, n: usize) {
    assert!(k >= 1 && n >= 1, "need k >= 1 and n >= 1");
    assert_eq!(
        outputs.nrows(),
        output_dim(k, n),
        "outputs rows != K * (1 + 2n + n(n-1)/2)"
    );
    assert_eq!(y.nrows(), n, "y rows != n");
    assert_eq!(
        outputs.ncols(),
        y.ncols(),
        "outputs and y batch sizes differ"
    );
}

/// Mean NLL over the batch of a K-component mixture over `R^n` given the network outputs
/// (`(K*P, batch)`, layout in the module doc) and the targets `y` (`(n, batch)`), and its
/// gradient w.r.t. every output (same shape as `outputs`).
pub fn mixture_nll_and_grad<T: Scalar>(
    outputs: &DMatrix<T>,
    y: &DMatrix<T>,
    k: usize,
    n: usize,
) -> (T, DMatrix<T>) {
    check_shapes(outputs, y, k, n);
    let batch = y.ncols();
    let mut g = DMatrix::<T>::zeros(outputs.nrows(), batch);
    if batch == 0 {
        return (T::zero(), g);
    }
    let scale = T::one() / c::<T>(batch as f64);
    let mut w = Work::new(k, n);
    let mut total = T::zero();
    let p = output_dim(k, n);
    for ((o, yc), gc) in outputs
        .as_slice()
        .chunks_exact(p)
        .zip(y.as_slice().chunks_exact(n))
        .zip(g.as_mut_slice().chunks_exact_mut(p))
    {
        total += column_nll(o, yc, k, n, &mut w, Some((gc, scale)));
    }
    (total * scale, g)
}

/// Mean NLL over the batch (no gradient).
pub fn mixture_nll<T: Scalar>(outputs: &DMatrix<T>, y: &DMatrix<T>, k: usize, n: usize) -> T {
    check_shapes(outputs, y, k, n);
    let batch = y.ncols();
    if batch == 0 {
        return T::zero();
    }
    let mut w = Work::new(k, n);
    let mut total = T::zero();
    let p = output_dim(k, n);
    for (o, yc) in outputs
        .as_slice()
        .chunks_exact(p)
        .zip(y.as_slice().chunks_exact(n))
    {
        total += column_nll(o, yc, k, n, &mut w, None);
    }
    total / c::<T>(batch as f64)
}

/// `log p(y)` for one output column (`K*P` values) and one target (`n` values).
pub fn mixture_log_density<T: Scalar>(output: &[T], y: &[T], k: usize, n: usize) -> T {
    assert_eq!(output.len(), output_dim(k, n));
    assert_eq!(y.len(), n);
    -column_nll(output, y, k, n, &mut Work::new(k, n), None)
}

/// Decodes one output column into `(weights, means, A factors)` (in f64).
pub fn decode_mixture(
    output: &[f64],
    k: usize,
    n: usize,
) -> (Vec<f64>, Vec<Vec<f64>>, Vec<DMatrix<f64>>) {
    let p = params_per_component(n);
    assert_eq!(output.len(), k * p);
    let lmax = (0..k)
        .map(|ci| output[ci * p])
        .fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = (0..k).map(|ci| (output[ci * p] - lmax).exp()).collect();
    let s: f64 = e.iter().sum();
    let weights = e.iter().map(|v| v / s).collect();
    let mut means = Vec::with_capacity(k);
    let mut factors = Vec::with_capacity(k);
    for ci in 0..k {
        let b = &output[ci * p..(ci + 1) * p];
        means.push(b[1..1 + n].to_vec());
        let mut a = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            a[(i, i)] = clamp_diag(b[1 + n + i]).exp();
            for j in i + 1..n {
                a[(i, j)] = b[1 + 2 * n + offdiag_index(i, j, n)];
            }
        }
        factors.push(a);
    }
    (weights, means, factors)
}

/// One draw from the mixture in `output` (one network output column, widened to f64 element by
/// element): one uniform picks the component, then `n` standard normals into `z` (length `n`,
/// scratch, so that a batch allocates nothing per sample); always consumes exactly `1 + n`
/// variates.
pub(super) fn draw(
    output: &[f32],
    k: usize,
    n: usize,
    rng: &mut StdRng,
    z: &mut [f64],
    out: &mut [f32],
) {
    let p = params_per_component(n);
    let o = |i: usize| output[i] as f64;
    let lmax = (0..k).map(|ci| o(ci * p)).fold(f64::NEG_INFINITY, f64::max);
    let total: f64 = (0..k).map(|ci| (o(ci * p) - lmax).exp()).sum();
    let u: f64 = rng.random::<f64>() * total;
    let mut acc = 0.0;
    let mut comp = k - 1;
    for ci in 0..k {
        acc += (o(ci * p) - lmax).exp();
        if u < acc {
            comp = ci;
            break;
        }
    }
    let b = comp * p;
    for v in z.iter_mut() {
        *v = rng.sample::<f64, _>(StandardNormal);
    }
    // back substitution: A v' = z, in place (z holds z, then the solution)
    for i in (0..n).rev() {
        let mut s = z[i];
        for (j, zj) in z.iter().enumerate().skip(i + 1) {
            s -= o(b + 1 + 2 * n + offdiag_index(i, j, n)) * zj;
        }
        z[i] = s / clamp_diag(o(b + 1 + n + i)).exp();
    }
    for i in 0..n {
        out[i] = (o(b + 1 + i) + z[i]) as f32;
    }
}

/// Reusable buffers of [`Mdn::sample_batch_into`].
#[derive(Clone, Debug, Default)]
pub struct SampleWorkspace {
    pub(super) net: colwise::Workspace,
    pub(super) z: Vec<f64>,
}

/// Mean NLL and its gradient w.r.t. the body's parameters (flat order), generic so that the
/// gradient checks run in f64.
pub fn body_nll_and_grad<T: Scalar>(
    body: &Mlp<T>,
    x: &DMatrix<T>,
    y: &DMatrix<T>,
    k: usize,
    n: usize,
) -> (T, Vec<T>) {
    let tape = body.forward(x);
    let (nll, g) = mixture_nll_and_grad(tape.output(), y, k, n);
    let (grads, _) = body.backward(&tape, &g);
    (nll, grads)
}
