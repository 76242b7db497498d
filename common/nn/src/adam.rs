//! The Adam optimiser on flat `f32` parameter vectors.

use serde::{Deserialize, Serialize};

use super::*;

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
pub(super) fn flush(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// A target network's Polyak average, fused into the optimiser's pass over the parameters
/// ([`Adam::step_mlp_polyak`]): `target = keep * target + t * p` with `p` just stepped.
pub(super) struct PolyakStep<'a> {
    pub(super) target: &'a mut [f32],
    pub(super) keep: f32,
    pub(super) t: f32,
}

/// `fn NAME(ARGS) BODY` as the function `NAME` that runs `BODY` compiled for the widest vectors
/// of [`crate::gemm::current`]'s kernel: `BODY` inlined into one target-feature function per
/// vector unit and into the portable fallback, the signature written once. For element-wise
/// loops the compiler vectorises: the same IEEE operations at any width, so the same bits.
///
/// The arguments stay separate down to the target-feature functions: gathered in one struct
/// they cost 0.16% more instructions per DDPG update (callgrind, release, the extra inside the
/// AVX2 function's loop), the same bits.
macro_rules! widest {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body

            /// # Safety
            /// The CPU supports AVX-512F.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            unsafe fn avx512($($arg: $ty),*) {
                body($($arg),*)
            }

            /// # Safety
            /// The CPU supports AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) {
                body($($arg),*)
            }

            use crate::gemm::Kernel;
            match crate::gemm::current() {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `current` only returns kernels this CPU supports.
                Kernel::Avx512 => unsafe { avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above.
                Kernel::Avx2 => unsafe { avx2($($arg),*) },
                _ => body($($arg),*),
            }
        }
    };
}

widest! {
    /// [`update_part`] on a flat parameter vector, no target.
    fn adam_flat(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        update_part(k, p, g, m, v, None)
    }
}

widest! {
    /// [`update_part`] over every weight matrix and bias of `layers` in the flat parameter
    /// order (`grads`, `m` and `v` hold them in turn), the target's layers averaged alongside:
    /// one dispatch and one target-feature function for the whole network, not one per part.
    fn adam_layers(
        k: &AdamStep,
        layers: &mut [Linear<f32>],
        grads: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        target: Option<(&mut [Linear<f32>], f32, f32)>,
    ) {
        let (mut tlayers, keep, t) = match target {
            Some((tl, keep, t)) => (Some(tl), keep, t),
            None => (None, 0.0, 0.0),
        };
        let mut o = 0;
        for (li, l) in layers.iter_mut().enumerate() {
            let (tw, tb) = match tlayers.as_deref_mut() {
                Some(tl) => {
                    let tl = &mut tl[li];
                    (Some(tl.w.as_mut_slice()), Some(tl.b.as_mut_slice()))
                }
                None => (None, None),
            };
            for (part, tpart) in [(l.w.as_mut_slice(), tw), (l.b.as_mut_slice(), tb)] {
                let n = part.len();
                let polyak = tpart.map(|target| PolyakStep { target, keep, t });
                let (g, mo, vo) = (&grads[o..o + n], &mut m[o..o + n], &mut v[o..o + n]);
                update_part(k, part, g, mo, vo, polyak);
                o += n;
            }
        }
    }
}

/// Adam's element-wise update (a plain loop; the compiler vectorises it; tested for the same
/// bits on every kernel here and in `ddpg.rs`), then, given `polyak`, the target's average
/// toward the stepped parameter in the same pass. Inlined into each caller's target-feature
/// function.
#[inline(always)]
fn update_part(
    k: &AdamStep,
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    polyak: Option<PolyakStep<'_>>,
) {
    assert!(g.len() == p.len() && m.len() == p.len() && v.len() == p.len());
    #[inline(always)]
    fn one(k: &AdamStep, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
        *m = flush(k.b1 * *m + k.one_m_b1 * g);
        *v = flush(k.b2 * *v + k.one_m_b2 * g * g);
        *p -= k.step * *m / (v.sqrt() * k.inv_sqrt_bc2 + k.eps);
    }
    if let Some(pk) = &polyak {
        assert_eq!(pk.target.len(), p.len(), "Polyak target of another size");
    }
    let params = p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut());
    match polyak {
        None => params.for_each(|(((p, &g), m), v)| one(k, p, g, m, v)),
        Some(PolyakStep { target, keep, t }) => {
            for ((((p, &g), m), v), x) in params.zip(target.iter_mut()) {
                one(k, p, g, m, v);
                *x = super::polyak(keep, t, *x, *p);
            }
        }
    }
}

/// `x.powi(n)` by the multiplications of Rust's `powi` in their order (compiler-builtins'
/// `__powidf2`, which `powi` with a run-time exponent calls: the running product times each
/// square `x^(2^i)` whose bit `i` of `n` is set, lowest bit first), so the same bits (tested
/// in this file). The bit picks the factor, `sq` or 1.0 (a product with 1.0 is exact), by an
/// integer mask rather than a branch: with a new `n` every step, `__powidf2`'s branch (and a
/// plain `if`, which the compiler turns back into one) mispredicts (docs/performance.md).
#[inline]
fn powi_same(x: f64, n: u32) -> f64 {
    const ONE: u64 = 0x3ff0_0000_0000_0000; // 1.0f64's bits
    let (mut acc, mut sq, mut n) = (1.0f64, x, n);
    loop {
        // all ones if bit 0 is set: the factor's bits are sq's, else 1.0's
        let mask = 0u64.wrapping_sub(u64::from(n & 1));
        acc *= f64::from_bits(ONE.wrapping_add(sq.to_bits().wrapping_sub(ONE) & mask));
        n >>= 1;
        if n == 0 {
            return acc;
        }
        sq *= sq;
    }
}

/// Per-step constants, computed in f64 then used in f32.
pub(super) struct AdamStep {
    pub(super) b1: f32,
    pub(super) b2: f32,
    pub(super) one_m_b1: f32,
    pub(super) one_m_b2: f32,
    /// lr / (1 - b1^t)
    pub(super) step: f32,
    /// 1 / sqrt(1 - b2^t)
    pub(super) inv_sqrt_bc2: f32,
    pub(super) eps: f32,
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

    pub(super) fn begin_step(&mut self) -> AdamStep {
        self.t += 1;
        let cfg = self.config;
        let t = self.t.min(i32::MAX as u64) as u32;
        let bc1 = 1.0 - powi_same(cfg.beta1, t);
        let bc2 = 1.0 - powi_same(cfg.beta2, t);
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

    /// Panics unless the parameters and the gradients both have the optimiser's size.
    fn check_sizes(&self, what: &str, params: usize, grads: usize) {
        let size = self.m.len();
        assert_eq!(params, size, "{what}: params length != optimiser size");
        assert_eq!(grads, size, "{what}: grads length != optimiser size");
    }

    /// One Adam step with bias correction.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        self.check_sizes("Adam::step", params.len(), grads.len());
        let k = self.begin_step();
        adam_flat(&k, params, grads, &mut self.m, &mut self.v);
    }

    /// One step on an `Mlp<f32>` in place, `grads` in the flat order of [`Mlp::backward`].
    pub fn step_mlp(&mut self, mlp: &mut Mlp<f32>, grads: &[f32]) {
        self.step_mlp_with(mlp, grads, None);
    }

    /// [`Adam::step_mlp`], then `target.soft_update_from(mlp, tau)` in the same pass over the
    /// parameters (the same operations on every value, so the same bits as the two calls; one
    /// read of the parameters instead of two).
    pub fn step_mlp_polyak(
        &mut self,
        mlp: &mut Mlp<f32>,
        grads: &[f32],
        target: &mut Mlp<f32>,
        tau: f64,
    ) {
        assert!(
            target.same_shapes(mlp),
            "step_mlp_polyak: architectures differ"
        );
        self.step_mlp_with(mlp, grads, Some((target, tau)));
    }

    fn step_mlp_with(
        &mut self,
        mlp: &mut Mlp<f32>,
        grads: &[f32],
        target: Option<(&mut Mlp<f32>, f64)>,
    ) {
        self.check_sizes("Adam::step_mlp", mlp.num_params(), grads.len());
        let k = self.begin_step();
        let target = target.map(|(tg, tau)| {
            let (keep, t) = polyak_weights::<f32>(tau);
            (tg.layers.as_mut_slice(), keep, t)
        });
        adam_layers(&k, &mut mlp.layers, grads, &mut self.m, &mut self.v, target);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// [`powi_same`] gives `powi`'s bits: every exponent up to 2^17 (Adam's `t` over a long
    /// run), random ones up to `i32::MAX` (where `t` is capped) and the edges, for Adam's
    /// default betas and a few other bases.
    #[test]
    fn powi_same_gives_the_bits_of_powi() {
        use std::hint::black_box;
        let mut rng = rand::rngs::StdRng::seed_from_u64(34);
        let mut exps: Vec<u32> = (0..=1 << 17).collect();
        exps.extend((0..20_000).map(|_| rng.random_range(0..=i32::MAX as u32)));
        exps.extend([i32::MAX as u32, i32::MAX as u32 - 1, 1 << 30, (1 << 30) - 1]);
        for x in [0.9f64, 0.999, 0.5, 0.99, 1.0 - 1e-9, 1.5, 1e-3, -0.7] {
            for &n in &exps {
                let want = black_box(x).powi(black_box(n as i32));
                let got = powi_same(x, n);
                assert_eq!(
                    got.to_bits(),
                    want.to_bits(),
                    "{x}^{n}: {got:e} != {want:e}"
                );
            }
        }
    }

    /// [`Adam::step_mlp`] (one pass over all layers) gives the bits of [`Adam::step`] on the
    /// flat parameters, and the fused step-and-average [`Adam::step_mlp_polyak`] those of
    /// `step_mlp` then `soft_update_from`, on every kernel (so at every vector width), over
    /// several steps (moments not zero), for layers wider than a vector register and parts
    /// shorter than one.
    #[test]
    fn step_mlp_equals_the_flat_step_and_the_fused_polyak_bitwise_on_every_kernel() {
        for &kernel in crate::gemm::available() {
            crate::gemm::with_kernel(kernel, || {
                let mut rng = rand::rngs::StdRng::seed_from_u64(35);
                let mut mlp = Mlp::<f32>::new(&[3, 37, 19, 2], Activation::Relu, Activation::Tanh);
                mlp.init_ddpg(0.1, &mut rng);
                let mut target = mlp.clone();
                target.init_ddpg(0.5, &mut rng);
                let mut flat = mlp.flat_params();
                let (mut fused, mut fused_target) = (mlp.clone(), target.clone());
                let mut a1 = Adam::new(mlp.num_params(), AdamConfig::default());
                let (mut a2, mut a3) = (a1.clone(), a1.clone());
                for _ in 0..5 {
                    let g: Vec<f32> = (0..flat.len())
                        .map(|_| rng.random_range(-1.0f32..1.0))
                        .collect();
                    a1.step_mlp(&mut mlp, &g);
                    target.soft_update_from(&mlp, 0.01);
                    a2.step(&mut flat, &g);
                    a3.step_mlp_polyak(&mut fused, &g, &mut fused_target, 0.01);
                }
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                let params = bits(&mlp.flat_params());
                assert_eq!(params, bits(&flat), "{kernel:?}: the flat step");
                assert_eq!(
                    params,
                    bits(&fused.flat_params()),
                    "{kernel:?}: fused, parameters"
                );
                let averaged = bits(&target.flat_params());
                assert_eq!(
                    averaged,
                    bits(&fused_target.flat_params()),
                    "{kernel:?}: fused, target"
                );
                assert_ne!(averaged, params, "{kernel:?}: the target was not averaged");
                assert_eq!(a1, a2, "{kernel:?}: optimiser state");
                assert_eq!(a1, a3, "{kernel:?}: fused, optimiser state");
            })
        }
    }
}
