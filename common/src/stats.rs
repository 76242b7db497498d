//! Statistics over seeds: mean, sample standard deviation, the 95% confidence interval of the
//! mean (Student t), and Welch's unequal-variance t-test between two methods.

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, StudentsT};

/// One metric over the seeds of one (domain, method).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Describe {
    pub mean: f64,
    /// Sample standard deviation (n - 1); 0 for a single value.
    pub std: f64,
    /// 95% confidence interval of the mean, `mean ± t_{0.975, n-1} std / sqrt(n)`; for one
    /// value, `[mean, mean]`.
    pub ci95: [f64; 2],
    pub n: usize,
    pub values: Vec<f64>,
}

/// The nearest-rank `q`-quantile (0..=1) of `values` (sorts them); `None` when empty. The one
/// percentile of the project's figures (latencies, round trips).
pub fn percentile<T: Copy + Ord>(values: &mut [T], q: f64) -> Option<T> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable();
    let i = ((values.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    Some(values[i])
}

pub fn describe(values: &[f64]) -> Describe {
    let n = values.len();
    let mean = if n == 0 {
        f64::NAN
    } else {
        values.iter().sum::<f64>() / n as f64
    };
    let std = if n < 2 {
        0.0
    } else {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    };
    let half = if n < 2 {
        0.0
    } else {
        t_quantile(0.975, (n - 1) as f64) * std / (n as f64).sqrt()
    };
    Describe {
        mean,
        std,
        ci95: [mean - half, mean + half],
        n,
        values: values.to_vec(),
    }
}

/// The `p` quantile of Student's t with `df` degrees of freedom.
pub fn t_quantile(p: f64, df: f64) -> f64 {
    StudentsT::new(0.0, 1.0, df)
        .map(|t| t.inverse_cdf(p))
        .unwrap_or(f64::NAN)
}

/// Welch's t-test of `mean(a) - mean(b)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Welch {
    /// mean(a) - mean(b)
    pub diff: f64,
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value; null where undefined (fewer than 2 values a side, or no variance).
    pub p_value: Option<f64>,
}

pub fn welch(a: &[f64], b: &[f64]) -> Welch {
    let (da, db) = (describe(a), describe(b));
    let diff = da.mean - db.mean;
    if a.len() < 2 || b.len() < 2 {
        return Welch {
            diff,
            t: f64::NAN,
            df: f64::NAN,
            p_value: None,
        };
    }
    let (va, vb) = (
        da.std.powi(2) / a.len() as f64,
        db.std.powi(2) / b.len() as f64,
    );
    let se2 = va + vb;
    if se2 <= 0.0 {
        return Welch {
            diff,
            t: f64::NAN,
            df: f64::NAN,
            p_value: None,
        };
    }
    let t = diff / se2.sqrt();
    let df = se2 * se2 / (va * va / (a.len() - 1) as f64 + vb * vb / (b.len() - 1) as f64);
    let p = StudentsT::new(0.0, 1.0, df)
        .map(|dist| 2.0 * (1.0 - dist.cdf(t.abs())))
        .ok();
    Welch {
        diff,
        t,
        df,
        p_value: p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two-sided tail of Student's t by Simpson integration of its density: an independent
    /// check of the library's CDF.
    fn tail_by_integration(t: f64, df: f64) -> f64 {
        let ln_c = statrs::function::gamma::ln_gamma((df + 1.0) / 2.0)
            - statrs::function::gamma::ln_gamma(df / 2.0)
            - 0.5 * (df * std::f64::consts::PI).ln();
        let pdf = |x: f64| (ln_c - (df + 1.0) / 2.0 * (1.0 + x * x / df).ln()).exp();
        let n = 200_000;
        let h = t / n as f64;
        let mut s = pdf(0.0) + pdf(t);
        for i in 1..n {
            s += pdf(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        1.0 - 2.0 * s * h / 3.0
    }

    #[test]
    fn describe_known_values() {
        let d = describe(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(d.mean, 3.0);
        assert!((d.std - 2.5f64.sqrt()).abs() < 1e-12);
        // t_{0.975, 4} = 2.776445 (tables).
        assert!((t_quantile(0.975, 4.0) - 2.776445).abs() < 1e-5);
        let half = 2.776445 * 2.5f64.sqrt() / 5f64.sqrt();
        assert!((d.ci95[1] - 3.0 - half).abs() < 1e-5);
        let one = describe(&[7.0]);
        assert_eq!((one.std, one.ci95), (0.0, [7.0, 7.0]));
    }

    #[test]
    fn welch_against_hand_computation() {
        // a: mean 3, var 2.5; b: mean 6, var 10; se^2 = 0.5 + 2 = 2.5.
        let w = welch(&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(w.diff, -3.0);
        assert!((w.t - (-3.0 / 2.5f64.sqrt())).abs() < 1e-12);
        // df = 2.5^2 / (0.5^2/4 + 2^2/4) = 6.25 / 1.0625
        assert!((w.df - 6.25 / 1.0625).abs() < 1e-12);
        let p = w.p_value.unwrap();
        assert!(
            (p - tail_by_integration(w.t.abs(), w.df)).abs() < 1e-6,
            "p {p}"
        );
        assert!(p > 0.10 && p < 0.11);
        assert_eq!(welch(&[1.0], &[2.0, 3.0]).p_value, None);
        assert_eq!(welch(&[1.0, 1.0], &[1.0, 1.0]).p_value, None);
    }
}
