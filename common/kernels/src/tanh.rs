//! `tanh` for f32 as fdlibm computes it (`tanhf` through `expm1f`), in plain Rust, for 16
//! lanes at a time with AVX-512 and for 8 with AVX2.
//!
//! The actor's output layer calls tanh 128 times per minibatch; the C library's scalar `tanhf`
//! took about 10 ns a call, 3% of a DDPG update. This is the same algorithm, operation by
//! operation (no fused multiply-adds, the same order of roundings), so it gives the same bits
//! as the C library it was checked against: glibc 2.36's `tanhf` for every one of the 2^32 f32
//! inputs (NaNs as NaNs; `every_f32_matches_the_c_library`, ignored by default, ~1 minute in
//! release). Being our own code, it also gives those bits on every machine, whatever its C
//! library: a training step no longer depends on the libm it runs with.
//!
//! The vector path computes every branch of the scalar code for all lanes and selects each
//! lane's by the same conditions; lanes with a NaN or an infinity go through the scalar code.
//!
//! The algorithm and constants are fdlibm's, whose notice is kept:
//!
//! > Copyright (C) 1993 by Sun Microsystems, Inc. All rights reserved.
//! > Developed at SunPro, a Sun Microsystems, Inc. business.
//! > Permission to use, copy, modify, and distribute this software is freely granted, provided
//! > that this notice is preserved.

use crate::cpu::Kernel;

// fdlibm's constants, by their bits
const HUGE: f32 = f32::from_bits(0x7149_f2ca); // 1.0e30
const TINY: f32 = f32::from_bits(0x0da2_4260); // 1.0e-30
const O_THRESHOLD: f32 = f32::from_bits(0x42b1_7180); // 8.8721679688e+01
const LN2_HI: f32 = f32::from_bits(0x3f31_7180); // 6.9313812256e-01
const LN2_LO: f32 = f32::from_bits(0x3717_f7d1); // 9.0580006145e-06
const INVLN2: f32 = f32::from_bits(0x3fb8_aa3b); // 1.4426950216e+00
const Q1: f32 = f32::from_bits(0xbd08_8889); // -3.3333335072e-02
const Q2: f32 = f32::from_bits(0x3ad0_0d01); // 1.5873016091e-03
const Q3: f32 = f32::from_bits(0xb8a6_70cd); // -7.9365076090e-05
const Q4: f32 = f32::from_bits(0x3686_7e54); // 4.0082177293e-06
const Q5: f32 = f32::from_bits(0xb457_edbb); // -2.0109921195e-07

#[inline]
fn bits(x: f32) -> u32 {
    x.to_bits()
}

#[inline]
fn float(b: u32) -> f32 {
    f32::from_bits(b)
}

/// `e^x - 1` (fdlibm's `expm1f`).
#[inline] // called per element from the networks' crate (common/nn/src/colwise.rs)
pub fn expm1(mut x: f32) -> f32 {
    let mut hx = bits(x);
    let xsb = hx & 0x8000_0000;
    hx &= 0x7fff_ffff;
    // huge and non-finite arguments
    if hx >= 0x4195_b844 {
        if hx >= 0x42b1_7218 {
            if hx > 0x7f80_0000 {
                return x + x;
            }
            if hx == 0x7f80_0000 {
                return if xsb == 0 { x } else { -1.0 };
            }
            if x > O_THRESHOLD {
                return HUGE * HUGE;
            }
        }
        if xsb != 0 {
            return TINY - 1.0;
        }
    }
    // argument reduction: x = k ln2 + (hi - lo), c the rounding error of hi - lo
    let k: i32;
    let mut c = 0.0;
    if hx > 0x3eb1_7218 {
        let (hi, lo);
        if hx < 0x3f85_1592 {
            if xsb == 0 {
                (hi, lo, k) = (x - LN2_HI, LN2_LO, 1);
            } else {
                (hi, lo, k) = (x + LN2_HI, -LN2_LO, -1);
            }
        } else {
            k = (INVLN2 * x + if xsb == 0 { 0.5 } else { -0.5 }) as i32;
            let t = k as f32;
            hi = x - t * LN2_HI;
            lo = t * LN2_LO;
        }
        x = hi - lo;
        c = (hi - x) - lo;
    } else if hx < 0x3300_0000 {
        // |x| < 2^-25: x itself
        let t = HUGE + x;
        return x - (t - (HUGE + x));
    } else {
        k = 0;
    }
    let hfx = 0.5 * x;
    let hxs = x * hfx;
    let r1 = 1.0 + hxs * (Q1 + hxs * (Q2 + hxs * (Q3 + hxs * (Q4 + hxs * Q5))));
    let t = 3.0 - r1 * hfx;
    let mut e = hxs * ((r1 - t) / (6.0 - x * t));
    if k == 0 {
        return x - (x * e - hxs);
    }
    e = x * (e - c) - c;
    e -= hxs;
    if k == -1 {
        return 0.5 * (x - e) - 0.5;
    }
    if k == 1 {
        return if x < -0.25 {
            -2.0 * (e - (x + 0.5))
        } else {
            1.0 + 2.0 * (x - e)
        };
    }
    let scale = |y: f32| float(bits(y).wrapping_add((k << 23) as u32));
    if k <= -2 || k > 56 {
        return scale(1.0 - (e - x)) - 1.0;
    }
    if k < 23 {
        let t = float(0x3f80_0000 - (0x0100_0000 >> k)); // 1 - 2^-k
        scale(t - (e - x))
    } else {
        let t = float(((0x7f - k) << 23) as u32); // 2^-k
        let mut y = x - (e + t);
        y += 1.0;
        scale(y)
    }
}

/// The hyperbolic tangent (fdlibm's `tanhf`).
#[inline] // as expm1: inlinable across the crate boundary, same IEEE operations
pub fn tanh(x: f32) -> f32 {
    let jx = bits(x) as i32;
    let ix = jx & 0x7fff_ffff;
    if ix >= 0x7f80_0000 {
        // tanh(±inf) = ±1, tanh(NaN) = NaN
        return if jx >= 0 {
            1.0 / x + 1.0
        } else {
            1.0 / x - 1.0
        };
    }
    let z;
    if ix < 0x41b0_0000 {
        // |x| < 22
        if ix == 0 {
            return x;
        }
        if ix < 0x2400_0000 {
            // |x| < 2^-55
            return x * (1.0 + x);
        }
        if ix >= 0x3f80_0000 {
            let t = expm1(2.0 * x.abs());
            z = 1.0 - 2.0 / (t + 2.0);
        } else {
            let t = expm1(-2.0 * x.abs());
            z = -t / (t + 2.0);
        }
    } else {
        z = 1.0 - TINY;
    }
    if jx >= 0 {
        z
    } else {
        -z
    }
}

/// `v[i] = tanh(v[i])` with [`crate::gemm::current`]'s kernel (the same bits on every one).
pub fn tanh_in_place(v: &mut [f32]) {
    tanh_in_place_with(crate::gemm::current(), v)
}

/// [`tanh_in_place`] with a chosen kernel.
pub fn tanh_in_place_with(kernel: Kernel, v: &mut [f32]) {
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => {
            kernel.assert_runs_here();
            // SAFETY: the CPU has AVX-512F (checked above).
            unsafe { x86::tanh_in_place(v) }
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => {
            kernel.assert_runs_here();
            // SAFETY: the CPU has AVX2 (checked above).
            unsafe { x86::tanh_in_place_256(v) }
        }
        _ => v.iter_mut().for_each(|x| *x = tanh(*x)),
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU supports AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tanh_in_place(v: &mut [f32]) {
        for chunk in v.chunks_mut(16) {
            let n = chunk.len();
            let mask = ((1u32 << n) - 1) as __mmask16;
            let x = _mm512_maskz_loadu_ps(mask, chunk.as_ptr());
            let ix = _mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(0x7fff_ffff));
            let non_finite = _mm512_mask_cmpge_epi32_mask(mask, ix, _mm512_set1_epi32(0x7f80_0000));
            if non_finite != 0 {
                chunk.iter_mut().for_each(|x| *x = tanh(*x));
                continue;
            }
            _mm512_mask_storeu_ps(chunk.as_mut_ptr(), mask, avx512::tanh_lanes(x));
        }
    }

    /// # Safety
    /// The CPU supports AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn tanh_in_place_256(v: &mut [f32]) {
        let mut chunks = v.chunks_exact_mut(8);
        for chunk in &mut chunks {
            let x = _mm256_loadu_ps(chunk.as_ptr());
            if !all_finite8(x) {
                chunk.iter_mut().for_each(|x| *x = tanh(*x));
                continue;
            }
            _mm256_storeu_ps(chunk.as_mut_ptr(), avx2::tanh_lanes(x));
        }
        // the tail through a zero-padded register (tanh(0) is computed and dropped)
        let tail = chunks.into_remainder();
        if !tail.is_empty() {
            let mut lanes = [0.0f32; 8];
            lanes[..tail.len()].copy_from_slice(tail);
            let x = _mm256_loadu_ps(lanes.as_ptr());
            if all_finite8(x) {
                _mm256_storeu_ps(lanes.as_mut_ptr(), avx2::tanh_lanes(x));
                tail.copy_from_slice(&lanes[..tail.len()]);
            } else {
                tail.iter_mut().for_each(|x| *x = tanh(*x));
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn all_finite8(x: __m256) -> bool {
        let ix = _mm256_and_si256(_mm256_castps_si256(x), _mm256_set1_epi32(0x7fff_ffff));
        // |x| >= inf (as integers) is a NaN or an infinity
        _mm256_movemask_epi8(_mm256_cmpgt_epi32(ix, _mm256_set1_epi32(0x7f7f_ffff))) == 0
    }

    /// The vector algorithm, once for every instruction set: [`super::tanh`] and
    /// [`super::expm1`] operation by operation, each scalar branch computed for all lanes and
    /// each lane's result selected by the scalar code's conditions, in its order of tests. It is
    /// written in the operations of `instruction_sets!` (`F` floats, `I` integers, `M` a lane
    /// mask), which each module defines for its own vectors.
    macro_rules! lanes {
        ($features:literal) => {
            /// `tanh` of finite lanes.
            #[inline]
            #[target_feature(enable = $features)]
            pub(super) unsafe fn tanh_lanes(x: F) -> F {
                let jx = as_int(x);
                let ix = and(jx, i(0x7fff_ffff));
                let ax = as_float(ix);
                let big = ge(ix, 0x3f80_0000); // |x| >= 1
                let arg = pick(big, mul(f(-2.0), ax), mul(f(2.0), ax));
                let t = expm1_lanes(arg);
                let t2 = add(t, f(2.0));
                let z_big = sub(f(1.0), div(f(2.0), t2));
                let minus_t = as_float(xor(as_int(t), i(i32::MIN)));
                let z_small = div(minus_t, t2);
                let mut z = pick(big, z_small, z_big);
                let beyond_22 = ge(ix, 0x41b0_0000);
                z = pick(beyond_22, z, sub(f(1.0), f(TINY)));
                // -z for a negative x: its sign bit
                let sign = and(jx, i(i32::MIN));
                let signed = as_float(xor(as_int(z), sign));
                // |x| < 2^-55, zeros included: x (1 + x)
                let tiny = lt(ix, 0x2400_0000);
                let small = mul(x, add(f(1.0), x));
                pick(tiny, signed, small)
            }

            /// `expm1` of lanes whose arguments are below 27 ln2 or negative (what
            /// tanh passes; others are computed but not used).
            #[inline]
            #[target_feature(enable = $features)]
            unsafe fn expm1_lanes(x0: F) -> F {
                let bits0 = as_int(x0);
                let hx = and(bits0, i(0x7fff_ffff));
                let negative = lt(bits0, 0);
                // argument reduction
                let reduce = gt(hx, 0x3eb1_7218);
                let near = lt(hx, 0x3f85_1592);
                let half = pick(negative, f(0.5), f(-0.5));
                let k_far = to_int(add(mul(f(INVLN2), x0), half));
                let k_near = pick_int(negative, i(1), i(-1));
                let k_reduced = pick_int(near, k_far, k_near);
                let k = only_int(reduce, k_reduced);
                let tk = to_float(k);
                let hi = sub(x0, mul(tk, f(LN2_HI)));
                let lo = mul(tk, f(LN2_LO));
                let reduced = sub(hi, lo);
                let x = pick(reduce, x0, reduced);
                let c = only(reduce, sub(sub(hi, reduced), lo));
                // the primary range
                let hfx = mul(f(0.5), x);
                let hxs = mul(x, hfx);
                let mut poly = add(f(Q4), mul(hxs, f(Q5)));
                poly = add(f(Q3), mul(hxs, poly));
                poly = add(f(Q2), mul(hxs, poly));
                poly = add(f(Q1), mul(hxs, poly));
                let r1 = add(f(1.0), mul(hxs, poly));
                let t = sub(f(3.0), mul(r1, hfx));
                let e = mul(hxs, div(sub(r1, t), sub(f(6.0), mul(x, t))));
                let r_k0 = sub(x, sub(mul(x, e), hxs));
                let e = sub(sub(mul(x, sub(e, c)), c), hxs);
                let r_km1 = sub(mul(f(0.5), sub(x, e)), f(0.5));
                let below_quarter = lt_float(x, f(-0.25));
                let r_k1 = pick(
                    below_quarter,
                    add(f(1.0), mul(f(2.0), sub(x, e))),
                    mul(f(-2.0), sub(e, add(x, f(0.5)))),
                );
                let scale = |y: F| as_float(add_int(as_int(y), shl::<23>(k)));
                let e_minus_x = sub(e, x);
                let r_far = sub(scale(sub(f(1.0), e_minus_x)), f(1.0));
                let one_minus = as_float(sub_int(i(0x3f80_0000), shr(i(0x0100_0000), k)));
                let r_mid = scale(sub(one_minus, e_minus_x));
                let two_minus_k = as_float(shl::<23>(sub_int(i(0x7f), k)));
                let r_high = scale(add(sub(x, add(e, two_minus_k)), f(1.0)));
                // each lane's branch, in the scalar code's order of tests
                let mut r = r_high;
                r = pick(lt(k, 23), r, r_mid);
                let far = either(le(k, -2), gt(k, 56));
                r = pick(far, r, r_far);
                r = pick(eq(k, 1), r, r_k1);
                r = pick(eq(k, -1), r, r_km1);
                r = pick(eq(k, 0), r, r_k0);
                // |x| < 2^-25 (not reduced): x itself
                r = pick(lt(hx, 0x3300_0000), r, x0);
                // x <= -27 ln2: -1
                let minus_one = both(negative, ge(hx, 0x4195_b844));
                pick(minus_one, r, sub(f(TINY), f(1.0)))
            }
        };
    }

    /// The operations `lanes!` is written in, each with its AVX-512 form and its AVX2 form,
    /// side by side: one module per instruction set, with its vector types and `lanes!`'s
    /// functions. AVX-512 keeps its masks in mask registers; AVX2 has lanes of all ones or
    /// zeros, compares signed integers only by `>` and `==`, and selects by `blendv`.
    macro_rules! instruction_sets {
        (
            $(use $alias:ident = $avx512_alias:ident, $avx2_alias:ident;)*
            $(fn $op:ident($($a:ident: $t:ident),*) -> $r:ident = $avx512:expr, $avx2:expr;)*
        ) => {
            instruction_sets!(@isa avx512, "avx512f", __m512, __m512i, __mmask16;
                $(use $alias = $avx512_alias;)* $(fn $op($($a: $t),*) -> $r = $avx512;)*);
            instruction_sets!(@isa avx2, "avx2", __m256, __m256i, __m256i;
                $(use $alias = $avx2_alias;)* $(fn $op($($a: $t),*) -> $r = $avx2;)*);
        };
        (@isa $isa:ident, $features:literal, $f:ty, $i:ty, $m:ty;
            $(use $alias:ident = $intrinsic:ident;)*
            $(fn $op:ident($($a:ident: $t:ident),*) -> $r:ident = $body:expr;)*) => {
            mod $isa {
                use super::*;
                $(use std::arch::x86_64::$intrinsic as $alias;)*
                type F = $f;
                type I = $i;
                type M = $m;
                $(
                    #[inline]
                    #[target_feature(enable = $features)]
                    unsafe fn $op($($a: $t),*) -> $r {
                        $body
                    }
                )*
                lanes!($features);
            }
        };
    }

    instruction_sets! {
        // one intrinsic each, taken as it is
        use add = _mm512_add_ps, _mm256_add_ps;
        use sub = _mm512_sub_ps, _mm256_sub_ps;
        use mul = _mm512_mul_ps, _mm256_mul_ps;
        use div = _mm512_div_ps, _mm256_div_ps;
        use as_int = _mm512_castps_si512, _mm256_castps_si256;
        use as_float = _mm512_castsi512_ps, _mm256_castsi256_ps;
        use to_int = _mm512_cvttps_epi32, _mm256_cvttps_epi32;
        use to_float = _mm512_cvtepi32_ps, _mm256_cvtepi32_ps;
        use and = _mm512_and_si512, _mm256_and_si256;
        use xor = _mm512_xor_si512, _mm256_xor_si256;
        use add_int = _mm512_add_epi32, _mm256_add_epi32;
        use sub_int = _mm512_sub_epi32, _mm256_sub_epi32;
        use shl = _mm512_slli_epi32, _mm256_slli_epi32;
        use shr = _mm512_srlv_epi32, _mm256_srlv_epi32;
        fn f(x: f32) -> F = _mm512_set1_ps(x), _mm256_set1_ps(x);
        fn i(x: i32) -> I = _mm512_set1_epi32(x), _mm256_set1_epi32(x);
        // lane masks of signed integer compares with a constant
        fn gt(a: I, b: i32) -> M = _mm512_cmpgt_epi32_mask(a, i(b)), _mm256_cmpgt_epi32(a, i(b));
        fn ge(a: I, b: i32) -> M = _mm512_cmpge_epi32_mask(a, i(b)), _mm256_cmpgt_epi32(a, i(b - 1));
        fn lt(a: I, b: i32) -> M = _mm512_cmplt_epi32_mask(a, i(b)), _mm256_cmpgt_epi32(i(b), a);
        fn le(a: I, b: i32) -> M = _mm512_cmple_epi32_mask(a, i(b)), _mm256_cmpgt_epi32(i(b + 1), a);
        fn eq(a: I, b: i32) -> M = _mm512_cmpeq_epi32_mask(a, i(b)), _mm256_cmpeq_epi32(a, i(b));
        fn lt_float(a: F, b: F) -> M =
            _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b),
            _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(a, b));
        fn both(a: M, b: M) -> M = a & b, _mm256_and_si256(a, b);
        fn either(a: M, b: M) -> M = a | b, _mm256_or_si256(a, b);
        // `b` where `m`, else `a`; `only`: `a` where `m`, else 0
        fn pick(m: M, a: F, b: F) -> F =
            _mm512_mask_blend_ps(m, a, b),
            _mm256_blendv_ps(a, b, as_float(m));
        fn pick_int(m: M, a: I, b: I) -> I =
            _mm512_mask_blend_epi32(m, a, b),
            as_int(_mm256_blendv_ps(as_float(a), as_float(b), as_float(m)));
        fn only(m: M, a: F) -> F = _mm512_maskz_mov_ps(m, a), _mm256_and_ps(as_float(m), a);
        fn only_int(m: M, a: I) -> I = _mm512_maskz_mov_epi32(m, a), _mm256_and_si256(m, a);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn same(a: f32, b: f32) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    /// Inputs around every threshold of both functions (as tanh's argument and as the expm1
    /// arguments ±2|x| it makes), zeros, infinities, NaN, and random bit patterns and values.
    fn probes() -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(4);
        let mut v = vec![
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            1.0,
            -1.0,
        ];
        let edges = [
            0x2400_0000u32,
            0x3f80_0000,
            0x41b0_0000,
            0x3300_0000,
            0x3eb1_7218,
            0x3f85_1592,
            0x4195_b844,
        ];
        for e in edges {
            for d in 0..64u32 {
                for b in [e.wrapping_add(d), e.wrapping_sub(d)] {
                    let x = f32::from_bits(b);
                    v.extend([x, -x, 0.5 * x, -0.5 * x]);
                }
            }
        }
        // every k of the reduction: 2|x| near k ln2 and (k + 1/2) ln2
        for k in 0..70 {
            for frac in [0.0f32, 0.5] {
                let x = (k as f32 + frac) * std::f32::consts::LN_2 / 2.0;
                for d in -8i32..8 {
                    let y = f32::from_bits(x.to_bits().wrapping_add(d as u32));
                    v.extend([y, -y]);
                }
            }
        }
        v.extend((0..200_000).map(|_| f32::from_bits(rng.random())));
        v.extend((0..200_000).map(|_| rng.random_range(-25.0f32..25.0)));
        v
    }

    /// The vector path gives the scalar code's bits (in chunks, tails and with non-finite
    /// lanes among finite ones).
    #[test]
    fn every_kernel_equals_the_scalar_code_bitwise() {
        let probes = probes();
        let want: Vec<f32> = probes.iter().map(|&x| tanh(x)).collect();
        for &k in crate::gemm::available() {
            for len in [probes.len(), 13] {
                let mut got = probes[..len].to_vec();
                tanh_in_place_with(k, &mut got);
                for (j, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        same(g, w),
                        "{k:?}: tanh({:e}) = {g:e}, want {w:e}",
                        probes[j]
                    );
                }
            }
        }
    }

    /// Within two ulps of the exact value (f64 tanh), anywhere, on any C library (fdlibm's
    /// bound is under 2); exact at the special values.
    #[test]
    fn within_two_ulps_of_the_exact_value() {
        for x in probes() {
            let got = tanh(x);
            let exact = (x as f64).tanh();
            if x.is_nan() {
                assert!(got.is_nan());
                continue;
            }
            let ulp = f32::from_bits(got.abs().to_bits() + 1) - got.abs();
            assert!(
                (got as f64 - exact).abs() <= 2.0 * ulp as f64,
                "tanh({x:e}) = {got:e}, exact {exact:e}"
            );
        }
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(tanh(f32::INFINITY), 1.0);
        assert_eq!(tanh(f32::NEG_INFINITY), -1.0);
        assert_eq!(expm1(f32::NEG_INFINITY), -1.0);
        assert!(expm1(100.0).is_infinite());
    }

    /// The claim of the module doc: every f32 gives this C library's bits, and the vector path
    /// the scalar code's. About a minute in release; run with `--ignored`.
    #[test]
    #[ignore]
    fn every_f32_matches_the_c_library() {
        let kernels = crate::gemm::available();
        let mut chunk = Vec::with_capacity(1 << 16);
        for hi in 0..(1u32 << 16) {
            chunk.clear();
            chunk.extend((0..(1u32 << 16)).map(|lo| f32::from_bits(hi << 16 | lo)));
            for &x in &chunk {
                let (ours, libm) = (tanh(x), std::hint::black_box(x).tanh());
                assert!(
                    same(ours, libm),
                    "tanh({x:e}): {ours:e}, the C library {libm:e}"
                );
            }
            for &k in kernels {
                let mut v = chunk.clone();
                tanh_in_place_with(k, &mut v);
                for (&x, &g) in chunk.iter().zip(&v) {
                    assert!(same(g, tanh(x)), "{k:?} tanh({x:e}) = {g:e}");
                }
            }
        }
    }
}
