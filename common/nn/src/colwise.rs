//! A batch-independent dense forward pass for f32 networks, as matrix products over the batch.
//!
//! [`Mlp::predict_colwise`] (one nalgebra `gemv` per column) makes a column's result independent
//! of the batch it is computed in, which the MDN sampler needs (a sample is a pure function of
//! model, state and seed), but nalgebra's `gemv` on dynamic matrices runs scalar code. This
//! module computes exactly the same numbers, faster:
//!
//! - every output element is `((w[i,0]·x[0] + w[i,1]·x[1]) + ... + w[i,p-1]·x[p-1]) + b[i]`,
//!   products and sums rounded one at a time in this order (nalgebra's `gemv` order: it starts
//!   from the first product, not from 0, which matters for the sign of a zero), then the
//!   activation;
//! - the kernels compute tiles of rows × a few columns with the accumulators in registers, so
//!   one load of a weight column serves several states. Tiling changes which elements are
//!   computed together, never the order of one element's operations, so a column's result is
//!   bitwise the same for any batch size, position, tile shape or instruction set;
//! - the AVX2 and AVX-512 kernels (intrinsics, chosen at run time by CPU detection) use separate
//!   multiply and add instructions, never a fused multiply-add, and plain Rust never contracts
//!   `a * b + c` either, so they round exactly like the portable code. The tests check every
//!   available [`Kernel`] bitwise against [`Mlp::predict_colwise`].

use crate::cpu::{self, Kernel};
use crate::{Activation, Mlp};

/// Rows per register block: 16 f32 are one AVX-512 register or two AVX2 registers.
const ROWS: usize = 16;

/// Zero-padded copies of a layer whose output count is not a multiple of [`ROWS`]: the SIMD
/// kernels see whole 16-row blocks only (the padding rows compute zeros and are dropped).
#[derive(Clone, Debug, Default)]
struct Pad {
    w: Vec<f32>,
    b: Vec<f32>,
    out: Vec<f32>,
}

/// One dense layer `out = act(w x + b)`: `w` column-major `(o, p)`, `b` of length `o`.
#[derive(Clone, Copy)]
struct Dense<'a> {
    w: &'a [f32],
    b: &'a [f32],
    o: usize,
    p: usize,
    act: Activation,
}

/// `layer` over `n` columns: `x` column-major `(p, n)`, `out` column-major `(o, n)`.
fn dense(kernel: Kernel, layer: Dense<'_>, x: &[f32], n: usize, out: &mut [f32], pad: &mut Pad) {
    let Dense { w, b, o, p, .. } = layer;
    assert!(p >= 1, "a layer needs at least one input");
    assert_eq!(w.len(), o * p, "weights are not (out, in)");
    assert_eq!(b.len(), o, "bias length != outputs");
    assert_eq!(x.len(), p * n, "input is not (in, batch)");
    assert_eq!(out.len(), o * n, "output is not (out, batch)");
    if kernel == Kernel::Portable {
        dense_generic::<4>(layer, x, n, out);
        return;
    }
    if !o.is_multiple_of(ROWS) {
        let o16 = o.div_ceil(ROWS) * ROWS;
        let Pad {
            w: pw,
            b: pb,
            out: po,
        } = pad;
        pw.clear();
        pw.resize(o16 * p, 0.0);
        for k in 0..p {
            pw[k * o16..k * o16 + o].copy_from_slice(&w[k * o..(k + 1) * o]);
        }
        pb.clear();
        pb.resize(o16, 0.0);
        pb[..o].copy_from_slice(b);
        po.clear();
        po.resize(o16 * n, 0.0);
        let padded = Dense {
            w: pw,
            b: pb,
            o: o16,
            ..layer
        };
        simd(kernel, padded, x, n, po);
        for j in 0..n {
            out[j * o..(j + 1) * o].copy_from_slice(&po[j * o16..j * o16 + o]);
        }
        return;
    }
    simd(kernel, layer, x, n, out);
}

/// The SIMD kernels (`o` a multiple of 16; shapes checked by [`dense`]).
fn simd(kernel: Kernel, layer: Dense<'_>, x: &[f32], n: usize, out: &mut [f32]) {
    let Dense { w, b, o, p, .. } = layer;
    assert!(o.is_multiple_of(ROWS) && w.len() == o * p && b.len() == o);
    assert!(x.len() == p * n && out.len() == o * n && p >= 1);
    match kernel {
        Kernel::Portable => dense_generic::<4>(layer, x, n, out),
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => {
            kernel.assert_runs_here();
            // SAFETY: the CPU supports AVX2 (checked just above); the shapes are checked above,
            // which is what the kernel's unchecked loads and stores rely on.
            unsafe { x86::dense256(layer, x, n, out) }
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => {
            kernel.assert_runs_here();
            // SAFETY: as for AVX2, with AVX-512F.
            unsafe { x86::dense512(layer, x, n, out) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => dense_generic::<4>(layer, x, n, out),
    }
}

/// Intrinsics kernels: a tile of up to 64 rows (AVX-512) or 32 rows (AVX2) times a few columns
/// is accumulated in registers over the whole input, one weight load serving every column of
/// the tile. Products and sums are separate `mul` and `add` instructions (never a fused
/// multiply-add), in the order of the module doc, so every element rounds as in the portable
/// code. ReLU is `max(v, 0)`, which returns its second operand `+0` when `v` is NaN or a zero of
/// either sign: the select `if v > 0 { v } else { 0 }` of `bias_act`.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Activation, Dense};
    use std::arch::x86_64::*;

    macro_rules! kernel {
        ($name:ident, $rows_fn:ident, $tile:ident, $feature:literal, $vec:ty, $lanes:literal,
         $max_r:literal, $cols:literal, $zero:ident, $set1:ident, $load:ident, $store:ident,
         $mul:ident, $add:ident, $max:ident) => {
            /// # Safety
            /// The CPU supports the target feature; `o` is a multiple of 16 and the slices have
            /// the shapes [`super::dense`] checks.
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(layer: Dense<'_>, x: &[f32], n: usize, out: &mut [f32]) {
                let mut j = 0;
                while j + $cols <= n {
                    $rows_fn::<$cols>(layer, x, j, out);
                    j += $cols;
                }
                while j < n {
                    $rows_fn::<1>(layer, x, j, out);
                    j += 1;
                }
            }

            #[inline(always)]
            unsafe fn $rows_fn<const C: usize>(
                layer: Dense<'_>,
                x: &[f32],
                j: usize,
                out: &mut [f32],
            ) {
                let step = $max_r * $lanes;
                let mut r0 = 0;
                while r0 + step <= layer.o {
                    $tile::<$max_r, C>(layer, x, j, r0, out);
                    r0 += step;
                }
                // what is left is a multiple of 16 rows
                match (layer.o - r0) / $lanes {
                    0 => {}
                    1 => $tile::<1, C>(layer, x, j, r0, out),
                    2 => $tile::<2, C>(layer, x, j, r0, out),
                    3 => $tile::<3, C>(layer, x, j, r0, out),
                    _ => unreachable!("tiles cover at most {} rows", $max_r * $lanes),
                }
            }

            /// Rows `r0 .. r0 + R * lanes`, columns `j .. j + C`.
            #[inline(always)]
            unsafe fn $tile<const R: usize, const C: usize>(
                layer: Dense<'_>,
                x: &[f32],
                j: usize,
                r0: usize,
                out: &mut [f32],
            ) {
                let Dense { w, b, o, p, act } = layer;
                let wp = w.as_ptr().add(r0);
                let xp = x.as_ptr().add(j * p);
                let mut acc: [[$vec; R]; C] = [[$zero(); R]; C];
                // the first product starts the sum (not 0 + product: the sign of a zero)
                for c in 0..C {
                    let xv = $set1(*xp.add(c * p));
                    for r in 0..R {
                        acc[c][r] = $mul($load(wp.add(r * $lanes)), xv);
                    }
                }
                for k in 1..p {
                    let mut wk: [$vec; R] = [$zero(); R];
                    for r in 0..R {
                        wk[r] = $load(wp.add(k * o + r * $lanes));
                    }
                    for c in 0..C {
                        let xv = $set1(*xp.add(c * p + k));
                        for r in 0..R {
                            acc[c][r] = $add(acc[c][r], $mul(wk[r], xv));
                        }
                    }
                }
                for c in 0..C {
                    for r in 0..R {
                        let v = $add(acc[c][r], $load(b.as_ptr().add(r0 + r * $lanes)));
                        let dst = out.as_mut_ptr().add((j + c) * o + r0 + r * $lanes);
                        match act {
                            Activation::Identity => $store(dst, v),
                            Activation::Relu => $store(dst, $max(v, $zero())),
                            Activation::Tanh => {
                                $store(dst, v);
                                for i in 0..$lanes {
                                    *dst.add(i) = crate::tanh::tanh(*dst.add(i));
                                }
                            }
                        }
                    }
                }
            }
        };
    }

    // AVX-512: 32 registers; 4 x 16 rows x 4 columns = 16 accumulators.
    kernel!(
        dense512,
        rows512,
        tile512,
        "avx512f",
        __m512,
        16,
        4,
        4,
        _mm512_setzero_ps,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_mul_ps,
        _mm512_add_ps,
        _mm512_max_ps
    );
    // AVX2: 16 registers; 4 x 8 rows x 2 columns = 8 accumulators.
    kernel!(
        dense256,
        rows256,
        tile256,
        "avx2",
        __m256,
        8,
        4,
        2,
        _mm256_setzero_ps,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_mul_ps,
        _mm256_add_ps,
        _mm256_max_ps
    );
}

#[inline(always)]
fn activate(v: f32, act: Activation) -> f32 {
    match act {
        Activation::Identity => v,
        // the select of `bias_act` in nn/products.rs (a NaN maps to 0 there too)
        Activation::Relu => {
            if v > 0.0 {
                v
            } else {
                0.0
            }
        }
        Activation::Tanh => crate::tanh::tanh(v),
    }
}

/// Columns in blocks of `C` (then one by one), rows in blocks of [`ROWS`] (then one by one).
#[inline(always)]
fn dense_generic<const C: usize>(layer: Dense<'_>, x: &[f32], n: usize, out: &mut [f32]) {
    let (o, p) = (layer.o, layer.p);
    let full = n / C * C;
    for j in (0..full).step_by(C) {
        columns::<C>(layer, &x[j * p..(j + C) * p], &mut out[j * o..(j + C) * o]);
    }
    for j in full..n {
        columns::<1>(layer, &x[j * p..(j + 1) * p], &mut out[j * o..(j + 1) * o]);
    }
}

/// `K` columns: `x` is `(p, K)`, `out` is `(o, K)`.
#[inline(always)]
fn columns<const K: usize>(layer: Dense<'_>, x: &[f32], out: &mut [f32]) {
    let Dense { w, b, o, p, act } = layer;
    let row_blocks = o / ROWS * ROWS;
    let mut r0 = 0;
    while r0 < row_blocks {
        let mut acc = [[0f32; ROWS]; K];
        let w0: &[f32; ROWS] = w[r0..r0 + ROWS].try_into().expect("16 rows");
        for c in 0..K {
            let xv = x[c * p];
            for i in 0..ROWS {
                acc[c][i] = w0[i] * xv;
            }
        }
        for k in 1..p {
            let wk: &[f32; ROWS] = w[k * o + r0..k * o + r0 + ROWS]
                .try_into()
                .expect("16 rows");
            for c in 0..K {
                let xv = x[c * p + k];
                for i in 0..ROWS {
                    acc[c][i] += wk[i] * xv;
                }
            }
        }
        let bb: &[f32; ROWS] = b[r0..r0 + ROWS].try_into().expect("16 rows");
        for c in 0..K {
            let dst = &mut out[c * o + r0..c * o + r0 + ROWS];
            for i in 0..ROWS {
                dst[i] = activate(acc[c][i] + bb[i], act);
            }
        }
        r0 += ROWS;
    }
    // the last o % 16 rows, same order of operations per element
    for r in row_blocks..o {
        for c in 0..K {
            let xc = &x[c * p..(c + 1) * p];
            let mut acc = w[r] * xc[0];
            for k in 1..p {
                acc += w[k * o + r] * xc[k];
            }
            out[c * o + r] = activate(acc + b[r], act);
        }
    }
}

/// Reusable activation buffers for [`forward`].
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    a: Vec<f32>,
    b: Vec<f32>,
    pad: Pad,
}

/// The network's output for `n` inputs (`x` column-major `(in, n)`), bitwise equal to
/// [`Mlp::predict_colwise`] per column; the result lives in `ws` (column-major `(out, n)`).
pub fn forward<'w>(mlp: &Mlp<f32>, x: &[f32], n: usize, ws: &'w mut Workspace) -> &'w [f32] {
    forward_with(cpu::detected(), mlp, x, n, ws)
}

/// [`forward`] with a chosen kernel (tests run every available one).
pub fn forward_with<'w>(
    kernel: Kernel,
    mlp: &Mlp<f32>,
    x: &[f32],
    n: usize,
    ws: &'w mut Workspace,
) -> &'w [f32] {
    assert_eq!(x.len(), mlp.input_dim() * n, "input is not (in, batch)");
    let layers = mlp.layers.len();
    assert!(layers >= 1, "an MLP has at least one layer");
    let Workspace { a, b, pad } = ws;
    // `a` holds the current layer's input (after the first), `b` its output
    for (l, layer) in mlp.layers.iter().enumerate() {
        let (o, p) = layer.w.shape();
        let act = if l + 1 == layers {
            mlp.output
        } else {
            mlp.hidden
        };
        b.clear();
        b.resize(o * n, 0.0);
        let input: &[f32] = if l == 0 { x } else { a };
        let dense_layer = Dense {
            w: layer.w.as_slice(),
            b: layer.b.as_slice(),
            o,
            p,
            act,
        };
        dense(kernel, dense_layer, input, n, b, pad);
        std::mem::swap(a, b);
    }
    &a[..mlp.output_dim() * n]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Every kernel, every batch size around the block sizes, odd layer widths: bitwise equal
    /// to nalgebra's per-column `gemv` (predict_colwise) and independent of the batch.
    #[test]
    fn every_kernel_equals_predict_colwise_bitwise() {
        let mut rng = StdRng::seed_from_u64(11);
        let kernels = cpu::available();
        assert_eq!(kernels[0], Kernel::Portable);
        eprintln!(
            "kernels on this CPU: {kernels:?}, detected {:?}",
            cpu::detected()
        );
        for sizes in [
            vec![2, 64, 64, 64, 64, 64, 64, 12],
            vec![2, 48, 80, 32, 16, 112],
            vec![3, 17, 33, 5],
            vec![2, 16, 1],
            vec![1, 40, 7],
        ] {
            for hidden in [Activation::Relu, Activation::Tanh] {
                let mut mlp = Mlp::<f32>::new(&sizes, hidden, Activation::Identity);
                mlp.init_fan_in(&mut rng);
                // some exact zeros in the weights and inputs: the sign of zero must match too
                mlp.layers[0].w[(0, 0)] = 0.0;
                let batch = 37;
                let mut x =
                    DMatrix::<f32>::from_fn(sizes[0], batch, |_, _| rng.random_range(-1.0..1.0));
                x[(0, 3)] = 0.0;
                x[(0, 4)] = -0.0;
                let reference = mlp.predict_colwise(&x);
                for &k in kernels {
                    for n in [1usize, 3, 4, 5, 8, 9, 16, 37] {
                        let mut ws = Workspace::default();
                        let xs = x.columns(0, n).into_owned();
                        let got = forward_with(k, &mlp, xs.as_slice(), n, &mut ws).to_vec();
                        assert_eq!(
                            bits(&got),
                            bits(reference.columns(0, n).into_owned().as_slice()),
                            "kernel {k:?}, sizes {sizes:?}, batch {n}"
                        );
                    }
                    // one column at an odd position, alone
                    let mut ws = Workspace::default();
                    let one = forward_with(k, &mlp, x.column(29).as_slice(), 1, &mut ws);
                    assert_eq!(bits(one), bits(reference.column(29).as_slice()));
                }
            }
        }
    }
}
