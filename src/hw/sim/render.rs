//! Image formation for the simulated rig.
//!
//! Rays are cast once per camera ([`CameraCast`]): each pixel's ray hits the ridged finger (or
//! not), the hit is tested for the projector's view (facing, cast shadow, inside the projector
//! frame) and projected into the projector. A frame is then cheap: the pattern's light at that
//! projector coordinate ([`PatternLight`]: the DMD's quantised, gamma-encoded values, each pixel a
//! box blurred by the projector's defocus), times Lambertian shading, albedo and inverse-square
//! falloff, plus ambient light; then camera defocus blur, Gaussian noise and quantisation.

use super::finger::Finger;
use super::params::{RenderParams, SimProjector, SkinParams};
use super::rng::{gaussian, mix64, stream};
use crate::algo::camera::Pinhole;
use crate::algo::phase::{FringeOrientation, Pattern};
use crate::types::{Frame, Pixels};
use nalgebra::Vector3;
use rayon::prelude::*;

/// Pixel flags of a cast.
pub const HIT: u8 = 1;
/// The hit point's ridged surface faces the projector, is not in shadow and lies inside the projector's frame.
pub const LIT: u8 = 2;

/// Per-pixel ground truth of one camera, row-major (structure of arrays).
#[derive(Clone, Debug)]
pub struct CameraCast {
    pub width: u32,
    pub height: u32,
    pub flags: Vec<u8>,
    /// Ridged hit point, world mm (NaN where no hit).
    pub point: Vec<[f32; 3]>,
    /// Base-surface normal under the hit, world (NaN where no hit).
    pub base_normal: Vec<[f32; 3]>,
    /// Ridge height at the hit above the base, mm.
    pub ridge_mm: Vec<f32>,
    /// Rolled coordinates (s, t), mm (NaN where no hit).
    pub st: Vec<[f32; 2]>,
    /// Projector coordinates (u, v), pixels (NaN where not lit).
    pub proj: Vec<[f32; 2]>,
    /// albedo·cos(incidence)·falloff for lit pixels, else 0.
    pub radiance: Vec<f32>,
    /// The specular layer's share of the light for lit pixels (Fresnel × normalised
    /// Blinn–Phong lobe × cos(incidence) × falloff; `SkinParams`), else 0.
    pub specular: Vec<f32>,
    pub albedo: Vec<f32>,
    /// (λ, θ, q) of each hit, a seed for the cast of the finger moved a little (NaN: no hit).
    pub seed: Vec<[f32; 3]>,
}

/// A smooth seeded albedo over the rolled domain (a few long-wavelength sinusoids).
#[derive(Clone, Debug)]
pub struct Albedo {
    lo: f64,
    hi: f64,
    waves: Vec<(f64, f64, f64)>,
}

impl Albedo {
    pub fn new(lo: f64, hi: f64, seed: u64) -> Albedo {
        let mut rng = super::rng::Rng::new(seed, stream::ALBEDO);
        let waves = (0..3)
            .map(|_| {
                let (ang, wl) = (
                    rng.uniform(0.0, std::f64::consts::TAU),
                    rng.uniform(3.0, 9.0),
                );
                let k = std::f64::consts::TAU / wl;
                (
                    k * ang.cos(),
                    k * ang.sin(),
                    rng.uniform(0.0, std::f64::consts::TAU),
                )
            })
            .collect();
        Albedo { lo, hi, waves }
    }

    pub fn at(&self, s: f64, t: f64) -> f64 {
        let v: f64 = self
            .waves
            .iter()
            .map(|(ks, kt, ph)| (ks * s + kt * t + ph).cos())
            .sum::<f64>()
            / self.waves.len() as f64;
        self.lo + (self.hi - self.lo) * 0.5 * (1.0 + v)
    }
}

impl CameraCast {
    /// Casts every pixel of `camera` at `finger`, as seen and lit by `projector`.
    pub fn new(
        camera: &Pinhole,
        projector: &Pinhole,
        finger: &Finger,
        albedo: &Albedo,
        skin: &SkinParams,
    ) -> CameraCast {
        CameraCast::moved(
            camera,
            projector,
            finger,
            albedo,
            skin,
            &Vector3::zeros(),
            None,
        )
    }

    /// The cast of the finger translated by `shift` (world mm; the finger's motion during a
    /// capture). With the still finger's cast as `reference`, each pixel's hit is found by
    /// Newton from the reference hit (the search's own solution where both converge), falling
    /// back to the full search where the ray is grazing, Newton does not converge or there was
    /// no hit. Not much cheaper than a full cast (~3.5 s per default-rig camera here): the
    /// shadow ray and the ridge field dominate.
    pub fn moved(
        camera: &Pinhole,
        projector: &Pinhole,
        finger: &Finger,
        albedo: &Albedo,
        skin: &SkinParams,
        shift: &Vector3<f64>,
        reference: Option<&CameraCast>,
    ) -> CameraCast {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let n = w * h;
        // The finger moved by `shift` is the still finger seen from `origin − shift` and lit
        // from `light − shift`.
        let origin = camera.centre_mm() - shift;
        let light = projector.centre_mm() - shift;
        let d0 = projector.centre_mm().norm();
        let nan3 = [f32::NAN; 3];
        let nan2 = [f32::NAN; 2];
        let slack = 3.0 * shift.norm();
        let rows: Vec<Vec<PixelTruth>> = (0..h)
            .into_par_iter()
            .map(|row| {
                (0..w)
                    .map(|col| {
                        let d = camera.pixel_ray(col as f64, row as f64);
                        // Seeded only where the ray meets the surface squarely: a grazing ray
                        // can converge on ridge crests the full search rightly passes by.
                        let seed = reference.and_then(|r| {
                            let i = row * w + col;
                            let (s, n) = (r.seed[i], r.base_normal[i]);
                            let facing =
                                (d.x * n[0] as f64 + d.y * n[1] as f64 + d.z * n[2] as f64).abs()
                                    / d.norm();
                            (s[0].is_finite() && facing > 0.3).then_some((
                                s[0] as f64,
                                s[1] as f64,
                                s[2] as f64,
                            ))
                        });
                        let hit = seed
                            .and_then(|s| finger.intersect_near(&origin, &d, s, slack))
                            .or_else(|| finger.intersect(&origin, &d));
                        cast_pixel(hit, shift, &d, projector, finger, albedo, skin, &light, d0)
                    })
                    .collect()
            })
            .collect();
        let mut cast = CameraCast {
            width: camera.width,
            height: camera.height,
            flags: vec![0; n],
            point: vec![nan3; n],
            base_normal: vec![nan3; n],
            ridge_mm: vec![0.0; n],
            st: vec![nan2; n],
            proj: vec![nan2; n],
            radiance: vec![0.0; n],
            specular: vec![0.0; n],
            albedo: vec![0.0; n],
            seed: vec![nan3; n],
        };
        for (i, px) in rows.into_iter().flatten().enumerate() {
            cast.flags[i] = px.flags;
            cast.point[i] = px.point;
            cast.base_normal[i] = px.base_normal;
            cast.ridge_mm[i] = px.height;
            cast.st[i] = px.st;
            cast.proj[i] = px.proj;
            cast.radiance[i] = px.radiance;
            cast.specular[i] = px.specular;
            cast.albedo[i] = px.albedo;
            cast.seed[i] = px.seed;
        }
        cast
    }

    pub fn count(&self, flags: u8) -> usize {
        self.flags.iter().filter(|&&f| f & flags == flags).count()
    }
}

struct PixelTruth {
    flags: u8,
    point: [f32; 3],
    base_normal: [f32; 3],
    height: f32,
    st: [f32; 2],
    proj: [f32; 2],
    radiance: f32,
    specular: f32,
    albedo: f32,
    seed: [f32; 3],
}

fn f3(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// The truth of one pixel whose ray found `hit` on the still finger (in its frame: the finger
/// is moved by `shift`, `light` is the projector's centre − `shift`).
#[allow(clippy::too_many_arguments)]
fn cast_pixel(
    hit: Option<super::finger::SurfaceHit>,
    shift: &Vector3<f64>,
    d: &Vector3<f64>,
    projector: &Pinhole,
    finger: &Finger,
    albedo: &Albedo,
    skin: &SkinParams,
    light: &Vector3<f64>,
    d0: f64,
) -> PixelTruth {
    let mut px = PixelTruth {
        flags: 0,
        point: [f32::NAN; 3],
        base_normal: [f32::NAN; 3],
        height: 0.0,
        st: [f32::NAN; 2],
        proj: [f32::NAN; 2],
        radiance: 0.0,
        specular: 0.0,
        albedo: 0.0,
        seed: [f32::NAN; 3],
    };
    let Some(hit) = hit else {
        return px;
    };
    px.seed = [hit.lambda as f32, hit.theta as f32, hit.q as f32];
    px.flags = HIT;
    px.point = f3(&(hit.point + shift));
    px.base_normal = f3(&hit.base_normal);
    px.height = hit.height as f32;
    px.st = [hit.s as f32, hit.t as f32];
    let a = albedo.at(hit.s, hit.t);
    px.albedo = a as f32;
    let to_light = light - hit.point;
    let dist = to_light.norm();
    let l = to_light / dist;
    // The projector sees the point when the ridged surface itself faces it (a ridge flank turned
    // away is dark even where the base faces the light) and nothing casts a shadow on it.
    if hit.normal.dot(&l) <= 0.0 || !finger.unshadowed(&hit.point, hit.t, light) {
        return px;
    }
    let Some([u, v]) = projector.project(&(hit.point + shift)) else {
        return px;
    };
    let (pw, ph) = (projector.width as f64, projector.height as f64);
    if !(-0.5..pw - 0.5).contains(&u) || !(-0.5..ph - 0.5).contains(&v) {
        return px;
    }
    px.flags |= LIT;
    px.proj = [u as f32, v as f32];
    let cos_inc = hit.normal.dot(&l).max(0.0);
    let falloff = (d0 / dist).powi(2);
    px.radiance = (a * cos_inc * falloff) as f32;
    if skin.specular_f0 > 0.0 {
        // Normalised Blinn–Phong with Schlick's Fresnel term, as radiance relative to a white
        // Lambertian surface (whose BRDF is 1/π): π·F·(n+2)/(8π)·(n·h)ⁿ·cos(incidence).
        let v = -d.normalize();
        let hv = (l + v).normalize();
        let nh = hit.normal.dot(&hv).max(0.0);
        let fresnel = skin.specular_f0 + (1.0 - skin.specular_f0) * (1.0 - l.dot(&hv)).powi(5);
        let e = skin.specular_exponent;
        px.specular = (fresnel * (e + 2.0) / 8.0 * nh.powf(e) * cos_inc * falloff) as f32;
    }
    px
}

/// The light one pattern puts at a continuous projector coordinate: DMD pixel values (gamma
/// pre-compensated, quantised to the pattern bit depth, then through the engine's true gamma),
/// each pixel a unit box convolved with a Gaussian of the defocus σ, sampled every 1/16 pixel.
#[derive(Clone, Debug)]
pub struct PatternLight {
    start: f64,
    table: Vec<f32>,
}

const LIGHT_SUBSTEPS: f64 = 16.0;

impl PatternLight {
    pub fn new(pattern: &Pattern, extent: u32, p: &SimProjector) -> PatternLight {
        let levels = ((1u32 << p.pattern_bits.clamp(1, 16)) - 1) as f64;
        let dmd: Vec<f64> = (0..extent)
            .map(|j| {
                let ideal = pattern.intensity(j as f64, extent as f64);
                let coded = (ideal.powf(1.0 / p.gamma_correction) * levels).round() / levels;
                coded.powf(p.gamma)
            })
            .collect();
        let sigma = p.defocus_px.max(0.0);
        let reach = (4.0 * sigma).ceil() as i64 + 1;
        let start = -(reach as f64) - 1.0;
        let len = ((extent as f64 - start + reach as f64 + 1.0) * LIGHT_SUBSTEPS) as usize;
        let table = (0..len)
            .into_par_iter()
            .map(|k| {
                let c = start + k as f64 / LIGHT_SUBSTEPS;
                let lo = ((c - reach as f64).floor() as i64).max(0);
                let hi = ((c + reach as f64).ceil() as i64).min(extent as i64 - 1);
                (lo..=hi)
                    .map(|j| dmd[j as usize] * box_gauss(c - j as f64, sigma))
                    .sum::<f64>() as f32
            })
            .collect();
        PatternLight { start, table }
    }

    /// No light at all (a blanked projector).
    pub fn dark() -> PatternLight {
        PatternLight {
            start: 0.0,
            table: Vec::new(),
        }
    }

    #[inline]
    pub fn at(&self, c: f32) -> f32 {
        let x = (c as f64 - self.start) * LIGHT_SUBSTEPS;
        let i = x.floor();
        let f = (x - i) as f32;
        let i = i as usize;
        match (self.table.get(i), self.table.get(i + 1)) {
            (Some(a), Some(b)) => a + (b - a) * f,
            _ => 0.0,
        }
    }
}

/// A unit box centred at 0 convolved with N(0, σ²), at x.
fn box_gauss(x: f64, sigma: f64) -> f64 {
    if sigma < 1e-6 {
        return if x.abs() < 0.5 { 1.0 } else { 0.0 };
    }
    let k = 1.0 / (sigma * std::f64::consts::SQRT_2);
    0.5 * (erf((x + 0.5) * k) - erf((x - 0.5) * k))
}

/// erf to 1.2e-7 (Numerical Recipes' erfc Chebyshev fit).
pub fn erf(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let y = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 { 1.0 - y } else { y - 1.0 }
}

/// Renders one frame of `cast` under `light`.
#[allow(clippy::too_many_arguments)]
pub fn render_frame(
    cast: &CameraCast,
    light: &PatternLight,
    orientation: FringeOrientation,
    r: &RenderParams,
    skin: &SkinParams,
    scattered: Option<(&super::scatter::SkinGrid, &[f32])>,
    defocus: Option<&[f32]>,
    noise_key: u64,
    sequence: u64,
    timestamp_us: u64,
) -> Frame {
    let (w, h) = (cast.width as usize, cast.height as usize);
    let axis = match orientation {
        FringeOrientation::Vertical => 0,
        FringeOrientation::Horizontal => 1,
    };
    let peak = r.peak_dn as f32;
    // Light entering the skin at each pixel (the diffuse part before it spreads).
    let entering = |i: usize| {
        if cast.flags[i] & LIT != 0 {
            cast.radiance[i] * peak * light.at(cast.proj[i][axis])
        } else {
            0.0
        }
    };
    let mut img: Vec<f32> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            if cast.flags[i] & HIT == 0 {
                return 0.0;
            }
            let diffuse = match scattered {
                // Subsurface scattering: what leaves the skin at this hit's (s, t).
                Some((grid, field)) => grid.sample(field, cast.st[i][0], cast.st[i][1]),
                None => entering(i),
            };
            cast.albedo[i] * r.ambient_dn as f32 + diffuse
        })
        .collect();
    if skin.specular_f0 > 0.0 {
        img.par_iter_mut().enumerate().for_each(|(i, o)| {
            if cast.flags[i] & LIT != 0 {
                *o += cast.specular[i] * peak * light.at(cast.proj[i][axis]);
            }
        });
    }
    if let Some(sigma) = defocus {
        img = variable_blur(&img, w, h, sigma);
    } else if r.blur_px > 0.0 {
        img = gaussian_blur(&img, w, h, r.blur_px);
    }
    let full = ((1u32 << r.bit_depth) - 1) as f32;
    let scale = full / 255.0;
    let sigma = r.noise_dn as f32;
    let noisy = |i: usize, v: f32| {
        let n = gaussian(noise_key, i as u64) as f32 * sigma;
        ((v + n) * scale).round().clamp(0.0, full)
    };
    let pixels = if r.bit_depth == 8 {
        Pixels::U8(
            img.par_iter()
                .enumerate()
                .map(|(i, &v)| noisy(i, v) as u8)
                .collect(),
        )
    } else {
        Pixels::U16(
            img.par_iter()
                .enumerate()
                .map(|(i, &v)| noisy(i, v) as u16)
                .collect(),
        )
    };
    Frame {
        width: cast.width,
        height: cast.height,
        pixels,
        sequence,
        timestamp_us,
    }
}

/// Each pixel's blur σ (camera pixels) for a lens of `aperture_mm` focused at `focus_mm`
/// (`RenderParams`): the thin lens's disc of confusion at the hit's distance, as a Gaussian of
/// σ = diameter / 4 (a uniform disc's), added in variance to `blur_px`. None for a pinhole.
pub fn defocus_map(camera: &Pinhole, cast: &CameraCast, r: &RenderParams) -> Option<Vec<f32>> {
    if r.aperture_mm <= 0.0 {
        return None;
    }
    let centre = camera.centre_mm();
    let f_px = 0.5 * (camera.fx + camera.fy);
    Some(
        cast.point
            .par_iter()
            .map(|p| {
                if !p[0].is_finite() {
                    return r.blur_px as f32;
                }
                let d =
                    (nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - centre).norm();
                let disc = r.aperture_mm * f_px * (d - r.focus_mm).abs() / (d * r.focus_mm);
                (r.blur_px.powi(2) + (disc / 4.0).powi(2)).sqrt() as f32
            })
            .collect(),
    )
}

/// A blur whose Gaussian σ varies per pixel (`sigma`, pixels; the defocus of a finger that
/// is not all at the focal distance): the image blurred at a ladder of σ (steps of 0.25 px,
/// or 10% beyond 2.5 px) and each pixel interpolated in variance between the two levels
/// around its own σ. The blend's transfer is within ~1% of the Gaussian's at the fringe
/// periods of the shipped rigs (≥ 5 px).
pub fn variable_blur(img: &[f32], w: usize, h: usize, sigma: &[f32]) -> Vec<f32> {
    let (lo, hi) = sigma
        .iter()
        .fold((f32::INFINITY, 0f32), |(a, b), &s| (a.min(s), b.max(s)));
    let mut levels = vec![lo.max(0.0) as f64];
    while *levels.last().unwrap() < hi as f64 {
        let s = *levels.last().unwrap();
        levels.push(s + (0.1 * s).max(0.25));
    }
    // Each pixel's level below its σ; two blurred images are held at a time, whatever the
    // ladder's length (σ up to ~60 px at the aperture's bound: ~40 levels).
    let below: Vec<u32> = sigma
        .par_iter()
        .map(|&s| {
            (levels
                .partition_point(|&l| l <= s as f64)
                .clamp(1, levels.len())
                - 1) as u32
        })
        .collect();
    let mut out = vec![0f32; w * h];
    let mut lower = blur_any(img, w, h, levels[0]);
    for k in 0..levels.len() {
        let upper = (k + 1 < levels.len()).then(|| blur_any(img, w, h, levels[k + 1]));
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            if below[i] as usize != k {
                return;
            }
            *o = match &upper {
                None => lower[i],
                Some(up) => {
                    let s = sigma[i] as f64;
                    let (v0, v1) = (levels[k].powi(2), levels[k + 1].powi(2));
                    let t = ((s * s - v0) / (v1 - v0)).clamp(0.0, 1.0) as f32;
                    lower[i] + (up[i] - lower[i]) * t
                }
            };
        });
        match upper {
            Some(up) => lower = up,
            None => break,
        }
    }
    out
}

/// Key for the noise of one frame of one scan of one camera.
pub fn noise_key(seed: u64, scan: u64, camera: usize, frame: usize) -> u64 {
    mix64(seed ^ mix64(stream::NOISE ^ mix64(scan ^ mix64(((camera as u64) << 32) | frame as u64))))
}

/// A Gaussian blur of any σ (pixels): the exact separable kernel up to σ = 8, beyond it three
/// running boxes (Wells 1986: the same variance, transfer within 1% of the Gaussian's where it
/// is above 0.05), whose cost does not grow with σ. Beyond the image's edge: clamped (kernel) or
/// zero (boxes) — the finger's light does not reach the edge on any shipped rig.
pub fn blur_any(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    if sigma <= 1e-3 {
        return img.to_vec();
    }
    if sigma <= 8.0 {
        return gaussian_blur(img, w, h, sigma);
    }
    // Three boxes of widths wl, wl, wu (odd) whose variances sum to σ² (Kovesi's choice).
    let ideal = (12.0 * sigma * sigma / 3.0 + 1.0).sqrt();
    let mut wl = ideal.floor() as usize;
    if wl % 2 == 0 {
        wl -= 1;
    }
    let wu = wl + 2;
    let m = ((12.0 * sigma * sigma - 3.0 * (wl * wl) as f64 - 12.0 * wl as f64 - 9.0)
        / (-4.0 * wl as f64 - 4.0))
        .round() as usize;
    let mut cur = img.to_vec();
    for k in 0..3 {
        let width = if k < m { wl } else { wu };
        cur = box_pass(&cur, w, h, width / 2, true);
        cur = box_pass(&cur, w, h, width / 2, false);
    }
    cur
}

/// One running-box average of half-width `r` along rows (`rows`) or columns, zero outside.
fn box_pass(img: &[f32], w: usize, h: usize, r: usize, rows: bool) -> Vec<f32> {
    let (n, lines, stride, step) = if rows { (w, h, w, 1) } else { (h, w, 1, w) };
    let norm = 1.0 / (2 * r + 1) as f64;
    let mut out = vec![0f32; w * h];
    let cols: Vec<Vec<f32>> = (0..lines)
        .into_par_iter()
        .map(|l| {
            let at = |i: isize| -> f64 {
                if i < 0 || i >= n as isize {
                    0.0
                } else {
                    img[l * stride + i as usize * step] as f64
                }
            };
            let mut acc: f64 = (-(r as isize)..=r as isize).map(at).sum();
            let mut line = Vec::with_capacity(n);
            for i in 0..n as isize {
                line.push((acc * norm) as f32);
                acc += at(i + r as isize + 1) - at(i - r as isize);
            }
            line
        })
        .collect();
    for (l, line) in cols.iter().enumerate() {
        for (i, v) in line.iter().enumerate() {
            out[l * stride + i * step] = *v;
        }
    }
    out
}

/// Separable Gaussian blur, edges clamped.
fn gaussian_blur(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r)
        .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let row = &img[y * w..(y + 1) * w];
        for (x, o) in out.iter_mut().enumerate() {
            *o = k
                .iter()
                .enumerate()
                .map(|(j, kv)| {
                    kv * row[(x as isize + j as isize - r).clamp(0, w as isize - 1) as usize]
                })
                .sum();
        }
    });
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        for (j, kv) in k.iter().enumerate() {
            let yy = (y as isize + j as isize - r).clamp(0, h as isize - 1) as usize;
            let src = &tmp[yy * w..(yy + 1) * w];
            for (ov, sv) in o.iter_mut().zip(src) {
                *ov += kv * sv;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_known_values() {
        for &(x, v) in &[
            (0.0, 0.0),
            (0.5, 0.520_499_877_8),
            (1.0, 0.842_700_792_9),
            (-2.0, -0.995_322_265),
        ] {
            assert!((erf(x) - v).abs() < 2e-7, "erf({x})");
        }
    }

    /// With gamma matched and fine quantisation, the projected light is the ideal sinusoid with
    /// its contrast reduced by exactly the box–Gaussian transfer function at that frequency.
    #[test]
    fn pattern_light_is_an_attenuated_sinusoid() {
        let p = SimProjector {
            pattern_bits: 16,
            ..SimProjector::default()
        };
        let pat = Pattern {
            periods: 64.0,
            shift_rad: 0.7,
        };
        let light = PatternLight::new(&pat, 912, &p);
        let f = 64.0 / 912.0; // cycles per pixel
        let sigma = p.defocus_px;
        let w = std::f64::consts::TAU * f;
        let mtf = (w / 2.0).sin() / (w / 2.0) * (-0.5 * (w * sigma).powi(2)).exp();
        for k in 0..500 {
            let c = 100.0 + k as f64 * 1.37;
            let ideal = 0.5 + 0.5 * mtf * (w * c + 0.7).cos();
            let got = light.at(c as f32) as f64;
            assert!((got - ideal).abs() < 2e-4, "at {c}: {got} vs {ideal}");
        }
    }
}
