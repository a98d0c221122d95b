//! The phase bias of subsurface scattering, and its correction.
//!
//! Light entering skin leaves it spread by the skin's diffusion profile `G` (docs/algorithms.md,
//! "Subsurface scattering"). A fringe pattern `e^{iφ}` landing with irradiance `E` leaves as
//! `G * (E·e^{iφ})`: on a plane of even irradiance that only lowers the modulation, but where
//! `E` varies — the ridges tilt the skin toward and away from the projector, so `E` ripples at
//! the ridge period — the light that scatters in from the brighter side pulls the measured
//! phase toward it. For a Gaussian profile of variance σ² and a slowly varying `E` the shift is
//! `δφ = σ²·∇φ·∇ln E` (gradients along the surface); written in projector coordinates `c`,
//! `δc = σ²·∇c·∇ln E`. It ripples at the ridge period: on the simulated rig under blue light it
//! is most of the depth error (0.13–0.22 px RMS per camera, 31 µm in depth, noiseless).
//!
//! The decoder sees `E` only through the texture `A = G * E` (the mean of the finest level's
//! frames), whose ridge ripple scattering has already attenuated — which is what the phase
//! sees too: for one Gaussian, in the limit of fringes long against σ, the shift is exactly
//! `σ²·∇ln A`, since `∇(G * E) = (∇G) * E` and `∇G(v) = −(v/σ²)·G(v)` make the centroid of the
//! light reaching a point `σ²·∇A/A` away from it. A sum of Gaussians weighs its terms
//! differently at the carrier and at the ridge frequency; that, and the finite fringe period,
//! are folded into one effective variance, `decode.scatter_variance_mm2`: a property of the skin
//! under the scanner's light, calibrated against truth (for blue light and d'Eon's profile
//! 0.0137 mm², the least-squares slope of the measured coordinate error on `∇c·∇ln A`,
//! 0.0131–0.0141 over the default rig's three cameras; docs/algorithms.md). The correction is
//! `c ← c − σ²_eff·∇c·∇ln A`, the gradients taken along the surface through the metric of the
//! camera's triangulated point grid, each a least-squares slope over the pixel's 5 × 5
//! neighbourhood. Pixels without a full decoded neighbourhood (the rim, next to masked pixels)
//! keep their coordinate.
//!
//! Room light adds to `A` without rippling, which weakens the correction by the share of `A`
//! it makes; calibrate under the scanner's own enclosure. An object that does not scatter (a
//! plaster replica) would be corrected wrongly: leave the variance 0 for it.

use super::phase::PhaseMap;
use super::triangulate::CameraPoints;
use rayon::prelude::*;

/// Half-width of the least-squares window.
const R: i64 = 2;
/// Σ dx² over the (2R+1)² window, the denominator of a least-squares slope.
const SLOPE_NORM: f64 = 50.0;
/// Largest correction applied, projector pixels: a bigger one means the neighbourhood is not
/// the smooth skin the model assumes (a highlight, an edge); the pixel keeps its coordinate.
const MAX_SHIFT_PX: f64 = 2.0;

/// Below this cosine of the viewing angle nothing is corrected; above `VIEW_COS_FULL` fully,
/// linearly between. Seen obliquely, a 5 × 5 window spans several ridges across the tilt and
/// the camera's pixels average the texture's ripple away: measured on the default rig under
/// blue light, the correction helps where the view's cosine is ≥ 0.4 and triples the error
/// below 0.35 (docs/algorithms.md).
const VIEW_COS_OFF: f64 = 0.35;
const VIEW_COS_FULL: f64 = 0.55;

/// What the correction did to one camera.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ScatterCorrection {
    /// Pixels whose coordinate was corrected.
    pub corrected: usize,
    /// RMS of the corrections applied, projector pixels.
    pub shift_rms_px: f32,
}

/// Removes the scattering bias from `phase.coord` in place, given the camera's points
/// triangulated from it (re-triangulate afterwards). `variance_mm2` ≤ 0 does nothing.
pub fn correct_scatter_bias(
    phase: &mut PhaseMap,
    points: &CameraPoints,
    variance_mm2: f32,
) -> ScatterCorrection {
    if variance_mm2 <= 0.0 {
        return ScatterCorrection::default();
    }
    let (w, h) = (phase.width as usize, phase.height as usize);
    assert_eq!(points.points.len(), w * h);
    // The bias moves ∇c too (by ~10% at the ridge period): the correction is the fixed point
    // of δ = σ²·∇(c − δ)·∇ln A, reached closely enough by a second pass over the first one's
    // corrected coordinates. A pixel whose neighbourhood the first pass did not wholly correct
    // (beside the rim) keeps the first pass's value.
    let mut shifts = bias(&phase.coord, &phase.texture, points, w, h, variance_mm2);
    let mut once = vec![f32::NAN; w * h];
    for &(i, s) in &shifts {
        once[i] = phase.coord[i] - s;
    }
    for (i, s) in bias(&once, &phase.texture, points, w, h, variance_mm2) {
        if let Ok(k) = shifts.binary_search_by_key(&i, |p| p.0) {
            shifts[k].1 = s;
        }
    }
    let mut sum2 = 0f64;
    for &(i, s) in &shifts {
        phase.coord[i] -= s;
        sum2 += (s as f64).powi(2);
    }
    ScatterCorrection {
        corrected: shifts.len(),
        shift_rms_px: if shifts.is_empty() {
            0.0
        } else {
            (sum2 / shifts.len() as f64).sqrt() as f32
        },
    }
}

/// Per pixel (in index order) the bias `σ²·∇c·∇ln A`, weighted by the view, of the pixels
/// whose whole neighbourhood has a coordinate (`coord` not NaN), a point and a texture.
fn bias(
    coord: &[f32],
    texture: &[f32],
    points: &CameraPoints,
    w: usize,
    h: usize,
    variance_mm2: f32,
) -> Vec<(usize, f32)> {
    let var = variance_mm2 as f64;
    // A pixel takes part when it is decoded, triangulated and lit.
    let usable =
        |i: usize| coord[i].is_finite() && points.points[i][0].is_finite() && texture[i] > 0.0;
    (R as usize..h.saturating_sub(R as usize))
        .into_par_iter()
        .flat_map_iter(|y| {
            let mut row = Vec::new();
            'pixel: for x in R as usize..w.saturating_sub(R as usize) {
                let i = y * w + x;
                if !usable(i) {
                    continue;
                }
                // Least-squares slopes along x and y of c, ln A and the point, relative to the
                // centre (so the sums stay small).
                let (c0, l0, p0) = (coord[i] as f64, (texture[i] as f64).ln(), points.points[i]);
                let mut d = [[0f64; 2]; 5];
                for dy in -R..=R {
                    for dx in -R..=R {
                        let j = (y as i64 + dy) as usize * w + (x as i64 + dx) as usize;
                        if !usable(j) {
                            continue 'pixel;
                        }
                        let p = points.points[j];
                        let v = [
                            coord[j] as f64 - c0,
                            (texture[j] as f64).ln() - l0,
                            (p[0] - p0[0]) as f64,
                            (p[1] - p0[1]) as f64,
                            (p[2] - p0[2]) as f64,
                        ];
                        for (dk, vk) in d.iter_mut().zip(v) {
                            dk[0] += dx as f64 * vk;
                            dk[1] += dy as f64 * vk;
                        }
                    }
                }
                let s = |k: usize, a: usize| d[k][a] / SLOPE_NORM;
                // Metric of the surface in pixel coordinates, and ∇c·∇ln A through its inverse.
                let px = [s(2, 0), s(3, 0), s(4, 0)];
                let py = [s(2, 1), s(3, 1), s(4, 1)];
                let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
                let (gxx, gxy, gyy) = (dot(px, px), dot(px, py), dot(py, py));
                let det = gxx * gyy - gxy * gxy;
                if det.is_nan() || det <= 1e-12 {
                    continue;
                }
                // The cosine of the viewing angle, from the footprint's anisotropy (a pixel's
                // footprint on a surface seen at angle θ is 1/cos θ longer across the tilt).
                let tr = gxx + gyy;
                let root = (tr * tr - 4.0 * det).max(0.0).sqrt();
                let view_cos = ((tr - root) / (tr + root)).sqrt();
                let weight =
                    ((view_cos - VIEW_COS_OFF) / (VIEW_COS_FULL - VIEW_COS_OFF)).clamp(0.0, 1.0);
                if weight <= 0.0 {
                    continue;
                }
                let (cx, cy, lx, ly) = (s(0, 0), s(0, 1), s(1, 0), s(1, 1));
                let grad_dot = (cx * (gyy * lx - gxy * ly) + cy * (gxx * ly - gxy * lx)) / det;
                let shift = weight * var * grad_dot;
                if shift.is_finite() && shift.abs() <= MAX_SHIFT_PX {
                    row.push((i, shift as f32));
                }
            }
            row
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::phase::DecodeStats;

    /// A tilted plane whose texture ripples: the coordinate biased by exactly σ²·∇c·∇ln A
    /// (gradients along the plane, not the image) comes back to the true linear ramp, where
    /// the plane is seen face-on enough; seen at 70°, nothing is touched. Without the metric
    /// (gradients in pixels) the 40° plane would be corrected by cos²40° = 0.59 of its bias
    /// across the tilt.
    #[test]
    fn the_bias_of_an_analytic_texture_is_removed_along_the_surface() {
        let (w, h) = (64usize, 48usize);
        let var = 0.0137f64;
        for (tilt_deg, corrected) in [(0.0f64, true), (40.0, true), (70.0, false)] {
            // Pixel (x, y) sees the plane point (u, v) = (0.03·x / cos tilt, 0.03·y) mm: the
            // plane is tilted about the image's y axis.
            let ct = tilt_deg.to_radians().cos();
            let st = tilt_deg.to_radians().sin();
            let (sx, sy) = (0.03 / ct, 0.03);
            let true_c = |u: f64, v: f64| 20.0 * u + 5.0 * v + 100.0;
            let ln_a = |u: f64, v: f64| 0.3 * (std::f64::consts::TAU * (u / 0.9 + v / 1.3)).sin();
            let (mut coord, mut texture, mut points) = (vec![], vec![], vec![]);
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f64 * sx, y as f64 * sy);
                    // Analytic gradients along the plane.
                    let g = std::f64::consts::TAU
                        * 0.3
                        * (std::f64::consts::TAU * (u / 0.9 + v / 1.3)).cos();
                    let bias = var * (20.0 * g / 0.9 + 5.0 * g / 1.3);
                    coord.push((true_c(u, v) + bias) as f32);
                    texture.push((100.0 * ln_a(u, v).exp()) as f32);
                    points.push([(u * ct) as f32, v as f32, (50.0 + u * st) as f32]);
                }
            }
            let mut phase = PhaseMap {
                width: w as u32,
                height: h as u32,
                coord,
                modulation: vec![10.0; w * h],
                texture,
                stats: DecodeStats::default(),
            };
            let before = phase.coord.clone();
            let cloud = CameraPoints {
                width: w as u32,
                height: h as u32,
                points,
            };
            let done = correct_scatter_bias(&mut phase, &cloud, var as f32);
            let interior = (w - 4) * (h - 4);
            let mut worst = 0f64;
            for y in 4..h - 4 {
                for x in 4..w - 4 {
                    let i = y * w + x;
                    let want = true_c(x as f64 * sx, y as f64 * sy);
                    worst = worst.max((phase.coord[i] as f64 - want).abs());
                }
            }
            if corrected {
                assert_eq!(done.corrected, interior, "tilt {tilt_deg}°");
                assert!(done.shift_rms_px > 0.1, "tilt {tilt_deg}°: {done:?}");
                // The bias is up to 0.67 px; what is left (≥ 4 px from the edge, where the second
                // pass ran) is the 5 × 5 slopes' truncation, ~2% of each gradient.
                assert!(worst < 0.05, "tilt {tilt_deg}°: {worst:.4} px left");
            } else {
                assert_eq!(done.corrected, 0, "tilt {tilt_deg}°");
                assert_eq!(phase.coord, before);
            }
        }
    }
}
