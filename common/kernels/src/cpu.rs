//! The instruction sets the kernels are compiled for, and the one CPU detection every kernel
//! uses (the products of gemm.rs, the tanh of tanh.rs, the column-wise forward of colwise.rs).

use std::sync::OnceLock;

/// The instruction sets the kernels are compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Whatever the build's baseline target allows (SSE2 on x86_64); runs everywhere.
    Portable,
    /// x86_64 with AVX2 and FMA (runtime-detected).
    Avx2,
    /// x86_64 with AVX-512F (runtime-detected).
    Avx512,
}

impl Kernel {
    /// Panics unless this CPU has what the kernel is compiled for (AVX2 with FMA, or
    /// AVX-512F): every kernel entry point checks this before its `unsafe` target-feature code,
    /// since a caller may name a kernel the CPU lacks (a test may; `detected` never does).
    #[inline]
    pub fn assert_runs_here(self) {
        #[cfg(target_arch = "x86_64")]
        match self {
            Kernel::Portable => {}
            Kernel::Avx2 => assert!(
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
                "no AVX2+FMA on this CPU"
            ),
            Kernel::Avx512 => assert!(
                std::is_x86_feature_detected!("avx512f"),
                "no AVX-512F on this CPU"
            ),
        }
    }
}

/// The kernels this CPU can run, slowest first (the portable one always; AVX2 needs FMA too,
/// which the products use).
pub fn available() -> &'static [Kernel] {
    static K: OnceLock<Vec<Kernel>> = OnceLock::new();
    K.get_or_init(|| {
        #[allow(unused_mut)]
        let mut v = vec![Kernel::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                v.push(Kernel::Avx2);
            }
            if std::is_x86_feature_detected!("avx512f") {
                v.push(Kernel::Avx512);
            }
        }
        v
    })
}

/// The fastest available kernel (detected once), or the one `MDNP_GEMM_KERNEL` names
/// (`portable`, `avx2`, `avx512`; for benchmarks) when this CPU has it.
pub fn detected() -> Kernel {
    static K: OnceLock<Kernel> = OnceLock::new();
    *K.get_or_init(|| {
        let best = *available().last().expect("portable is always available");
        let Ok(name) = std::env::var("MDNP_GEMM_KERNEL") else {
            return best;
        };
        let wanted = match name.as_str() {
            "portable" => Kernel::Portable,
            "avx2" => Kernel::Avx2,
            "avx512" => Kernel::Avx512,
            _ => {
                tracing::warn!(
                    "MDNP_GEMM_KERNEL={name} is not portable, avx2 or avx512; using {best:?}"
                );
                return best;
            }
        };
        if available().contains(&wanted) {
            wanted
        } else {
            tracing::warn!("MDNP_GEMM_KERNEL={name}: this CPU cannot run it; using {best:?}");
            best
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_detected_kernel_is_available_and_the_fallback_is_portable() {
        let k = detected();
        assert!(available().contains(&k));
        assert_eq!(available()[0], Kernel::Portable);
        if std::env::var_os("MDNP_GEMM_KERNEL").is_some() {
            return; // a forced kernel is checked by its name, not by the CPU
        }
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx512f") {
            assert_eq!(k, Kernel::Avx512);
        } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            assert_eq!(k, Kernel::Avx2);
        } else {
            assert_eq!(k, Kernel::Portable);
        }
    }
}
