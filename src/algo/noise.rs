//! Sensor noise estimated from the captured frames themselves, so the decoder's thresholds follow
//! the capture instead of an assumed sensor.
//!
//! Two estimators, both per pixel and pooled robustly over the image:
//! - **Phase-shift residuals** (any level with N ≥ 4 steps): the N samples of a pixel fit
//!   `A + B·cos(φ + δ_n)` with 3 unknowns, so the residual sum of squares has N − 3 degrees of
//!   freedom and `RSS / (N − 3)` estimates σ² at that pixel. For equally spaced steps
//!   `RSS = Σ I² − (Σ I)²/N − (2/N)(S² + C²)` (Parseval). Pooled by the median, divided by the
//!   median of χ²_ν/ν.
//! - **Order consistency** (every multi-level schedule, the only one for 3-step schemes): the
//!   residual `e = r·Φ_k − φ_{k+1}` (mod 2π) of a correct fringe order has variance
//!   `σ²·g` with `g = r²·(2/N_k)/B_k² + (2/N_{k+1})/B_{k+1}²`, so `e/√g` has standard deviation σ;
//!   pooled by the median absolute value (×1.4826), over the better-modulated half of the samples
//!   (where a wrapped residual cannot fold back).
//!
//! Both see everything that moves a sample away from the model (sensor noise, quantisation, and in
//! the consistency case also gamma and blur): the *effective* noise, which is what the thresholds
//! need. Pixels near black or full scale are left out, since clipping hides noise.

use serde::Serialize;

/// How the noise figure was obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NoiseMethod {
    /// From the N ≥ 4 phase-shift residuals.
    PhaseResiduals,
    /// From the coarse/fine order residuals.
    OrderConsistency,
    /// `decode.noise_dn` was set, or the frames had too few usable pixels to tell.
    #[default]
    Configured,
}

/// A capture's noise estimate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Default)]
pub struct NoiseEstimate {
    /// σ of one sample, in the frames' DN.
    pub sigma_dn: f32,
    pub method: NoiseMethod,
    /// Pixels the estimate pooled (0 when configured).
    pub samples: usize,
}

/// Fewest samples an estimate is trusted from.
pub const MIN_SAMPLES: usize = 200;

/// Median of χ²_ν / ν (exact for ν = 1, 2; Wilson–Hilferty beyond, within 0.3%).
fn chi2_median_over_nu(nu: u32) -> f32 {
    match nu {
        0 => f32::NAN,
        1 => 0.454_936,
        2 => std::f32::consts::LN_2,
        _ => {
            let t = 2.0 / (9.0 * nu as f32);
            (1.0 - t).powi(3)
        }
    }
}

fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m
}

/// σ from per-pixel `RSS/ν` values (each with ν degrees of freedom).
pub fn from_residuals(mut per_pixel_var: Vec<f32>, nu: u32) -> Option<NoiseEstimate> {
    per_pixel_var.retain(|v| v.is_finite() && *v >= 0.0);
    if per_pixel_var.len() < MIN_SAMPLES || nu == 0 {
        return None;
    }
    let m = median(&mut per_pixel_var) / chi2_median_over_nu(nu);
    Some(NoiseEstimate {
        sigma_dn: m.max(0.0).sqrt(),
        method: NoiseMethod::PhaseResiduals,
        samples: per_pixel_var.len(),
    })
}

/// σ from order residuals: `(e, g)` pairs, `e` the wrapped residual (rad) and `g` its variance per
/// unit σ² (DN⁻²). Uses the half of the samples with the smallest `g`.
pub fn from_order_residuals(mut samples: Vec<(f32, f32)>) -> Option<NoiseEstimate> {
    samples.retain(|(e, g)| e.is_finite() && g.is_finite() && *g > 0.0);
    if samples.len() < 2 * MIN_SAMPLES {
        return None;
    }
    let half = samples.len() / 2;
    samples.select_nth_unstable_by(half, |a, b| a.1.total_cmp(&b.1));
    let mut z: Vec<f32> = samples[..half]
        .iter()
        .map(|(e, g)| e.abs() / g.sqrt())
        .collect();
    Some(NoiseEstimate {
        sigma_dn: 1.482_6 * median(&mut z),
        method: NoiseMethod::OrderConsistency,
        samples: half,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded Gaussian (Box–Muller on a 64-bit LCG), so the tests need no RNG crate.
    fn gaussians(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        let mut u = || {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (a, b) = (u(), u());
                ((-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()) as f32
            })
            .collect()
    }

    /// RSS/ν of N-step fits to pure noise of σ = 3: the estimate recovers 3 within 3%.
    #[test]
    fn residual_estimator_recovers_sigma() {
        for steps in [4u32, 5, 8] {
            let nu = steps - 3;
            let g = gaussians(20_000 * steps as usize, steps as u64);
            let vars: Vec<f32> = g
                .chunks(steps as usize)
                .map(|c| {
                    let n = steps as f32;
                    let (mut s, mut co, mut sum, mut sq) = (0f32, 0f32, 0f32, 0f32);
                    for (k, v) in c.iter().enumerate() {
                        let v = 3.0 * v + 100.0;
                        let d = std::f32::consts::TAU * k as f32 / n;
                        s += v * d.sin();
                        co += v * d.cos();
                        sum += v;
                        sq += v * v;
                    }
                    (sq - sum * sum / n - 2.0 / n * (s * s + co * co)) / nu as f32
                })
                .collect();
            let e = from_residuals(vars, nu).unwrap();
            assert!((e.sigma_dn - 3.0).abs() < 0.09, "N = {steps}: {e:?}");
        }
    }

    #[test]
    fn order_estimator_recovers_sigma() {
        let g = gaussians(10_000, 7);
        let samples: Vec<(f32, f32)> = g
            .iter()
            .enumerate()
            .map(|(i, z)| {
                let gi = 1e-4 * (1.0 + (i % 10) as f32);
                (z * 2.0 * gi.sqrt(), gi)
            })
            .collect();
        let e = from_order_residuals(samples).unwrap();
        assert!((e.sigma_dn - 2.0).abs() < 0.1, "{e:?}");
    }

    #[test]
    fn too_few_samples_give_no_estimate() {
        assert!(from_residuals(vec![1.0; 10], 1).is_none());
        assert!(from_order_residuals(vec![(0.1, 1.0); 10]).is_none());
    }
}
