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
//! `f32` products (training) go through [`crate::gemm`]'s packing-free fused multiply-add
//! kernels, which give the same bits on every CPU. `f64` products (the gradient checks) go
//! through nalgebra (`gemm`, `tr_mul_to`, `gemv`), which hands dynamic products with every
//! dimension above 5 to `matrixmultiply`; transposed operands are strided views there. Below
//! that size nalgebra's fallback needs contiguous operands (see `NALGEBRA_SMALL`). Bias, activation and activation derivative are element-wise passes over
//! the product. [`Mlp::predict_colwise`] runs one `gemv` per column, so a column's result is
//! bitwise independent of the batch it is computed in (used by the MDN sampler).

use anyhow::{bail, ensure, Result};
use nalgebra::{DMatrix, DMatrixView, DMatrixViewMut, DVector, Dyn};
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
    /// Whether [`Scalar::fast_gemm`] is implemented (`f32`); otherwise the products use
    /// nalgebra.
    const HAS_FAST_GEMM: bool = false;
    /// `out (m×n, column-major) = a (m×p, column-major) · b`, `b`'s element `(k, j)` at
    /// `b[k * rs + j * cs]`, through [`crate::gemm`]'s packing-free kernels.
    #[allow(clippy::too_many_arguments)]
    fn fast_gemm(
        _m: usize,
        _n: usize,
        _p: usize,
        _a: &[Self],
        _b: &[Self],
        _rs: usize,
        _cs: usize,
        _out: &mut [Self],
    ) {
        unreachable!("fast_gemm is only called where HAS_FAST_GEMM is true")
    }
    /// `dst (c×r) = srcᵀ` for a column-major `r×c` `src` (`f32`: [`crate::gemm::transpose`]).
    fn transpose(src: &[Self], r: usize, c: usize, dst: &mut [Self]) {
        transpose_into(src, r, c, dst)
    }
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
    const HAS_FAST_GEMM: bool = true;
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn fast_gemm(
        m: usize,
        n: usize,
        p: usize,
        a: &[f32],
        b: &[f32],
        rs: usize,
        cs: usize,
        out: &mut [f32],
    ) {
        crate::gemm::gemm(m, n, p, a, crate::gemm::Rhs { data: b, rs, cs }, out);
    }
    fn transpose(src: &[f32], r: usize, c: usize, dst: &mut [f32]) {
        crate::gemm::transpose(src, r, c, dst)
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
const NALGEBRA_SMALL: usize = 5;

#[inline]
fn big(m: usize, n: usize, p: usize) -> bool {
    m > NALGEBRA_SMALL && n > NALGEBRA_SMALL && p > NALGEBRA_SMALL
}

/// The transpose of a column-major `r×c` matrix as a strided `c×r` view (no copy).
fn tview<T: Scalar>(m: &DMatrix<T>) -> DMatrixView<'_, T, Dyn, Dyn> {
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

/// The transpose of `a` (`r×c`) written contiguously into `buf`, as a `c×r` view of it.
fn transposed<'b, T: Scalar>(a: &DMatrix<T>, buf: &'b mut Vec<T>) -> DMatrixView<'b, T> {
    let (r, cc) = a.shape();
    buf.clear();
    buf.resize(r * cc, T::zero());
    a.transpose_to(&mut DMatrixViewMut::from_slice(buf, cc, r));
    DMatrixView::from_slice(buf, cc, r)
}

/// Rows of one AVX-512 register: an f32 product with fewer output rows than this but more
/// columns is computed transposed, so that the kernels' registers fill.
const FAST_ROWS: usize = 16;

/// `dst (c×r, column-major) = srcᵀ` for a column-major `r×c` `src`.
fn transpose_into<T: Copy>(src: &[T], r: usize, c: usize, dst: &mut [T]) {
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
fn gemm_nn<T: Scalar>(out: &mut [T], m: usize, n: usize, a: &DMatrix<T>, b: &DMatrix<T>) {
    let p = a.ncols();
    assert_eq!(
        (a.nrows(), b.nrows(), b.ncols(), out.len()),
        (m, p, n, m * n),
        "gemm_nn: shape mismatch"
    );
    if T::HAS_FAST_GEMM {
        T::fast_gemm(m, n, p, a.as_slice(), b.as_slice(), 1, p, out);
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

/// `out (m×n) = a (m×p) * bᵀ` with `b` of shape `n×p`.
fn gemm_nt<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    a: &DMatrix<T>,
    b: &DMatrix<T>,
    s: &mut Scratch<T>,
) {
    let p = a.ncols();
    assert_eq!(
        (a.nrows(), b.nrows(), b.ncols(), out.len()),
        (m, n, p, m * n),
        "gemm_nt: shape mismatch"
    );
    if T::HAS_FAST_GEMM {
        if m < FAST_ROWS && n >= FAST_ROWS {
            // few output rows (an output layer's weights): outᵀ (n×m) = b aᵀ fills the registers
            if m == 1 {
                // a 1×n matrix and its n×1 transpose have the same storage
                T::fast_gemm(n, m, p, b.as_slice(), a.as_slice(), m, 1, out);
            } else {
                s.out.clear();
                s.out.resize(n * m, T::zero());
                T::fast_gemm(n, m, p, b.as_slice(), a.as_slice(), m, 1, &mut s.out);
                T::transpose(&s.out, n, m, out);
            }
        } else {
            T::fast_gemm(m, n, p, a.as_slice(), b.as_slice(), n, 1, out);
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
            s.out.clear();
            s.out.resize(n * m, T::zero());
            let mut ot = DMatrixViewMut::from_slice(&mut s.out, n, m);
            ot.gemm(T::one(), b, &at, T::zero());
            ot.transpose_to(&mut DMatrixViewMut::from_slice(out, m, n));
        }
    } else {
        tview(a).tr_mul_to(&tview(b), &mut DMatrixViewMut::from_slice(out, m, n));
    }
}

/// `out (m×n) = aᵀ * b` with `a` of shape `p×m`.
fn gemm_tn<T: Scalar>(
    out: &mut [T],
    m: usize,
    n: usize,
    a: &DMatrix<T>,
    b: &DMatrix<T>,
    s: &mut Scratch<T>,
) {
    let p = a.nrows();
    assert_eq!(
        (a.ncols(), b.nrows(), b.ncols(), out.len()),
        (m, p, n, m * n),
        "gemm_tn: shape mismatch"
    );
    if T::HAS_FAST_GEMM {
        // the kernels want a contiguous left operand: aᵀ (a 1×m matrix is its own transpose)
        if p == 1 {
            T::fast_gemm(m, n, p, a.as_slice(), b.as_slice(), 1, p, out);
        } else {
            s.lhs.clear();
            s.lhs.resize(m * p, T::zero());
            T::transpose(a.as_slice(), p, m, &mut s.lhs);
            T::fast_gemm(m, n, p, &s.lhs, b.as_slice(), 1, p, out);
        }
        return;
    }
    let mut o = DMatrixViewMut::from_slice(out, m, n);
    if big(m, n, p) {
        o.gemm(T::one(), &tview(a), b, T::zero());
    } else if m > NALGEBRA_SMALL && p <= NALGEBRA_SMALL {
        // short inner dimension: nalgebra's fallback on a contiguous aᵀ
        if p == 1 {
            // a 1×m matrix and its m×1 transpose have the same storage
            o.gemm(
                T::one(),
                &DMatrixView::from_slice(a.as_slice(), m, 1),
                b,
                T::zero(),
            );
        } else {
            let at = transposed(a, &mut s.lhs);
            o.gemm(T::one(), &at, b, T::zero());
        }
    } else {
        // dot products of `a`'s and `b`'s contiguous columns
        a.tr_mul_to(b, &mut o);
    }
}

/// `out[:, j] += bias` for every column, then the activation.
fn bias_act<T: Scalar>(out: &mut [T], bias: &[T], act: Activation) {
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
        crate::gemm::wide(|| match self {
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
        })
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

    /// `act(w x + b)` into `out`: the product, then one element-wise bias + activation pass.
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
        gemm_nn(out.as_mut_slice(), m, n, &self.w, x);
        bias_act(out.as_mut_slice(), self.b.as_slice(), act);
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
        let mut s = Scratch::default();
        let mut dw = DMatrix::zeros(self.outputs(), self.inputs());
        gemm_nt(
            dw.as_mut_slice(),
            self.outputs(),
            self.inputs(),
            grad_out,
            x,
            &mut s,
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
            &mut s,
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
    crate::gemm::wide(|| {
        for col in g.as_slice().chunks_exact(out.len()) {
            for (o, &v) in out.iter_mut().zip(col) {
                *o += v;
            }
        }
    })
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
    scratch: Scratch<T>,
}

impl<T: Scalar> BackpropWs<T> {
    pub fn new() -> Self {
        BackpropWs {
            bufs: Vec::new(),
            scratch: Scratch::default(),
        }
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

    /// Forward pass computed column by column (one nalgebra `gemv` per column and layer, on
    /// contiguous operands, then the bias and activation): output column `j` depends only on
    /// input column `j` and is bitwise identical whatever the batch size or the column's
    /// position. [`Mlp::predict`] may choose a different product by shape; this one is used
    /// where reproducibility across batching matters.
    pub fn predict_colwise(&self, x: &DMatrix<T>) -> DMatrix<T> {
        assert_eq!(x.nrows(), self.input_dim());
        let batch = x.ncols();
        let mut cur = x.clone();
        let mut next = DMatrix::<T>::zeros(0, 0);
        for l in 0..self.layers.len() {
            let layer = &self.layers[l];
            let (o, i) = layer.w.shape();
            debug_assert_eq!(cur.nrows(), i);
            if next.shape() != (o, batch) {
                next = DMatrix::zeros(o, batch);
            }
            for j in 0..batch {
                // contiguous `w` and columns: safe on nalgebra's small-matrix path too
                next.column_mut(j)
                    .gemv(T::one(), &layer.w, &cur.column(j), T::zero());
            }
            bias_act(next.as_mut_slice(), layer.b.as_slice(), self.act_of(l));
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
        let BackpropWs { bufs, scratch } = ws;
        bufs.truncate(n + 1);
        while bufs.len() < n + 1 {
            bufs.push(DMatrix::zeros(0, 0));
        }
        // bufs[l + 1] holds dL/dz_l (pre-activation gradient of layer l).
        {
            let top = &mut bufs[n];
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
            let (lo, hi) = bufs.split_at_mut(l + 1);
            let g = &hi[0];
            if let Some(grads) = grads.as_deref_mut() {
                let (wpart, bpart) = grads[off..off + o * i + o].split_at_mut(o * i);
                gemm_nt(wpart, o, i, g, &tape.acts[l], scratch);
                row_sums_into(g, bpart);
            }
            if l == 0 && !input {
                break;
            }
            let gx = &mut lo[l];
            if gx.shape() != (i, batch) {
                *gx = DMatrix::zeros(i, batch);
            }
            // dL/dz_{l-1} = (wᵀ g) ⊙ act'(a_l); plain dL/dx below the first layer
            gemm_tn(gx.as_mut_slice(), i, batch, &layer.w, g, scratch);
            if l > 0 {
                self.hidden
                    .backprop_in_place(gx.as_mut_slice(), tape.acts[l].as_slice());
            }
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
        crate::gemm::wide(|| {
            for (a, b) in self.layers.iter_mut().zip(&other.layers) {
                for (x, &y) in a.w.as_mut_slice().iter_mut().zip(b.w.as_slice()) {
                    *x = keep * *x + t * y;
                }
                for (x, &y) in a.b.as_mut_slice().iter_mut().zip(b.b.as_slice()) {
                    *x = keep * *x + t * y;
                }
            }
        })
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
        // Check the sizes against the parameters before allocating: corrupt sizes must be an
        // error, not an overflow or a huge allocation.
        let count = r.sizes.windows(2).try_fold(0usize, |n, w| {
            w[0].checked_mul(w[1])
                .and_then(|weights| weights.checked_add(w[1]))
                .and_then(|layer| n.checked_add(layer))
        });
        if count != Some(r.params.len()) {
            return Err(serde::de::Error::custom(format!(
                "Mlp sizes {:?} do not match its {} parameters",
                r.sizes,
                r.params.len()
            )));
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

/// [`Adam::update`] compiled for the widest vectors of [`crate::gemm::current`]'s kernel (the
/// same IEEE operations at any width, so the same bits; tested in `ddpg.rs`).
fn adam_update(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    use crate::gemm::Kernel;
    match crate::gemm::current() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `current` only returns kernels this CPU supports.
        Kernel::Avx512 => unsafe { adam_update_512(k, p, g, m, v) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Kernel::Avx2 => unsafe { adam_update_256(k, p, g, m, v) },
        _ => Adam::update(k, p, g, m, v),
    }
}

/// # Safety
/// The CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_update_512(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    Adam::update(k, p, g, m, v)
}

/// # Safety
/// The CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn adam_update_256(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    Adam::update(k, p, g, m, v)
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

    /// The element-wise update (a plain loop; the compiler vectorises it).
    #[inline(always)]
    fn update(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        assert!(g.len() == p.len() && m.len() == p.len() && v.len() == p.len());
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
        adam_update(&k, params, grads, &mut self.m, &mut self.v);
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
                adam_update(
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
        // Every dispatch class: all dimensions > 5 (matrixmultiply, strided views), few output
        // rows, few output columns, short inner dimension (p = 1 and p > 1), in all three
        // product forms; one scratch reused across shapes; outputs prefilled with NaN (a
        // product must not read its output).
        let mut rng = StdRng::seed_from_u64(99);
        let mut s = Scratch::default();
        for &m in &[1usize, 2, 4, 5, 6, 7, 8, 9, 17, 64] {
            for &n in &[1usize, 2, 3, 6, 9, 64] {
                for &p in &[1usize, 2, 4, 6, 8, 13, 64] {
                    let a = rand_mat(m, p, &mut rng, 1.0);
                    let b = rand_mat(p, n, &mut rng, 1.0);
                    // naive reference, independent of nalgebra's product code
                    let reference = DMatrix::from_fn(m, n, |i, j| {
                        (0..p).map(|k| a[(i, k)] * b[(k, j)]).sum::<f64>()
                    });
                    let close = |out: &[f64], what: &str| {
                        let err = (DMatrix::from_column_slice(m, n, out) - &reference)
                            .abs()
                            .max();
                        assert!(err < 1e-12, "{what} {m}x{p}x{n}: error {err}");
                    };
                    let mut out = vec![f64::NAN; m * n];
                    gemm_nn(&mut out, m, n, &a, &b);
                    close(&out, "nn");
                    let bt = b.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    gemm_nt(&mut out, m, n, &a, &bt, &mut s);
                    close(&out, "nt");
                    let at = a.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    gemm_tn(&mut out, m, n, &at, &b, &mut s);
                    close(&out, "tn");
                }
            }
        }
    }

    /// The same product forms in f32 (the training type) against f64, and a layer's
    /// bias + activation and the activation-derivative passes against a direct formula.
    #[test]
    fn f32_products_and_activation_passes_match_reference() {
        let mut rng = StdRng::seed_from_u64(17);
        let mut s = Scratch::default();
        for &m in &[1usize, 2, 7, 16, 33, 64, 65] {
            for &n in &[1usize, 3, 6, 13, 64] {
                for &p in &[1usize, 2, 5, 6, 64] {
                    let a = rand_mat(m, p, &mut rng, 1.0);
                    let b = rand_mat(p, n, &mut rng, 1.0);
                    let prod = &a * &b;
                    let (a32, b32) = (a.map(|v| v as f32), b.map(|v| v as f32));
                    let tol = 1e-5 * (p as f64 + 1.0);
                    let check = |got: &[f32], want: &DMatrix<f64>, what: &str| {
                        for (g, w) in got.iter().zip(want.iter()) {
                            assert!(
                                (*g as f64 - w).abs() <= tol,
                                "{what} {m}x{p}x{n}: {g} vs {w}"
                            );
                        }
                    };
                    let mut out = vec![f32::NAN; m * n];
                    gemm_nn(&mut out, m, n, &a32, &b32);
                    check(&out, &prod, "nn");
                    out.iter_mut().for_each(|v| *v = f32::NAN);
                    gemm_nt(&mut out, m, n, &a32, &b32.transpose(), &mut s);
                    check(&out, &prod, "nt");
                    out.iter_mut().for_each(|v| *v = f32::NAN);
                    gemm_tn(&mut out, m, n, &a32.transpose(), &b32, &mut s);
                    check(&out, &prod, "tn");
                }
            }
        }
        let mut lin = Linear::<f32>::new(6, 9);
        lin.init_uniform(1.0, &mut rng);
        let x = DMatrix::<f32>::from_fn(6, 7, |_, _| rng.random_range(-1.0..1.0));
        let z = DMatrix::from_fn(9, 7, |i, j| {
            lin.b[i] + (0..6).map(|k| lin.w[(i, k)] * x[(k, j)]).sum::<f32>()
        });
        let g = DMatrix::<f32>::from_fn(9, 7, |_, _| rng.random_range(-1.0..1.0));
        for (act, f) in [
            (Activation::Identity, (|v| v) as fn(f32) -> f32),
            (Activation::Relu, |v: f32| v.max(0.0)),
            (Activation::Tanh, |v: f32| v.tanh()),
        ] {
            let mut out = DMatrix::zeros(0, 0);
            lin.forward_act_into(&x, &mut out, act);
            assert!((&out - z.map(f)).abs().max() < 1e-5, "{act:?}");
            let mut d = g.clone();
            act.backprop_in_place(d.as_mut_slice(), out.as_slice());
            let want = g.zip_map(&out, |gi, ai| match act {
                Activation::Identity => gi,
                Activation::Relu => {
                    if ai > 0.0 {
                        gi
                    } else {
                        0.0
                    }
                }
                Activation::Tanh => gi * (1.0 - ai * ai),
            });
            assert_eq!(d, want, "{act:?}");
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

    /// The f32 products (the packing-free kernels, with the transposed layouts of the
    /// backward pass) agree with the same network cast to f64, which runs on nalgebra, for
    /// every branch of `gemm_nn`/`gemm_nt`/`gemm_tn`: output layers of 1 and 2 rows, input
    /// layers of 2 and 4 columns, batches of 1, 5 and 64.
    #[test]
    fn f32_fast_products_match_the_f64_nalgebra_products() {
        let mut rng = StdRng::seed_from_u64(21);
        for (sizes, batch) in [
            (vec![2, 64, 64, 2], 64usize),
            (vec![4, 64, 64, 1], 64),
            (vec![4, 64, 64, 1], 5),
            (vec![2, 17, 3], 1),
            (vec![3, 20, 9], 33),
        ] {
            let mut net = Mlp::<f32>::new(&sizes, Activation::Relu, Activation::Tanh);
            net.init_fan_in(&mut rng);
            let x = rand_mat(sizes[0], batch, &mut rng, 1.0);
            let g = rand_mat(*sizes.last().unwrap(), batch, &mut rng, 1.0);
            let wide = net.cast::<f64>();
            let tape64 = wide.forward(&x);
            let (grads64, gx64) = wide.backward(&tape64, &g);
            let tape = net.forward(&x.cast::<f32>());
            let (grads, gx) = net.backward(&tape, &g.cast::<f32>());
            let close = |what: &str, a: &[f32], b: &[f64]| {
                assert_eq!(a.len(), b.len());
                for (i, (&a, &b)) in a.iter().zip(b).enumerate() {
                    assert!(
                        (a as f64 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "{sizes:?} batch {batch} {what}[{i}]: f32 {a} vs f64 {b}"
                    );
                }
            };
            close(
                "output",
                tape.output().as_slice(),
                tape64.output().as_slice(),
            );
            close("param grads", &grads, &grads64);
            close("input grads", gx.as_slice(), gx64.as_slice());
        }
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
    fn adam_flushes_subnormal_moments_and_matches_scalar_formula() {
        let cfg = AdamConfig::default();
        let n = 37; // not a multiple of any vector width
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
