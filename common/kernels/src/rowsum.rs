//! Row sums of a column-major f32 matrix (the layers' bias gradients): `out[i] = sum_j g[i, j]`,
//! each sum from `+0` in column order.
//!
//! The vector paths keep a block of rows in registers, one lane per row, and add the columns in
//! order: every lane does the scalar sum's additions in the scalar sum's order, so every kernel
//! gives the portable code's bits. Explicit `target_feature` functions, because a plain loop
//! inside `gemm::wide`'s closure is compiled for the baseline (SSE) when the closure is not
//! inlined, which spilled the 64 sums kept in registers.

use crate::cpu::Kernel;

/// [`row_sums_with`] with [`crate::gemm::current`]'s kernel.
pub fn row_sums(g: &[f32], rows: usize, out: &mut [f32]) {
    row_sums_with(crate::gemm::current(), g, rows, out)
}

/// `out[i] = sum_j g[i, j]` for a column-major `g` of `rows` rows (`out.len() == rows`).
pub fn row_sums_with(kernel: Kernel, g: &[f32], rows: usize, out: &mut [f32]) {
    assert_eq!(out.len(), rows, "row sums: out is not one per row");
    #[cfg(feature = "profile")]
    let _timer = crate::profile::Timer::start(crate::profile::Key {
        op: "rowsum",
        m: rows,
        n: g.len() / rows.max(1),
        p: 0,
        rhs: "-",
        ep: "-",
    });
    if rows == 0 {
        return;
    }
    assert_eq!(
        g.len() % rows,
        0,
        "row sums: g is not a whole number of columns"
    );
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => {
            kernel.assert_runs_here();
            // SAFETY: the CPU has AVX-512F (checked above); the shapes are checked above.
            unsafe { x86::sums512(g, rows, out) }
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => {
            kernel.assert_runs_here();
            // SAFETY: as above, with AVX2.
            unsafe { x86::sums256(g, rows, out) }
        }
        _ => portable(g, rows, out),
    }
}

/// The reference: one running sum per row, the columns in order.
fn portable(g: &[f32], rows: usize, out: &mut [f32]) {
    out.fill(0.0);
    for col in g.chunks_exact(rows) {
        for (o, &v) in out.iter_mut().zip(col) {
            *o += v;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    // the products' masked loads and stores (a mask of the first `rows` lanes)
    use crate::gemm::x86::{load256, load512, mask256, mask512, store256, store512};
    use std::arch::x86_64::*;

    macro_rules! sums {
        ($name:ident, $block:ident, $feature:literal, $vec:ty, $lanes:literal, $regs:literal,
         $zero:ident, $add:ident, $load:ident, $store:ident, $mask:ident) => {
            /// # Safety
            /// The CPU supports the target feature; `out.len() == rows > 0` and `g` holds whole
            /// columns of `rows` elements.
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(g: &[f32], rows: usize, out: &mut [f32]) {
                let cols = g.len() / rows;
                let mut r0 = 0;
                while r0 < rows {
                    let regs = (rows - r0).div_ceil($lanes).min($regs);
                    // a fixed register count per block, so the sums stay in registers
                    match regs {
                        1 => $block::<1>(g, rows, cols, r0, out),
                        2 => $block::<2>(g, rows, cols, r0, out),
                        3 => $block::<3>(g, rows, cols, r0, out),
                        _ => $block::<$regs>(g, rows, cols, r0, out),
                    }
                    r0 += regs * $lanes;
                }
            }

            /// Rows `r0 .. min(rows, r0 + R·lanes)`.
            #[inline]
            #[target_feature(enable = $feature)]
            unsafe fn $block<const R: usize>(
                g: &[f32],
                rows: usize,
                cols: usize,
                r0: usize,
                out: &mut [f32],
            ) {
                let masks: [_; R] = std::array::from_fn(|r| {
                    $mask(rows.saturating_sub(r0 + r * $lanes).min($lanes))
                });
                let gp = g.as_ptr().add(r0);
                let mut acc: [$vec; R] = [$zero(); R];
                for j in 0..cols {
                    for r in 0..R {
                        acc[r] = $add(acc[r], $load(gp.add(j * rows + r * $lanes), masks[r]));
                    }
                }
                let op = out.as_mut_ptr().add(r0);
                for r in 0..R {
                    $store(op.add(r * $lanes), masks[r], acc[r]);
                }
            }
        };
    }

    // AVX-512: 4 × 16 rows (the networks' 64-unit layers in one block).
    sums!(
        sums512,
        block512,
        "avx512f",
        __m512,
        16,
        4,
        _mm512_setzero_ps,
        _mm512_add_ps,
        load512,
        store512,
        mask512
    );
    // AVX2: 8 × 8 rows, 8 of its 16 registers (the masks' helpers are compiled with FMA too,
    // which every CPU running the AVX2 kernel has).
    sums!(
        sums256,
        block256,
        "avx2,fma",
        __m256,
        8,
        8,
        _mm256_setzero_ps,
        _mm256_add_ps,
        load256,
        store256,
        mask256
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Every kernel gives the portable sums' bits, and those are a plain column-order sum from
    /// +0, for row counts around the blocks (1, 2, 7, 8, 9, 16, 17, 63, 64, 65, 130) with
    /// signed zeros, a NaN and cancelling terms in the data.
    #[test]
    fn every_kernel_equals_a_column_order_sum_bitwise() {
        let mut rng = StdRng::seed_from_u64(31);
        for rows in [1usize, 2, 7, 8, 9, 16, 17, 63, 64, 65, 130] {
            for cols in [1usize, 3, 64] {
                let mut g: Vec<f32> = (0..rows * cols)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                g[0] = -0.0;
                if g.len() > 5 {
                    (g[1], g[2]) = (1.0e8, -1.0e8);
                    g[5] = f32::NAN;
                }
                let want: Vec<u32> = (0..rows)
                    .map(|i| (0..cols).fold(0.0f32, |s, j| s + g[j * rows + i]).to_bits())
                    .collect();
                for &k in crate::cpu::available() {
                    let mut out = vec![f32::NAN; rows];
                    row_sums_with(k, &g, rows, &mut out);
                    let got: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
                    assert_eq!(got, want, "{k:?} {rows}x{cols}");
                }
            }
        }
    }

    #[test]
    fn the_portable_path_is_the_reference() {
        // a sum of -0 terms from +0 is +0, as the scalar sum gives
        let mut out = [f32::NAN; 2];
        row_sums_with(Kernel::Portable, &[-0.0, 1.0, -0.0, 2.0], 2, &mut out);
        assert_eq!(out[0].to_bits(), 0.0f32.to_bits());
        assert_eq!(out[1], 3.0);
    }
}
