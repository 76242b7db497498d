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
//! the product (for a ReLU in f32, fused into the kernels' stores: [`crate::gemm::Epilogue`]).
//! [`Mlp::infer_into`] and [`Mlp::infer_input_grad`] run f32 networks batch-major without a
//! tape, for the passes nothing takes weight gradients of. [`Mlp::predict_colwise`] runs one `gemv` per column, so a column's result is
//! bitwise independent of the batch it is computed in (used by the MDN sampler).

use mdnp_kernels::gemm::{Epilogue, Operands, Rhs};
// the kernels under the names the files use (`crate::gemm`, `crate::tanh`, `crate::cpu`)
use anyhow::{bail, ensure, Result};
use mdnp_kernels::{cpu, gemm, tanh};
use nalgebra::{DMatrix, DVector};
use rand::Rng;
use serde::{Deserialize, Serialize};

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
    /// `out (m×n, column-major) = a (m×p, column-major) · b`, then `ep`, through
    /// [`crate::gemm`]'s packing-free kernels.
    fn fast_gemm(ops: Operands<'_, Self>, out: &mut [Self], ep: Epilogue<'_, Self>) {
        let _ = (ops, out, ep);
        unreachable!("fast_gemm is only called where HAS_FAST_GEMM is true")
    }
    /// `v[i] = tanh(v[i])` (`f32`: [`crate::tanh`], the same bits on every machine).
    fn tanh_in_place(v: &mut [Self]) {
        v.iter_mut().for_each(|x| *x = x.tanh());
    }
    /// `dst (c×r) = srcᵀ` for a column-major `r×c` `src` (`f32`: [`crate::gemm::transpose`]).
    fn transpose(src: &[Self], r: usize, c: usize, dst: &mut [Self]) {
        transpose_into(src, r, c, dst)
    }
    /// `out[i] = sum_j g[i, j]` for a column-major `g` of `rows` rows, each sum from `+0` in
    /// column order (`f32`: [`mdnp_kernels::rowsum`], the same bits on every kernel).
    fn row_sums(g: &[Self], rows: usize, out: &mut [Self]) {
        out.iter_mut().for_each(|o| *o = Self::zero());
        if rows > 0 {
            for col in g.chunks_exact(rows) {
                for (o, &v) in out.iter_mut().zip(col) {
                    *o += v;
                }
            }
        }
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
    fn fast_gemm(ops: Operands<'_>, out: &mut [f32], ep: Epilogue<'_>) {
        crate::gemm::gemm_with_ep(crate::gemm::current(), ops, out, ep);
    }
    fn tanh_in_place(v: &mut [f32]) {
        crate::tanh::tanh_in_place(v);
    }
    fn transpose(src: &[f32], r: usize, c: usize, dst: &mut [f32]) {
        crate::gemm::transpose(src, r, c, dst)
    }
    #[inline]
    fn row_sums(g: &[f32], rows: usize, out: &mut [f32]) {
        mdnp_kernels::rowsum::row_sums(g, rows, out)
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

mod adam;
pub mod colwise;
#[cfg(test)]
pub(crate) mod gradcheck;
pub mod mdn;
mod products;
mod serial;

pub use adam::*;
use products::*;
use serial::*;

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
            Activation::Tanh => T::tanh_in_place(v),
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
        gemm_nn_bias_act(out.as_mut_slice(), &self.w, x, self.b.as_slice(), act);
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
        s.gemm_nt(dw.as_mut_slice(), grad_out, x);
        let mut db = DVector::zeros(self.outputs());
        row_sums_into(grad_out, db.as_mut_slice());
        let mut gx = DMatrix::zeros(self.inputs(), x.ncols());
        s.gemm_tn(gx.as_mut_slice(), &self.w, grad_out);
        (gx, dw, db)
    }
}

/// `out[i] = sum_j g[i, j]`, each sum from `+0` in column order.
#[inline]
fn row_sums_into<T: Scalar>(g: &DMatrix<T>, out: &mut [T]) {
    debug_assert_eq!(out.len(), g.nrows());
    T::row_sums(g.as_slice(), out.len(), out);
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

/// Reusable buffers of [`Mlp::infer_into`] and [`Mlp::infer_input_grad`].
#[derive(Clone, Debug, Default)]
pub struct InferWs<T: Scalar> {
    /// The input, batch-major.
    input: Vec<T>,
    /// Layer outputs, batch-major.
    acts: Vec<Vec<T>>,
    /// Gradients, batch-major.
    cur: Vec<T>,
    next: Vec<T>,
    /// `dL/dx` of [`Mlp::infer_input_grad`], `(in, batch)`.
    grad_in: DMatrix<T>,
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

    /// Forward pass without a tape, for networks nothing backpropagates through (DDPG's
    /// targets), into `out` (`(out, batch)`). In f32 it runs batch-major, one sample per row
    /// (`yᵀ = act(xᵀ wᵀ + b)`), so every product's rows are the batch and fill the kernels'
    /// registers, and no activation is transposed but the input and the output; every element
    /// is the same chain of operations as in [`Mlp::forward_into`], so the same bits.
    pub fn infer_into(&self, x: &DMatrix<T>, out: &mut DMatrix<T>, ws: &mut InferWs<T>) {
        assert_eq!(
            x.nrows(),
            self.input_dim(),
            "infer: input rows != network inputs"
        );
        if !T::HAS_FAST_GEMM || self.layers.is_empty() {
            *out = self.predict(x);
            return;
        }
        let at = self.forward_batch_major(x, ws, false);
        let batch = x.ncols();
        let o = self.output_dim();
        if out.shape() != (o, batch) {
            *out = DMatrix::zeros(o, batch);
        }
        T::transpose(&ws.acts[at][..batch * o], batch, o, out.as_mut_slice());
    }

    /// [`Mlp::infer_into`], then the gradient of a loss with `grad_out = dL/d output` (shape
    /// `(out, batch)`) with respect to the input, batch-major too (`gᵀ w` per layer, gated by the
    /// layer's ReLU output): DDPG's dQ/da through the critic, without weight gradients. The same
    /// bits as [`Mlp::forward_into`] then [`Mlp::input_grad_ws`]; returns `dL/dx`.
    pub fn infer_input_grad<'w>(
        &self,
        x: &DMatrix<T>,
        grad_out: &DMatrix<T>,
        out: &mut DMatrix<T>,
        ws: &'w mut InferWs<T>,
    ) -> &'w DMatrix<T> {
        if !T::HAS_FAST_GEMM || self.layers.is_empty() {
            let tape = self.forward(x);
            *out = tape.output().clone();
            ws.grad_in = self.input_grad(&tape, grad_out);
            return &ws.grad_in;
        }
        let batch = x.ncols();
        let n = self.layers.len();
        self.forward_batch_major(x, ws, true);
        let o = self.output_dim();
        assert_eq!(
            grad_out.shape(),
            (o, batch),
            "grad_out shape != output shape"
        );
        if out.shape() != (o, batch) {
            *out = DMatrix::zeros(o, batch);
        }
        let InferWs {
            acts,
            cur,
            next,
            grad_in,
            ..
        } = ws;
        // acts[l] is layer l's output, batch-major; the network's output is acts[n - 1]
        T::transpose(&acts[n - 1][..batch * o], batch, o, out.as_mut_slice());
        // gᵀ at the output's pre-activation: grad_outᵀ ⊙ act'(output)
        T::transpose(grad_out.as_slice(), o, batch, sized(cur, batch * o));
        self.output
            .backprop_in_place(&mut cur[..batch * o], &acts[n - 1][..batch * o]);
        for l in (0..n).rev() {
            let layer = &self.layers[l];
            let (o, i) = layer.w.shape();
            let w = Rhs::colmajor(layer.w.as_slice(), o);
            let g = sized(next, batch * i);
            let ops = Operands::new(batch, i, o, &cur[..batch * o], w);
            // below the first layer, times the hidden activation's derivative at its output
            let below = (l > 0).then(|| &acts[l - 1][..batch * i]);
            match (below, self.hidden) {
                (Some(gate), Activation::Relu) => T::fast_gemm(ops, g, Epilogue::ReluGate(gate)),
                (below, act) => {
                    T::fast_gemm(ops, g, Epilogue::None);
                    if let Some(a) = below {
                        act.backprop_in_place(g, a);
                    }
                }
            }
            std::mem::swap(cur, next);
        }
        let i = self.input_dim();
        if grad_in.shape() != (i, batch) {
            *grad_in = DMatrix::zeros(i, batch);
        }
        T::transpose(&cur[..batch * i], batch, i, grad_in.as_mut_slice());
        grad_in
    }

    /// The batch-major forward pass of [`Mlp::infer_into`]: layer `l`'s output into `ws.acts[l]`
    /// (`keep`, for a backward pass) or into two alternating buffers; returns the index of the
    /// network's output in `ws.acts`.
    fn forward_batch_major(&self, x: &DMatrix<T>, ws: &mut InferWs<T>, keep: bool) -> usize {
        let batch = x.ncols();
        let n = self.layers.len();
        let InferWs { acts, input, .. } = ws;
        let slot = |l: usize| if keep { l } else { l % 2 };
        acts.resize_with(if keep { n } else { 2 }.max(acts.len()), Vec::new);
        T::transpose(x.as_slice(), x.nrows(), batch, sized(input, x.len()));
        for (l, layer) in self.layers.iter().enumerate() {
            let (o, i) = layer.w.shape();
            let wt = Rhs::transposed(layer.w.as_slice(), o);
            let (src, dst): (&[T], &mut Vec<T>) = if l == 0 {
                (input, &mut acts[slot(0)])
            } else {
                let (from, to) = (slot(l - 1), slot(l));
                if from < to {
                    let (lo, hi) = acts.split_at_mut(to);
                    (&lo[from], &mut hi[0])
                } else {
                    let (lo, hi) = acts.split_at_mut(from);
                    (&hi[0], &mut lo[to])
                }
            };
            let src = &src[..batch * i];
            let y = sized(dst, batch * o);
            let act = self.act_of(l);
            if act == Activation::Relu {
                let ep = Epilogue::ColumnBiasRelu(layer.b.as_slice());
                T::fast_gemm(Operands::new(batch, o, i, src, wt), y, ep);
            } else {
                T::fast_gemm(Operands::new(batch, o, i, src, wt), y, Epilogue::None);
                crate::gemm::wide(|| {
                    for (col, &b) in y.chunks_exact_mut(batch.max(1)).zip(layer.b.iter()) {
                        for v in col {
                            *v += b;
                        }
                    }
                    act.apply_in_place(y);
                });
            }
        }
        slot(n - 1)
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
                scratch.gemm_nt(wpart, g, &tape.acts[l]);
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
            let below = (l > 0).then_some((self.hidden, tape.acts[l].as_slice()));
            scratch.gemm_tn_backprop(gx.as_mut_slice(), &layer.w, g, below);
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

    /// Whether `other`'s layers have this network's shapes (without allocating, unlike
    /// comparing [`Mlp::sizes`]: it runs on every update).
    pub fn same_shapes(&self, other: &Mlp<T>) -> bool {
        self.layers.len() == other.layers.len()
            && self
                .layers
                .iter()
                .zip(&other.layers)
                .all(|(a, b)| a.w.shape() == b.w.shape() && a.b.len() == b.b.len())
    }

    /// Soft (Polyak) update: `self = (1 - tau) * self + tau * other` (same architecture).
    pub fn soft_update_from(&mut self, other: &Mlp<T>, tau: f64) {
        assert!(
            self.same_shapes(other),
            "soft_update_from: architectures differ"
        );
        let (keep, t) = polyak_weights::<T>(tau);
        crate::gemm::wide(|| {
            for (a, b) in self.layers.iter_mut().zip(&other.layers) {
                for (x, &y) in a.w.as_mut_slice().iter_mut().zip(b.w.as_slice()) {
                    *x = polyak(keep, t, *x, y);
                }
                for (x, &y) in a.b.as_mut_slice().iter_mut().zip(b.b.as_slice()) {
                    *x = polyak(keep, t, *x, y);
                }
            }
        })
    }
}

/// `(1 - tau, tau)` in `T`, the weights of [`polyak`].
pub(crate) fn polyak_weights<T: Scalar>(tau: f64) -> (T, T) {
    (c(1.0 - tau), c(tau))
}

/// One element of a Polyak average, `keep * x + t * y` (two products and a sum, never fused):
/// [`Mlp::soft_update_from`] and the pass fused into [`Adam::step_mlp_polyak`].
#[inline(always)]
pub(crate) fn polyak<T: Scalar>(keep: T, t: T, x: T, y: T) -> T {
    keep * x + t * y
}

#[cfg(test)]
mod tests {
    use super::gradcheck::{assert_grads_close, numeric_grad};
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    fn rand_mat(r: usize, c: usize, rng: &mut StdRng, scale: f64) -> DMatrix<f64> {
        DMatrix::from_fn(r, c, |_, _| rng.random_range(-scale..scale))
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
                    gemm_nn(&mut out, &a, &b);
                    close(&out, "nn");
                    let bt = b.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    s.gemm_nt(&mut out, &a, &bt);
                    close(&out, "nt");
                    let at = a.transpose();
                    out.iter_mut().for_each(|v| *v = f64::NAN);
                    s.gemm_tn(&mut out, &at, &b);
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
                    gemm_nn(&mut out, &a32, &b32);
                    check(&out, &prod, "nn");
                    out.iter_mut().for_each(|v| *v = f32::NAN);
                    s.gemm_nt(&mut out, &a32, &b32.transpose());
                    check(&out, &prod, "nt");
                    out.iter_mut().for_each(|v| *v = f32::NAN);
                    s.gemm_tn(&mut out, &a32.transpose(), &b32);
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
            (Activation::Tanh, crate::tanh::tanh),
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

    /// A `Linear` of `(inputs, outputs)` with uniform weights in `±scale`, a random input batch
    /// of `batch` columns and a random output weighting `r` (all seeded by `seed`).
    fn random_linear(
        seed: u64,
        (inputs, outputs): (usize, usize),
        batch: usize,
        scale: f64,
    ) -> (Linear<f64>, DMatrix<f64>, DMatrix<f64>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut lin = Linear::<f64>::new(inputs, outputs);
        lin.init_uniform(scale, &mut rng);
        let x = rand_mat(inputs, batch, &mut rng, 1.0);
        let r = rand_mat(outputs, batch, &mut rng, 1.0);
        (lin, x, r)
    }

    #[test]
    fn linear_gradcheck_params_and_inputs() {
        let (lin, x, r) = random_linear(1, (4, 3), 5, 1.0);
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
        let (lin, x, r) = random_linear(2, (9, 7), 8, 0.5);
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
        gradcheck::assert_kink_free(&mlp, &x);
        (mlp, x, r)
    }

    /// `mlp.backward`'s parameter and input gradients of `sum(r ∘ mlp(x))` against central
    /// differences.
    fn check_mlp_grads(name: &str, mlp: &Mlp<f64>, x: &DMatrix<f64>, r: &DMatrix<f64>) {
        let tape = mlp.forward(x);
        let (grads, gx) = mlp.backward(&tape, r);
        assert_eq!(grads.len(), mlp.num_params());
        let p = mlp.flat_params();
        let mut probe = mlp.clone();
        let num = numeric_grad(&p, H, |q| {
            probe.load_flat(q).unwrap();
            weighted_sum(&probe.predict(x), r)
        });
        assert_grads_close(&format!("{name} params"), &grads, &num, TOL);
        let (rows, cols) = x.shape();
        let numx = numeric_grad(x.as_slice(), H, |q| {
            weighted_sum(&mlp.predict(&DMatrix::from_column_slice(rows, cols, q)), r)
        });
        assert_grads_close(&format!("{name} input"), gx.as_slice(), &numx, TOL);
    }

    #[test]
    fn mlp_gradcheck_params_and_inputs() {
        let (mlp, x, r) = kink_free_mlp();
        check_mlp_grads("mlp", &mlp, &x, &r);
    }

    #[test]
    fn mlp_gradcheck_wide_batch() {
        // Same check with every dimension above 5, so every product takes the gemm path.
        let mut rng = StdRng::seed_from_u64(11);
        let mut mlp = Mlp::<f64>::new(&[6, 10, 9, 7], Activation::Tanh, Activation::Identity);
        mlp.init_ddpg(0.3, &mut rng);
        let x = rand_mat(6, 12, &mut rng, 1.0);
        let r = rand_mat(7, 12, &mut rng, 1.0);
        check_mlp_grads("wide mlp", &mlp, &x, &r);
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

    /// An f32 ReLU MLP of `sizes` with `output` activation and DDPG's initialisation (final layer
    /// ±3e-3) and a batch of `batch` random inputs, seeded by `seed`.
    fn random_mlp(
        seed: u64,
        sizes: &[usize],
        output: Activation,
        batch: usize,
    ) -> (Mlp<f32>, DMatrix<f32>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut mlp = Mlp::<f32>::new(sizes, Activation::Relu, output);
        mlp.init_ddpg(3e-3, &mut rng);
        let x = DMatrix::<f32>::from_fn(sizes[0], batch, |_, _| rng.random_range(-1.0..1.0));
        (mlp, x)
    }

    #[test]
    fn forward_predict_colwise_and_reused_tape_agree() {
        let (mlp, x) = random_mlp(3, &[2, 64, 64, 9], Activation::Identity, 40);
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

    /// The batch-major passes give the tape's output and input gradient bitwise, on every
    /// kernel, for the DDPG shapes, an odd-sized net, the tanh and identity outputs, batches of
    /// 1, 7 and 64, and a reused workspace (f64 falls back to the tape).
    #[test]
    fn infer_and_its_input_gradient_equal_the_tape_bitwise() {
        let mut ws = InferWs::default();
        let mut out = DMatrix::zeros(0, 0);
        for &kernel in crate::gemm::available() {
            for (sizes, act) in [
                (&[2usize, 64, 64, 2][..], Activation::Tanh),
                (&[4, 64, 64, 1][..], Activation::Identity),
                (&[3, 17, 33, 5][..], Activation::Tanh),
            ] {
                for batch in [1usize, 7, 64] {
                    let (mut mlp, x) = random_mlp(5, sizes, act, batch);
                    // outputs well inside tanh's curve, not only near 0
                    mlp.init_fan_in(&mut StdRng::seed_from_u64(batch as u64));
                    let grad_out = DMatrix::<f32>::from_fn(sizes[3], batch, |i, j| {
                        ((i + 3 * j) % 7) as f32 - 3.0
                    });
                    crate::gemm::with_kernel(kernel, || {
                        let bits =
                            |m: &DMatrix<f32>| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                        let what = format!("{kernel:?} {sizes:?} batch {batch}");
                        let tape = mlp.forward(&x);
                        mlp.infer_into(&x, &mut out, &mut ws);
                        assert_eq!(bits(&out), bits(tape.output()), "{what}");
                        let mut bws = BackpropWs::new();
                        let want = mlp.input_grad_ws(&tape, &grad_out, &mut bws).clone();
                        out.fill(f32::NAN);
                        let got = mlp.infer_input_grad(&x, &grad_out, &mut out, &mut ws);
                        assert_eq!(bits(got), bits(&want), "dL/dx: {what}");
                        assert_eq!(bits(&out), bits(tape.output()), "{what}");
                    });
                }
            }
        }
        let (mlp, x) = random_mlp(6, &[2, 8, 3], Activation::Tanh, 5);
        let (mlp, x) = (mlp.cast::<f64>(), x.cast::<f64>());
        let mut out64 = DMatrix::zeros(0, 0);
        let mut ws64 = InferWs::default();
        mlp.infer_into(&x, &mut out64, &mut ws64);
        assert_eq!(out64, mlp.predict(&x));
        let g = DMatrix::from_element(3, 5, 1.0);
        let got = mlp.infer_input_grad(&x, &g, &mut out64, &mut ws64).clone();
        assert_eq!(got, mlp.input_grad(&mlp.forward(&x), &g));
    }

    #[test]
    fn flat_params_round_trip_and_validation() {
        let (a, x) = random_mlp(4, &[3, 16, 16, 2], Activation::Tanh, 10);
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
    /// every branch of `gemm_nn`/`Scratch::gemm_nt`/`gemm_tn`: output layers of 1 and 2 rows, input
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
        assert_within_1e6("step 1", &p, &[0.9, -1.9, 0.4]);
        adam.step(&mut p, &[1.0, 1.0, -2.0]);
        assert_within_1e6("step 2", &p, &[0.803481771, -1.905263158, 0.405263158]);
        assert_eq!(adam.t, 2);
        // and against the straightforward f64 formula for 3 steps
        let grads = vec![
            vec![0.5, -1.0, 2.0],
            vec![1.0, 1.0, -2.0],
            vec![-0.3, 0.2, 0.7],
        ];
        adam.step(&mut p, &[-0.3, 0.2, 0.7]);
        let r = adam_reference(&[1.0, -2.0, 0.5], &grads, cfg);
        assert_within_1e6("step 3", &p, &r);
    }

    /// Every `got[i]` within 1e-6 of `want[i]`.
    fn assert_within_1e6(what: &str, got: &[f32], want: &[f64]) {
        assert_eq!(got.len(), want.len());
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            assert!((g as f64 - w).abs() < 1e-6, "{what} [{i}]: {g} vs {w}");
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

    /// The bias gradients' row sums (common/kernels/src/rowsum.rs for f32) equal a plain
    /// column-order sum bitwise (row counts 1, 2, 3, 64, 65, 130), on every kernel.
    #[test]
    fn row_sums_equal_a_column_order_sum_bitwise() {
        let mut rng = StdRng::seed_from_u64(22);
        for rows in [1usize, 2, 3, 64, 65, 130] {
            let g = DMatrix::<f32>::from_fn(rows, 9, |_, _| rng.random_range(-1.0..1.0));
            let want: Vec<u32> = (0..rows)
                .map(|i| (0..9).fold(0.0f32, |s, j| s + g[(i, j)]).to_bits())
                .collect();
            for &k in crate::gemm::available() {
                let mut out = vec![f32::NAN; rows];
                crate::gemm::with_kernel(k, || row_sums_into(&g, &mut out));
                let got: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
                assert_eq!(got, want, "{k:?} rows {rows}");
            }
        }
    }
}
