//! Hand-written dense networks: [`Linear`] layers, the [`Mlp`] with a forward tape and exact
//! backpropagation, and the [`Adam`] optimiser on flat parameter vectors.
//!
//! Conventions:
//! - a batch is a column-major `DMatrix<T>` of shape `(features, batch)`, one sample per column;
//! - the flat parameter order (used by [`Mlp::flat_params`], [`Mlp::backward`], [`Adam`] and the
//!   policy messages) is, for each layer in turn, `w` in nalgebra's column-major storage order
//!   (shape `(out, in)`), then `b`;
//! - training runs in `f32`; gradient checks cast a model to `f64` with [`Mlp::cast`].
//!
//! Matrix products go through nalgebra's `gemm`, which hands dynamic `f32`/`f64` products larger
//! than 5x5 to `matrixmultiply`. Transposed operands are passed as strided views (no copies).
//! The one exception is [`Mlp::predict_colwise`], a plain loop whose result for a column is
//! bitwise independent of the batch it is computed in (used by the MDN sampler).

use anyhow::{bail, ensure, Result};
use nalgebra::{DMatrix, DVector};
use rand::Rng;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The real scalar types the networks run in (`f32` for training, `f64` for gradient checks).
pub trait Scalar:
    nalgebra::RealField + Copy + Default + Send + Sync + Serialize + for<'de> Deserialize<'de> + 'static
{
    /// Lossless widening to f64 (used for casts and reporting).
    fn as_f64(self) -> f64;
    /// Conversion from f64 (rounding for f32).
    fn of_f64(x: f64) -> Self;
}

impl Scalar for f32 {
    #[inline]
    fn as_f64(self) -> f64 {
        self as f64
    }
    #[inline]
    fn of_f64(x: f64) -> Self {
        x as f32
    }
}

impl Scalar for f64 {
    #[inline]
    fn as_f64(self) -> f64 {
        self
    }
    #[inline]
    fn of_f64(x: f64) -> Self {
        x
    }
}

#[inline]
fn c<T: Scalar>(x: f64) -> T {
    T::of_f64(x)
}

/// What happens to each element of a product as it is stored (fusing the passes that would
/// otherwise re-read the output).
#[derive(Clone, Copy)]
enum Epi<'a, T> {
    /// The plain product.
    None,
    /// Accumulation starts from `bias[i]` (so each element is `b_i + Σ_k ...` summed in `k`
    /// order), then the activation is applied.
    BiasAct(&'a [T], Activation),
    /// The product times the activation's derivative, expressed through the activation's
    /// output `a` (same `(m, n)` layout as the output): backprop through a hidden layer.
    Deriv(&'a [T], Activation),
}

/// Applies `epi` to a finished product (used by the kernels that do not fuse it).
fn apply_epi<T: Scalar>(out: &mut [T], m: usize, epi: Epi<'_, T>) {
    match epi {
        Epi::None => {}
        Epi::BiasAct(b, act) => {
            if m > 0 {
                for col in out.chunks_exact_mut(m) {
                    for (o, &bi) in col.iter_mut().zip(b) {
                        *o += bi;
                    }
                }
            }
            act.apply_in_place(out);
        }
        Epi::Deriv(a, act) => act.backprop_in_place(out, a),
    }
}

/// The core kernel: `out (m×n) = A (m×p) * B (p×n)` with `A` column-major contiguous and
/// `B[k, j] = b[k * rs + j * cs]`, computed as axpy over `A`'s columns. Every output element is
/// a single accumulation chain `start; += A[i,k] B[k,j]` for `k = 0, 1, ..., p-1` (start 0 or
/// the bias), so its value depends only on row `i` of `A` and column `j` of `B`: not on `n`, on
/// the column's position, or on how columns are blocked (the MDN sampler relies on this).
/// On x86-64 with AVX-512 the f32 case runs a register-blocked kernel with fused multiply-adds
/// (one rounding per step); elsewhere a portable loop with separate multiply and add.
#[allow(clippy::too_many_arguments)]
fn axpy_gemm<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    p: usize,
    a: &[T],
    b: &[T],
    rs: usize,
    cs: usize,
    epi: Epi<'_, T>,
) {
    assert_eq!(out.len(), m * n, "axpy_gemm: output size");
    assert!(a.len() >= m * p, "axpy_gemm: A too short");
    if n > 0 && p > 0 {
        assert!(
            (p - 1) * rs + (n - 1) * cs < b.len(),
            "axpy_gemm: B too short"
        );
    }
    match epi {
        Epi::BiasAct(bias, _) => assert_eq!(bias.len(), m, "axpy_gemm: bias length"),
        Epi::Deriv(d, _) => assert_eq!(d.len(), m * n, "axpy_gemm: derivative length"),
        Epi::None => {}
    }
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        use std::any::TypeId;
        if TypeId::of::<T>() == TypeId::of::<f32>() && x86::has_avx512() {
            // SAFETY: T is f32 (checked above), so the casts are identities; the bounds were
            // asserted above and the CPU supports AVX-512F.
            unsafe {
                let cast = |s: &[T]| std::slice::from_raw_parts(s.as_ptr() as *const f32, s.len());
                let (bias, deriv, act, mode) = match epi {
                    Epi::None => (
                        std::ptr::null(),
                        std::ptr::null(),
                        Activation::Identity,
                        0u8,
                    ),
                    Epi::BiasAct(bs, act) => (cast(bs).as_ptr(), std::ptr::null(), act, 1),
                    Epi::Deriv(d, act) => (std::ptr::null(), cast(d).as_ptr(), act, 2),
                };
                let k = x86::Gemm {
                    out: out.as_mut_ptr() as *mut f32,
                    m,
                    n,
                    p,
                    a: a.as_ptr() as *const f32,
                    b: b.as_ptr() as *const f32,
                    rs,
                    cs,
                    bias,
                    deriv,
                    act,
                    mode,
                };
                x86::gemm_avx512(&k);
                if mode == 1 && act == Activation::Tanh {
                    Activation::Tanh.apply_in_place(out);
                }
            }
            return;
        }
    }
    axpy_gemm_portable(out, m, n, p, a, b, rs, cs, epi);
}

#[allow(clippy::too_many_arguments)]
fn axpy_gemm_portable<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    p: usize,
    a: &[T],
    b: &[T],
    rs: usize,
    cs: usize,
    epi: Epi<'_, T>,
) {
    for j in 0..n {
        let oc = &mut out[j * m..(j + 1) * m];
        match epi {
            Epi::BiasAct(bias, _) => oc.copy_from_slice(bias),
            _ => oc.iter_mut().for_each(|v| *v = T::zero()),
        }
        for k in 0..p {
            let bkj = b[k * rs + j * cs];
            for (o, &x) in oc.iter_mut().zip(&a[k * m..(k + 1) * m]) {
                *o += x * bkj;
            }
        }
        match epi {
            Epi::None => {}
            Epi::BiasAct(_, act) => act.apply_in_place(oc),
            Epi::Deriv(d, act) => act.backprop_in_place(oc, &d[j * m..(j + 1) * m]),
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Activation;
    use std::arch::x86_64::*;
    use std::sync::atomic::{AtomicU8, Ordering};

    static AVX512: AtomicU8 = AtomicU8::new(0);

    /// Whether the CPU has AVX-512F (detected once). `MDN_PRIORS_NO_AVX512=1` forces the
    /// portable kernels (for testing them on an AVX-512 machine).
    #[inline]
    pub(super) fn has_avx512() -> bool {
        match AVX512.load(Ordering::Relaxed) {
            1 => true,
            2 => false,
            _ => {
                let yes = std::is_x86_feature_detected!("avx512f")
                    && std::env::var_os("MDN_PRIORS_NO_AVX512").is_none();
                AVX512.store(if yes { 1 } else { 2 }, Ordering::Relaxed);
                yes
            }
        }
    }

    pub(super) struct Gemm {
        pub out: *mut f32,
        pub m: usize,
        pub n: usize,
        pub p: usize,
        pub a: *const f32,
        pub b: *const f32,
        pub rs: usize,
        pub cs: usize,
        /// mode 1: accumulation start values (length m)
        pub bias: *const f32,
        /// mode 2: activation outputs (m×n)
        pub deriv: *const f32,
        pub act: Activation,
        /// 0 plain, 1 bias + activation (tanh applied by the caller), 2 derivative
        pub mode: u8,
    }

    /// # Safety
    /// AVX-512F available; the pointers valid for the sizes in `g`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm_avx512(g: &Gemm) {
        let mut i0 = 0;
        while i0 < g.m {
            let rows = (g.m - i0).min(64);
            let rem = rows % 16;
            let last: __mmask16 = if rem == 0 { 0xFFFF } else { (1u16 << rem) - 1 };
            match rows.div_ceil(16) {
                4 => panel::<4, 6>(g, i0, last),
                3 => panel::<3, 8>(g, i0, last),
                2 => panel::<2, 12>(g, i0, last),
                _ => panel::<1, 16>(g, i0, last),
            }
            i0 += rows;
        }
    }

    #[inline(always)]
    unsafe fn panel<const R: usize, const NR: usize>(g: &Gemm, i0: usize, last: __mmask16) {
        let mut j0 = 0;
        while j0 + NR <= g.n {
            block::<R, NR>(g, i0, j0, last);
            j0 += NR;
        }
        while j0 + 4 <= g.n {
            block::<R, 4>(g, i0, j0, last);
            j0 += 4;
        }
        while j0 < g.n {
            block::<R, 1>(g, i0, j0, last);
            j0 += 1;
        }
    }

    #[inline(always)]
    unsafe fn mask_of<const R: usize>(r: usize, last: __mmask16) -> __mmask16 {
        if r + 1 == R {
            last
        } else {
            0xFFFF
        }
    }

    #[inline(always)]
    #[allow(clippy::needless_range_loop)]
    unsafe fn block<const R: usize, const NR: usize>(
        g: &Gemm,
        i0: usize,
        j0: usize,
        last: __mmask16,
    ) {
        let zero = _mm512_setzero_ps();
        let mut acc = [[zero; NR]; R];
        if g.mode == 1 {
            for (r, accr) in acc.iter_mut().enumerate() {
                let bv = _mm512_maskz_loadu_ps(mask_of::<R>(r, last), g.bias.add(i0 + 16 * r));
                for v in accr.iter_mut() {
                    *v = bv;
                }
            }
        }
        let mut ap = g.a.add(i0);
        let mut bp = g.b.add(j0 * g.cs);
        for _ in 0..g.p {
            let mut av = [zero; R];
            for (r, v) in av.iter_mut().enumerate() {
                *v = _mm512_maskz_loadu_ps(mask_of::<R>(r, last), ap.add(16 * r));
            }
            for jj in 0..NR {
                let bv = _mm512_set1_ps(*bp.add(jj * g.cs));
                for r in 0..R {
                    acc[r][jj] = _mm512_fmadd_ps(av[r], bv, acc[r][jj]);
                }
            }
            ap = ap.add(g.m);
            bp = bp.add(g.rs);
        }
        let one = _mm512_set1_ps(1.0);
        for (r, accr) in acc.iter().enumerate() {
            let mk = mask_of::<R>(r, last);
            for (jj, &v0) in accr.iter().enumerate() {
                let off = i0 + 16 * r + (j0 + jj) * g.m;
                let mut v = v0;
                match (g.mode, g.act) {
                    (1, Activation::Relu) => v = _mm512_max_ps(v, zero),
                    (2, Activation::Relu) => {
                        let a = _mm512_maskz_loadu_ps(mk, g.deriv.add(off));
                        v = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, zero), v);
                    }
                    (2, Activation::Tanh) => {
                        let a = _mm512_maskz_loadu_ps(mk, g.deriv.add(off));
                        v = _mm512_mul_ps(v, _mm512_sub_ps(one, _mm512_mul_ps(a, a)));
                    }
                    _ => {}
                }
                _mm512_mask_storeu_ps(g.out.add(off), mk, v);
            }
        }
    }

    /// `p -= step * m / (sqrt(v) * isb + eps)` with the moment updates, 16 lanes at a time;
    /// element-wise IEEE operations in the same order as the scalar loop (bitwise identical).
    ///
    /// # Safety
    /// AVX-512F available.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn adam_avx512(
        k: [f32; 7],
        p: &mut [f32],
        gr: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) {
        let [b1, b2, omb1, omb2, step, isb, eps] = k.map(|x| _mm512_set1_ps(x));
        let n = p.len();
        assert!(gr.len() == n && m.len() == n && v.len() == n);
        let mut i = 0;
        while i < n {
            let mk: __mmask16 = if n - i >= 16 {
                0xFFFF
            } else {
                (1u16 << (n - i)) - 1
            };
            let g = _mm512_maskz_loadu_ps(mk, gr.as_ptr().add(i));
            let mm = _mm512_maskz_loadu_ps(mk, m.as_ptr().add(i));
            let vv = _mm512_maskz_loadu_ps(mk, v.as_ptr().add(i));
            let pp = _mm512_maskz_loadu_ps(mk, p.as_ptr().add(i));
            let mm = _mm512_add_ps(_mm512_mul_ps(b1, mm), _mm512_mul_ps(omb1, g));
            let vv = _mm512_add_ps(
                _mm512_mul_ps(b2, vv),
                _mm512_mul_ps(_mm512_mul_ps(omb2, g), g),
            );
            // flush subnormal moments to zero, as `super::flush` (NaN kept: unordered compare)
            let minp = _mm512_set1_ps(f32::MIN_POSITIVE);
            let mm = _mm512_maskz_mov_ps(
                _mm512_cmp_ps_mask::<_CMP_NLT_UQ>(_mm512_abs_ps(mm), minp),
                mm,
            );
            let vv = _mm512_maskz_mov_ps(
                _mm512_cmp_ps_mask::<_CMP_NLT_UQ>(_mm512_abs_ps(vv), minp),
                vv,
            );
            let den = _mm512_add_ps(_mm512_mul_ps(_mm512_sqrt_ps(vv), isb), eps);
            let pp = _mm512_sub_ps(pp, _mm512_div_ps(_mm512_mul_ps(step, mm), den));
            _mm512_mask_storeu_ps(m.as_mut_ptr().add(i), mk, mm);
            _mm512_mask_storeu_ps(v.as_mut_ptr().add(i), mk, vv);
            _mm512_mask_storeu_ps(p.as_mut_ptr().add(i), mk, pp);
            i += 16;
        }
    }
}

/// Rows below which the axpy form's inner loop is too short to be efficient.
const SHORT: usize = 8;

/// Dot product with 8 independent accumulators (vectorisable; fixed summation order).
#[inline]
fn dot<T: Scalar>(a: &[T], b: &[T]) -> T {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [T::zero(); 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = T::zero();
    for (&x, &y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// `out (m×n) = at (p×m)ᵀ * b (p×n)` as contiguous dot products (inner loop over p).
fn small_tn_dot<T: Scalar>(out: &mut [T], m: usize, n: usize, p: usize, at: &[T], b: &[T]) {
    for j in 0..n {
        let bc = &b[j * p..(j + 1) * p];
        for i in 0..m {
            out[i + j * m] = dot(&at[i * p..(i + 1) * p], bc);
        }
    }
}

/// Column-major transpose of `a` (`r×c`) into `out` (`c×r`), in 8×8 tiles.
fn transpose_into<T: Scalar>(a: &[T], r: usize, c: usize, out: &mut Vec<T>) {
    assert!(a.len() >= r * c);
    out.clear();
    out.resize(r * c, T::zero());
    const BS: usize = 8;
    let o = out.as_mut_slice();
    let (rf, cf) = (r - r % BS, c - c % BS);
    for j0 in (0..cf).step_by(BS) {
        for i0 in (0..rf).step_by(BS) {
            let mut t = [[T::zero(); BS]; BS];
            for (jj, tj) in t.iter_mut().enumerate() {
                tj.copy_from_slice(&a[i0 + (j0 + jj) * r..i0 + (j0 + jj) * r + BS]);
            }
            for ii in 0..BS {
                let dst = &mut o[j0 + (i0 + ii) * c..j0 + (i0 + ii) * c + BS];
                for (jj, d) in dst.iter_mut().enumerate() {
                    *d = t[jj][ii];
                }
            }
        }
    }
    // ragged edges
    for j in 0..c {
        let i_start = if j < cf { rf } else { 0 };
        for i in i_start..r {
            o[j + i * c] = a[i + j * r];
        }
    }
}

/// `out = a * b` (all column-major, contiguous), with the epilogue fused where possible.
fn gemm_nn<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    a: &DMatrix<T>,
    b: &DMatrix<T>,
    epi: Epi<'_, T>,
) {
    assert_eq!(out.len(), m * n);
    let p = a.ncols();
    assert_eq!(
        (a.nrows(), b.nrows(), b.ncols()),
        (m, p, n),
        "gemm_nn: shape mismatch"
    );
    if m >= SHORT || p < SHORT {
        axpy_gemm(out, m, n, p, a.as_slice(), b.as_slice(), 1, p, epi);
    } else {
        // few long rows: dot products of the rows of `a` (transposed, small) with `b`'s columns
        let mut at = Vec::new();
        transpose_into(a.as_slice(), m, p, &mut at);
        small_tn_dot(out, m, n, p, &at, b.as_slice());
        apply_epi(out, m, epi);
    }
}

/// `out = a * bᵀ` (`a` is `m×p`, `b` is `n×p`).
fn gemm_nt<T: Scalar>(out: &mut [T], m: usize, n: usize, a: &DMatrix<T>, b: &DMatrix<T>) {
    assert_eq!(out.len(), m * n);
    let p = a.ncols();
    assert_eq!(
        (a.nrows(), b.nrows(), b.ncols()),
        (m, n, p),
        "gemm_nt: shape mismatch"
    );
    if m >= SHORT || n < SHORT {
        // B[k, j] = b[j, k]
        axpy_gemm(out, m, n, p, a.as_slice(), b.as_slice(), n, 1, Epi::None);
    } else if m == 1 {
        // outᵀ (n×1) = b * aᵀ has the same layout
        axpy_gemm(out, n, 1, p, b.as_slice(), a.as_slice(), 1, 1, Epi::None);
    } else {
        let mut t = vec![T::zero(); m * n];
        axpy_gemm(&mut t, n, m, p, b.as_slice(), a.as_slice(), m, 1, Epi::None);
        for j in 0..n {
            for i in 0..m {
                out[i + j * m] = t[j + i * n];
            }
        }
    }
}

/// `out = aᵀ * b` (`a` is `p×m`), with the epilogue fused where possible.
fn gemm_tn<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    a: &DMatrix<T>,
    b: &DMatrix<T>,
    epi: Epi<'_, T>,
) {
    assert_eq!(out.len(), m * n);
    let p = a.nrows();
    assert_eq!(
        (a.ncols(), b.nrows(), b.ncols()),
        (m, p, n),
        "gemm_tn: shape mismatch"
    );
    if m >= SHORT && p > 1 {
        let mut at = Vec::new();
        transpose_into(a.as_slice(), p, m, &mut at);
        axpy_gemm(out, m, n, p, &at, b.as_slice(), 1, p, epi);
    } else if m >= SHORT {
        // p == 1: aᵀ is a's own storage
        axpy_gemm(out, m, n, p, a.as_slice(), b.as_slice(), 1, p, epi);
    } else {
        small_tn_dot(out, m, n, p, a.as_slice(), b.as_slice());
        apply_epi(out, m, epi);
    }
}

/// Element-wise activation function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activation {
    Identity,
    Relu,
    Tanh,
}

impl Activation {
    fn code(self) -> u8 {
        match self {
            Activation::Identity => 0,
            Activation::Relu => 1,
            Activation::Tanh => 2,
        }
    }

    #[inline]
    fn apply_in_place<T: Scalar>(self, v: &mut [T]) {
        match self {
            Activation::Identity => {}
            Activation::Relu => {
                // unconditional store of a select: vectorises (a branch per element does not)
                let z = T::zero();
                for x in v {
                    *x = if *x > z { *x } else { z };
                }
            }
            Activation::Tanh => {
                for x in v {
                    *x = x.tanh();
                }
            }
        }
    }

    /// Multiplies `g` by the derivative, expressed through the activation's output `a`
    /// (ReLU: 1 where `a > 0`, else 0 — the subgradient at exactly 0 is taken as 0; tanh: 1 - a²).
    #[inline]
    fn backprop_in_place<T: Scalar>(self, g: &mut [T], a: &[T]) {
        debug_assert_eq!(g.len(), a.len());
        match self {
            Activation::Identity => {}
            Activation::Relu => {
                let z = T::zero();
                for (gi, &ai) in g.iter_mut().zip(a) {
                    *gi = if ai > z { *gi } else { z };
                }
            }
            Activation::Tanh => {
                for (gi, &ai) in g.iter_mut().zip(a) {
                    *gi *= T::one() - ai * ai;
                }
            }
        }
    }
}

/// A dense affine layer `y = w x + b`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "")]
pub struct Linear<T: Scalar> {
    /// Weights, shape `(out, in)`.
    #[serde(with = "serde_dmatrix")]
    pub w: DMatrix<T>,
    /// Bias, length `out`.
    #[serde(with = "serde_dvector")]
    pub b: DVector<T>,
}

impl<T: Scalar> Linear<T> {
    /// A layer with all weights and biases zero.
    pub fn new(inputs: usize, outputs: usize) -> Self {
        Linear {
            w: DMatrix::zeros(outputs, inputs),
            b: DVector::zeros(outputs),
        }
    }

    pub fn inputs(&self) -> usize {
        self.w.ncols()
    }

    pub fn outputs(&self) -> usize {
        self.w.nrows()
    }

    pub fn num_params(&self) -> usize {
        self.w.len() + self.b.len()
    }

    /// Draws every weight and bias from `U(-bound, bound)`.
    pub fn init_uniform(&mut self, bound: f64, rng: &mut impl Rng) {
        for x in self.w.iter_mut().chain(self.b.iter_mut()) {
            *x = c(rng.random_range(-bound..=bound));
        }
    }

    /// Writes `w x + b` into `out` (shape `(out, batch)`, resized if needed).
    pub fn forward_into(&self, x: &DMatrix<T>, out: &mut DMatrix<T>) {
        self.forward_act_into(x, out, Activation::Identity);
    }

    /// `act(w x + b)` into `out`, bias and activation fused into the product's store.
    fn forward_act_into(&self, x: &DMatrix<T>, out: &mut DMatrix<T>, act: Activation) {
        assert_eq!(
            x.nrows(),
            self.inputs(),
            "Linear::forward: input rows != layer inputs"
        );
        let batch = x.ncols();
        if out.shape() != (self.outputs(), batch) {
            *out = DMatrix::zeros(self.outputs(), batch);
        }
        let (m, n) = out.shape();
        gemm_nn(
            out.as_mut_slice(),
            m,
            n,
            &self.w,
            x,
            Epi::BiasAct(self.b.as_slice(), act),
        );
    }

    /// `w x + b`, shape `(out, batch)`.
    pub fn forward(&self, x: &DMatrix<T>) -> DMatrix<T> {
        let mut out = DMatrix::zeros(self.outputs(), x.ncols());
        self.forward_into(x, &mut out);
        out
    }

    /// Gradients of a scalar loss given `grad_out = dL/dy` (shape `(out, batch)`):
    /// returns `(dL/dx (in, batch), dL/dw (out, in), dL/db (out))`.
    pub fn backward(
        &self,
        x: &DMatrix<T>,
        grad_out: &DMatrix<T>,
    ) -> (DMatrix<T>, DMatrix<T>, DVector<T>) {
        assert_eq!(grad_out.nrows(), self.outputs());
        assert_eq!(grad_out.ncols(), x.ncols());
        let mut dw = DMatrix::zeros(self.outputs(), self.inputs());
        gemm_nt(
            dw.as_mut_slice(),
            self.outputs(),
            self.inputs(),
            grad_out,
            x,
        );
        let mut db = DVector::zeros(self.outputs());
        row_sums_into(grad_out, db.as_mut_slice());
        let mut gx = DMatrix::zeros(self.inputs(), x.ncols());
        gemm_tn(
            gx.as_mut_slice(),
            self.inputs(),
            x.ncols(),
            &self.w,
            grad_out,
            Epi::None,
        );
        (gx, dw, db)
    }
}

/// `out[i] = sum_j g[i, j]`.
#[inline]
fn row_sums_into<T: Scalar>(g: &DMatrix<T>, out: &mut [T]) {
    debug_assert_eq!(out.len(), g.nrows());
    out.iter_mut().for_each(|o| *o = T::zero());
    if out.is_empty() {
        return;
    }
    for col in g.as_slice().chunks_exact(out.len()) {
        for (o, &v) in out.iter_mut().zip(col) {
            *o += v;
        }
    }
}

/// A multilayer perceptron: `hidden` after every layer but the last, `output` after the last.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp<T: Scalar> {
    pub layers: Vec<Linear<T>>,
    pub hidden: Activation,
    pub output: Activation,
}

/// The activations of one forward pass: `acts[0]` is the input, `acts[l+1]` the output of layer
/// `l` after its activation. Reusable across calls with [`Mlp::forward_into`].
#[derive(Clone, Debug, Default)]
pub struct MlpTape<T: Scalar> {
    acts: Vec<DMatrix<T>>,
}

impl<T: Scalar> MlpTape<T> {
    pub fn new() -> Self {
        MlpTape { acts: Vec::new() }
    }

    /// The network's output, shape `(out, batch)`.
    pub fn output(&self) -> &DMatrix<T> {
        self.acts.last().expect("empty tape")
    }

    /// The input the pass was run on.
    pub fn input(&self) -> &DMatrix<T> {
        &self.acts[0]
    }

    /// All activations (`[input, layer 1 output, ..., network output]`).
    pub fn activations(&self) -> &[DMatrix<T>] {
        &self.acts
    }
}

/// Reusable gradient buffers for [`Mlp::param_grad_ws`] and [`Mlp::input_grad_ws`].
#[derive(Clone, Debug, Default)]
pub struct BackpropWs<T: Scalar> {
    bufs: Vec<DMatrix<T>>,
}

impl<T: Scalar> BackpropWs<T> {
    pub fn new() -> Self {
        BackpropWs { bufs: Vec::new() }
    }
}

impl<T: Scalar> Mlp<T> {
    /// `sizes = [in, h1, ..., out]` (at least two entries); all parameters zero.
    pub fn new(sizes: &[usize], hidden: Activation, output: Activation) -> Self {
        assert!(
            sizes.len() >= 2,
            "Mlp::new needs at least [inputs, outputs]"
        );
        let layers = sizes.windows(2).map(|w| Linear::new(w[0], w[1])).collect();
        Mlp {
            layers,
            hidden,
            output,
        }
    }

    /// DDPG/baselines initialisation: hidden layers `w, b ~ U(±1/sqrt(fan_in))`, final layer
    /// `w, b ~ U(±final_bound)` (3e-3 in DDPG).
    pub fn init_ddpg(&mut self, final_bound: f64, rng: &mut impl Rng) {
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter_mut().enumerate() {
            let bound = if l == last {
                final_bound
            } else {
                1.0 / (layer.inputs().max(1) as f64).sqrt()
            };
            layer.init_uniform(bound, rng);
        }
    }

    /// PyTorch-default-style initialisation: every layer `U(±1/sqrt(fan_in))`.
    pub fn init_fan_in(&mut self, rng: &mut impl Rng) {
        for layer in &mut self.layers {
            let bound = 1.0 / (layer.inputs().max(1) as f64).sqrt();
            layer.init_uniform(bound, rng);
        }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].inputs()
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().unwrap().outputs()
    }

    /// `[in, h1, ..., out]`.
    pub fn sizes(&self) -> Vec<usize> {
        let mut s = vec![self.input_dim()];
        s.extend(self.layers.iter().map(|l| l.outputs()));
        s
    }

    #[inline]
    fn act_of(&self, l: usize) -> Activation {
        if l + 1 == self.layers.len() {
            self.output
        } else {
            self.hidden
        }
    }

    /// Forward pass into a reusable tape (buffers are reused when the batch size is unchanged).
    pub fn forward_into(&self, x: &DMatrix<T>, tape: &mut MlpTape<T>) {
        let n = self.layers.len();
        tape.acts.truncate(n + 1);
        while tape.acts.len() < n + 1 {
            tape.acts.push(DMatrix::zeros(0, 0));
        }
        if tape.acts[0].shape() == x.shape() {
            tape.acts[0].copy_from(x);
        } else {
            tape.acts[0] = x.clone();
        }
        for l in 0..n {
            let (prev, next) = tape.acts.split_at_mut(l + 1);
            self.layers[l].forward_act_into(&prev[l], &mut next[0], self.act_of(l));
        }
    }

    /// Forward pass keeping every activation for [`Mlp::backward`].
    pub fn forward(&self, x: &DMatrix<T>) -> MlpTape<T> {
        let mut tape = MlpTape::new();
        self.forward_into(x, &mut tape);
        tape
    }

    /// Forward pass without a tape.
    pub fn predict(&self, x: &DMatrix<T>) -> DMatrix<T> {
        let mut cur = DMatrix::zeros(0, 0);
        let mut next = DMatrix::zeros(0, 0);
        for l in 0..self.layers.len() {
            let input = if l == 0 { x } else { &cur };
            self.layers[l].forward_act_into(input, &mut next, self.act_of(l));
            std::mem::swap(&mut cur, &mut next);
        }
        if self.layers.is_empty() {
            return x.clone();
        }
        cur
    }

    /// Forward pass with a fixed-order accumulation per output element: output column `j`
    /// depends only on input column `j` and is bitwise identical whatever the batch size or the
    /// column's position (each element is `b_i + Σ_k w_ik x_kj` accumulated in `k` order by the
    /// axpy kernel, however the columns are blocked). [`Mlp::predict`] may choose a different
    /// kernel by shape; this one is used where reproducibility across batching matters.
    pub fn predict_colwise(&self, x: &DMatrix<T>) -> DMatrix<T> {
        assert_eq!(x.nrows(), self.input_dim());
        let batch = x.ncols();
        let mut cur = x.clone();
        let mut next = DMatrix::<T>::zeros(0, 0);
        for l in 0..self.layers.len() {
            let layer = &self.layers[l];
            let (o, i) = layer.w.shape();
            if next.shape() != (o, batch) {
                next = DMatrix::zeros(o, batch);
            }
            axpy_gemm(
                next.as_mut_slice(),
                o,
                batch,
                i,
                layer.w.as_slice(),
                cur.as_slice(),
                1,
                i,
                Epi::BiasAct(layer.b.as_slice(), self.act_of(l)),
            );
            std::mem::swap(&mut cur, &mut next);
        }
        cur
    }

    /// Backpropagation of `grad_out = dL/d output` (shape `(out, batch)`): writes `dL/dθ` into
    /// `grads` (flat parameter order, length [`Mlp::num_params`]) and returns `dL/dx`.
    pub fn backward_into(
        &self,
        tape: &MlpTape<T>,
        grad_out: &DMatrix<T>,
        grads: &mut [T],
    ) -> DMatrix<T> {
        let mut ws = BackpropWs::new();
        self.backprop(tape, grad_out, Some(grads), true, &mut ws);
        std::mem::take(&mut ws.bufs[0])
    }

    /// Backpropagation: `(dL/dθ in flat parameter order, dL/dx (in, batch))`.
    pub fn backward(&self, tape: &MlpTape<T>, grad_out: &DMatrix<T>) -> (Vec<T>, DMatrix<T>) {
        let mut grads = vec![T::zero(); self.num_params()];
        let gx = self.backward_into(tape, grad_out, &mut grads);
        (grads, gx)
    }

    /// Only `dL/dx` (e.g. DDPG's dQ/da), skipping the weight gradients.
    pub fn input_grad(&self, tape: &MlpTape<T>, grad_out: &DMatrix<T>) -> DMatrix<T> {
        let mut ws = BackpropWs::new();
        self.backprop(tape, grad_out, None, true, &mut ws);
        std::mem::take(&mut ws.bufs[0])
    }

    /// [`Mlp::backward_into`] with reusable buffers and without computing `dL/dx` (the hot
    /// path of a training step).
    pub fn param_grad_ws(
        &self,
        tape: &MlpTape<T>,
        grad_out: &DMatrix<T>,
        grads: &mut [T],
        ws: &mut BackpropWs<T>,
    ) {
        self.backprop(tape, grad_out, Some(grads), false, ws);
    }

    /// [`Mlp::input_grad`] with reusable buffers; the result lives in `ws`.
    pub fn input_grad_ws<'w>(
        &self,
        tape: &MlpTape<T>,
        grad_out: &DMatrix<T>,
        ws: &'w mut BackpropWs<T>,
    ) -> &'w DMatrix<T> {
        self.backprop(tape, grad_out, None, true, ws);
        &ws.bufs[0]
    }

    /// Fills `ws.bufs[l]` with `dL/d(input of layer l)` for `l = n` (the output gradient
    /// through the output activation's derivative, i.e. `dL/dz` of the last layer), down to
    /// `l = 1`, and `l = 0` (`dL/dx`) if `input` is set; weight gradients into `grads`.
    fn backprop(
        &self,
        tape: &MlpTape<T>,
        grad_out: &DMatrix<T>,
        mut grads: Option<&mut [T]>,
        input: bool,
        ws: &mut BackpropWs<T>,
    ) {
        let n = self.layers.len();
        assert_eq!(
            tape.acts.len(),
            n + 1,
            "tape does not belong to this network"
        );
        assert_eq!(
            grad_out.shape(),
            tape.output().shape(),
            "grad_out shape != output shape"
        );
        if let Some(g) = grads.as_deref() {
            assert_eq!(g.len(), self.num_params(), "grads length != num_params");
        }
        let batch = grad_out.ncols();
        ws.bufs.truncate(n + 1);
        while ws.bufs.len() < n + 1 {
            ws.bufs.push(DMatrix::zeros(0, 0));
        }
        // bufs[l + 1] holds dL/dz_l (pre-activation gradient of layer l).
        {
            let top = &mut ws.bufs[n];
            if top.shape() == grad_out.shape() {
                top.copy_from(grad_out);
            } else {
                *top = grad_out.clone();
            }
            self.output
                .backprop_in_place(top.as_mut_slice(), tape.acts[n].as_slice());
        }
        let mut off = self.num_params();
        for l in (0..n).rev() {
            let layer = &self.layers[l];
            let (o, i) = layer.w.shape();
            off -= o * i + o;
            let (lo, hi) = ws.bufs.split_at_mut(l + 1);
            let g = &hi[0];
            if let Some(grads) = grads.as_deref_mut() {
                let (wpart, bpart) = grads[off..off + o * i + o].split_at_mut(o * i);
                gemm_nt(wpart, o, i, g, &tape.acts[l]);
                row_sums_into(g, bpart);
            }
            if l == 0 && !input {
                break;
            }
            let gx = &mut lo[l];
            if gx.shape() != (i, batch) {
                *gx = DMatrix::zeros(i, batch);
            }
            // dL/dz_{l-1} = (wᵀ g) ⊙ act'(a_l), fused; plain dL/dx below the first layer
            let epi = if l == 0 {
                Epi::None
            } else {
                Epi::Deriv(tape.acts[l].as_slice(), self.hidden)
            };
            gemm_tn(gx.as_mut_slice(), i, batch, &layer.w, g, epi);
        }
    }

    pub fn num_params(&self) -> usize {
        self.layers.iter().map(|l| l.num_params()).sum()
    }

    /// All parameters in the flat order (per layer: `w` column-major, then `b`).
    pub fn flat_params(&self) -> Vec<T> {
        let mut v = vec![T::zero(); self.num_params()];
        self.write_flat(&mut v);
        v
    }

    /// Writes the flat parameters into `out` (`out.len() == num_params()`).
    pub fn write_flat(&self, out: &mut [T]) {
        assert_eq!(out.len(), self.num_params(), "write_flat: wrong length");
        let mut o = 0;
        for l in &self.layers {
            let w = l.w.as_slice();
            out[o..o + w.len()].copy_from_slice(w);
            o += w.len();
            let b = l.b.as_slice();
            out[o..o + b.len()].copy_from_slice(b);
            o += b.len();
        }
    }

    /// Loads flat parameters; refuses a wrong length or any non-finite value (leaving `self`
    /// unchanged).
    pub fn load_flat(&mut self, flat: &[T]) -> Result<()> {
        ensure!(
            flat.len() == self.num_params(),
            "parameter vector has {} values, the network {:?} needs {}",
            flat.len(),
            self.sizes(),
            self.num_params()
        );
        if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
            bail!("parameter {} is not finite ({:?})", i, flat[i]);
        }
        let mut o = 0;
        for l in &mut self.layers {
            let nw = l.w.len();
            l.w.as_mut_slice().copy_from_slice(&flat[o..o + nw]);
            o += nw;
            let nb = l.b.len();
            l.b.as_mut_slice().copy_from_slice(&flat[o..o + nb]);
            o += nb;
        }
        Ok(())
    }

    /// Stable 64-bit FNV-1a hash of the architecture (sizes and activations), identical across
    /// processes, builds and platforms.
    pub fn arch_hash(&self) -> u64 {
        const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
        const PRIME: u64 = 0x0000_0100_0000_01b3;
        let mut h = OFFSET;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(PRIME);
            }
        };
        let sizes = self.sizes();
        eat(&(sizes.len() as u64).to_le_bytes());
        for s in sizes {
            eat(&(s as u64).to_le_bytes());
        }
        eat(&[self.hidden.code(), self.output.code()]);
        h
    }

    /// The same network in another scalar type.
    pub fn cast<U: Scalar>(&self) -> Mlp<U> {
        Mlp {
            layers: self
                .layers
                .iter()
                .map(|l| Linear {
                    w: l.w.map(|x| U::of_f64(x.as_f64())),
                    b: l.b.map(|x| U::of_f64(x.as_f64())),
                })
                .collect(),
            hidden: self.hidden,
            output: self.output,
        }
    }

    /// Soft (Polyak) update: `self = (1 - tau) * self + tau * other` (same architecture).
    pub fn soft_update_from(&mut self, other: &Mlp<T>, tau: f64) {
        assert_eq!(
            self.sizes(),
            other.sizes(),
            "soft_update_from: architectures differ"
        );
        let t: T = c(tau);
        let keep: T = c(1.0 - tau);
        for (a, b) in self.layers.iter_mut().zip(&other.layers) {
            for (x, &y) in a.w.as_mut_slice().iter_mut().zip(b.w.as_slice()) {
                *x = keep * *x + t * y;
            }
            for (x, &y) in a.b.as_mut_slice().iter_mut().zip(b.b.as_slice()) {
                *x = keep * *x + t * y;
            }
        }
    }
}

/// Serialised form of an [`Mlp`]: sizes, activations and the flat parameters (validated on load).
#[derive(Serialize, Deserialize)]
#[serde(bound = "")]
struct MlpRepr<T: Scalar> {
    sizes: Vec<usize>,
    hidden: Activation,
    output: Activation,
    params: Vec<T>,
}

impl<T: Scalar> Serialize for Mlp<T> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        MlpRepr {
            sizes: self.sizes(),
            hidden: self.hidden,
            output: self.output,
            params: self.flat_params(),
        }
        .serialize(s)
    }
}

impl<'de, T: Scalar> Deserialize<'de> for Mlp<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let r = MlpRepr::<T>::deserialize(d)?;
        if r.sizes.len() < 2 {
            return Err(serde::de::Error::custom("Mlp needs at least two sizes"));
        }
        let mut m = Mlp::new(&r.sizes, r.hidden, r.output);
        m.load_flat(&r.params).map_err(serde::de::Error::custom)?;
        Ok(m)
    }
}

mod serde_dmatrix {
    use super::Scalar;
    use nalgebra::DMatrix;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<T: Scalar, S: Serializer>(m: &DMatrix<T>, s: S) -> Result<S::Ok, S::Error> {
        (m.nrows(), m.ncols(), m.as_slice()).serialize(s)
    }

    pub fn deserialize<'de, T: Scalar, D: Deserializer<'de>>(d: D) -> Result<DMatrix<T>, D::Error> {
        let (r, c, v): (usize, usize, Vec<T>) = Deserialize::deserialize(d)?;
        if r.checked_mul(c) != Some(v.len()) {
            return Err(serde::de::Error::custom(
                "matrix data length != rows * cols",
            ));
        }
        Ok(DMatrix::from_vec(r, c, v))
    }
}

mod serde_dvector {
    use super::Scalar;
    use nalgebra::DVector;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<T: Scalar, S: Serializer>(v: &DVector<T>, s: S) -> Result<S::Ok, S::Error> {
        v.as_slice().serialize(s)
    }

    pub fn deserialize<'de, T: Scalar, D: Deserializer<'de>>(d: D) -> Result<DVector<T>, D::Error> {
        let v: Vec<T> = Deserialize::deserialize(d)?;
        Ok(DVector::from_vec(v))
    }
}

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Learning rate (step size). Default 1e-3.
    pub lr: f64,
    /// Decay rate of the first-moment (mean) estimate. Default 0.9.
    pub beta1: f64,
    /// Decay rate of the second-moment (uncentred variance) estimate. Default 0.999.
    pub beta2: f64,
    /// Added to the bias-corrected sqrt of the second moment. Default 1e-8.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl AdamConfig {
    pub fn with_lr(lr: f64) -> Self {
        AdamConfig {
            lr,
            ..Default::default()
        }
    }
}

/// Adam (Kingma & Ba 2015, Algorithm 1) on a flat `f32` parameter vector:
/// `m = b1 m + (1-b1) g; v = b2 v + (1-b2) g²; p -= lr * (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps)`.
/// The whole state is serialisable for checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub config: AdamConfig,
    /// First-moment estimates, one per parameter.
    pub m: Vec<f32>,
    /// Second-moment estimates, one per parameter.
    pub v: Vec<f32>,
    /// Number of steps taken.
    pub t: u64,
}

/// Subnormal values to zero (NaN and everything else unchanged). Applied to Adam's moments:
/// the first moment of a parameter whose gradient stays 0 (a dead ReLU unit) decays into the
/// subnormal range and then sticks at the smallest subnormal forever (`0.9 * 2^-149` rounds back
/// to `2^-149`), and every operation on a subnormal costs a microcode assist (~100 cycles) on
/// x86. Flushing changes a parameter step by at most `lr * 1e-38 / eps`, i.e. nothing.
#[inline(always)]
fn flush(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// Per-step constants, computed in f64 then used in f32.
struct AdamStep {
    b1: f32,
    b2: f32,
    one_m_b1: f32,
    one_m_b2: f32,
    /// lr / (1 - b1^t)
    step: f32,
    /// 1 / sqrt(1 - b2^t)
    inv_sqrt_bc2: f32,
    eps: f32,
}

impl Adam {
    pub fn new(num_params: usize, config: AdamConfig) -> Self {
        Adam {
            config,
            m: vec![0.0; num_params],
            v: vec![0.0; num_params],
            t: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    fn begin_step(&mut self) -> AdamStep {
        self.t += 1;
        let cfg = self.config;
        let t = self.t.min(i32::MAX as u64) as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2 = 1.0 - cfg.beta2.powi(t);
        AdamStep {
            b1: cfg.beta1 as f32,
            b2: cfg.beta2 as f32,
            one_m_b1: (1.0 - cfg.beta1) as f32,
            one_m_b2: (1.0 - cfg.beta2) as f32,
            step: (cfg.lr / bc1) as f32,
            inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
            eps: cfg.eps as f32,
        }
    }

    #[inline]
    fn update(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if x86::has_avx512() {
            let kk = [
                k.b1,
                k.b2,
                k.one_m_b1,
                k.one_m_b2,
                k.step,
                k.inv_sqrt_bc2,
                k.eps,
            ];
            // SAFETY: AVX-512F detected.
            unsafe { x86::adam_avx512(kk, p, g, m, v) };
            return;
        }
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = flush(k.b1 * *m + k.one_m_b1 * g);
            *v = flush(k.b2 * *v + k.one_m_b2 * g * g);
            *p -= k.step * *m / (v.sqrt() * k.inv_sqrt_bc2 + k.eps);
        }
    }

    /// One Adam step with bias correction.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(
            params.len(),
            self.m.len(),
            "Adam::step: params length != optimiser size"
        );
        assert_eq!(
            grads.len(),
            self.m.len(),
            "Adam::step: grads length != optimiser size"
        );
        let k = self.begin_step();
        Self::update(&k, params, grads, &mut self.m, &mut self.v);
    }

    /// One step on an `Mlp<f32>` in place, `grads` in the flat order of [`Mlp::backward`].
    pub fn step_mlp(&mut self, mlp: &mut Mlp<f32>, grads: &[f32]) {
        assert_eq!(
            mlp.num_params(),
            self.m.len(),
            "Adam::step_mlp: network size != optimiser size"
        );
        assert_eq!(
            grads.len(),
            self.m.len(),
            "Adam::step_mlp: grads length != optimiser size"
        );
        let k = self.begin_step();
        let mut o = 0;
        for l in &mut mlp.layers {
            for part in [l.w.as_mut_slice(), l.b.as_mut_slice()] {
                let n = part.len();
                Self::update(
                    &k,
                    part,
                    &grads[o..o + n],
                    &mut self.m[o..o + n],
                    &mut self.v[o..o + n],
                );
                o += n;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    fn rand_mat(r: usize, c: usize, rng: &mut StdRng, scale: f64) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.random_range(-scale..scale))
    }

    /// Relative error of an analytic gradient `a` against a numerical one `n`, with a floor of
    /// 1e-3 on the denominator so that entries that are (nearly) zero are judged absolutely.
    fn rel_err(a: f64, n: f64) -> f64 {
        (a - n).abs() / a.abs().max(n.abs()).max(1e-3)
    }

    fn assert_grads_close(name: &str, analytic: &[f64], numeric: &[f64], tol: f64) {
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
    fn numeric_grad(p: &[f64], h: f64, mut f: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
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

    /// Loss used by the checks: L = sum(R ∘ output), so dL/d output = R.
    fn weighted_sum(out: &DMatrix<f64>, r: &DMatrix<f64>) -> f64 {
        out.component_mul(r).sum()
    }

    const H: f64 = 1e-5;
    const TOL: f64 = 1e-6;

    #[test]
    fn matmul_kernels_match_reference_on_all_small_and_large_shapes() {
        let mut rng = StdRng::seed_from_u64(99);
        for &m in &[1usize, 2, 5, 6, 7, 8, 9, 17] {
            for &n in &[1usize, 3, 6, 9, 64] {
                for &p in &[1usize, 4, 6, 8, 13] {
                    let a = rand_mat(m, p, &mut rng, 1.0);
                    let b = rand_mat(p, n, &mut rng, 1.0);
                    let reference = &a * &b; // nalgebra, no strided views
                    let mut out = vec![0.0; m * n];
                    gemm_nn(&mut out, m, n, &a, &b, Epi::None);
                    assert!(
                        (DMatrix::from_column_slice(m, n, &out) - &reference)
                            .abs()
                            .max()
                            < 1e-12,
                        "nn {m}x{p}x{n}"
                    );
                    let bt = b.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    gemm_nt(&mut out, m, n, &a, &bt);
                    assert!(
                        (DMatrix::from_column_slice(m, n, &out) - &reference)
                            .abs()
                            .max()
                            < 1e-12,
                        "nt {m}x{p}x{n}"
                    );
                    let at = a.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    gemm_tn(&mut out, m, n, &at, &b, Epi::None);
                    assert!(
                        (DMatrix::from_column_slice(m, n, &out) - &reference)
                            .abs()
                            .max()
                            < 1e-12,
                        "tn {m}x{p}x{n}"
                    );
                }
            }
        }
    }

    /// The f32 kernels (the AVX-512 path on machines that have it) on every row-block and
    /// column-tail class, each epilogue, against an f64 reference; and per-column results
    /// bitwise independent of the batch they are computed in.
    #[test]
    fn f32_kernels_match_reference_and_are_column_independent() {
        let mut rng = StdRng::seed_from_u64(17);
        let acts = [Activation::Identity, Activation::Relu, Activation::Tanh];
        for &m in &[1usize, 2, 7, 8, 12, 15, 16, 17, 31, 33, 48, 50, 64, 65, 130] {
            for &n in &[1usize, 3, 4, 5, 6, 7, 12, 13, 17, 40] {
                for &p in &[0usize, 1, 2, 5, 64] {
                    let a = rand_mat(m, p, &mut rng, 1.0);
                    let b = rand_mat(p, n, &mut rng, 1.0);
                    let bias = rand_mat(m, 1, &mut rng, 1.0);
                    let d = rand_mat(m, n, &mut rng, 1.0);
                    let prod = &a * &b;
                    let (a32, b32) = (a.map(|v| v as f32), b.map(|v| v as f32));
                    let (bias32, d32) = (bias.map(|v| v as f32), d.map(|v| v as f32));
                    let tol = 1e-5 * (p as f64 + 1.0);
                    let check = |got: &[f32], want: &DMatrix<f64>, what: &str| {
                        for (g, w) in got.iter().zip(want.iter()) {
                            assert!(
                                (*g as f64 - w).abs() <= tol,
                                "{what} {m}x{p}x{n}: {g} vs {w}"
                            );
                        }
                    };
                    for act in acts {
                        // bias + activation
                        let mut out = vec![f32::NAN; m * n];
                        axpy_gemm(
                            &mut out,
                            m,
                            n,
                            p,
                            a32.as_slice(),
                            b32.as_slice(),
                            1,
                            p,
                            Epi::BiasAct(bias32.as_slice(), act),
                        );
                        let mut want = prod.clone();
                        apply_epi(want.as_mut_slice(), m, Epi::BiasAct(bias.as_slice(), act));
                        check(&out, &want, "bias-act");
                        // bitwise column independence
                        for j in [0, n / 2, n - 1] {
                            let mut one = vec![f32::NAN; m];
                            axpy_gemm(
                                &mut one,
                                m,
                                1,
                                p,
                                a32.as_slice(),
                                &b32.as_slice()[j * p..],
                                1,
                                p,
                                Epi::BiasAct(bias32.as_slice(), act),
                            );
                            assert_eq!(&one[..], &out[j * m..(j + 1) * m], "{m}x{p}x{n} col {j}");
                        }
                        // derivative epilogue
                        let mut out = vec![f32::NAN; m * n];
                        axpy_gemm(
                            &mut out,
                            m,
                            n,
                            p,
                            a32.as_slice(),
                            b32.as_slice(),
                            1,
                            p,
                            Epi::Deriv(d32.as_slice(), act),
                        );
                        let mut want = prod.clone();
                        apply_epi(want.as_mut_slice(), m, Epi::Deriv(d.as_slice(), act));
                        check(&out, &want, "deriv");
                    }
                    // the three product forms in f32
                    let mut out = vec![f32::NAN; m * n];
                    gemm_nn(&mut out, m, n, &a32, &b32, Epi::None);
                    check(&out, &prod, "nn");
                    gemm_nt(&mut out, m, n, &a32, &b32.transpose());
                    check(&out, &prod, "nt");
                    gemm_tn(&mut out, m, n, &a32.transpose(), &b32, Epi::None);
                    check(&out, &prod, "tn");
                }
            }
        }
    }

    #[test]
    fn linear_gradcheck_params_and_inputs() {
        let mut rng = StdRng::seed_from_u64(1);
        let mut lin = Linear::<f64>::new(4, 3);
        lin.init_uniform(1.0, &mut rng);
        let x = rand_mat(4, 5, &mut rng, 1.0);
        let r = rand_mat(3, 5, &mut rng, 1.0);
        let (gx, dw, db) = lin.backward(&x, &r);

        let mut p: Vec<f64> = lin.w.as_slice().to_vec();
        p.extend_from_slice(lin.b.as_slice());
        let num = numeric_grad(&p, H, |q| {
            let l = Linear {
                w: DMatrix::from_column_slice(3, 4, &q[..12]),
                b: DVector::from_column_slice(&q[12..]),
            };
            weighted_sum(&l.forward(&x), &r)
        });
        let mut ana: Vec<f64> = dw.as_slice().to_vec();
        ana.extend_from_slice(db.as_slice());
        assert_grads_close("linear params", &ana, &num, TOL);

        let numx = numeric_grad(x.as_slice(), H, |q| {
            weighted_sum(&lin.forward(&DMatrix::from_column_slice(4, 5, q)), &r)
        });
        assert_grads_close("linear input", gx.as_slice(), &numx, TOL);
    }

    #[test]
    fn linear_gradcheck_large_uses_gemm_path() {
        // Above nalgebra's 5x5 threshold the products go through matrixmultiply with strided
        // (transposed) views; check those too.
        let mut rng = StdRng::seed_from_u64(2);
        let mut lin = Linear::<f64>::new(9, 7);
        lin.init_uniform(0.5, &mut rng);
        let x = rand_mat(9, 8, &mut rng, 1.0);
        let r = rand_mat(7, 8, &mut rng, 1.0);
        let (gx, dw, db) = lin.backward(&x, &r);
        assert!((&dw - &r * x.transpose()).abs().max() < 1e-12);
        assert!((&gx - lin.w.transpose() * &r).abs().max() < 1e-12);
        let db_ref: DVector<f64> = r.column_sum();
        assert!((&db - db_ref).abs().max() < 1e-12);
        assert!(
            (lin.forward(&x) - (&lin.w * &x + DMatrix::from_fn(7, 8, |i, _| lin.b[i])))
                .abs()
                .max()
                < 1e-12
        );
    }

    /// An f64 MLP with ReLU hidden / tanh output whose hidden pre-activations are all at least
    /// `min_margin` away from 0 on `x`, so that central differences with step 1e-5 never cross a
    /// ReLU kink (asserted, so a change of seed cannot make the check silently flaky).
    fn kink_free_mlp() -> (Mlp<f64>, DMatrix<f64>, DMatrix<f64>) {
        let mut rng = StdRng::seed_from_u64(7);
        let mut mlp = Mlp::<f64>::new(&[3, 8, 7, 2], Activation::Relu, Activation::Tanh);
        mlp.init_ddpg(0.5, &mut rng);
        let x = rand_mat(3, 6, &mut rng, 1.0);
        let r = rand_mat(2, 6, &mut rng, 1.0);
        // Check the margin of each hidden pre-activation.
        let mut a = x.clone();
        let mut min_margin = f64::INFINITY;
        for l in 0..mlp.layers.len() - 1 {
            let z = mlp.layers[l].forward(&a);
            min_margin = min_margin.min(z.iter().fold(f64::INFINITY, |m, v| m.min(v.abs())));
            a = z.map(|v| v.max(0.0));
        }
        assert!(
            min_margin > 1e-3,
            "test setup: a ReLU pre-activation is within {min_margin} of its kink"
        );
        (mlp, x, r)
    }

    #[test]
    fn mlp_gradcheck_params_and_inputs() {
        let (mlp, x, r) = kink_free_mlp();
        let tape = mlp.forward(&x);
        let (grads, gx) = mlp.backward(&tape, &r);
        assert_eq!(grads.len(), mlp.num_params());

        let p = mlp.flat_params();
        let mut probe = mlp.clone();
        let num = numeric_grad(&p, H, |q| {
            probe.load_flat(q).unwrap();
            weighted_sum(&probe.predict(&x), &r)
        });
        assert_grads_close("mlp params", &grads, &num, TOL);

        let numx = numeric_grad(x.as_slice(), H, |q| {
            weighted_sum(&mlp.predict(&DMatrix::from_column_slice(3, 6, q)), &r)
        });
        assert_grads_close("mlp input", gx.as_slice(), &numx, TOL);
    }

    #[test]
    fn mlp_gradcheck_wide_batch() {
        // Same check with every dimension above 5, so every product takes the gemm path.
        let mut rng = StdRng::seed_from_u64(11);
        let mut mlp = Mlp::<f64>::new(&[6, 10, 9, 7], Activation::Tanh, Activation::Identity);
        mlp.init_ddpg(0.3, &mut rng);
        let x = rand_mat(6, 12, &mut rng, 1.0);
        let r = rand_mat(7, 12, &mut rng, 1.0);
        let tape = mlp.forward(&x);
        let (grads, gx) = mlp.backward(&tape, &r);
        let p = mlp.flat_params();
        let mut probe = mlp.clone();
        let num = numeric_grad(&p, H, |q| {
            probe.load_flat(q).unwrap();
            weighted_sum(&probe.predict(&x), &r)
        });
        assert_grads_close("wide mlp params", &grads, &num, TOL);
        let numx = numeric_grad(x.as_slice(), H, |q| {
            weighted_sum(&mlp.predict(&DMatrix::from_column_slice(6, 12, q)), &r)
        });
        assert_grads_close("wide mlp input", gx.as_slice(), &numx, TOL);
    }

    #[test]
    fn input_grad_equals_backward_input_part() {
        let (mlp, x, r) = kink_free_mlp();
        let tape = mlp.forward(&x);
        let (_, gx) = mlp.backward(&tape, &r);
        let gi = mlp.input_grad(&tape, &r);
        assert_eq!(gx, gi);
        assert!(gx.abs().max() > 1e-3);
    }

    #[test]
    fn forward_predict_colwise_and_reused_tape_agree() {
        let mut rng = StdRng::seed_from_u64(3);
        let mut mlp = Mlp::<f32>::new(&[2, 64, 64, 9], Activation::Relu, Activation::Identity);
        mlp.init_ddpg(3e-3, &mut rng);
        let x = DMatrix::<f32>::from_fn(2, 40, |_, _| rng.random_range(-1.0..1.0));
        let p = mlp.predict(&x);
        let t = mlp.forward(&x);
        assert_eq!(t.output(), &p);
        let mut tape = MlpTape::new();
        mlp.forward_into(&x, &mut tape);
        mlp.forward_into(&x, &mut tape);
        assert_eq!(tape.output(), &p);
        let cw = mlp.predict_colwise(&x);
        assert!((&cw - &p).abs().max() < 1e-5);
        // colwise: bitwise independent of batching
        for j in [0usize, 17, 39] {
            let one = mlp.predict_colwise(&x.columns(j, 1).into_owned());
            assert_eq!(one.as_slice(), cw.column(j).as_slice());
        }
    }

    #[test]
    fn flat_params_round_trip_and_validation() {
        let mut rng = StdRng::seed_from_u64(4);
        let mut a = Mlp::<f32>::new(&[3, 16, 16, 2], Activation::Relu, Activation::Tanh);
        a.init_ddpg(3e-3, &mut rng);
        let x = DMatrix::<f32>::from_fn(3, 10, |_, _| rng.random_range(-1.0..1.0));
        let flat = a.flat_params();
        assert_eq!(flat.len(), a.num_params());
        assert_eq!(a.num_params(), 3 * 16 + 16 + 16 * 16 + 16 + 16 * 2 + 2);
        // order: first layer's w column-major, then b
        assert_eq!(flat[0], a.layers[0].w[(0, 0)]);
        assert_eq!(flat[1], a.layers[0].w[(1, 0)]);
        assert_eq!(flat[16], a.layers[0].w[(0, 1)]);
        assert_eq!(flat[48], a.layers[0].b[0]);
        let mut b = Mlp::<f32>::new(&[3, 16, 16, 2], Activation::Relu, Activation::Tanh);
        assert_ne!(b.predict(&x), a.predict(&x));
        b.load_flat(&flat).unwrap();
        assert_eq!(b.predict(&x), a.predict(&x));
        let mut buf = vec![0.0; a.num_params()];
        b.write_flat(&mut buf);
        assert_eq!(buf, flat);

        assert!(b.load_flat(&flat[1..]).is_err());
        let mut longer = flat.clone();
        longer.push(0.0);
        assert!(b.load_flat(&longer).is_err());
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut v = flat.clone();
            v[100] = bad;
            assert!(b.load_flat(&v).is_err());
        }
        assert_eq!(
            b.predict(&x),
            a.predict(&x),
            "a refused load must leave the network unchanged"
        );
    }

    #[test]
    fn arch_hash_is_stable_and_discriminates() {
        let base = Mlp::<f32>::new(&[2, 64, 64, 2], Activation::Relu, Activation::Tanh);
        let mut trained = base.clone();
        trained.init_ddpg(3e-3, &mut StdRng::seed_from_u64(0));
        assert_eq!(
            base.arch_hash(),
            trained.arch_hash(),
            "hash must not depend on the weights"
        );
        assert_eq!(base.arch_hash(), base.cast::<f64>().arch_hash());
        let others = [
            Mlp::<f32>::new(&[2, 64, 64, 3], Activation::Relu, Activation::Tanh),
            Mlp::<f32>::new(&[2, 64, 2], Activation::Relu, Activation::Tanh),
            Mlp::<f32>::new(&[2, 64, 64, 64, 2], Activation::Relu, Activation::Tanh),
            Mlp::<f32>::new(&[2, 64, 64, 2], Activation::Tanh, Activation::Tanh),
            Mlp::<f32>::new(&[2, 64, 64, 2], Activation::Relu, Activation::Identity),
            Mlp::<f32>::new(&[4, 64, 64, 2], Activation::Relu, Activation::Tanh),
        ];
        for o in &others {
            assert_ne!(base.arch_hash(), o.arch_hash(), "{:?}", o.sizes());
        }
        // Pinned value: the hash is part of the wire format, it must not change silently.
        let again = Mlp::<f32>::new(&[2, 64, 64, 2], Activation::Relu, Activation::Tanh);
        assert_eq!(base.arch_hash(), again.arch_hash());
        eprintln!("arch_hash = {:#x}", base.arch_hash());
        assert_eq!(base.arch_hash(), PINNED_HASH_2_64_64_2_RELU_TANH);
    }

    // FNV-1a 64 of le_u64(4), le_u64(2), le_u64(64), le_u64(64), le_u64(2), [1 (Relu), 2 (Tanh)],
    // cross-checked with a 5-line Python FNV-1a.
    const PINNED_HASH_2_64_64_2_RELU_TANH: u64 = 0x8935_dd1b_d211_ede6;

    #[test]
    fn init_ddpg_bounds() {
        let mut m = Mlp::<f64>::new(&[4, 100, 25, 2], Activation::Relu, Activation::Tanh);
        m.init_ddpg(3e-3, &mut StdRng::seed_from_u64(5));
        let b0 = 0.5; // 1/sqrt(4)
        let b1 = 0.1; // 1/sqrt(100)
        let max = |l: &Linear<f64>| l.w.abs().max().max(l.b.abs().max());
        assert!(max(&m.layers[0]) <= b0 && max(&m.layers[0]) > 0.9 * b0);
        assert!(max(&m.layers[1]) <= b1 && max(&m.layers[1]) > 0.9 * b1);
        assert!(max(&m.layers[2]) <= 3e-3 && max(&m.layers[2]) > 1e-3);
    }

    #[test]
    fn soft_update_and_cast() {
        let mut rng = StdRng::seed_from_u64(6);
        let mut a = Mlp::<f32>::new(&[2, 5, 1], Activation::Relu, Activation::Identity);
        let mut b = a.clone();
        a.init_ddpg(0.1, &mut rng);
        b.init_ddpg(0.1, &mut rng);
        let (pa, pb) = (a.flat_params(), b.flat_params());
        a.soft_update_from(&b, 0.25);
        for ((x, y), z) in pa.iter().zip(&pb).zip(a.flat_params()) {
            assert!((0.75 * x + 0.25 * y - z).abs() < 1e-7);
        }
        a.soft_update_from(&b, 1.0);
        assert_eq!(a.flat_params(), pb);
        let c64 = a.cast::<f64>();
        assert_eq!(
            c64.flat_params(),
            pb.iter().map(|&v| v as f64).collect::<Vec<_>>()
        );
        assert_eq!(c64.cast::<f32>(), a);
    }

    #[test]
    fn mlp_serde_round_trip() {
        let mut a = Mlp::<f32>::new(&[2, 8, 3], Activation::Relu, Activation::Tanh);
        a.init_ddpg(0.1, &mut StdRng::seed_from_u64(8));
        let js = serde_json::to_string(&a).unwrap();
        let b: Mlp<f32> = serde_json::from_str(&js).unwrap();
        assert_eq!(a, b);
        let bytes = bincode::serde::encode_to_vec(&a, bincode::config::standard()).unwrap();
        let (c, _): (Mlp<f32>, usize) =
            bincode::serde::decode_from_slice(&bytes, bincode::config::standard()).unwrap();
        assert_eq!(a, c);
        // inconsistent payload is refused
        let bad = js.replace("[2,8,3]", "[2,8,4]");
        assert!(serde_json::from_str::<Mlp<f32>>(&bad).is_err());
    }

    /// Straightforward f64 Adam (Algorithm 1 of Kingma & Ba) for cross-checking.
    fn adam_reference(p0: &[f64], grads: &[Vec<f64>], cfg: AdamConfig) -> Vec<f64> {
        let mut p = p0.to_vec();
        let mut m = vec![0.0; p.len()];
        let mut v = vec![0.0; p.len()];
        for (t, g) in grads.iter().enumerate() {
            let t = (t + 1) as i32;
            for i in 0..p.len() {
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g[i];
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g[i] * g[i];
                let mh = m[i] / (1.0 - cfg.beta1.powi(t));
                let vh = v[i] / (1.0 - cfg.beta2.powi(t));
                p[i] -= cfg.lr * mh / (vh.sqrt() + cfg.eps);
            }
        }
        p
    }

    #[test]
    fn adam_matches_hand_computed_values() {
        // lr 0.1, b1 0.9, b2 0.999, eps 1e-8; p0 = [1, -2, 0.5]; g1 = [0.5, -1, 2]; g2 = [1, 1, -2].
        // Step 1: m = 0.1 g1, v = 0.001 g1², m̂ = g1, v̂ = g1², update = lr * sign(g1) (eps
        //   negligible): p1 = [0.9, -1.9, 0.4].
        // Step 2, first entry: m = 0.9*0.05 + 0.1*1 = 0.145; v = 0.999*0.00025 + 0.001*1
        //   = 0.00124975; m̂ = 0.145/0.19 = 0.763157894736842; v̂ = 0.00124975/0.001999
        //   = 0.625187593796898; sqrt = 0.790688051; update = 0.1*0.763157895/0.790688051
        //   = 0.096518229 -> p = 0.803481771.
        //   Second entry: m = 0.9*(-0.1) + 0.1*1 = 0.01; v = 0.999*0.001 + 0.001 = 0.001999;
        //   m̂ = 0.0526315789; v̂ = 1; update = 0.00526315789 -> p = -1.905263158.
        //   Third entry: m = 0.9*0.2 - 0.2 = -0.02; v = 0.999*0.004 + 0.004 = 0.007996;
        //   m̂ = -0.105263158; v̂ = 4; update = -0.00526315789 -> p = 0.405263158.
        let cfg = AdamConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        };
        let mut adam = Adam::new(3, cfg);
        let mut p = vec![1.0f32, -2.0, 0.5];
        adam.step(&mut p, &[0.5, -1.0, 2.0]);
        let e1 = [0.9f32, -1.9, 0.4];
        for i in 0..3 {
            assert!(
                (p[i] - e1[i]).abs() < 1e-6,
                "step 1 [{i}]: {} vs {}",
                p[i],
                e1[i]
            );
        }
        adam.step(&mut p, &[1.0, 1.0, -2.0]);
        let e2 = [0.803481771f64, -1.905263158, 0.405263158];
        for i in 0..3 {
            assert!(
                (p[i] as f64 - e2[i]).abs() < 1e-6,
                "step 2 [{i}]: {} vs {}",
                p[i],
                e2[i]
            );
        }
        assert_eq!(adam.t, 2);
        // and against the straightforward f64 formula for 3 steps
        let grads = vec![
            vec![0.5, -1.0, 2.0],
            vec![1.0, 1.0, -2.0],
            vec![-0.3, 0.2, 0.7],
        ];
        adam.step(&mut p, &[-0.3, 0.2, 0.7]);
        let r = adam_reference(&[1.0, -2.0, 0.5], &grads, cfg);
        for i in 0..3 {
            assert!(
                (p[i] as f64 - r[i]).abs() < 1e-6,
                "step 3 [{i}]: {} vs {}",
                p[i],
                r[i]
            );
        }
    }

    #[test]
    fn adam_flushes_subnormal_moments_and_vector_path_matches_scalar() {
        let cfg = AdamConfig::default();
        let n = 37; // a masked tail on the 16-lane path
        let mut rng = StdRng::seed_from_u64(21);
        let mut a = Adam::new(n, cfg);
        for (i, (m, v)) in a.m.iter_mut().zip(a.v.iter_mut()).enumerate() {
            *m = if i % 3 == 0 {
                1e-45
            } else {
                rng.random_range(-1e-3f32..1e-3)
            };
            *v = if i % 5 == 0 {
                1e-44
            } else {
                rng.random_range(0f32..1e-6)
            };
        }
        let g: Vec<f32> = (0..n)
            .map(|i| {
                if i % 3 == 0 {
                    0.0
                } else {
                    rng.random_range(-1f32..1.0)
                }
            })
            .collect();
        let p0: Vec<f32> = (0..n).map(|_| rng.random_range(-1f32..1.0)).collect();
        let (mut p, mut b) = (p0.clone(), a.clone());
        a.step(&mut p, &g);
        for (i, m) in a.m.iter().enumerate() {
            assert!(!m.is_subnormal(), "m[{i}] = {m:e}");
            if i % 3 == 0 {
                assert_eq!(*m, 0.0);
            }
        }
        assert!(a.v.iter().all(|v| !v.is_subnormal()));
        // the same step in plain scalar code
        let k = b.begin_step();
        let mut q = p0;
        for i in 0..n {
            b.m[i] = flush(k.b1 * b.m[i] + k.one_m_b1 * g[i]);
            b.v[i] = flush(k.b2 * b.v[i] + k.one_m_b2 * g[i] * g[i]);
            q[i] -= k.step * b.m[i] / (b.v[i].sqrt() * k.inv_sqrt_bc2 + k.eps);
        }
        assert_eq!(p, q);
        assert_eq!(a, b);
    }

    #[test]
    fn adam_step_moves_every_parameter_and_step_mlp_matches_step() {
        let mut rng = StdRng::seed_from_u64(9);
        let mut mlp = Mlp::<f32>::new(&[3, 7, 2], Activation::Relu, Activation::Tanh);
        mlp.init_ddpg(0.1, &mut rng);
        let grads: Vec<f32> = (0..mlp.num_params())
            .map(|_| rng.random_range(0.01f32..1.0) * if rng.random::<bool>() { 1.0 } else { -1.0 })
            .collect();
        let before = mlp.flat_params();
        let mut a1 = Adam::new(mlp.num_params(), AdamConfig::default());
        let mut a2 = a1.clone();
        let mut m2 = mlp.clone();
        a1.step_mlp(&mut mlp, &grads);
        let after = mlp.flat_params();
        for (i, (b, a)) in before.iter().zip(&after).enumerate() {
            assert_ne!(b, a, "parameter {i} did not move");
            // first step moves by ~lr against the gradient sign
            assert!(((b - a) - 1e-3 * grads[i].signum()).abs() < 1e-5);
        }
        let mut flat = m2.flat_params();
        a2.step(&mut flat, &grads);
        m2.load_flat(&flat).unwrap();
        assert_eq!(m2.flat_params(), after);
        assert_eq!(a1, a2);
    }
}
