//! Test artefacts in the simulator, after VDI/VDE 2634 part 2 (acceptance of optical 3D
//! measuring systems): a sphere, a ball bar (two spheres at a certified spacing) and a flat
//! plate, matte white, with exact geometry. Each camera's view of an artefact is cast once into
//! the same per-pixel form as the printed target ([`BoardCast`]: albedo, the projector's light
//! on the surface, and where in the projector it comes from), so it renders under white light
//! or any fringe pattern through the rig's optics.
//!
//! A pixel integrates 3 × 3 sub-pixel rays: its albedo is the matte coat's times the fraction of
//! rays that hit, its light and projector coordinate the mean over the lit hits. A point is lit
//! when it faces the projector, lies inside the projector's image and no other part of the
//! artefact stands between it and the projector (a ball bar's spheres can shadow each other).

use super::target::BoardCast;
use crate::algo::camera::Pinhole;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Albedo of the artefacts' matte coat (white, diffuse, no subsurface scattering: the
/// standard's artefacts are sprayed or ground so that they are "optically cooperative").
pub const MATTE_ALBEDO: f64 = 0.8;

/// A rectangular plate: centre, orientation (columns: the plate's x and y in the world, then
/// its normal, towards the cameras) and half sizes, mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plate {
    pub centre_mm: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub half_mm: [f64; 2],
}

/// An artefact: spheres (centre, radius, mm) and at most one plate.
#[derive(Clone, Debug, PartialEq)]
pub struct Artefact {
    pub spheres: Vec<(Vector3<f64>, f64)>,
    pub plate: Option<Plate>,
}

impl Artefact {
    /// A sphere of diameter `diameter_mm` centred at `centre_mm`.
    pub fn sphere(centre_mm: [f64; 3], diameter_mm: f64) -> Artefact {
        Artefact {
            spheres: vec![(Vector3::from(centre_mm), 0.5 * diameter_mm)],
            plate: None,
        }
    }

    /// A ball bar: two spheres of `diameter_mm` whose centres are `spacing_mm` apart along
    /// `direction`, symmetric about `centre_mm`.
    pub fn ball_bar(
        centre_mm: [f64; 3],
        direction: [f64; 3],
        spacing_mm: f64,
        diameter_mm: f64,
    ) -> Artefact {
        let d = Vector3::from(direction).normalize() * (0.5 * spacing_mm);
        let c = Vector3::from(centre_mm);
        Artefact {
            spheres: vec![(c - d, 0.5 * diameter_mm), (c + d, 0.5 * diameter_mm)],
            plate: None,
        }
    }

    /// A plate of `size_mm` centred at `centre_mm`, its normal +z tilted by `tilt_deg` about the
    /// world x axis.
    pub fn plate(centre_mm: [f64; 3], size_mm: [f64; 2], tilt_deg: f64) -> Artefact {
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_deg.to_radians());
        Artefact {
            spheres: Vec::new(),
            plate: Some(Plate {
                centre_mm: Vector3::from(centre_mm),
                rotation: r.into_inner(),
                half_mm: [0.5 * size_mm[0], 0.5 * size_mm[1]],
            }),
        }
    }

    /// The nearest hit of the ray `o + s·d` (d unit) with s > `s_min`: distance and normal.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>, s_min: f64) -> Option<(f64, Vector3<f64>)> {
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let mut keep = |s: f64, n: Vector3<f64>| {
            if s > s_min && best.is_none_or(|(b, _)| s < b) {
                best = Some((s, n));
            }
        };
        for (c, r) in &self.spheres {
            let oc = o - c;
            let b = oc.dot(d);
            let disc = b * b - (oc.norm_squared() - r * r);
            if disc < 0.0 {
                continue;
            }
            let q = disc.sqrt();
            for s in [-b - q, -b + q] {
                if s > s_min {
                    keep(s, (o + d * s - c) / *r);
                    break;
                }
            }
        }
        if let Some(p) = &self.plate {
            let n = p.rotation.column(2).into_owned();
            let denom = d.dot(&n);
            if denom.abs() > 1e-12 {
                let s = (p.centre_mm - o).dot(&n) / denom;
                let local = p.rotation.transpose() * (o + d * s - p.centre_mm);
                if local.x.abs() <= p.half_mm[0] && local.y.abs() <= p.half_mm[1] {
                    keep(s, if denom < 0.0 { n } else { -n });
                }
            }
        }
        best
    }
}

/// Camera `cam`'s view of `artefact`, lit by `projector` (see the module doc).
pub fn cast(cam: &Pinhole, projector: &Pinhole, artefact: &Artefact) -> BoardCast {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let o = cam.centre_mm();
    let light = projector.centre_mm();
    let d0 = light.norm();
    let (pw, ph) = (projector.width as f64, projector.height as f64);
    const N: usize = 3;
    let px: Vec<(f32, f32, [f32; 2])> = (0..w * h)
        .into_par_iter()
        .map(|k| {
            let (x, y) = ((k % w) as f64, (k / w) as f64);
            let (mut hits, mut lit, mut irr, mut uv) = (0usize, 0usize, 0.0, [0.0f64; 2]);
            for sy in 0..N {
                for sx in 0..N {
                    let col = x - 0.5 + (sx as f64 + 0.5) / N as f64;
                    let row = y - 0.5 + (sy as f64 + 0.5) / N as f64;
                    let d = cam.pixel_ray(col, row);
                    let Some((s, n)) = artefact.hit(&o, &d, 1e-6) else {
                        continue;
                    };
                    hits += 1;
                    let p = o + d * s;
                    let to_light = light - p;
                    let dist = to_light.norm();
                    let l = to_light / dist;
                    let cos_inc = l.dot(&n);
                    if cos_inc <= 0.0 {
                        continue;
                    }
                    // Shadowed by another part of the artefact?
                    if artefact
                        .hit(&p, &l, 1e-6)
                        .is_some_and(|(s2, _)| s2 < dist - 1e-6)
                    {
                        continue;
                    }
                    let Some(q) = projector.project(&p).filter(|q| {
                        (-0.5..pw - 0.5).contains(&q[0]) && (-0.5..ph - 0.5).contains(&q[1])
                    }) else {
                        continue;
                    };
                    lit += 1;
                    irr += cos_inc * (d0 / dist).powi(2);
                    uv[0] += q[0];
                    uv[1] += q[1];
                }
            }
            let albedo = (MATTE_ALBEDO * hits as f64 / (N * N) as f64) as f32;
            if lit == 0 {
                return (albedo, 0.0, [f32::NAN; 2]);
            }
            let f = lit as f64;
            // Unlit sub-pixels add no light: the pixel's mean light is over all its hits.
            (
                albedo,
                (irr / hits as f64) as f32,
                [(uv[0] / f) as f32, (uv[1] / f) as f32],
            )
        })
        .collect();
    BoardCast {
        width: cam.width,
        height: cam.height,
        albedo: px.iter().map(|p| p.0).collect(),
        irradiance: px.iter().map(|p| p.1).collect(),
        proj: px.iter().map(|p| p.2).collect(),
    }
}

/// One capture of `artefact` by the rig of `params` (rendered with its true devices), every
/// camera under every pattern of `schedule`, as a frame set that carries `calibration` for
/// decoding (the true one, or one recovered by `rollscan calibrate`; its camera ids and sizes
/// must be the rig's). Sensor noise is keyed by `seed`, camera and pattern.
pub fn capture(
    params: &super::SimParams,
    schedule: &crate::algo::phase::PatternSchedule,
    artefact: &Artefact,
    calibration: &crate::types::RigCalibration,
    seed: u64,
) -> Result<crate::types::FrameSet, super::SimError> {
    let truth = super::rig_calibration(params)?;
    let projector = &truth.projector.model;
    let extent = schedule.extent(projector.width, projector.height) as u32;
    let axis = match schedule.orientation {
        crate::algo::phase::FringeOrientation::Vertical => 0,
        crate::algo::phase::FringeOrientation::Horizontal => 1,
    };
    let lights: Vec<super::render::PatternLight> = schedule
        .patterns()
        .iter()
        .map(|p| super::render::PatternLight::new(p, extent, &params.projector))
        .collect();
    let frames = truth
        .cameras
        .iter()
        .enumerate()
        .map(|(ci, c)| {
            let view = cast(&c.model, projector, artefact);
            lights
                .iter()
                .enumerate()
                .map(|(k, light)| {
                    let key = super::rng::mix64(seed ^ ((ci as u64) << 32) ^ k as u64);
                    crate::types::Frame {
                        width: view.width,
                        height: view.height,
                        pixels: crate::types::Pixels::U8(view.frame(
                            &params.render,
                            Some((light, axis)),
                            0.0,
                            key,
                        )),
                        sequence: k as u64,
                        timestamp_us: k as u64 * params.render.frame_period_us,
                    }
                })
                .collect()
        })
        .collect();
    Ok(crate::types::FrameSet {
        calibration: calibration.clone(),
        schedule: schedule.clone(),
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_nearest_surface_with_outward_normals() {
        let a = Artefact::ball_bar([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 25.0, 10.0);
        let o = Vector3::new(0.0, 12.5, 100.0);
        let (s, n) = a.hit(&o, &-Vector3::z(), 0.0).unwrap();
        assert!((s - 95.0).abs() < 1e-9 && (n - Vector3::z()).norm() < 1e-9);
        // Between the spheres the ray misses; from inside a sphere it finds the far wall.
        assert!(
            a.hit(&Vector3::new(0.0, 0.0, 100.0), &-Vector3::z(), 0.0)
                .is_none()
        );
        let (s, _) = a
            .hit(&Vector3::new(0.0, 12.5, 0.0), &Vector3::z(), 1e-6)
            .unwrap();
        assert!((s - 5.0).abs() < 1e-9);
        let p = Artefact::plate([0.0, 0.0, 0.0], [10.0, 10.0], 30.0);
        // The tilted plane at y = 12.5 is outside the 10 mm plate: a miss.
        assert!(p.hit(&o, &-Vector3::z(), 0.0).is_none());
        let (s, n) = p
            .hit(&Vector3::new(0.0, 2.0, 100.0), &-Vector3::z(), 0.0)
            .unwrap();
        let z = 2.0 * 30f64.to_radians().tan();
        assert!((s - (100.0 - z)).abs() < 1e-9 && n.z > 0.8, "{s} {n}");
    }
}
