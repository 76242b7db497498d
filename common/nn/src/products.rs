//! The products and element-wise passes of the layers: f32 through `crate::gemm`, f64 through
//! nalgebra (see the module doc of common/nn/src/lib.rs).

use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut, Dyn};

use super::*;

#[inline]
pub(super) fn c<T: Scalar>(x: f64) -> T {
    T::of_f64(x)
}

/// nalgebra's `gemm` hands a dynamic `f32`/`f64` product to `matrixmultiply` only when the
/// output's rows and columns and the left operand's rows and columns all exceed this; otherwise
/// it runs its generic fallback: one `gemv` per output column, i.e. one `axcpy` per column of the
/// left operand. That fallback walks a column as a slice of `(len - 1) * stride + 1` elements
/// *times* its stride, so it reads out of bounds for a left operand (or output) whose row
/// stride is not 1, e.g. a transposed view. Every product below therefore gives nalgebra's
/// fallback only contiguous (column-major, unit row stride) left operands and outputs,
/// transposing small operands explicitly into preallocated [`Scratch`] buffers; transposed views
/// go only to `matrixmultiply` (which takes arbitrary strides) and to `tr_mul_to`, whose dot
/// products index every element through both strides.
pub(super) const NALGEBRA_SMALL: usize = 5;

#[inline]
pub(super) fn big(m: usize, n: usize, p: usize) -> bool {
    m > NALGEBRA_SMALL && n > NALGEBRA_SMALL && p > NALGEBRA_SMALL
}

/// The transpose of a column-major `r×c` matrix as a strided `c×r` view (no copy).
pub(super) fn tview<T: Scalar>(m: &DMatrix<T>) -> DMatrixView<'_, T, Dyn, Dyn> {
    let (r, cc) = m.shape();
    DMatrixView::<T, Dyn, Dyn>::from_slice_with_strides(m.as_slice(), cc, r, r.max(1), 1)
}

/// Reusable operand and result buffers for the products that need a contiguous transpose.
#[derive(Clone, Debug, Default)]
pub(crate) struct Scratch<T: Scalar> {
    lhs: Vec<T>,
    rhs: Vec<T>,
    out: Vec<T>,
}

/// `buf` as `len` zeros (a reused buffer, no allocation once it is large enough).
pub(super) fn zeroed<T: Scalar>(buf: &mut Vec<T>, len: usize) -> &mut [T] {
    buf.clear();
    buf.resize(len, T::zero());
    buf
}

/// `buf` as `len` elements of whatever it held (for a result the caller overwrites entirely:
/// the f32 kernels' outputs and transposes, which write every element).
pub(super) fn sized<T: Scalar>(buf: &mut Vec<T>, len: usize) -> &mut [T] {
    // never shrinks, so that buffers reused for several shapes are not zero-filled again
    if buf.len() < len {
        buf.resize(len, T::zero());
    }
    &mut buf[..len]
}

/// The transpose of `a` (`r×c`) written contiguously into `buf`, as a `c×r` view of it.
pub(super) fn transposed<'b, T: Scalar>(a: &DMatrix<T>, buf: &'b mut Vec<T>) -> DMatrixView<'b, T> {
    let (r, cc) = a.shape();
    a.transpose_to(&mut DMatrixViewMut::from_slice(zeroed(buf, r * cc), cc, r));
    DMatrixView::from_slice(buf, cc, r)
}

/// The inner dimension of `out = x · y` for operands of shapes `x` and `y` (as the product
/// sees them, after any transpose), after checking that they agree and that `out` holds the
/// `x.0 × y.1` result.
fn inner_dim(what: &str, out: usize, x: (usize, usize), y: (usize, usize)) -> usize {
    assert!(
        x.1 == y.0 && out == x.0 * y.1,
        "{what}: shape mismatch: {x:?} · {y:?} into {out} elements"
    );
    x.1
}

/// Rows of one AVX-512 register: an f32 product with fewer output rows than this but more
/// columns is computed transposed, so that the kernels' registers fill.
pub(super) const FAST_ROWS: usize = 16;

/// `dst (c×r, column-major) = srcᵀ` for a column-major `r×c` `src`.
pub(super) fn transpose_into<T: Copy>(src: &[T], r: usize, c: usize, dst: &mut [T]) {
    assert!(
        src.len() == r * c && dst.len() == r * c,
        "transpose: not r×c"
    );
    if r == 0 || c == 0 {
        return;
    }
    // column j of `src` is row j of `dst`: elements j, j + c, j + 2c, ...
    for (j, col) in src.chunks_exact(r).enumerate() {
        for (d, &v) in dst[j..].iter_mut().step_by(c).zip(col) {
            *d = v;
        }
    }
}

/// `out (m×n) = a (m×p) * b (p×n)` (column-major slices).
pub(super) fn gemm_nn<T: Scalar>(out: &mut [T], a: &DMatrix<T>, b: &DMatrix<T>) {
    let p = inner_dim("gemm_nn", out.len(), a.shape(), b.shape());
    let (m, n) = (a.nrows(), b.ncols());
    if T::HAS_FAST_GEMM {
        T::fast_gemm(
            Operands::new(m, n, p, a.as_slice(), Rhs::colmajor(b.as_slice(), p)),
            out,
            Epilogue::None,
        );
        return;
    }
    let mut o = DMatrixViewMut::from_slice(out, m, n);
    if m > NALGEBRA_SMALL {
        // matrixmultiply if `n` and `p` are large too, else nalgebra's fallback on a
        // contiguous `a` and output
        o.gemm(T::one(), a, b, T::zero());
    } else {
        // few output rows: dot products of `a`'s rows with `b`'s columns
        tview(a).tr_mul_to(b, &mut o);
    }
}

/// The products that need a contiguous transpose of an operand (the backward pass's).
impl<T: Scalar> Scratch<T> {
    /// `out (m×n) = a (m×p) * bᵀ` with `b` of shape `n×p`.
    pub(super) fn gemm_nt(&mut self, out: &mut [T], a: &DMatrix<T>, b: &DMatrix<T>) {
        let s = self;
        let (n, bp) = b.shape();
        let p = inner_dim("gemm_nt", out.len(), a.shape(), (bp, n));
        let m = a.nrows();
        if T::HAS_FAST_GEMM {
            if m < FAST_ROWS && n >= FAST_ROWS {
                // few output rows (an output layer's weights): outᵀ (n×m) = b aᵀ fills the registers;
                // a 1×n matrix and its n×1 transpose have the same storage
                let at = Rhs::transposed(a.as_slice(), m);
                if m == 1 {
                    T::fast_gemm(
                        Operands::new(n, m, p, b.as_slice(), at),
                        out,
                        Epilogue::None,
                    );
                } else {
                    T::fast_gemm(
                        Operands::new(n, m, p, b.as_slice(), at),
                        sized(&mut s.out, n * m),
                        Epilogue::None,
                    );
                    T::transpose(&s.out[..n * m], n, m, out);
                }
            } else {
                T::fast_gemm(
                    Operands::new(m, n, p, a.as_slice(), Rhs::transposed(b.as_slice(), n)),
                    out,
                    Epilogue::None,
                );
            }
            return;
        }
        if big(m, n, p) {
            DMatrixViewMut::from_slice(out, m, n).gemm(T::one(), a, &tview(b), T::zero());
        } else if m > NALGEBRA_SMALL {
            let bt = transposed(b, &mut s.rhs);
            DMatrixViewMut::from_slice(out, m, n).gemm(T::one(), a, &bt, T::zero());
        } else if n > NALGEBRA_SMALL {
            // few output rows: outᵀ (n×m) = b aᵀ with `b` contiguous
            let at = transposed(a, &mut s.lhs);
            if m == 1 {
                // a 1×n matrix and its n×1 transpose have the same storage
                DMatrixViewMut::from_slice(out, n, m).gemm(T::one(), b, &at, T::zero());
            } else {
                let mut ot = DMatrixViewMut::from_slice(zeroed(&mut s.out, n * m), n, m);
                ot.gemm(T::one(), b, &at, T::zero());
                ot.transpose_to(&mut DMatrixViewMut::from_slice(out, m, n));
            }
        } else {
            tview(a).tr_mul_to(&tview(b), &mut DMatrixViewMut::from_slice(out, m, n));
        }
    }

    /// `out (m×n) = aᵀ * b` with `a` of shape `p×m`.
    pub(super) fn gemm_tn(&mut self, out: &mut [T], a: &DMatrix<T>, b: &DMatrix<T>) {
        self.gemm_tn_backprop(out, a, b, None);
    }

    /// [`Scratch::gemm_tn`], then, given `(act, a_l)`, times the activation's derivative at its
    /// output `a_l` (`out`'s shape): one backpropagation step `(wᵀ g) ⊙ act'(a_l)`. A ReLU's
    /// gate is fused into the f32 kernels' stores.
    pub(super) fn gemm_tn_backprop(
        &mut self,
        out: &mut [T],
        a: &DMatrix<T>,
        b: &DMatrix<T>,
        below: Option<(Activation, &[T])>,
    ) {
        let s = self;
        let (ap, m) = a.shape();
        let p = inner_dim("gemm_tn", out.len(), (m, ap), b.shape());
        let n = b.ncols();
        // a ReLU's gate is fused into the f32 kernels; any other derivative is a pass after
        let mut after = below;
        if T::HAS_FAST_GEMM {
            let ep = match below {
                Some((Activation::Relu, gate)) => {
                    after = None;
                    Epilogue::ReluGate(gate)
                }
                _ => Epilogue::None,
            };
            // the kernels want a contiguous left operand: aᵀ (a 1×m matrix is its own transpose)
            let b = Rhs::colmajor(b.as_slice(), p);
            if p == 1 {
                T::fast_gemm(Operands::new(m, n, p, a.as_slice(), b), out, ep);
            } else {
                T::transpose(a.as_slice(), p, m, sized(&mut s.lhs, m * p));
                T::fast_gemm(Operands::new(m, n, p, &s.lhs[..m * p], b), out, ep);
            }
        } else {
            s.gemm_tn_nalgebra(out, a, b, m, n, p);
        }
        if let Some((act, a_l)) = after {
            act.backprop_in_place(out, a_l);
        }
    }

    /// The f64 (nalgebra) path of [`Scratch::gemm_tn_backprop`]'s product.
    fn gemm_tn_nalgebra(
        &mut self,
        out: &mut [T],
        a: &DMatrix<T>,
        b: &DMatrix<T>,
        m: usize,
        n: usize,
        p: usize,
    ) {
        let s = self;
        let mut o = DMatrixViewMut::from_slice(out, m, n);
        if big(m, n, p) {
            o.gemm(T::one(), &tview(a), b, T::zero());
        } else if m > NALGEBRA_SMALL && p <= NALGEBRA_SMALL {
            // short inner dimension: nalgebra's fallback on a contiguous aᵀ (a 1×m matrix and its
            // m×1 transpose have the same storage)
            let at = if p == 1 {
                DMatrixView::from_slice(a.as_slice(), m, 1)
            } else {
                transposed(a, &mut s.lhs)
            };
            o.gemm(T::one(), &at, b, T::zero());
        } else {
            // dot products of `a`'s and `b`'s contiguous columns
            a.tr_mul_to(b, &mut o);
        }
    }
}

/// `out = act(a b + bias)`: for a ReLU in f32 the bias and the select are fused into the
/// kernels' stores, otherwise [`gemm_nn`] then [`bias_act`] (the same bits).
pub(super) fn gemm_nn_bias_act<T: Scalar>(
    out: &mut [T],
    a: &DMatrix<T>,
    b: &DMatrix<T>,
    bias: &[T],
    act: Activation,
) {
    if T::HAS_FAST_GEMM && act == Activation::Relu {
        let p = inner_dim("gemm_nn", out.len(), a.shape(), b.shape());
        let (m, n) = (a.nrows(), b.ncols());
        let b = Rhs::colmajor(b.as_slice(), p);
        T::fast_gemm(
            Operands::new(m, n, p, a.as_slice(), b),
            out,
            Epilogue::BiasRelu(bias),
        );
        return;
    }
    gemm_nn(out, a, b);
    bias_act(out, bias, act);
}

/// `out[:, j] += bias` for every column, then the activation.
pub(super) fn bias_act<T: Scalar>(out: &mut [T], bias: &[T], act: Activation) {
    crate::gemm::wide(|| {
        if !bias.is_empty() {
            for col in out.chunks_exact_mut(bias.len()) {
                for (o, &bi) in col.iter_mut().zip(bias) {
                    *o += bi;
                }
            }
        }
        act.apply_in_place(out);
    })
}
