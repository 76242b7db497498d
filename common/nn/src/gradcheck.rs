//! What the finite-difference gradient tests of nn/ and mdn/ share (tests only).

use super::Mlp;
use nalgebra::DMatrix;

/// Relative error of an analytic gradient `a` against a numerical one `n`, with a floor of
/// 1e-3 on the denominator so that entries that are (nearly) zero are judged absolutely.
pub fn rel_err(a: f64, n: f64) -> f64 {
    (a - n).abs() / a.abs().max(n.abs()).max(1e-3)
}

/// Every entry of `analytic` within `tol` (relative, [`rel_err`]) of `numeric`, and not all ~0.
pub fn assert_grads_close(name: &str, analytic: &[f64], numeric: &[f64], tol: f64) {
    assert_eq!(analytic.len(), numeric.len());
    let mut worst = 0.0f64;
    for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
        let e = rel_err(a, n);
        assert!(
            e < tol,
            "{name}[{i}]: analytic {a} vs numeric {n} (rel err {e:e})"
        );
        worst = worst.max(e);
    }
    assert!(
        analytic.iter().any(|x| x.abs() > 1e-3),
        "{name}: gradients all ~0, check is vacuous"
    );
    eprintln!(
        "{name}: worst rel err {worst:e} over {} entries",
        analytic.len()
    );
}

/// Central differences of `f` at `p`.
pub fn numeric_grad(p: &[f64], h: f64, mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut q = p.to_vec();
    (0..p.len())
        .map(|i| {
            let orig = q[i];
            q[i] = orig + h;
            let fp = f(&q);
            q[i] = orig - h;
            let fm = f(&q);
            q[i] = orig;
            (fp - fm) / (2.0 * h)
        })
        .collect()
}

/// Asserts that every hidden (ReLU) pre-activation of `mlp` on `x` is more than 1e-3 from 0,
/// so that central differences with step 1e-5 never cross a kink (a change of seed cannot make
/// a check silently flaky).
pub fn assert_kink_free(mlp: &Mlp<f64>, x: &DMatrix<f64>) {
    let mut a = x.clone();
    let mut margin = f64::INFINITY;
    for layer in &mlp.layers[..mlp.layers.len() - 1] {
        let z = layer.forward(&a);
        margin = margin.min(z.iter().fold(f64::INFINITY, |m, v| m.min(v.abs())));
        a = z.map(|v| v.max(0.0));
    }
    assert!(
        margin > 1e-3,
        "test setup: a ReLU pre-activation is within {margin} of its kink"
    );
}
