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

/// Per-camera state for triangulating against one projector, built once per calibration.
///
/// For a pixel with undistorted ray `o + λd`, the stripe plane of projector coordinate `c` is
/// `(P_axis − a·P_z)·X = 0` in projector coordinates, with `a = (c − c₀)/f`; so
/// `λ = −(p_axis − a·p_z) / (q_axis − a·q_z)`, where `p = R_p·o + t_p` is shared by every pixel
/// and `q = R_p·d` is tabulated per pixel here. Triangulating a pixel is then a handful of
/// multiply-adds and one division, in a loop the compiler vectorises.
pub struct Triangulator {
    rays: RayTable,
    projector: Pinhole,
    orientation: FringeOrientation,
    /// (q_axis, q_z) per pixel.
    q: Vec<[f64; 2]>,
    p_axis: f64,
    p_z: f64,
    c0: f64,
    inv_f: f64,
}

impl Triangulator {
    pub fn new(
        rays: RayTable,
        projector: &Pinhole,
        orientation: FringeOrientation,
    ) -> Triangulator {
        let p = projector.to_device(&rays.origin_mm);
        let (axis, c0, f) = match orientation {
            FringeOrientation::Vertical => (0, projector.cx, projector.fx),
            FringeOrientation::Horizontal => (1, projector.cy, projector.fy),
        };
        let q = rays
            .dirs
            .par_iter()
            .map(|d| {
                let q = projector.rotation * Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
                [q[axis], q.z]
            })
            .collect();
        Triangulator {
            p_axis: p[axis],
            p_z: p.z,
            c0,
            inv_f: 1.0 / f,
            rays,
            projector: projector.clone(),
            orientation,
            q,
        }
    }

    pub fn rays(&self) -> &RayTable {
        &self.rays
    }

    /// Triangulates every decoded pixel of `phase`.
    pub fn triangulate(&self, phase: &PhaseMap) -> CameraPoints {
        let w = phase.width as usize;
        let mut points = vec![[f32::NAN; 3]; phase.coord.len()];
        let o = self.rays.origin_mm;
        let exact = self.projector.distortion.is_zero();
        let po = self.projector.to_device(&o);
        points.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
            let span = row * w..(row + 1) * w;
            let (coord, q, dirs) = (
                &phase.coord[span.clone()],
                &self.q[span.clone()],
                &self.rays.dirs[span],
            );
            for (((p, &c), q), d) in out.iter_mut().zip(coord).zip(q).zip(dirs) {
                let a = (c as f64 - self.c0) * self.inv_f;
                let den = q[0] - a * q[1];
                let lambda = -(self.p_axis - a * self.p_z) / den;
                let ok = c.is_finite() && den.abs() > 1e-6 && lambda > 0.0;
                let x = o.x + lambda * d[0] as f64;
                let y = o.y + lambda * d[1] as f64;
                let z = o.z + lambda * d[2] as f64;
                *p = if ok {
                    [x as f32, y as f32, z as f32]
                } else {
                    [f32::NAN; 3]
                };
            }
            if !exact {
                for (col, p) in out.iter_mut().enumerate() {
                    let i = row * w + col;
                    let c = phase.coord[i];
                    if !c.is_finite() {
                        continue;
                    }
                    let d = self.rays.dir(i);
                    *p = match intersect(&self.projector, self.orientation, &po, &o, &d, c as f64) {
                        Some(l) => {
                            let x = o + d * l;
                            [x.x as f32, x.y as f32, x.z as f32]
                        }
                        None => [f32::NAN; 3],
                    };
                }
            }
        });
        CameraPoints {
            width: phase.width,
            height: phase.height,
            points,
        }
    }
}

/// One-off triangulation (builds a [`Triangulator`] for a single map).
pub fn triangulate(
    phase: &PhaseMap,
    rays: &RayTable,
    projector: &Pinhole,
    orientation: FringeOrientation,
) -> CameraPoints {
    Triangulator::new(rays.clone(), projector, orientation).triangulate(phase)
}

/// Ray parameter (mm from the camera centre) where the ray meets projector coordinate `c`
/// through a distorted projector: the plane solution refined by Newton's method.
#[inline]
fn intersect(
    projector: &Pinhole,
    orientation: FringeOrientation,
    po: &Vector3<f64>,
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    c: f64,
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
    {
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
                stats: Default::default(),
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
