//! Subsurface scattering on the finger's surface.
//!
//! Light entering the skin leaves it spread by the diffusion profile (`SkinParams`), a sum of
//! Gaussians in surface millimetres. The convolution is done where distances are millimetres:
//! on a regular grid of the finger's rolled coordinates (s, t) — arc lengths across and along
//! the finger — so foreshortening, the silhouette and the shadow terminator are where they are
//! on the skin, not in an image: lit skin glows into the shadow beside it, and nothing crosses
//! from the finger to the background. Each grid node holds the ridged surface point and normal
//! (local frame, fixed); per frame the light entering there (pattern × albedo × cos(incidence) ×
//! falloff, zero where the projector does not reach) is blurred with the profile, and every
//! camera pixel reads the result at its hit's (s, t).
//!
//! Approximations: (s, t) is isometric to within the base's metric distortion (a few % toward
//! the tip, where the cap's meridians converge); distances are along the surface, which for the
//! profile's widths (σ ≤ 2.7 mm on a radius ≥ 3 mm) differ from straight ones by < 3%; the
//! grid does not wrap around the back of the finger (it is dark there).

use super::finger::Finger;
use super::render::{Albedo, PatternLight, blur_any};
use crate::algo::camera::Pinhole;
use nalgebra::Vector3;
use rayon::prelude::*;

/// The finger's surface on a regular (s, t) grid.
pub struct SkinGrid {
    pub s0: f64,
    pub t0: f64,
    /// Grid spacing, mm.
    pub h: f64,
    pub ns: usize,
    pub nt: usize,
    /// Ridged surface point and normal per node, local frame (NaN off the finger).
    point: Vec<[f32; 3]>,
    normal: Vec<[f32; 3]>,
    albedo: Vec<f32>,
}

/// Where the projector's light lands on the grid: its coordinate (along the fringe axis) and
/// the factor albedo·cos(incidence)·falloff, for one pose of the finger.
pub struct GridLight {
    pub coord: Vec<f32>,
    pub factor: Vec<f32>,
}

impl SkinGrid {
    /// The grid over the whole finger at spacing `h` mm.
    pub fn new(finger: &Finger, albedo: &Albedo, h: f64) -> SkinGrid {
        let base = &finger.base;
        let half = (0..=64)
            .map(|k| {
                let q = -base.shape.body_mm + (base.q_max() + base.shape.body_mm) * k as f64 / 64.0;
                base.half_perimeter(q)
            })
            .fold(0f64, f64::max);
        let t_end = base.sample(0.0, -base.shape.body_mm).t;
        let (s0, t0) = (-half, 0.0);
        let ns = (2.0 * half / h).ceil() as usize + 1;
        let nt = ((t_end - t0) / h).ceil() as usize + 1;
        let nodes: Vec<([f32; 3], [f32; 3], f32)> = (0..ns * nt)
            .into_par_iter()
            .map(|k| {
                let (s, t) = (s0 + (k % ns) as f64 * h, t0 + (k / ns) as f64 * h);
                match finger.surface_local_st(s, t) {
                    Some((p, n)) => (
                        [p.x as f32, p.y as f32, p.z as f32],
                        [n.x as f32, n.y as f32, n.z as f32],
                        albedo.at(s, t) as f32,
                    ),
                    None => ([f32::NAN; 3], [f32::NAN; 3], 0.0),
                }
            })
            .collect();
        SkinGrid {
            s0,
            t0,
            h,
            ns,
            nt,
            point: nodes.iter().map(|n| n.0).collect(),
            normal: nodes.iter().map(|n| n.1).collect(),
            albedo: nodes.iter().map(|n| n.2).collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.ns * self.nt
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The projector's light on the grid with the finger moved by `shift` (world mm): as
    /// `render::cast_pixel` lights a camera's hit (facing, cast shadow, inside the frame).
    pub fn light(
        &self,
        finger: &Finger,
        projector: &Pinhole,
        axis: usize,
        shift: &Vector3<f64>,
    ) -> GridLight {
        let light = projector.centre_mm() - shift;
        let d0 = projector.centre_mm().norm();
        let (pw, ph) = (projector.width as f64, projector.height as f64);
        let lit: Vec<(f32, f32)> = (0..self.len())
            .into_par_iter()
            .map(|k| {
                let p = self.point[k];
                if !p[0].is_finite() {
                    return (f32::NAN, 0.0);
                }
                let local = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let world = finger.to_world(&local);
                let n = self.normal[k];
                let normal =
                    finger.dir_to_world(&Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64));
                let to_light = light - world;
                let dist = to_light.norm();
                let cos_inc = normal.dot(&(to_light / dist));
                let t = self.t0 + (k / self.ns) as f64 * self.h;
                if cos_inc <= 0.0 || !finger.unshadowed(&world, t, &light) {
                    return (f32::NAN, 0.0);
                }
                let Some(uv) = projector.project(&(world + shift)) else {
                    return (f32::NAN, 0.0);
                };
                if !(-0.5..pw - 0.5).contains(&uv[0]) || !(-0.5..ph - 0.5).contains(&uv[1]) {
                    return (f32::NAN, 0.0);
                }
                let f = self.albedo[k] as f64 * cos_inc * (d0 / dist).powi(2);
                (uv[axis] as f32, f as f32)
            })
            .collect();
        GridLight {
            coord: lit.iter().map(|l| l.0).collect(),
            factor: lit.iter().map(|l| l.1).collect(),
        }
    }

    /// The light that leaves the skin at every node for one pattern: the entering light
    /// (`peak` DN × pattern × factor) convolved with `profile` ((σ mm, weight) pairs).
    pub fn scattered(
        &self,
        gl: &GridLight,
        pattern: &PatternLight,
        peak: f32,
        profile: &[(f64, f64)],
    ) -> Vec<f32> {
        let e: Vec<f32> = gl
            .coord
            .par_iter()
            .zip(&gl.factor)
            .map(|(c, f)| {
                if c.is_finite() {
                    peak * f * pattern.at(*c)
                } else {
                    0.0
                }
            })
            .collect();
        scatter(&e, self.ns, self.nt, self.h, profile)
    }

    /// Bilinear sample of a node field at rolled coordinates (0 off the grid).
    pub fn sample(&self, field: &[f32], s: f32, t: f32) -> f32 {
        let x = (s as f64 - self.s0) / self.h;
        let y = (t as f64 - self.t0) / self.h;
        if !(x >= 0.0 && y >= 0.0) {
            return 0.0;
        }
        let (i, j) = (x.floor() as usize, y.floor() as usize);
        if i + 1 >= self.ns || j + 1 >= self.nt {
            return 0.0;
        }
        let (fx, fy) = ((x - i as f64) as f32, (y - j as f64) as f32);
        let at = |i: usize, j: usize| field[j * self.ns + i];
        let top = at(i, j) + (at(i + 1, j) - at(i, j)) * fx;
        let bottom = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * fx;
        top + (bottom - top) * fy
    }
}

/// A field on an `ns` × `nt` grid of spacing `h` mm convolved with a sum of Gaussians
/// ((σ mm, weight) pairs); zero beyond the grid.
pub fn scatter(e: &[f32], ns: usize, nt: usize, h: f64, profile: &[(f64, f64)]) -> Vec<f32> {
    let mut out = vec![0f32; e.len()];
    for (sigma_mm, weight) in profile {
        let b = blur_any(e, ns, nt, sigma_mm / h);
        out.par_iter_mut()
            .zip(b.par_iter())
            .for_each(|(o, v)| *o += *weight as f32 * v);
    }
    out
}

/// The grid spacing for a profile: half its narrowest σ, within [0.02, 0.05] mm (fine enough
/// for the ridges, 0.2–1 mm apart, whatever the profile).
pub fn grid_spacing(profile: &[(f64, f64)]) -> f64 {
    let narrowest = profile.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    (0.5 * narrowest).clamp(0.02, 0.05)
}

#[cfg(test)]
mod tests {
    use super::super::params::{LightColour, SkinParams};
    use super::*;

    /// On a plane (the grid itself), a sinusoid of period Λ keeps Σ wₖ·exp(−2π²σₖ²/Λ²) of its
    /// modulation and all of its mean, for each light colour and period (the big-σ red terms
    /// go through the box approximation).
    #[test]
    fn scattering_lowers_modulation_by_the_profiles_transfer_function() {
        let h = 0.02;
        let (ns, nt) = (1500usize, 700usize);
        for period_mm in [0.45, 0.8, 1.5, 3.0] {
            let e: Vec<f32> = (0..ns * nt)
                .map(|k| {
                    let s = (k % ns) as f64 * h;
                    (100.0 + 50.0 * (std::f64::consts::TAU * s / period_mm).cos()) as f32
                })
                .collect();
            for colour in [LightColour::Blue, LightColour::Green, LightColour::Red] {
                let skin = SkinParams {
                    light: colour,
                    scatter_scale: 1.0,
                    ..SkinParams::default()
                };
                let out = scatter(&e, ns, nt, h, &skin.profile());
                // Least squares of mean + cos + sin at the known frequency over the middle
                // third of the middle row.
                let row = nt / 2;
                let mut ata = nalgebra::Matrix3::<f64>::zeros();
                let mut atb = nalgebra::Vector3::<f64>::zeros();
                for i in ns / 3..2 * ns / 3 {
                    let v = out[row * ns + i] as f64;
                    let a = std::f64::consts::TAU * i as f64 * h / period_mm;
                    let x = nalgebra::Vector3::new(1.0, a.cos(), a.sin());
                    ata += x * x.transpose();
                    atb += x * v;
                }
                let fit = ata.lu().solve(&atb).unwrap();
                let (mean, modulation) = (fit[0], fit[1].hypot(fit[2]) / 50.0);
                let want = skin.modulation_transfer(period_mm);
                assert!(
                    (modulation - want).abs() < 0.005 + 0.02 * want,
                    "{colour:?} at {period_mm} mm: transfer {modulation:.4}, profile says \
                     {want:.4}"
                );
                assert!((mean - 100.0).abs() < 0.5, "{colour:?}: mean {mean}");
            }
        }
    }
}
