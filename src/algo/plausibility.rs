//! Plausibility of a decoded capture: are its points where the rig can measure at all?
//!
//! A wrong setup decodes cleanly and triangulates nonsense: a flipped `shift_sign` mirrors every
//! decoded coordinate (`c → E − c`, the coarse/fine orders stay consistent for integer frequency
//! ratios), a wrong `orientation` reads a column as a row; either puts the points tens of mm to
//! metres from where the cameras look. The check counts the points inside the *working volume*,
//! a sphere where the devices' optical axes converge (by default: the least-squares point closest
//! to every optical axis, with the largest camera field of view there as radius: the half
//! diagonal of its image at that distance); when too few are inside,
//! the caller tries the alternative schedules and names the key that explains the data.

use crate::types::RigCalibration;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// `[checks]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckParams {
    /// Working volume radius, mm; 0 derives centre and radius from the calibration.
    pub volume_radius_mm: f64,
    /// Working volume centre, world mm (used when `volume_radius_mm` > 0).
    pub volume_centre_mm: [f64; 3],
    /// A capture with fewer of its points inside the volume is refused; the points outside of
    /// an accepted capture are dropped (and counted).
    pub min_inside_fraction: f64,
}

impl Default for CheckParams {
    fn default() -> Self {
        CheckParams {
            volume_radius_mm: 0.0,
            volume_centre_mm: [0.0; 3],
            min_inside_fraction: 0.5,
        }
    }
}

impl CheckParams {
    /// Checks every field against its documented bound; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.volume_radius_mm.is_finite() && (0.0..=10_000.0).contains(&self.volume_radius_mm))
        {
            return Err(format!(
                "volume_radius_mm: must be in [0, 10000], not {}",
                self.volume_radius_mm
            ));
        }
        if !self
            .volume_centre_mm
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 10_000.0)
        {
            return Err("volume_centre_mm: each coordinate must be within ±10000 mm".into());
        }
        if !(0.0..=1.0).contains(&self.min_inside_fraction) {
            return Err(format!(
                "min_inside_fraction: must be in [0, 1], not {}",
                self.min_inside_fraction
            ));
        }
        Ok(())
    }

    /// The working volume: configured, or derived from the calibration.
    pub fn volume(&self, cal: &RigCalibration) -> Option<WorkingVolume> {
        if self.volume_radius_mm > 0.0 {
            return Some(WorkingVolume {
                centre_mm: self.volume_centre_mm,
                radius_mm: self.volume_radius_mm,
            });
        }
        WorkingVolume::from_calibration(cal)
    }
}

/// A sphere, world mm.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct WorkingVolume {
    pub centre_mm: [f64; 3],
    pub radius_mm: f64,
}

impl WorkingVolume {
    /// The point closest (least squares) to every device's optical axis, and the largest
    /// camera's field of view there (half its image diagonal at that distance); None when the
    /// axes are (near) parallel. A single camera's axis and the projector's suffice.
    pub fn from_calibration(cal: &RigCalibration) -> Option<WorkingVolume> {
        let devices = std::iter::once(&cal.projector).chain(&cal.cameras);
        let (mut a, mut b) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
        let mut centres = Vec::new();
        for d in devices {
            let c = d.model.centre_mm();
            // The optical axis is the device's +Z, in world: the third row of R.
            let r = &d.model.rotation;
            let dir = Vector3::new(r[(2, 0)], r[(2, 1)], r[(2, 2)]).normalize();
            let m = Matrix3::identity() - dir * dir.transpose();
            a += m;
            b += m * c;
            centres.push(c);
        }
        let _ = centres;
        if a.determinant().abs() < 1e-9 {
            return None;
        }
        let p = a.try_inverse()? * b;
        let radius = cal
            .cameras
            .iter()
            .map(|c| {
                let m = &c.model;
                let half_diag_px = 0.5 * (m.width as f64).hypot(m.height as f64);
                half_diag_px / m.fx.min(m.fy) * m.to_device(&p).z.abs()
            })
            .fold(0.0, f64::max);
        (p.iter().all(|v| v.is_finite()) && radius > 0.0).then_some(WorkingVolume {
            centre_mm: [p.x, p.y, p.z],
            radius_mm: radius,
        })
    }

    pub fn contains(&self, p: &[f32; 3]) -> bool {
        let d2: f64 = (0..3)
            .map(|k| (p[k] as f64 - self.centre_mm[k]).powi(2))
            .sum();
        d2 <= self.radius_mm * self.radius_mm
    }

    /// (inside, valid) over a camera's grid points.
    pub fn count(&self, points: &[[f32; 3]]) -> (usize, usize) {
        use rayon::prelude::*;
        points
            .par_iter()
            .filter(|p| p[0].is_finite())
            .fold(
                || (0, 0),
                |(i, n), p| (i + self.contains(p) as usize, n + 1),
            )
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::camera::Pinhole;
    use crate::types::Device;

    fn device(pos: Vector3<f64>) -> Device {
        let (rotation, translation_mm) = Pinhole::look_at(
            pos,
            Vector3::new(1.0, 2.0, 3.0),
            Vector3::new(0.0, 1.0, 0.0),
        )
        .unwrap();
        Device {
            id: "d".into(),
            model: Pinhole {
                width: 100,
                height: 100,
                fx: 100.0,
                fy: 100.0,
                cx: 49.5,
                cy: 49.5,
                distortion: Default::default(),
                rotation,
                translation_mm,
            },
        }
    }

    /// Devices looking at (1, 2, 3) from 100 mm: the volume is centred there, its radius the
    /// cameras' half diagonal (70.7 px at f = 100 px: 0.707 rad) at 100 mm.
    #[test]
    fn volume_from_converging_axes() {
        let at = Vector3::new(1.0, 2.0, 3.0);
        let cal = RigCalibration {
            projector: device(at + Vector3::new(0.0, 60.0, 80.0)),
            cameras: vec![
                device(at + Vector3::new(-60.0, 0.0, 80.0)),
                device(at + Vector3::new(60.0, 0.0, 80.0)),
            ],
        };
        let v = WorkingVolume::from_calibration(&cal).unwrap();
        for k in 0..3 {
            assert!((v.centre_mm[k] - at[k]).abs() < 1e-9, "{v:?}");
        }
        let r = 0.5 * 100f64.hypot(100.0) / 100.0 * 100.0;
        assert!((v.radius_mm - r).abs() < 1e-9, "{v:?}");
        assert!(v.contains(&[1.0, 2.0, 3.0 + 70.0]) && !v.contains(&[1.0, 2.0, 3.0 + 71.0]));
    }
}
