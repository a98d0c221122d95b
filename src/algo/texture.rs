//! The second ridge signal: the ridges as the mean image shows them, and its fusion with the
//! height, region by region, by measured quality.
//!
//! Lit by one source, skin of albedo ρ under a ridge height h has the mean image
//! A ∝ ρ·(n·l) with n = n₀ − ∇h, so ln A = ln ρ + ln cos i − tan i·∂_d h: the ridges appear as
//! the height's derivative along d, the light's direction projected on the skin, scaled by the
//! tangent of the incidence angle i. The texture alone is therefore a quarter period off the
//! ridges and blind where they run along the light or the light falls head-on. [`texture_map`]
//! undoes that on the print's fine (θ, v) grid: ln A high-passed (σ 0.5 mm, below the ridge
//! band), integrated along d with the leaky kernel ½·sign(s)·e^{−|s|/L} (the integral 1/(iω)
//! above the ridge band's lowest frequency along d, 1/L; L = 0.4 mm) and divided by tan i, which
//! gives a height in mm from the texture alone. The light's position is the projector's centre
//! from the calibration, so the signal needs a scan: a foreign cloud has no light.
//!
//! [`fuse`] then weighs the two signals per region by how well each shows ridges: the coherence
//! c of its structure tensor (gradients at σ 0.07 mm, tensor over σ 1 mm; the orientation
//! certainty of fingerprint quality measures), and for the texture also cos² of the angle
//! between that orientation's ridge normal and d — the share of a ridge pattern's contrast that
//! reaches the texture, which is 0 for a streak drawn along d by integrating noise. Each signal is
//! normalised to unit local contrast (σ 0.5 mm) and weighted by √q/(1 − q), the weight a
//! signal of correlation √q with the truth gets in a least-squares combination, taking the
//! quality q as its share of ridge power.

use super::base::BaseSurface;
use super::unwrap::FineGrid;
use nalgebra::{Matrix2, Vector2, Vector3};
use rayon::prelude::*;

/// Leaky integration length along the light, mm: the lowest frequency along d the conversion
/// integrates (1/L rad/mm; ridges 0.45 mm apart are at 14 rad/mm across).
pub const INTEGRATION_MM: f64 = 0.4;
/// The high-pass that removes shading by the finger's shape before the integration, mm (σ).
pub const HIGH_PASS_MM: f64 = 0.5;
/// Skin lit more obliquely than this (cos i) carries no texture signal: its shading is noise.
pub const MIN_COS_INCIDENCE: f64 = 0.05;
/// Below this tan i the light falls too squarely to shade the ridges: the division is capped.
pub const MIN_TAN_INCIDENCE: f64 = 0.1;

/// The light over a fine grid: per cell, its direction on the skin and its incidence (`None`
/// off the base or where the skin is unlit).
pub struct Lighting {
    cells: Vec<Option<CellLight>>,
}

impl Lighting {
    /// The light from `light_mm` (world) at every cell of `fine` over the base surface.
    pub fn new(fine: &FineGrid, base: &BaseSurface, light_mm: [f64; 3]) -> Lighting {
        Lighting {
            cells: cell_lights(fine, base, &Vector3::from(light_mm)),
        }
    }
}

/// The light at a fine-grid cell: the direction d on the skin in index steps per mm of arc,
/// d as a unit vector in (θ-arc, v) mm, and tan i.
#[derive(Clone, Copy, Debug)]
struct CellLight {
    steps_per_mm: Vector2<f64>,
    dir: Vector2<f64>,
    tan_i: f64,
}

/// The light's direction and incidence at every fine cell over the base surface.
fn cell_lights(
    fine: &FineGrid,
    base: &BaseSurface,
    light_mm: &Vector3<f64>,
) -> Vec<Option<CellLight>> {
    let frame = &base.frame;
    (0..fine.nu * fine.nv)
        .into_par_iter()
        .map(|k| {
            let (th, v) = fine.base_coords(base, k % fine.nu, k / fine.nu);
            let r = base.radius_at(th, v);
            if !r.is_finite() {
                return None;
            }
            let at = |dth: f64, dv: f64| {
                let rr = base.radius_at(th + dth, v + dv);
                frame.base_to_world(th + dth, v + dv, if rr.is_finite() { rr } else { r })
            };
            let p = frame.base_to_world(th, v, r);
            // Tangents per index step, central differences.
            let ti = (at(fine.dtheta, 0.0) - at(-fine.dtheta, 0.0)) * 0.5;
            let tj = (at(0.0, fine.cell_mm) - at(0.0, -fine.cell_mm)) * 0.5;
            let mut n = ti.cross(&tj);
            if n.dot(&frame.base_ray(th, v).1) < 0.0 {
                n = -n;
            }
            let n = n.try_normalize(1e-12)?;
            let l = (light_mm - p).try_normalize(1e-12)?;
            let cos_i = l.dot(&n);
            if cos_i < MIN_COS_INCIDENCE {
                return None;
            }
            let lt = l - n * cos_i;
            let sin_i = lt.norm();
            let g = Matrix2::new(ti.dot(&ti), ti.dot(&tj), ti.dot(&tj), tj.dot(&tj));
            let b = Vector2::new(ti.dot(&lt), tj.dot(&lt));
            let a = g.try_inverse()? * b;
            let (si, sj) = (ti.norm(), tj.norm());
            let (steps_per_mm, dir) = if sin_i > 1e-6 {
                (
                    a / sin_i,
                    Vector2::new(a.x * si, a.y * sj).try_normalize(1e-12)?,
                )
            } else {
                (Vector2::zeros(), Vector2::zeros())
            };
            Some(CellLight {
                steps_per_mm,
                dir,
                tan_i: sin_i / cos_i,
            })
        })
        .collect()
}

/// The texture's ridge signal on the fine grid, as a height in mm (NaN where the skin is not
/// lit or has no texture): `gray[k]` is point k's mean image level (0 and 255 — black and
/// saturated — carry no shading); `cells` are the points' cells in `fine`
/// ([`Unwrapped::fine`](super::unwrap::Unwrapped::fine)).
pub fn texture_map(
    cells: &[u32],
    gray: &[u8],
    lighting: &Lighting,
    base: &BaseSurface,
    fine: &FineGrid,
) -> Vec<f64> {
    let (nu, nv) = (fine.nu, fine.nv);
    let log = fine.bin(cells, base, |k| {
        let g = gray[k];
        (g > 0 && g < 255).then(|| (g as f64).ln())
    });
    // High-pass: the shape's shading out, the ridge band kept.
    let valid: Vec<f64> = log.iter().map(|v| v.is_finite() as u8 as f64).collect();
    let vals: Vec<f64> = log
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let mean = fine.smooth_wide(&vals, &valid, base, HIGH_PASS_MM / fine.cell_mm, 0.05);
    let hp: Vec<f64> = log.iter().zip(&mean).map(|(v, m)| v - m).collect();
    let lights = &lighting.cells;
    // Two cells a step: ridges 0.45 mm apart are still sampled 7 times a period at 0.03 mm cells.
    let ds = 2.0 * fine.cell_mm;
    let steps = ((3.0 * INTEGRATION_MM / ds).ceil() as usize).clamp(1, 400);
    let kernel: Vec<f64> = (1..=steps)
        .map(|m| 0.5 * ds * (-(m as f64) * ds / INTEGRATION_MM).exp())
        .collect();
    (0..nu * nv)
        .into_par_iter()
        .map(|k| {
            let (Some(cl), true) = (lights[k], hp[k].is_finite()) else {
                return f64::NAN;
            };
            let (i, j) = ((k % nu) as f64, (k / nu) as f64);
            let step = cl.steps_per_mm * ds;
            let sample = |m: f64| {
                let v = super::base::bilinear(&hp, nu, nv, (i + step.x * m, j + step.y * m));
                if v.is_finite() { v } else { 0.0 }
            };
            // ∫ ∂_d h = −∫ ln A / tan i: forward minus backward, the light ahead.
            let acc: f64 = kernel
                .iter()
                .enumerate()
                .map(|(m, w)| {
                    let m = (m + 1) as f64;
                    w * (sample(m) - sample(-m))
                })
                .sum();
            acc / cl.tan_i.max(MIN_TAN_INCIDENCE)
        })
        .collect()
}

/// How two ridge signals were fused.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Fusion {
    /// Share of the cells both signals cover (with a weight above 0) where the texture
    /// outweighs the height.
    pub texture_share: f64,
    /// Mean quality (share of ridge power) of each over the cells both cover.
    pub height_quality: f64,
    pub texture_quality: f64,
}

/// A signal's quality per cell (see the module doc) and its normalised value; `light` gives the
/// cos² factor for the texture.
fn quality(
    map: &[f64],
    base: &BaseSurface,
    fine: &FineGrid,
    light: Option<&Lighting>,
) -> (Vec<f64>, Vec<f64>) {
    let (nu, nv, cell) = (fine.nu, fine.nv, fine.cell_mm);
    let valid: Vec<f64> = map.iter().map(|v| v.is_finite() as u8 as f64).collect();
    let vals: Vec<f64> = map
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let smooth =
        |s: &[f64], sigma_mm: f64| fine.smooth_wide(s, &valid, base, sigma_mm / cell, 0.05);
    // Unit local contrast.
    let mean = smooth(&vals, 0.5);
    let sq: Vec<f64> = (0..map.len())
        .map(|k| {
            if map[k].is_finite() {
                (map[k] - mean[k]).powi(2)
            } else {
                0.0
            }
        })
        .collect();
    let var = smooth(&sq, 0.5);
    let norm: Vec<f64> = (0..map.len())
        .map(|k| (map[k] - mean[k]) / var[k].sqrt().max(1e-12))
        .collect();
    // Gradients (per mm of arc) of the signal smoothed at 0.07 mm, and their tensor over 1 mm.
    let normz: Vec<f64> = norm
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let s = smooth(&normz, 0.07);
    let at = |i: isize, j: isize| {
        if i < 0 || j < 0 || i as usize >= nu || j as usize >= nv {
            return f64::NAN;
        }
        s[j as usize * nu + i as usize]
    };
    let stretch: Vec<f64> = (0..nv)
        .map(|j| base.frame.theta_stretch(base.grid.y0 + j as f64 * cell))
        .collect();
    let grads: Vec<[f64; 3]> = (0..nu * nv)
        .into_par_iter()
        .map(|k| {
            let (i, j) = ((k % nu) as isize, (k / nu) as isize);
            let gx = (at(i + 1, j) - at(i - 1, j)) * 0.5 / cell * stretch[j as usize];
            let gy = (at(i, j + 1) - at(i, j - 1)) * 0.5 / cell;
            if gx.is_finite() && gy.is_finite() {
                [gx * gx, gy * gy, gx * gy]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    let comp = |c: usize| -> Vec<f64> { grads.iter().map(|g| g[c]).collect() };
    let (txx, tyy, txy) = (comp(0), comp(1), comp(2));
    let (txx, tyy, txy) = (smooth(&txx, 1.0), smooth(&tyy, 1.0), smooth(&txy, 1.0));
    let q = (0..nu * nv)
        .map(|k| {
            let (a, b, c) = (txx[k], tyy[k], txy[k]);
            let tr = a + b;
            if tr.is_nan() || tr <= 0.0 || !norm[k].is_finite() {
                return f64::NAN;
            }
            let coherence = ((a - b).powi(2) + 4.0 * c * c).sqrt() / tr;
            let crossing = match light {
                None => 1.0,
                Some(l) => match l.cells[k] {
                    None => 0.0,
                    Some(cl) => {
                        // The dominant gradient (ridge normal): the tensor's major eigenvector.
                        let ang = 0.5 * (2.0 * c).atan2(a - b);
                        let g = Vector2::new(ang.cos(), ang.sin());
                        g.dot(&cl.dir).powi(2)
                    }
                },
            };
            (coherence * crossing).clamp(0.0, 0.99)
        })
        .collect();
    (q, norm)
}

/// Fuses the height and the texture maps (both on `fine`) into one signal, each region weighted
/// by its measured quality (module doc). The result has unit local contrast.
pub fn fuse(
    height: &[f64],
    texture: &[f64],
    lighting: &Lighting,
    base: &BaseSurface,
    fine: &FineGrid,
) -> (Vec<f64>, Fusion) {
    let (qh, nh) = quality(height, base, fine, None);
    let (qt, nt) = quality(texture, base, fine, Some(lighting));
    let weight = |q: f64| {
        if q.is_finite() {
            q.sqrt() / (1.0 - q)
        } else {
            0.0
        }
    };
    let (mut both, mut texture_wins, mut sum_qh, mut sum_qt) = (0usize, 0usize, 0.0, 0.0);
    let fused = (0..height.len())
        .map(|k| {
            let (wh, wt) = (weight(qh[k]), weight(qt[k]));
            let (h, t) = (nh[k], nt[k]);
            match (h.is_finite() && wh > 0.0, t.is_finite() && wt > 0.0) {
                (true, true) => {
                    both += 1;
                    sum_qh += qh[k];
                    sum_qt += qt[k];
                    texture_wins += (wt > wh) as usize;
                    (wh * h + wt * t) / (wh + wt)
                }
                (true, false) => h,
                (false, true) => t,
                (false, false) => {
                    if h.is_finite() {
                        h
                    } else {
                        t
                    }
                }
            }
        })
        .collect();
    let n = both.max(1) as f64;
    (
        fused,
        Fusion {
            texture_share: texture_wins as f64 / n,
            height_quality: sum_qh / n,
            texture_quality: sum_qt / n,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::metrics::ncc;
    use crate::algo::unwrap::{UnwrapParams, render_map, unwrap_cloud};

    const R: f64 = 8.0;
    const PERIOD: f64 = 0.5;
    const AMPLITUDE: f64 = 0.02;
    /// A distant light 31° to the +x side, level with the patch (so its direction has no
    /// component along the axis): skin at θ ≈ 0.54 is lit head-on (no shading), at θ = −0.9 at
    /// 82° (strong shading).
    const LIGHT: [f64; 3] = [6.0e4, 10.0, 1.0e5];

    /// Deterministic noise in [−1, 1).
    fn noise(k: usize) -> f64 {
        let mut x = (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        x ^= x >> 31;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 29;
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    /// A ridged cylinder patch (R 8 mm about Y, θ ∈ [−0.9, 1.1], y ∈ [0, 20] mm, a point every
    /// 0.045 mm), ridges of 20 µm amplitude 0.5 mm apart running along the axis (`axial`: the
    /// light crosses them) or around it (the light runs along them). Returns the points (heights
    /// with noise of σ `noise_mm` where θ < 0.1), their gray levels under `LIGHT` (Lambertian,
    /// ±2 DN noise, 8 bits) and their true ridge signal cos φ.
    fn ridged_patch(axial: bool, noise_mm: f64) -> (Vec<[f32; 3]>, Vec<u8>, Vec<f64>, Vec<f64>) {
        let step = 0.045;
        let (nt, ny) = ((2.0 * R / step) as usize, (20.0 / step) as usize);
        let light = Vector3::from(LIGHT);
        let (mut pts, mut gray, mut truth, mut theta) = (vec![], vec![], vec![], vec![]);
        for j in 0..=ny {
            for i in 0..=nt {
                let (th, y) = (
                    -0.9 + 2.0 * i as f64 / nt as f64,
                    20.0 * j as f64 / ny as f64,
                );
                let w = 2.0 * std::f64::consts::PI / PERIOD;
                let (phase, dphase_th, dphase_y) = if axial {
                    (w * R * th, w * R, 0.0)
                } else {
                    (w * y, 0.0, w)
                };
                let h = AMPLITUDE * phase.cos();
                let (dh_th, dh_y) = (
                    -AMPLITUDE * phase.sin() * dphase_th,
                    -AMPLITUDE * phase.sin() * dphase_y,
                );
                let radial = Vector3::new(th.sin(), 0.0, th.cos());
                let e_th = Vector3::new(th.cos(), 0.0, -th.sin());
                let n = (radial - e_th * (dh_th / R) - Vector3::y() * dh_y).normalize();
                let r = R + h;
                let p = Vector3::new(r * th.sin(), y, r * th.cos());
                let k = pts.len();
                let lit = n.dot(&(light - p).normalize()).max(0.0);
                gray.push(
                    (30.0 + 200.0 * lit + 2.0 * noise(2 * k))
                        .round()
                        .clamp(0.0, 255.0) as u8,
                );
                let rn = if th < 0.1 {
                    r + noise_mm * 3f64.sqrt() * noise(2 * k + 1)
                } else {
                    r
                };
                pts.push([(rn * th.sin()) as f32, y as f32, (rn * th.cos()) as f32]);
                truth.push(phase.cos());
                theta.push(th);
            }
        }
        (pts, gray, truth, theta)
    }

    /// Print correlation with the truth of the height, texture and fused signals, over the
    /// points `keep` selects (by θ).
    fn signals(axial: bool, noise_mm: f64, keep: impl Fn(f64) -> bool) -> [f64; 3] {
        let (pts, gray, truth, theta) = ridged_patch(axial, noise_mm);
        let un = unwrap_cloud(&pts, &UnwrapParams::default()).unwrap();
        let (fine, cells) = un.fine().unwrap();
        let lighting = Lighting::new(&fine, &un.base, LIGHT);
        let height = fine.bin(cells, &un.base, |k| Some(un.ridge_mm[k] as f64));
        let texture = texture_map(cells, &gray, &lighting, &un.base, &fine);
        let (fused, _) = fuse(&height, &texture, &lighting, &un.base, &fine);
        [height, texture, fused].map(|map| {
            let print = render_map(&un, &fine, &map, 500.0).unwrap();
            let (mut got, mut want) = (vec![], vec![]);
            for k in (0..pts.len()).filter(|&k| keep(theta[k])) {
                let p = un.point_uw[k];
                got.push(print.sample(p[0] as f64, p[1] as f64));
                want.push(truth[k]);
            }
            ncc(&got, &want)
        })
    }

    /// Ridges the light crosses: the texture alone, converted, prints them where the light is
    /// oblique (read raw, a quarter period off, it would correlate ~0; with the integration's
    /// sign wrong, negatively); and where noise buries the height, the fusion takes the
    /// texture, while keeping the height where that is clean.
    #[test]
    fn the_texture_prints_ridges_the_light_crosses_and_the_fusion_takes_the_better() {
        let oblique = |th: f64| th < 0.1;
        let [_, texture, _] = signals(true, 0.0, oblique);
        assert!(
            texture >= 0.9,
            "texture alone, obliquely lit half: NCC {texture:.3}"
        );
        let [height, texture, fused] = signals(true, 0.04, oblique);
        assert!(
            fused >= height + 0.25 && fused >= texture - 0.02,
            "noisy heights: fused {fused:.3}, height {height:.3}, texture {texture:.3}"
        );
        let [height, _, fused] = signals(true, 0.04, |th| th > 0.3);
        assert!(
            fused >= height - 0.01,
            "clean heights, head-on light: fused {fused:.3}, height {height:.3}"
        );
    }

    /// Ridges along the light: the texture cannot see them, and the fusion must not let its
    /// streaks in.
    #[test]
    fn ridges_along_the_light_keep_the_height() {
        let [height, texture, fused] = signals(false, 0.0, |_| true);
        assert!(texture < 0.3, "texture should be blind: NCC {texture:.3}");
        assert!(
            height >= 0.9 && fused >= height - 0.01,
            "fused {fused:.3}, height {height:.3}"
        );
    }
}
