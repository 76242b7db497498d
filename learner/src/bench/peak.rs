//! The FMA peak probe of `learner bench`: a loop of fused multiply-adds on registers only (no
//! memory traffic), on the widest vector unit this CPU has (AVX-512, else AVX2+FMA, else a
//! portable loop the compiler vectorises as it can). What one core can do at most, so that the
//! update rate can be put as a fraction of it.

use std::time::Instant;

/// Independent accumulators: enough to cover the FMA latency on two ports (4 cycles x 2), and
/// with the two constants still within 16 vector registers.
const ACC: usize = 12;

/// One kernel per vector unit: `ACC` accumulators of x <- x a + b, added into one vector,
/// which `|s| reduce` sums to a scalar (the units differ only in their intrinsics).
macro_rules! fma_kernel {
    ($name:ident, $features:literal, $set1:ident, $fmadd:ident, $add:ident, |$s:ident| $reduce:block) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(iters: u64) -> f32 {
            use std::arch::x86_64::*;
            let (a, b) = ($set1(0.999_999), $set1(1e-7));
            let mut acc = [$set1(1.0); ACC];
            for _ in 0..iters {
                for v in acc.iter_mut() {
                    *v = $fmadd(*v, a, b);
                }
            }
            let mut $s = acc[0];
            for v in &acc[1..] {
                $s = $add($s, *v);
            }
            $reduce
        }
    };
}

fma_kernel!(
    fma_avx512,
    "avx512f",
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    |s| { _mm512_reduce_add_ps(s) }
);
fma_kernel!(
    fma_avx2,
    "avx2,fma",
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    |s| {
        let mut out = [0.0f32; 8];
        _mm256_storeu_ps(out.as_mut_ptr(), s);
        out.iter().sum()
    }
);

/// 8 lanes per accumulator, multiply then add (2 flops, not fused without FMA hardware).
fn fma_portable(iters: u64) -> f32 {
    let (a, b) = (0.999_999f32, 1e-7f32);
    let mut acc = [[1.0f32; 8]; ACC];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            for x in v.iter_mut() {
                *x = *x * a + b;
            }
        }
    }
    acc.iter().flatten().sum()
}

/// The unit the probe uses and its f32 lanes.
pub fn unit() -> (&'static str, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return ("avx512", 16);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return ("avx2", 8);
        }
    }
    ("portable", 8)
}

fn probe(iters: u64) -> f32 {
    let iters = std::hint::black_box(iters);
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: each kernel runs only where `unit` detected its features.
        match unit().0 {
            "avx512" => return unsafe { fma_avx512(iters) },
            "avx2" => return unsafe { fma_avx2(iters) },
            _ => {}
        }
    }
    fma_portable(iters)
}

/// GFLOP/s of the probe: the best of `trials` runs of `iters` iterations (a run slowed by
/// other processes does not count), each FMA counted as 2 flops.
pub fn fma_peak_gflops(iters: u64, trials: usize) -> f64 {
    let (_, lanes) = unit();
    let flops = (iters * (ACC * lanes * 2) as u64) as f64;
    let mut best = 0.0f64;
    for _ in 0..trials {
        let t = Instant::now();
        std::hint::black_box(probe(iters));
        best = best.max(flops / t.elapsed().as_secs_f64() / 1e9);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_probe_the_cpu_runs_computes_the_same_sums() {
        // x <- x a + b from 1, summed over the lanes: the vector kernels agree with the loop
        let lanes_total = (ACC * 8) as f32;
        let want = fma_portable(1000) / lanes_total;
        assert!(want.is_finite() && want < 1.0 && want > 0.99);
        let (name, lanes) = unit();
        let got = probe(1000) / (ACC * lanes) as f32;
        assert!((got - want).abs() < 1e-5, "{name}: {got} vs {want}");
        assert!(fma_peak_gflops(10_000, 1) > 0.0);
    }
}
