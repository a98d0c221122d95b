//! Triangulation: each decoded camera pixel's undistorted ray meets the projector's surface of
//! constant decoded coordinate.
//!
//! Without projector distortion that surface is a plane through the projector centre and the
//! point is closed-form; with distortion the plane's point seeds a Newton iteration along the ray
//! on the projector's full (distorted) projection, so both devices' lens models are honoured
//! exactly.

use super::camera::{Pinhole, RayTable};
use super::phase::{FringeOrientation, PhaseMap};
use nalgebra::Vector3;
use rayon::prelude::*;

/// A camera's organised point grid: one point per pixel (NaN where nothing was decoded), so
/// pixel neighbours give mesh connectivity.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraPoints {
    pub width: u32,
    pub height: u32,
    /// World coordinates, mm.
    pub points: Vec<[f32; 3]>,
}

impl CameraPoints {
    pub fn valid(&self) -> usize {
        self.points.iter().filter(|p| p[0].is_finite()).count()
    }

    pub fn get(&self, index: usize) -> Option<Vector3<f64>> {
        let p = self.points[index];
        p[0].is_finite()
            .then(|| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
    }
}

/// Triangulates every decoded pixel of `phase` seen through `rays` against `projector`.
pub fn triangulate(
    phase: &PhaseMap,
    rays: &RayTable,
    projector: &Pinhole,
    orientation: FringeOrientation,
) -> CameraPoints {
    let w = phase.width as usize;
    let mut points = vec![[f32::NAN; 3]; phase.coord.len()];
    let o = rays.origin_mm;
    let po = projector.to_device(&o);
    let exact = projector.distortion.is_zero();
    points.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        for (col, p) in out.iter_mut().enumerate() {
            let i = row * w + col;
            let c = phase.coord[i];
            if !c.is_finite() {
                continue;
            }
            let d = rays.dir(i);
            if let Some(lambda) = intersect(projector, orientation, &po, &o, &d, c as f64, exact) {
                let x = o + d * lambda;
                *p = [x.x as f32, x.y as f32, x.z as f32];
            }
        }
    });
    CameraPoints {
        width: phase.width,
        height: phase.height,
        points,
    }
}

/// Ray parameter (mm from the camera centre) where the ray meets projector coordinate `c`.
#[inline]
fn intersect(
    projector: &Pinhole,
    orientation: FringeOrientation,
    po: &Vector3<f64>,
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    c: f64,
    exact: bool,
) -> Option<f64> {
    let pd = projector.rotation * d;
    let (a, num_axis, den_axis) = match orientation {
        FringeOrientation::Vertical => ((c - projector.cx) / projector.fx, po.x, pd.x),
        FringeOrientation::Horizontal => ((c - projector.cy) / projector.fy, po.y, pd.y),
    };
    let denom = den_axis - a * pd.z;
    // Ray nearly inside the stripe plane: no usable triangulation angle.
    if denom.abs() < 1e-6 {
        return None;
    }
    let mut lambda = -(num_axis - a * po.z) / denom;
    if !exact {
        let coord = |l: f64| -> Option<f64> {
            let [u, v] = projector.project(&(o + d * l))?;
            Some(match orientation {
                FringeOrientation::Vertical => u,
                FringeOrientation::Horizontal => v,
            })
        };
        for _ in 0..8 {
            let g = coord(lambda)? - c;
            let h = 1e-3;
            let slope = (coord(lambda + h)? - c - g) / h;
            if slope.abs() < 1e-9 {
                return None;
            }
            let step = g / slope;
            lambda -= step;
            if step.abs() < 1e-9 {
                break;
            }
        }
    }
    let x = projector.to_device(&(o + d * lambda));
    (lambda > 0.0 && x.z > 0.0 && lambda.is_finite()).then_some(lambda)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::camera::Distortion;

    fn device(pos: Vector3<f64>, w: u32, h: u32, f: f64, dist: Distortion) -> Pinhole {
        let (rotation, translation_mm) =
            Pinhole::look_at(pos, Vector3::zeros(), Vector3::new(-1.0, 0.0, 0.0)).unwrap();
        Pinhole {
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: (w as f64 - 1.0) / 2.0,
            cy: (h as f64 - 1.0) / 2.0,
            distortion: dist,
            rotation,
            translation_mm,
        }
    }

    /// A known plane z = 0.7 mm seen by a camera: exact projector coordinates triangulate back
    /// onto the plane, with and without projector distortion.
    #[test]
    fn known_phase_gives_known_depth() {
        let cam = device(
            Vector3::new(0.0, 0.0, 110.0),
            64,
            48,
            500.0,
            Distortion {
                k1: -0.1,
                ..Default::default()
            },
        );
        for pdist in [
            Distortion::default(),
            Distortion {
                k1: 0.08,
                p2: 0.001,
                ..Default::default()
            },
        ] {
            let proj = device(Vector3::new(0.0, 45.0, 100.0), 912, 1140, 2500.0, pdist);
            let rays = RayTable::new(&cam);
            let n = (cam.width * cam.height) as usize;
            let mut truth = vec![Vector3::zeros(); n];
            let mut coord = vec![f32::NAN; n];
            for (i, t) in truth.iter_mut().enumerate() {
                let d = rays.dir(i);
                let lambda = (0.7 - rays.origin_mm.z) / d.z;
                *t = rays.origin_mm + d * lambda;
                coord[i] = proj.project(t).unwrap()[0] as f32;
            }
            let phase = PhaseMap {
                width: cam.width,
                height: cam.height,
                coord,
                modulation: vec![1.0; n],
                texture: vec![1.0; n],
            };
            let pts = triangulate(&phase, &rays, &proj, FringeOrientation::Vertical);
            let mut worst = 0f64;
            for (i, t) in truth.iter().enumerate() {
                let p = pts.get(i).expect("every pixel triangulates");
                worst = worst.max((p - t).norm());
            }
            // f32 storage of the coordinate (~3e-5 px) maps to well under a micrometre.
            assert!(
                worst < 1e-3,
                "worst error {worst} mm (distortion {pdist:?})"
            );
        }
    }
}
