//! The f32 matrix products of a training step (DDPG's and the MDN's), without packing.
//!
//! `matrixmultiply` (nalgebra's product) packs both operands into panels on every call, which
//! at the 64×64×64 shapes of a DDPG update costs about a third of the product. These kernels
//! read the operands in place instead: the left operand `a` is column-major and contiguous (a
//! weight matrix, or an activation), the right operand `b` any strided view (so `xᵀ` costs
//! nothing), and a tile of up to 64 rows × 6 columns of the output stays in registers over the
//! whole inner dimension.
//!
//! Every output element is `fma(a[i,p-1], b[p-1,j], ... fma(a[i,1], b[1,j], fma(a[i,0], b[0,j],
//! 0)))`: one fused multiply-add per inner index, in ascending order, from `+0`. Tiling changes
//! which elements are computed together, never one element's operations, so the result is
//! bitwise the same for every tile shape and instruction set: the AVX-512 and AVX2+FMA kernels
//! (chosen at run time by CPU detection) and the portable code (`f32::mul_add`, a correctly
//! rounded fused multiply-add on every platform) give the same bits, which the tests check, so
//! a training run gives the same numbers on any x86_64 machine. Rows that do not fill a
//! register are loaded and stored under a mask.

pub use crate::cpu::{available, detected, Kernel};
use std::cell::Cell;

thread_local! {
    static FORCED: Cell<Option<Kernel>> = const { Cell::new(None) };
}

/// Runs `f` with every product on this thread computed by `kernel` (tests compare whole
/// training steps across kernels with it).
pub fn with_kernel<R>(kernel: Kernel, f: impl FnOnce() -> R) -> R {
    assert!(
        available().contains(&kernel),
        "{kernel:?} is not available on this CPU"
    );
    let before = FORCED.with(|c| c.replace(Some(kernel)));
    let r = f();
    FORCED.with(|c| c.set(before));
    r
}

/// The kernel products on this thread use: the forced one, else [`detected`].
pub fn current() -> Kernel {
    FORCED.with(|c| c.get()).unwrap_or_else(detected)
}

/// Runs `f` compiled for the widest vector instructions of [`current`]'s kernel: for the
/// element-wise loops around the products (Adam, bias, activations), which the compiler
/// vectorises. Those are plain IEEE operations (Rust never fuses a multiply and an add), which
/// round the same at any vector width, so `f` gives the same bits on every kernel.
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    match current() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `current` only returns kernels this CPU supports.
        Kernel::Avx512 => unsafe { x86::wide512(f) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Kernel::Avx2 => unsafe { x86::wide256(f) },
        _ => f(),
    }
}

/// `dst (c×r, column-major) = srcᵀ` for a column-major `r×c` `src`: the backward pass's
/// contiguous copy of a transposed weight matrix. 16×16 blocks go through AVX-512 registers,
/// else 8×8 blocks through AVX ones where the CPU has them, the edges element by element (a
/// copy: the same bits either way).
pub fn transpose(src: &[f32], r: usize, c: usize, dst: &mut [f32]) {
    transpose_with(current(), src, r, c, dst)
}

/// [`transpose`] with a chosen kernel.
pub fn transpose_with(kernel: Kernel, src: &[f32], r: usize, c: usize, dst: &mut [f32]) {
    #[cfg(feature = "profile")]
    let _timer = crate::profile::Timer::start(crate::profile::Key {
        op: "transpose",
        m: r,
        n: c,
        p: 0,
        rhs: "-",
        ep: "-",
    });
    assert!(
        src.len() == r * c && dst.len() == r * c,
        "transpose: not r×c"
    );
    // the networks' narrow shapes (an output layer's one or two rows, a critic's four inputs)
    // as interleaving copies, which the compiler vectorises
    match (r, c) {
        (1, _) | (_, 1) => {
            dst.copy_from_slice(src);
            return;
        }
        (_, 2) => {
            let (x, y) = src.split_at(r);
            for ((d, &x), &y) in dst.chunks_exact_mut(2).zip(x).zip(y) {
                (d[0], d[1]) = (x, y);
            }
            return;
        }
        (2, _) => {
            let (x, y) = dst.split_at_mut(c);
            for ((s, x), y) in src.chunks_exact(2).zip(x).zip(y) {
                (*x, *y) = (s[0], s[1]);
            }
            return;
        }
        (4, _) => {
            let (x, rest) = dst.split_at_mut(c);
            let (y, rest) = rest.split_at_mut(c);
            let (z, w) = rest.split_at_mut(c);
            let cols = src.chunks_exact(4).zip(x).zip(y).zip(z).zip(w);
            for ((((s, x), y), z), w) in cols {
                (*x, *y, *z, *w) = (s[0], s[1], s[2], s[3]);
            }
            return;
        }
        (_, 4) => {
            let (x, rest) = src.split_at(r);
            let (y, rest) = rest.split_at(r);
            let (z, w) = rest.split_at(r);
            let rows = dst.chunks_exact_mut(4).zip(x).zip(y).zip(z).zip(w);
            for ((((d, &x), &y), &z), &w) in rows {
                (d[0], d[1], d[2], d[3]) = (x, y, z, w);
            }
            return;
        }
        _ => {}
    }
    let (r8, c8) = (r / 8 * 8, c / 8 * 8);
    let (r16, c16) = (r / 16 * 16, c / 16 * 16);
    // the rows and columns the blocks cover
    let (r0, c0) = match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 if r16 > 0 && c16 > 0 => {
            // SAFETY: the kernel is only chosen where AVX-512F is available; the blocks lie
            // inside both slices, whose lengths are checked above.
            unsafe { x86::transpose16(src, r, c, r16, c16, dst) };
            (r16, c16)
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 | Kernel::Avx512 if r8 > 0 && c8 > 0 => {
            // SAFETY: AVX2 and AVX-512 CPUs have AVX (the kernel is only chosen where available);
            // the blocks lie inside both slices, whose lengths are checked above.
            unsafe { x86::transpose8(src, r, c, r8, c8, dst) };
            (r8, c8)
        }
        _ => (0, 0),
    };
    // what the blocks left: rows r0.. of every column, and rows ..r0 of columns c0.. (only the
    // latter when the blocks cover every row: no pass over the covered columns)
    let cols = if r0 < r { 0..c } else { c0..c };
    for j in cols {
        let from = if j < c0 { r0 } else { 0 };
        let column = &src[j * r + from..(j + 1) * r];
        for (i, &v) in (from..r).zip(column) {
            // SAFETY: i < r and j < c, so i·c + j < r·c = dst.len() (checked above)
            unsafe { *dst.get_unchecked_mut(i * c + j) = v };
        }
    }
}

/// A strided view of the right operand: element `(k, j)` at `data[k * rs + j * cs]` (`f32` for
/// these kernels; generic so that [`crate::nn::Scalar`]'s products name it for `f64` too).
#[derive(Debug)]
pub struct Rhs<'a, T = f32> {
    pub data: &'a [T],
    pub rs: usize,
    pub cs: usize,
}

impl<T> Clone for Rhs<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for Rhs<'_, T> {}

impl<'a, T> Rhs<'a, T> {
    /// A column-major contiguous `p×n` matrix.
    pub fn colmajor(data: &'a [T], p: usize) -> Self {
        Rhs { data, rs: 1, cs: p }
    }

    /// The transpose of a column-major contiguous `n×p` matrix, as `p×n`.
    pub fn transposed(data: &'a [T], n: usize) -> Self {
        Rhs { data, rs: n, cs: 1 }
    }
}

/// One product's operands as the kernels take them: `a` (`m×p`, column-major, contiguous) and
/// `b` (`p×n`, any strides); generic so that [`crate::nn::Scalar`]'s products name it for `f64`.
#[derive(Debug)]
pub struct Operands<'a, T = f32> {
    pub m: usize,
    pub n: usize,
    pub p: usize,
    pub a: &'a [T],
    pub b: Rhs<'a, T>,
}

impl<T> Clone for Operands<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for Operands<'_, T> {}

impl<'a, T> Operands<'a, T> {
    pub fn new(m: usize, n: usize, p: usize, a: &'a [T], b: Rhs<'a, T>) -> Self {
        Operands { m, n, p, a, b }
    }
}

/// What happens to a finished output element before it is stored: the element-wise pass a
/// layer would run over the product next, done while the tile is still in registers. The
/// operations are those of the separate pass (an IEEE add, the select `if x > 0 { x } else
/// { 0 }`), so the bits are the same either way.
#[derive(Clone, Copy, Debug)]
pub enum Epilogue<'a, T = f32> {
    /// The product as it is.
    None,
    /// `relu(product + bias[row])`: a ReLU layer's forward (`bias` has `m` elements).
    BiasRelu(&'a [T]),
    /// The product where `gate > 0`, else 0 (`gate` is `m×n` like the output): ReLU's backward,
    /// gated by the layer's output.
    ReluGate(&'a [T]),
    /// `relu(product + bias[column])` (`bias` has `n` elements): a ReLU layer's forward on a
    /// batch-major input, one sample per row.
    ColumnBiasRelu(&'a [T]),
}

impl<T> Epilogue<'_, T>
where
    T: Copy + PartialOrd + std::ops::Add<Output = T> + Default,
{
    /// The epilogue as a pass over a stored `rows`-row output (the portable path, and the
    /// reference the kernels' fused form is tested against).
    pub fn apply(self, out: &mut [T], rows: usize) {
        let zero = T::default();
        match self {
            Epilogue::None => {}
            Epilogue::BiasRelu(bias) => {
                assert_eq!(bias.len(), rows, "gemm: the bias is not one per row");
                for col in out.chunks_exact_mut(rows.max(1)) {
                    for (o, &b) in col.iter_mut().zip(bias) {
                        let x = *o + b;
                        *o = if x > zero { x } else { zero };
                    }
                }
            }
            Epilogue::ReluGate(gate) => {
                assert_eq!(gate.len(), out.len(), "gemm: the gate is not m×n");
                for (o, &g) in out.iter_mut().zip(gate) {
                    *o = if g > zero { *o } else { zero };
                }
            }
            Epilogue::ColumnBiasRelu(bias) => {
                assert_eq!(
                    bias.len() * rows,
                    out.len(),
                    "gemm: the bias is not one per column"
                );
                for (col, &b) in out.chunks_exact_mut(rows.max(1)).zip(bias) {
                    for o in col {
                        let x = *o + b;
                        *o = if x > zero { x } else { zero };
                    }
                }
            }
        }
    }
}

/// `out (m×n, column-major) = a (m×p, column-major) · b (p×n)` with [`current`]'s kernel.
pub fn gemm(m: usize, n: usize, p: usize, a: &[f32], b: Rhs<'_>, out: &mut [f32]) {
    gemm_with(current(), m, n, p, a, b, out)
}

/// [`gemm`] with a chosen kernel.
pub fn gemm_with(
    kernel: Kernel,
    m: usize,
    n: usize,
    p: usize,
    a: &[f32],
    b: Rhs<'_>,
    out: &mut [f32],
) {
    gemm_with_ep(kernel, Operands::new(m, n, p, a, b), out, Epilogue::None)
}

/// Products with fewer output rows than this (and at least this many columns and inner
/// indices) are computed transposed, `outᵀ = bᵀ aᵀ`, so that the rows fill the registers: a
/// one-row tile is bound by its fused multiply-adds' latency, one chain per column.
const FEW_ROWS: usize = 16;

thread_local! {
    /// `bᵀ` and `outᵀ` of the transposed products (reused; they never nest).
    static TRANSPOSED: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// `out = a · b` with a chosen kernel, followed by `ep` (fused into the kernels' stores).
pub fn gemm_with_ep(kernel: Kernel, ops: Operands<'_>, out: &mut [f32], ep: Epilogue<'_>) {
    let Operands { m, n, p, a, b } = ops;
    #[cfg(feature = "profile")]
    let _timer = crate::profile::Timer::start(crate::profile::Key {
        op: "gemm",
        m,
        n,
        p,
        rhs: crate::profile::layout(b.rs, b.cs, p, n),
        ep: match ep {
            Epilogue::None => "-",
            Epilogue::BiasRelu(_) => "bias-relu",
            Epilogue::ReluGate(_) => "relu-gate",
            Epilogue::ColumnBiasRelu(_) => "col-bias-relu",
        },
    });
    assert_eq!(a.len(), m * p, "gemm: a is not m×p");
    assert_eq!(out.len(), m * n, "gemm: out is not m×n");
    match ep {
        Epilogue::None => {}
        Epilogue::BiasRelu(bias) => assert_eq!(bias.len(), m, "gemm: the bias is not one per row"),
        Epilogue::ReluGate(gate) => assert_eq!(gate.len(), m * n, "gemm: the gate is not m×n"),
        Epilogue::ColumnBiasRelu(bias) => {
            assert_eq!(bias.len(), n, "gemm: the bias is not one per column")
        }
    }
    if m == 0 || n == 0 {
        return;
    }
    if p == 0 {
        out.fill(0.0);
        ep.apply(out, m);
        return;
    }
    // the last element the kernels read, (p-1, n-1), must be inside `b`
    assert!(
        (p - 1) * b.rs + (n - 1) * b.cs < b.data.len(),
        "gemm: b's view does not fit its data"
    );
    if kernel != Kernel::Portable && m < FEW_ROWS && n >= FEW_ROWS && p >= FEW_ROWS {
        #[cfg(target_arch = "x86_64")]
        if kernel == Kernel::Avx512 && m <= 2 && b.rs == 1 && n % 16 == 0 && p % 16 == 0 {
            kernel.assert_runs_here();
            // SAFETY: the CPU has AVX-512F (checked just above); the shapes and the view's
            // extent are checked above, and the view has unit row stride.
            unsafe {
                if m == 1 {
                    x86::few_rows512::<1>(ops, out)
                } else {
                    x86::few_rows512::<2>(ops, out)
                }
            }
            ep.apply(out, m);
            return;
        }
        transposed_product(kernel, ops, out);
        ep.apply(out, m);
        return;
    }
    match kernel {
        Kernel::Portable => {
            portable(ops, out);
            ep.apply(out, m);
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => {
            kernel.assert_runs_here();
            // SAFETY: the CPU has the features (checked above); the shapes and the view's extent
            // are checked above, which is what the kernel's unchecked accesses rely on.
            unsafe { x86::gemm256(ops, out, ep) }
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => {
            kernel.assert_runs_here();
            if m <= 8 && available().contains(&Kernel::Avx2) {
                // a few rows fill an AVX2 register better, and its two FMA ports beat the one
                // 512-bit port of client cores (the same bits either way)
                // SAFETY: AVX2+FMA are available (checked just above); shapes as below.
                unsafe { x86::gemm256(ops, out, ep) }
            } else {
                // SAFETY: as for AVX2, with AVX-512F.
                unsafe { x86::gemm512(ops, out, ep) }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => {
            portable(ops, out);
            ep.apply(out, m);
        }
    }
}

/// `out = a b` as `outᵀ (n×m) = bᵀ (n×p) · aᵀ (p×m)`: `bᵀ` made contiguous (a transposed view
/// already is), `aᵀ` a strided view, `outᵀ` transposed back (a one-row output is its own
/// transpose). Every element is the same chain of fused multiply-adds, so the same bits.
fn transposed_product(kernel: Kernel, ops: Operands<'_>, out: &mut [f32]) {
    let Operands { m, n, p, a, b } = ops;
    TRANSPOSED.with(|bufs| {
        let (bt, ot) = &mut *bufs.borrow_mut();
        let bt: &[f32] = if b.rs == n && b.cs == 1 {
            &b.data[..n * p]
        } else {
            // every element is written below; the buffer never shrinks (no zero-fill again)
            if bt.len() < n * p {
                bt.resize(n * p, 0.0);
            }
            let bt = &mut bt[..n * p];
            if b.rs == 1 && b.cs == p {
                transpose_with(kernel, &b.data[..p * n], p, n, bt);
            } else {
                for k in 0..p {
                    for j in 0..n {
                        bt[k * n + j] = b.data[k * b.rs + j * b.cs];
                    }
                }
            }
            bt
        };
        let at = Rhs::transposed(a, m);
        if m == 1 {
            gemm_with(kernel, n, m, p, bt, at, out);
        } else {
            if ot.len() < n * m {
                ot.resize(n * m, 0.0);
            }
            let ot = &mut ot[..n * m];
            gemm_with(kernel, n, m, p, bt, at, ot);
            transpose_with(kernel, ot, n, m, out);
        }
    })
}

/// The reference order in plain Rust (the fallback on CPUs without the SIMD kernels).
fn portable(ops: Operands<'_>, out: &mut [f32]) {
    let Operands { m, n, p, a, b } = ops;
    for j in 0..n {
        let col = &mut out[j * m..(j + 1) * m];
        col.fill(0.0);
        for k in 0..p {
            let bkj = b.data[k * b.rs + j * b.cs];
            for (o, &aik) in col.iter_mut().zip(&a[k * m..(k + 1) * m]) {
                *o = aik.mul_add(bkj, *o);
            }
        }
    }
}

/// Register-tiled kernels. A tile is `R` registers of rows (the last one masked when `m` runs
/// out) × `C` columns; per inner index it loads `R` registers of `a`'s column, broadcasts `C`
/// elements of `b` and does `R·C` fused multiply-adds into the accumulators.
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::{Epilogue, Operands, Rhs};
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU supports AVX-512F.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn wide512<R>(f: impl FnOnce() -> R) -> R {
        f()
    }

    /// # Safety
    /// The CPU supports AVX2 and FMA.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wide256<R>(f: impl FnOnce() -> R) -> R {
        f()
    }

    /// The 8×8 blocks of rows `..r8` and columns `..c8` of `src` (`r×c`) into `dst` (`c×r`).
    ///
    /// # Safety
    /// The CPU supports AVX; `r8 <= r`, `c8 <= c` are multiples of 8 and both slices hold `r·c`.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn transpose8(
        src: &[f32],
        r: usize,
        c: usize,
        r8: usize,
        c8: usize,
        dst: &mut [f32],
    ) {
        let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr());
        for j0 in (0..c8).step_by(8) {
            for i0 in (0..r8).step_by(8) {
                // column k of the block is 8 consecutive elements of src's column j0 + k; each
                // register holds the halves of two columns four apart (the loads do the first
                // step of the transpose), then two rounds of shuffles
                let at = |k: usize, half: usize| sp.add((j0 + k) * r + i0 + 4 * half);
                let pair = |k: usize, half: usize| {
                    _mm256_insertf128_ps::<1>(
                        _mm256_castps128_ps256(_mm_loadu_ps(at(k, half))),
                        _mm_loadu_ps(at(k + 4, half)),
                    )
                };
                let mut w = [_mm256_setzero_ps(); 8];
                for half in 0..2 {
                    let (r0, r1, r2, r3) =
                        (pair(0, half), pair(1, half), pair(2, half), pair(3, half));
                    let t0 = _mm256_unpacklo_ps(r0, r1);
                    let t1 = _mm256_unpackhi_ps(r0, r1);
                    let t2 = _mm256_unpacklo_ps(r2, r3);
                    let t3 = _mm256_unpackhi_ps(r2, r3);
                    w[4 * half] = _mm256_shuffle_ps::<0x44>(t0, t2);
                    w[4 * half + 1] = _mm256_shuffle_ps::<0xEE>(t0, t2);
                    w[4 * half + 2] = _mm256_shuffle_ps::<0x44>(t1, t3);
                    w[4 * half + 3] = _mm256_shuffle_ps::<0xEE>(t1, t3);
                }
                // w[k] is src's row i0 + k over columns j0..j0+8: dst's column i0 + k
                for (k, wk) in w.iter().enumerate() {
                    _mm256_storeu_ps(dp.add((i0 + k) * c + j0), *wk);
                }
            }
        }
    }

    /// The 16×16 blocks of rows `..r16` and columns `..c16` of `src` (`r×c`) into `dst` (`c×r`):
    /// 16 loads, four rounds of 16 shuffles, 16 stores per block (half the 8×8 blocks'
    /// instructions per element).
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `r16 <= r`, `c16 <= c` are multiples of 16 and both slices
    /// hold `r·c`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose16(
        src: &[f32],
        r: usize,
        c: usize,
        r16: usize,
        c16: usize,
        dst: &mut [f32],
    ) {
        let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr());
        for j0 in (0..c16).step_by(16) {
            for i0 in (0..r16).step_by(16) {
                // v[k]: rows i0.. of src's column j0 + k
                let mut v = [_mm512_setzero_ps(); 16];
                for (k, vk) in v.iter_mut().enumerate() {
                    *vk = _mm512_loadu_ps(sp.add((j0 + k) * r + i0));
                }
                let v = transpose16x16(v);
                // v[k] is src's row i0 + k over columns j0..j0+16: dst's column i0 + k
                for (k, vk) in v.iter().enumerate() {
                    _mm512_storeu_ps(dp.add((i0 + k) * c + j0), *vk);
                }
            }
        }
    }

    /// The transpose of a 16×16 block held as 16 registers: `v[k]` lane `i` becomes lane `k`
    /// of the result's register `i` (four rounds of 16 shuffles).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn transpose16x16(mut v: [__m512; 16]) -> [__m512; 16] {
        let (lo, hi) = (
            |x: __m512, y: __m512| {
                _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(x), _mm512_castps_pd(y)))
            },
            |x: __m512, y: __m512| {
                _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(x), _mm512_castps_pd(y)))
            },
        );
        let mut t = [_mm512_setzero_ps(); 16];
        // interleave pairs of columns by 1, then by 2 elements
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(v[2 * i], v[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(v[2 * i], v[2 * i + 1]);
        }
        for b in (0..16).step_by(4) {
            v[b] = lo(t[b], t[b + 2]);
            v[b + 1] = hi(t[b], t[b + 2]);
            v[b + 2] = lo(t[b + 1], t[b + 3]);
            v[b + 3] = hi(t[b + 1], t[b + 3]);
        }
        // then the 128-bit lanes, in two rounds
        for b in [0, 8] {
            for i in 0..4 {
                t[b + i] = _mm512_shuffle_f32x4::<0x88>(v[b + i], v[b + i + 4]);
                t[b + i + 4] = _mm512_shuffle_f32x4::<0xdd>(v[b + i], v[b + i + 4]);
            }
        }
        for i in 0..8 {
            v[i] = _mm512_shuffle_f32x4::<0x88>(t[i], t[i + 8]);
            v[i + 8] = _mm512_shuffle_f32x4::<0xdd>(t[i], t[i + 8]);
        }
        v
    }

    /// `out (M×n) = a (M×p) · b` for one or two rows, `b` with unit row stride, `n` and `p`
    /// multiples of 16, without the transposed product's copies: each 16×16 block of `b` is
    /// transposed in registers, so that a register holds row `k` of `b` over 16 columns and
    /// every output element is the chain of fused multiply-adds over `k` in ascending order
    /// from `+0`, as in every kernel.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `a` holds `M·p` elements, `out` `M·n`, and `b`'s view
    /// (`rs == 1`) fits its data, as [`super::gemm_with_ep`] checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn few_rows512<const M: usize>(ops: Operands<'_>, out: &mut [f32]) {
        let Operands {
            n,
            p,
            a,
            b: Rhs { data: b, cs, .. },
            ..
        } = ops;
        let (ap, bp, op) = (a.as_ptr(), b.as_ptr(), out.as_mut_ptr());
        let mut j0 = 0;
        // four blocks of columns at a time: four times the independent chains, to hide the
        // fused multiply-adds' latency
        while j0 + 64 <= n {
            few_rows_blocks::<M, 4>(ap, bp, cs, p, op, j0);
            j0 += 64;
        }
        while j0 < n {
            few_rows_blocks::<M, 1>(ap, bp, cs, p, op, j0);
            j0 += 16;
        }
    }

    /// Columns `j0 .. j0 + 16·B` of [`few_rows512`]'s product.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn few_rows_blocks<const M: usize, const B: usize>(
        ap: *const f32,
        bp: *const f32,
        cs: usize,
        p: usize,
        op: *mut f32,
        j0: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); M]; B];
        for k0 in (0..p).step_by(16) {
            for (blk, acc) in acc.iter_mut().enumerate() {
                let j = j0 + 16 * blk;
                let mut v = [_mm512_setzero_ps(); 16];
                for (c, vc) in v.iter_mut().enumerate() {
                    *vc = _mm512_loadu_ps(bp.add((j + c) * cs + k0));
                }
                // t[kk]: row k0 + kk of b over columns j..j+16
                let t = transpose16x16(v);
                for (kk, tk) in t.iter().enumerate() {
                    for (i, acc) in acc.iter_mut().enumerate() {
                        let aik = _mm512_set1_ps(*ap.add((k0 + kk) * M + i));
                        *acc = _mm512_fmadd_ps(aik, *tk, *acc);
                    }
                }
            }
        }
        // out (M×n, column-major): element (i, j) at j·M + i
        for (blk, acc) in acc.iter().enumerate() {
            let j = j0 + 16 * blk;
            if M == 1 {
                _mm512_storeu_ps(op.add(j), acc[0]);
            } else {
                // two rows interleaved: (0, j), (1, j), (0, j + 1), ...
                let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
                let hi =
                    _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
                _mm512_storeu_ps(op.add(2 * j), _mm512_permutex2var_ps(acc[0], lo, acc[1]));
                _mm512_storeu_ps(
                    op.add(2 * j + 16),
                    _mm512_permutex2var_ps(acc[0], hi, acc[1]),
                );
            }
        }
    }

    macro_rules! kernel {
        ($name:ident, $tile:ident, $feature:literal, $vec:ty, $mask:ty, $lanes:literal,
         $max_r:literal, $max_c:literal, $narrow:expr, $zero:ident, $set1:ident, $fma:ident,
         $mask_of:ident, $load:ident, $store:ident, $add:ident, $gate:ident, $relu:ident) => {
            /// # Safety
            /// The CPU supports the target features; the slices have the shapes
            /// [`super::gemm_with_ep`] checks.
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(ops: Operands<'_>, out: &mut [f32], ep: Epilogue<'_>) {
                let Operands { m, n, .. } = ops;
                // registers of rows per tile for 1, 2, 3, ... columns: a tile of few columns
                // takes more rows, so that enough independent accumulators hide the fused
                // multiply-adds' latency (the same element-wise chains, so the same bits)
                let narrow: [usize; $max_c] = $narrow;
                let mut j = 0;
                while j < n {
                    let cols = (n - j).min($max_c);
                    let max_r = narrow[cols - 1];
                    let step = max_r * $lanes;
                    let mut r0 = 0;
                    while r0 < m {
                        let regs = (m - r0).div_ceil($lanes).min(max_r);
                        macro_rules! go {
                            ($r:literal, $c:literal) => {
                                $tile::<$r, $c>(ops, out, ep, r0, j)
                            };
                        }
                        macro_rules! by_cols {
                            ($r:literal) => {
                                match cols {
                                    1 => go!($r, 1),
                                    2 => go!($r, 2),
                                    3 => go!($r, 3),
                                    4 => go!($r, 4),
                                    5 => go!($r, 5),
                                    _ => go!($r, $max_c),
                                }
                            };
                        }
                        match (regs, cols) {
                            (1, _) => by_cols!(1),
                            (2, _) => by_cols!(2),
                            (3, _) => by_cols!(3),
                            (4, _) => by_cols!(4),
                            // the narrow tiles' rows (only where `narrow` allows them)
                            (5..=8, 1) => go!(8, 1),
                            _ => by_cols!($max_r),
                        }
                        r0 += step;
                    }
                    j += cols;
                }
            }

            /// Rows `r0 .. min(m, r0 + R·lanes)`, columns `j .. j + C`.
            #[inline]
            #[target_feature(enable = $feature)]
            unsafe fn $tile<const R: usize, const C: usize>(
                ops: Operands<'_>,
                out: &mut [f32],
                ep: Epilogue<'_>,
                r0: usize,
                j: usize,
            ) {
                let Operands {
                    m,
                    p,
                    a,
                    b: Rhs { data: b, rs, cs },
                    ..
                } = ops;
                let mut masks: [$mask; R] = [$mask_of($lanes); R];
                for (r, mk) in masks.iter_mut().enumerate() {
                    let left = m.saturating_sub(r0 + r * $lanes);
                    *mk = $mask_of(left.min($lanes));
                }
                let ap = a.as_ptr().add(r0);
                let bp = b.as_ptr().add(j * cs);
                let mut acc: [[$vec; R]; C] = [[$zero(); R]; C];
                // the inner loop, with the rows' loads given as `$ld(pointer, r)`
                macro_rules! inner {
                    ($ld:expr) => {
                        for k in 0..p {
                            let mut ak: [$vec; R] = [$zero(); R];
                            for r in 0..R {
                                ak[r] = $ld(ap.add(k * m + r * $lanes), r);
                            }
                            let bk = bp.add(k * rs);
                            for c in 0..C {
                                let bv = $set1(*bk.add(c * cs));
                                for r in 0..R {
                                    acc[c][r] = $fma(ak[r], bv, acc[c][r]);
                                }
                            }
                        }
                    };
                }
                if r0 + R * $lanes <= m {
                    // every row of the tile is inside `a`: plain loads, no mask to test per load
                    let full = $mask_of($lanes);
                    inner!(|p: *const f32, _r: usize| $load(p, full));
                } else {
                    inner!(|p: *const f32, r: usize| $load(p, masks[r]));
                }
                let op = out.as_mut_ptr().add(r0);
                match ep {
                    Epilogue::None => {
                        for c in 0..C {
                            for r in 0..R {
                                $store(op.add((j + c) * m + r * $lanes), masks[r], acc[c][r]);
                            }
                        }
                    }
                    Epilogue::BiasRelu(bias) => {
                        let mut bv: [$vec; R] = [$zero(); R];
                        for r in 0..R {
                            bv[r] = $load(bias.as_ptr().add(r0 + r * $lanes), masks[r]);
                        }
                        for c in 0..C {
                            for r in 0..R {
                                let v = $add(acc[c][r], bv[r]);
                                let v = $relu(v);
                                $store(op.add((j + c) * m + r * $lanes), masks[r], v);
                            }
                        }
                    }
                    Epilogue::ColumnBiasRelu(bias) => {
                        for c in 0..C {
                            let bv = $set1(*bias.as_ptr().add(j + c));
                            for r in 0..R {
                                let v = $add(acc[c][r], bv);
                                let v = $relu(v);
                                $store(op.add((j + c) * m + r * $lanes), masks[r], v);
                            }
                        }
                    }
                    Epilogue::ReluGate(gate) => {
                        let gp = gate.as_ptr().add(r0);
                        for c in 0..C {
                            for r in 0..R {
                                let at = (j + c) * m + r * $lanes;
                                let v = $gate(acc[c][r], $load(gp.add(at), masks[r]));
                                $store(op.add(at), masks[r], v);
                            }
                        }
                    }
                }
            }
        };
    }

    #[inline(always)]
    pub(crate) fn mask512(rows: usize) -> __mmask16 {
        ((1u32 << rows) - 1) as __mmask16
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn load512(p: *const f32, k: __mmask16) -> __m512 {
        _mm512_maskz_loadu_ps(k, p)
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn store512(p: *mut f32, k: __mmask16, v: __m512) {
        _mm512_mask_storeu_ps(p, k, v)
    }

    /// AVX2's mask: `rows` lanes on, as the lane sign bits `maskload`/`maskstore` read; the
    /// full mask selects the plain load and store.
    #[derive(Clone, Copy)]
    pub(crate) struct Mask256 {
        rows: usize,
        bits: __m256i,
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn mask256(rows: usize) -> Mask256 {
        let bits = _mm256_cmpgt_epi32(
            _mm256_set1_epi32(rows as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        Mask256 { rows, bits }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn load256(p: *const f32, k: Mask256) -> __m256 {
        if k.rows == 8 {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, k.bits)
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn store256(p: *mut f32, k: Mask256, v: __m256) {
        if k.rows == 8 {
            _mm256_storeu_ps(p, v)
        } else {
            _mm256_maskstore_ps(p, k.bits, v)
        }
    }

    // The epilogues' select, `x` where `gate > 0`, else +0, lane by lane (an ordered compare: a
    // NaN gate maps to +0, as in the scalar pass); a ReLU is `x` gated by itself.

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn gate512(x: __m512, gate: __m512) -> __m512 {
        _mm512_maskz_mov_ps(
            _mm512_cmp_ps_mask::<_CMP_GT_OQ>(gate, _mm512_setzero_ps()),
            x,
        )
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gate256(x: __m256, gate: __m256) -> __m256 {
        _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(gate, _mm256_setzero_ps()), x)
    }

    // AVX-512's ReLU in one instruction: `max(x, +0)` returns its second operand unless the
    // first is greater (x86's MAXPS: also for a NaN or two zeros), the select `x > 0 ? x : +0`.

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn relu512(x: __m512) -> __m512 {
        _mm512_max_ps(x, _mm512_setzero_ps())
    }

    /// AVX2's ReLU stays the select: its `max` took more instructions around the products of
    /// one column (callgrind's `actor-step-64`, tests/instruction_counts.rs), for the same bits.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn relu256(x: __m256) -> __m256 {
        gate256(x, x)
    }

    // AVX-512: 32 registers; 4 × 16 rows × 6 columns = 24 accumulators.
    kernel!(
        gemm512,
        tile512,
        "avx512f",
        __m512,
        __mmask16,
        16,
        4,
        6,
        [4; 6],
        _mm512_setzero_ps,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        mask512,
        load512,
        store512,
        _mm512_add_ps,
        gate512,
        relu512
    );
    // AVX2: 16 registers; 2 × 8 rows × 6 columns = 12 accumulators; tiles of fewer columns
    // take more rows (8 × 1, 4 × 2, 3 × 3: 8 or 9 accumulators beside the rows' loads).
    kernel!(
        gemm256,
        tile256,
        "avx2,fma",
        __m256,
        Mask256,
        8,
        2,
        6,
        [8, 4, 3, 2, 2, 2],
        _mm256_setzero_ps,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        mask256,
        load256,
        store256,
        _mm256_add_ps,
        gate256,
        relu256
    );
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

    fn random(len: usize, rng: &mut StdRng) -> Vec<f32> {
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// Every available kernel gives the portable code's bits, and both are nalgebra's product
    /// within f32 rounding, for every layout the networks use and shapes around the tile sizes.
    #[test]
    fn every_kernel_equals_portable_bitwise_and_nalgebra_closely() {
        let mut rng = StdRng::seed_from_u64(11);
        let kernels = available();
        for &m in &[1usize, 2, 4, 7, 8, 9, 16, 17, 24, 25, 33, 40, 64, 65, 70] {
            for &n in &[1usize, 2, 3, 4, 5, 6, 7, 13, 64] {
                for &p in &[1usize, 2, 4, 17, 64] {
                    let a = random(m * p, &mut rng);
                    let a_na = DMatrix::from_column_slice(m, p, &a);
                    // b column-major (p×n), and bᵀ stored as a column-major n×p matrix
                    let b = random(p * n, &mut rng);
                    let bt = DMatrix::from_column_slice(p, n, &b).transpose();
                    let views = [
                        (Rhs::colmajor(&b, p), DMatrix::from_column_slice(p, n, &b)),
                        (Rhs::transposed(bt.as_slice(), n), bt.transpose()),
                    ];
                    for (view, b_na) in views {
                        let mut reference = vec![f32::NAN; m * n];
                        gemm_with(Kernel::Portable, m, n, p, &a, view, &mut reference);
                        let exact = a_na.clone().cast::<f64>() * b_na.clone().cast::<f64>();
                        let na = &a_na * &b_na;
                        for (i, (&r, (&e, &x))) in reference
                            .iter()
                            .zip(exact.iter().zip(na.iter()))
                            .enumerate()
                        {
                            let tol = 1e-6 * p as f64;
                            assert!(
                                (r as f64 - e).abs() <= tol && (x as f64 - e).abs() <= tol,
                                "{m}x{n}x{p} element {i}: portable {r}, nalgebra {x}, f64 {e}"
                            );
                        }
                        for &k in kernels {
                            let mut out = vec![f32::NAN; m * n];
                            gemm_with(k, m, n, p, &a, view, &mut out);
                            assert_eq!(bits(&out), bits(&reference), "{k:?} {m}x{n}x{p}");
                        }
                    }
                }
            }
        }
    }

    /// The fused epilogues give the bits of the product followed by the separate pass (written
    /// out here as the layers' element-wise code has it), on every kernel, for contiguous,
    /// transposed and strided right operands, on the transposed few-row path too; a NaN, a
    /// negative zero and exact zeros in the product, the bias or the gate map as the scalar
    /// select does.
    #[test]
    fn fused_epilogues_equal_the_separate_passes_bitwise() {
        let mut rng = StdRng::seed_from_u64(12);
        for &(m, n, p) in &[
            (64usize, 64usize, 64usize),
            (4, 64, 64),
            (1, 64, 64),
            (2, 64, 17),
            (70, 13, 2),
            (17, 5, 64),
            (9, 20, 16),
            (64, 3, 64),
            (40, 2, 64),
            (25, 9, 8),
        ] {
            let mut a = random(m * p, &mut rng);
            a[0] = f32::NAN;
            let b = random(p * 2 * n, &mut rng);
            let bias: Vec<f32> = (0..m)
                .map(|i| {
                    if i % 5 == 0 {
                        -0.0
                    } else if i % 7 == 1 {
                        f32::NAN
                    } else {
                        rng.random_range(-1.0..1.0)
                    }
                })
                .collect();
            let mut gate = random(m * n, &mut rng);
            gate[1] = 0.0;
            gate[2] = -0.0;
            gate[3] = f32::NAN;
            let views = [
                Rhs::colmajor(&b[..p * n], p),
                Rhs::transposed(&b[..p * n], n),
                Rhs {
                    data: &b,
                    rs: 1,
                    cs: 2 * p,
                },
            ];
            for view in views {
                let mut product = vec![f32::NAN; m * n];
                gemm_with(Kernel::Portable, m, n, p, &a, view, &mut product);
                let mut bias_relu = product.clone();
                for col in bias_relu.chunks_exact_mut(m) {
                    for (o, &bi) in col.iter_mut().zip(&bias) {
                        *o += bi;
                        *o = if *o > 0.0 { *o } else { 0.0 };
                    }
                }
                let gated: Vec<f32> = product
                    .iter()
                    .zip(&gate)
                    .map(|(&x, &g)| if g > 0.0 { x } else { 0.0 })
                    .collect();
                let column_bias: Vec<f32> = (0..n).map(|j| bias[j % m]).collect();
                let mut column_bias_relu = product.clone();
                for (col, &bj) in column_bias_relu.chunks_exact_mut(m).zip(&column_bias) {
                    for o in col {
                        *o += bj;
                        *o = if *o > 0.0 { *o } else { 0.0 };
                    }
                }
                for &k in available() {
                    for (ep, want) in [
                        (Epilogue::ColumnBiasRelu(&column_bias), &column_bias_relu),
                        (Epilogue::BiasRelu(&bias), &bias_relu),
                        (Epilogue::ReluGate(&gate), &gated),
                        (Epilogue::None, &product),
                    ] {
                        let mut out = vec![f32::NAN; m * n];
                        gemm_with_ep(k, Operands::new(m, n, p, &a, view), &mut out, ep);
                        assert_eq!(bits(&out), bits(want), "{k:?} {m}x{n}x{p} {ep:?}");
                    }
                }
            }
        }
    }

    /// One- and two-row products over whole 16×16 blocks (the AVX-512 kernel that transposes
    /// `b` in registers) give the portable bits, for contiguous and strided right operands.
    #[test]
    fn few_row_products_over_whole_blocks_equal_portable_bitwise() {
        let mut rng = StdRng::seed_from_u64(14);
        for m in [1usize, 2] {
            for n in [16usize, 32, 64, 80] {
                for p in [16usize, 48, 64] {
                    let a = random(m * p, &mut rng);
                    let b = random((p + 3) * n, &mut rng);
                    let views = [
                        Rhs::colmajor(&b[..p * n], p),
                        Rhs {
                            data: &b,
                            rs: 1,
                            cs: p + 3,
                        },
                    ];
                    for view in views {
                        let mut want = vec![f32::NAN; m * n];
                        gemm_with(Kernel::Portable, m, n, p, &a, view, &mut want);
                        for &k in available() {
                            let mut out = vec![f32::NAN; m * n];
                            gemm_with(k, m, n, p, &a, view, &mut out);
                            assert_eq!(bits(&out), bits(&want), "{k:?} {m}x{n}x{p}");
                        }
                    }
                }
            }
        }
    }

    /// The order is the documented one: a sum that cancels in the first terms keeps the tiny
    /// last one, and a product of `-0` starts from `+0`.
    #[test]
    fn one_fused_multiply_add_per_inner_index_from_plus_zero() {
        let a = [1.0e8f32, -1.0e8, 1.0];
        let b = [1.0f32, 1.0, 1.0e-8];
        for &k in available() {
            let mut out = [f32::NAN];
            gemm_with(k, 1, 1, 3, &a, Rhs::colmajor(&b, 3), &mut out);
            assert_eq!(out[0], 1.0e-8, "{k:?}");
            gemm_with(k, 1, 1, 1, &[-0.0], Rhs::colmajor(&[1.0], 1), &mut out);
            assert_eq!(out[0].to_bits(), 0.0f32.to_bits(), "{k:?}");
        }
    }

    #[test]
    fn transpose_matches_nalgebra_on_every_kernel() {
        let mut rng = StdRng::seed_from_u64(3);
        for (r, c) in [
            (1usize, 1usize),
            (3, 9),
            (8, 8),
            (64, 64),
            (17, 5),
            (64, 4),
            (64, 2),
            (2, 64),
            (1, 7),
            (7, 1),
            (4, 4),
            (2, 2),
            (20, 35),
            (4, 64),
            (4, 7),
            (16, 16),
            (32, 48),
            (48, 17),
            (33, 70),
        ] {
            let src = random(r * c, &mut rng);
            let want = DMatrix::from_column_slice(r, c, &src).transpose();
            for &k in available() {
                let mut dst = vec![f32::NAN; r * c];
                transpose_with(k, &src, r, c, &mut dst);
                assert_eq!(bits(&dst), bits(want.as_slice()), "{k:?} {r}x{c}");
            }
        }
    }

    #[test]
    fn the_detected_kernel_is_available_and_can_be_forced_back_to_portable() {
        assert!(available().contains(&detected()));
        assert_eq!(available()[0], Kernel::Portable);
        with_kernel(Kernel::Portable, || assert_eq!(current(), Kernel::Portable));
        assert_eq!(current(), detected());
    }
}
