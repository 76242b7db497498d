//! The gate of `cap-gated` (docs/portable.md, "The gate rule"): an exploratory step takes the
//! prior's sample with probability `w(s) = min(1, n(s) / FULL)`, `n(s)` the number of the
//! model's training inputs within [`RADIUS`] of the network input at `s`, and a uniform action
//! otherwise. The coin and the uniform action come from seeds derived from the step's prior
//! request seed, so a gated prior is a pure function of (model, state, seed) as every prior
//! answer, and where `w = 1` it answers exactly what the ungated prior does.

use crate::explore::fallback_action;
use crate::seed::derive_seed;
use serde::{Deserialize, Serialize};

/// The radius in the network's input space (1.0 raw units in pothole's 50-wide box).
pub const RADIUS: f64 = 0.04;
/// Training inputs within the radius at which the prior is fully trusted.
pub const FULL: u32 = 10;

/// The gate's data: the training inputs (column after column, `dim` numbers each).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    pub radius: f64,
    pub full: u32,
    pub dim: usize,
    pub inputs: Vec<f32>,
}

/// Separates the gate's derived seeds from every other `derive_seed` use.
const GATE_STREAM: u64 = 0x4741_5445;

impl Gate {
    /// The fixed rule over these training inputs.
    pub fn new(dim: usize, inputs: Vec<f32>) -> Self {
        Gate {
            radius: RADIUS,
            full: FULL,
            dim,
            inputs,
        }
    }

    /// `w` at network input `x`: `min(1, n / full)`.
    pub fn weight(&self, x: &[f32]) -> f64 {
        let r2 = self.radius * self.radius;
        let mut n = 0u32;
        for p in self.inputs.chunks_exact(self.dim) {
            let d2: f64 = p
                .iter()
                .zip(x)
                .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                .sum();
            if d2 <= r2 {
                n += 1;
                if n >= self.full {
                    break;
                }
            }
        }
        (n as f64 / self.full as f64).min(1.0)
    }

    /// The gated answer for a step of request seed `seed` whose prior sample is `sample`, at
    /// gate weight `w`.
    pub fn choose(w: f64, seed: u64, sample: [f64; 2]) -> [f64; 2] {
        let coin = (derive_seed(seed, GATE_STREAM, 0) >> 11) as f64 / (1u64 << 53) as f64;
        if coin < w {
            sample
        } else {
            fallback_action(derive_seed(seed, GATE_STREAM, 1))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_counts_training_inputs_within_the_radius() {
        // 4 inputs at the origin, 12 at (0.5, 0), none elsewhere.
        let mut inputs = vec![0.0f32; 8];
        for _ in 0..12 {
            inputs.extend([0.5, 0.0]);
        }
        let g = Gate::new(2, inputs);
        assert_eq!(g.weight(&[0.0, 0.0]), 0.4);
        assert_eq!(g.weight(&[0.0, 0.03]), 0.4);
        assert_eq!(g.weight(&[0.0, 0.05]), 0.0);
        assert_eq!(g.weight(&[0.51, 0.0]), 1.0);
        assert_eq!(g.weight(&[-0.9, 0.9]), 0.0);
    }

    #[test]
    fn the_coin_follows_w_and_w_one_is_the_prior_itself() {
        let sample = [0.25, -0.75];
        let n = 20_000;
        let kept = |w: f64| {
            (0..n)
                .filter(|&seed| Gate::choose(w, seed, sample) == sample)
                .count() as f64
                / n as f64
        };
        assert_eq!(kept(1.0), 1.0);
        assert_eq!(kept(0.0), 0.0);
        assert!((kept(0.3) - 0.3).abs() < 0.015, "{}", kept(0.3));
        // The uniform answer is a pure function of the seed, spread over the box.
        assert_eq!(Gate::choose(0.0, 7, sample), Gate::choose(0.0, 7, sample));
        let xs: Vec<f64> = (0..1000).map(|s| Gate::choose(0.0, s, sample)[0]).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!(
            mean.abs() < 0.06 && xs.iter().all(|v| v.abs() <= 1.0),
            "{mean}"
        );
    }
}
