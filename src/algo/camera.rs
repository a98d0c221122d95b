//! The pinhole model with Brown–Conrady lens distortion, shared by cameras and the projector.
//!
//! Conventions (OpenCV's): a world point `X` maps to camera coordinates `Xc = R·X + t`
//! (millimetres); the camera looks along +Zc, image x to the right, y down; pixel centres sit at
//! integer coordinates. Distortion acts on normalised coordinates `(x, y) = (Xc/Zc, Yc/Zc)` with
//! radial `k1, k2, k3` and tangential `p1, p2` terms, and optionally OpenCV's rational radial
//! denominator `k4, k5, k6` (its 8-coefficient model).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Brown–Conrady distortion coefficients, in OpenCV's order `k1, k2, p1, p2, k3[, k4, k5, k6]`.
/// The rational terms are written only when nonzero, so five-term files stay as they were.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k4: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k5: f64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub k6: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Distortion {
    pub fn is_zero(&self) -> bool {
        *self == Distortion::default()
    }

    /// Maps undistorted normalised coordinates to distorted ones.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let mut radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // Without rational terms the denominator is exactly 1 for every finite r² and the
        // division changes nothing: skipped (the five-term model of most calibrations; the
        // merge projects every point into every other camera).
        if self.k4 != 0.0 || self.k5 != 0.0 || self.k6 != 0.0 || !r2.is_finite() {
            radial /= 1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6));
        }
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// [`Distortion::apply`]'s Jacobian at `(x, y)`: `[[∂xd/∂x, ∂xd/∂y], [∂yd/∂x, ∂yd/∂y]]`.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let r2 = x * x + y * y;
        // radial = num / den in r²; its derivative in r² by the quotient rule.
        let num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let dnum = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let (radial, dradial) = if self.k4 != 0.0 || self.k5 != 0.0 || self.k6 != 0.0 {
            let den = 1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6));
            let dden = self.k4 + r2 * (2.0 * self.k5 + 3.0 * r2 * self.k6);
            (num / den, (dnum * den - num * dden) / (den * den))
        } else {
            (num, dnum) // the denominator is 1: no division (as in `apply`)
        };
        let (p1, p2) = (self.p1, self.p2);
        // ∂r²/∂x = 2x, ∂r²/∂y = 2y; the mixed terms are equal.
        let mixed = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y;
        [
            [
                radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x,
                mixed,
            ],
            [
                mixed,
                radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x,
            ],
        ]
    }

    /// Inverts [`Distortion::apply`] by Newton's method on the 2×2 system with the analytic
    /// Jacobian (to a residual below 1e-15 in a few steps for the mild distortion of
    /// machine-vision lenses), starting from the distorted point itself.
    pub fn remove(&self, xd: f64, yd: f64) -> (f64, f64) {
        self.remove_from(xd, yd, (xd, yd))
    }

    /// [`Distortion::remove`] from a starting guess (a neighbouring pixel's answer shifted by
    /// the step between them needs about one step fewer); a guess that is not finite is
    /// replaced by the distorted point.
    pub fn remove_from(&self, xd: f64, yd: f64, start: (f64, f64)) -> (f64, f64) {
        if self.is_zero() {
            return (xd, yd);
        }
        let (mut x, mut y) = if start.0.is_finite() && start.1.is_finite() {
            start
        } else {
            (xd, yd)
        };
        for _ in 0..20 {
            let (fx, fy) = self.apply(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-15 && ey.abs() < 1e-15 {
                break;
            }
            let [[j00, j01], [j10, j11]] = self.jacobian(x, y);
            let det = j00 * j11 - j01 * j10;
            if det.abs() < 1e-12 || det.is_nan() {
                break;
            }
            let inv = 1.0 / det;
            x -= (j11 * ex - j01 * ey) * inv;
            y -= (-j10 * ex + j00 * ey) * inv;
        }
        (x, y)
    }
}

/// A calibrated pinhole device: intrinsics, distortion and pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Pinhole {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
    /// World → device rotation.
    pub rotation: Matrix3<f64>,
    /// World → device translation, mm.
    pub translation_mm: Vector3<f64>,
}

/// Why a calibration cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrationError {
    #[error("{field}: {why}")]
    Invalid { field: &'static str, why: String },
}

fn invalid(field: &'static str, why: impl Into<String>) -> CalibrationError {
    CalibrationError::Invalid {
        field,
        why: why.into(),
    }
}

impl Pinhole {
    /// Builds a pose that sits at `position_mm` and looks at `target_mm`, with `up` pointing up
    /// in the image (image y runs opposite to `up`).
    pub fn look_at(
        position_mm: Vector3<f64>,
        target_mm: Vector3<f64>,
        up: Vector3<f64>,
    ) -> Option<(Matrix3<f64>, Vector3<f64>)> {
        let z = (target_mm - position_mm).try_normalize(1e-12)?;
        let y = (-(up - z * up.dot(&z))).try_normalize(1e-9)?;
        let x = y.cross(&z);
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        Some((r, -(r * position_mm)))
    }

    /// Checks what a decoder relies on: positive size, finite invertible intrinsics, and a proper
    /// rotation. Names the offending field.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        crate::limits::check_image_size(self.width as u64, self.height as u64)
            .map_err(|why| invalid("width/height", why))?;
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !v.is_finite() || v.abs() < 1e-9 {
                let why = format!("{v} makes the camera matrix non-invertible");
                return Err(invalid(if name == "fx" { "fx" } else { "fy" }, why));
            }
        }
        if !self.cx.is_finite() || !self.cy.is_finite() {
            return Err(invalid("cx/cy", "must be finite"));
        }
        let d = self.distortion;
        if ![d.k1, d.k2, d.k3, d.p1, d.p2].iter().all(|v| v.is_finite()) {
            return Err(invalid("distortion", "coefficients must be finite"));
        }
        if !self.translation_mm.iter().all(|v| v.is_finite()) {
            return Err(invalid("translation_mm", "must be finite"));
        }
        let r = &self.rotation;
        let det = r.determinant();
        if !det.is_finite() || det.abs() < 1e-9 {
            return Err(invalid(
                "rotation",
                format!("matrix is singular (det = {det:.3e}), not invertible"),
            ));
        }
        let ortho = (r.transpose() * r - Matrix3::identity()).norm();
        if ortho > 1e-6 || det < 0.0 {
            return Err(invalid(
                "rotation",
                format!("not a rotation (|RᵀR − I| = {ortho:.2e}, det = {det:.6})"),
            ));
        }
        Ok(())
    }

    /// Centre of projection in the world frame, mm.
    pub fn centre_mm(&self) -> Vector3<f64> {
        -(self.rotation.transpose() * self.translation_mm)
    }

    /// World point to device coordinates.
    pub fn to_device(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation_mm
    }

    /// Projects a world point to (distorted) pixel coordinates; `None` behind the device.
    pub fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        let c = self.to_device(p);
        if c.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distortion.apply(c.x / c.z, c.y / c.z);
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }

    /// Unit ray direction in the world frame through pixel `(col, row)`, lens distortion removed.
    pub fn pixel_ray(&self, col: f64, row: f64) -> Vector3<f64> {
        let (x, y) = self
            .distortion
            .remove((col - self.cx) / self.fx, (row - self.cy) / self.fy);
        self.undistorted_ray(x, y)
    }

    /// Unit ray direction in the world frame through undistorted normalised coordinates.
    fn undistorted_ray(&self, x: f64, y: f64) -> Vector3<f64> {
        (self.rotation.transpose() * Vector3::new(x, y, 1.0)).normalize()
    }
}

/// Every pixel's undistorted viewing ray, computed once per calibration and reused for every frame.
#[derive(Clone, Debug)]
pub struct RayTable {
    pub width: u32,
    pub height: u32,
    pub origin_mm: Vector3<f64>,
    /// Row-major unit directions in the world frame.
    pub dirs: Vec<[f32; 3]>,
}

impl RayTable {
    pub fn new(cam: &Pinhole) -> RayTable {
        use rayon::prelude::*;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut dirs = vec![[0f32; 3]; w * h];
        dirs.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(row, out)| {
                // Along a row, each pixel's inversion starts from its left neighbour's answer
                // shifted by the step between them ([`Pinhole::pixel_ray`]'s rays, to the Newton
                // tolerance: a step fewer a pixel).
                let yd = (row as f64 - cam.cy) / cam.fy;
                let (mut last_xd, mut last) = (f64::NAN, (f64::NAN, f64::NAN));
                for (col, d) in out.iter_mut().enumerate() {
                    let xd = (col as f64 - cam.cx) / cam.fx;
                    let (x, y) =
                        cam.distortion
                            .remove_from(xd, yd, (last.0 + (xd - last_xd), last.1));
                    (last_xd, last) = (xd, (x, y));
                    let r = cam.undistorted_ray(x, y);
                    *d = [r.x as f32, r.y as f32, r.z as f32];
                }
            });
        RayTable {
            width: cam.width,
            height: cam.height,
            origin_mm: cam.centre_mm(),
            dirs,
        }
    }

    pub fn dir(&self, index: usize) -> Vector3<f64> {
        let d = self.dirs[index];
        Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Pinhole {
        let (rotation, translation_mm) = Pinhole::look_at(
            Vector3::new(30.0, 10.0, 100.0),
            Vector3::zeros(),
            Vector3::new(-1.0, 0.0, 0.0),
        )
        .unwrap();
        Pinhole {
            width: 640,
            height: 480,
            fx: 2000.0,
            fy: 2001.0,
            cx: 319.5,
            cy: 239.5,
            distortion: Distortion {
                k1: -0.12,
                k2: 0.05,
                p1: 0.001,
                p2: -0.0007,
                k3: 0.0,
                ..Default::default()
            },
            rotation,
            translation_mm,
        }
    }

    /// The analytic Jacobian equals central differences, with every term of the model (the
    /// rational denominator included).
    #[test]
    fn distortion_jacobian_equals_central_differences() {
        let d = Distortion {
            k1: -0.12,
            k2: 0.05,
            p1: 0.001,
            p2: -0.0007,
            k3: 0.02,
            k4: 0.03,
            k5: -0.01,
            k6: 0.004,
        };
        let h = 1e-6;
        for &(x, y) in &[
            (0.0, 0.0),
            (0.1, -0.05),
            (-0.16, 0.12),
            (0.2, 0.2),
            (-0.3, -0.25),
        ] {
            let j = d.jacobian(x, y);
            let ((ax, ay), (bx, by)) = (d.apply(x + h, y), d.apply(x - h, y));
            let ((cx, cy), (ex, ey)) = (d.apply(x, y + h), d.apply(x, y - h));
            let num = [
                [(ax - bx) / (2.0 * h), (cx - ex) / (2.0 * h)],
                [(ay - by) / (2.0 * h), (cy - ey) / (2.0 * h)],
            ];
            for (r, c) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                assert!(
                    (j[r][c] - num[r][c]).abs() < 1e-8,
                    "({x},{y}) [{r}][{c}]: {} vs {}",
                    j[r][c],
                    num[r][c]
                );
            }
        }
    }

    /// The ray table's rays (each row's inversions warm-started) are [`Pinhole::pixel_ray`]'s,
    /// and project back onto their pixels.
    #[test]
    fn ray_table_equals_pixel_rays() {
        let c = cam();
        let t = RayTable::new(&c);
        for (col, row) in [
            (0u32, 0u32),
            (1, 0),
            (319, 239),
            (639, 0),
            (600, 17),
            (5, 470),
            (639, 479),
        ] {
            let d = t.dir((row * c.width + col) as usize);
            let r = c.pixel_ray(col as f64, row as f64);
            assert!((d - r).norm() < 3e-7, "({col},{row}): {d:?} vs {r:?}");
            let [u, v] = c.project(&(c.centre_mm() + r * 97.0)).unwrap();
            assert!((u - col as f64).abs() < 1e-6 && (v - row as f64).abs() < 1e-6);
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        let rational = Distortion {
            k3: 0.02,
            k4: 0.03,
            k5: -0.01,
            k6: 0.004,
            ..cam().distortion
        };
        for d in [cam().distortion, rational] {
            for &(x, y) in &[(0.0, 0.0), (0.1, -0.05), (-0.16, 0.12), (0.2, 0.2)] {
                let (xd, yd) = d.apply(x, y);
                let (ux, uy) = d.remove(xd, yd);
                assert!(
                    (ux - x).abs() < 1e-12 && (uy - y).abs() < 1e-12,
                    "{d:?}: {x},{y} -> {ux},{uy}"
                );
                // From a poor start, and from none (NaN: the distorted point instead).
                for start in [(x + 0.01, y - 0.01), (f64::NAN, 0.0)] {
                    let (vx, vy) = d.remove_from(xd, yd, start);
                    assert!(
                        (vx - x).abs() < 1e-12 && (vy - y).abs() < 1e-12,
                        "{start:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn ray_through_pixel_projects_back_to_it() {
        let c = cam();
        c.validate().unwrap();
        for &(col, row) in &[(0.0, 0.0), (319.5, 239.5), (600.2, 17.9), (5.0, 470.0)] {
            let p = c.centre_mm() + c.pixel_ray(col, row) * 97.0;
            let [u, v] = c.project(&p).unwrap();
            assert!(
                (u - col).abs() < 1e-6 && (v - row).abs() < 1e-6,
                "({col},{row}) -> ({u},{v})"
            );
        }
    }

    #[test]
    fn look_at_centres_the_target() {
        let c = cam();
        let [u, v] = c.project(&Vector3::zeros()).unwrap();
        assert!((u - c.cx).abs() < 1e-9 && (v - c.cy).abs() < 1e-9);
        assert!((c.centre_mm() - Vector3::new(30.0, 10.0, 100.0)).norm() < 1e-9);
    }

    #[test]
    fn singular_rotation_is_rejected_by_name() {
        let mut c = cam();
        c.rotation = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0);
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.starts_with("rotation") && e.contains("not invertible"),
            "{e}"
        );
        let mut c = cam();
        c.fx = 0.0;
        assert!(c.validate().unwrap_err().to_string().starts_with("fx"));
    }
}
