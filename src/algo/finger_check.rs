//! Is this cloud a finger? A cheap check before the unwrap, whose cost should be bounded by a
//! finger's size, never by a stray object's.
//!
//! The cloud's principal axes (PCA) give its extent and the finger axis (the longest); the points
//! projected onto the plane across that axis are fitted with a circle (Kåsa's algebraic fit), which
//! gives the cross-section radius, how well a round cross-section explains them (the median
//! absolute radial residual, robust to the tip cap) and the angle the points cover around the
//! axis. A finger seen by a scanner's cameras is elongated or at least round in cross-section,
//! 3–14 mm in radius, covering ≥ 90° of its circumference; a flat plate fits a circle of huge
//! radius or covers a few degrees, a sphere's cap projects to a filled half-disk with a large
//! residual, and a 200 mm object is too long. Everything is O(n) with a 3 × 3 eigenproblem.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Limits of what counts as a finger (config `[finger]`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FingerParams {
    /// Run the check before the unwrap.
    pub check: bool,
    /// Fewest points.
    pub min_points: usize,
    /// Longest principal extent, mm.
    pub max_extent_mm: f64,
    /// Cross-section radius range, mm.
    pub min_radius_mm: f64,
    pub max_radius_mm: f64,
    /// Largest median |radial residual| of the cross-section circle, as a fraction of its radius.
    pub max_residual_ratio: f64,
    /// Smallest angle the points cover around the axis, degrees.
    pub min_coverage_deg: f64,
}

impl Default for FingerParams {
    fn default() -> Self {
        FingerParams {
            check: true,
            min_points: 2000,
            max_extent_mm: 80.0,
            min_radius_mm: 3.0,
            max_radius_mm: 14.0,
            max_residual_ratio: 0.12,
            min_coverage_deg: 90.0,
        }
    }
}

impl FingerParams {
    /// Checks every field against its documented bound; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=100_000_000).contains(&self.min_points) {
            return Err(format!(
                "min_points: must be in [1, 1e8], not {}",
                self.min_points
            ));
        }
        for (k, v, lo, hi) in [
            ("max_extent_mm", self.max_extent_mm, 1.0, 1000.0),
            ("min_radius_mm", self.min_radius_mm, 0.0, 100.0),
            ("max_radius_mm", self.max_radius_mm, 0.1, 100.0),
            ("max_residual_ratio", self.max_residual_ratio, 0.0, 1.0),
            ("min_coverage_deg", self.min_coverage_deg, 0.0, 360.0),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!("{k}: must be in [{lo}, {hi}], not {v}"));
            }
        }
        if self.min_radius_mm >= self.max_radius_mm {
            return Err(format!(
                "min_radius_mm: must be below max_radius_mm ({} ≥ {})",
                self.min_radius_mm, self.max_radius_mm
            ));
        }
        Ok(())
    }
}

/// What the check measured, and its verdict.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FingerCheck {
    pub is_finger: bool,
    /// Why not, naming the measurement and the config key.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub points: usize,
    /// Extents along the principal axes, longest first, mm.
    pub extent_mm: [f64; 3],
    /// Unit finger axis (longest principal axis), world.
    pub axis: [f64; 3],
    pub radius_mm: f64,
    /// Median |radial residual| / radius.
    pub residual_ratio: f64,
    pub coverage_deg: f64,
}

/// Measures `points` (mm) and decides whether they are a finger under `p`.
pub fn check_finger(points: &[[f32; 3]], p: &FingerParams) -> FingerCheck {
    let n = points.len();
    let mut out = FingerCheck {
        is_finger: false,
        reason: None,
        points: n,
        extent_mm: [0.0; 3],
        axis: [0.0; 3],
        radius_mm: f64::NAN,
        residual_ratio: f64::NAN,
        coverage_deg: 0.0,
    };
    if n < p.min_points.max(3) {
        out.reason = Some(format!(
            "{n} points, fewer than finger.min_points = {}",
            p.min_points
        ));
        return out;
    }
    let v = |q: &[f32; 3]| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    let mean = points.iter().map(v).sum::<Vector3<f64>>() / n as f64;
    let cov = points.iter().fold(Matrix3::zeros(), |acc, q| {
        let d = v(q) - mean;
        acc + d * d.transpose()
    }) / n as f64;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axes: Vec<Vector3<f64>> = order
        .iter()
        .map(|&k| eig.eigenvectors.column(k).into())
        .collect();
    // The extent along each axis, in parallel: least and greatest values are the same in any
    // order (a tie of −0 and +0 may keep either, and the difference is the same).
    let far = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let (lo, hi) = points
        .par_iter()
        .fold(
            || far,
            |(mut lo, mut hi), q| {
                let d = v(q) - mean;
                for k in 0..3 {
                    let x = d.dot(&axes[k]);
                    lo[k] = lo[k].min(x);
                    hi[k] = hi[k].max(x);
                }
                (lo, hi)
            },
        )
        .reduce(
            || far,
            |(a_lo, a_hi), (b_lo, b_hi)| {
                (
                    [0, 1, 2].map(|k| a_lo[k].min(b_lo[k])),
                    [0, 1, 2].map(|k| a_hi[k].max(b_hi[k])),
                )
            },
        );
    out.extent_mm = [0, 1, 2].map(|k| hi[k] - lo[k]);
    out.axis = [axes[0].x, axes[0].y, axes[0].z];
    if out.extent_mm[0] > p.max_extent_mm {
        out.reason = Some(format!(
            "{:.0} mm long, more than finger.max_extent_mm = {}",
            out.extent_mm[0], p.max_extent_mm
        ));
        return out;
    }
    // Kåsa fit in the cross-section plane: x² + y² + D·x + E·y + F = 0, least squares.
    // The per-point maps run in parallel (the sums stay serial, in point order: the same
    // figures bit for bit as one thread's).
    let xy: Vec<(f64, f64)> = points
        .par_iter()
        .map(|q| {
            let d = v(q) - mean;
            (d.dot(&axes[1]), d.dot(&axes[2]))
        })
        .collect();
    let (mut a, mut b) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
    for &(x, y) in &xy {
        let row = Vector3::new(x, y, 1.0);
        a += row * row.transpose();
        b += row * -(x * x + y * y);
    }
    let Some(sol) = a.lu().solve(&b) else {
        out.reason = Some("the cross-section is degenerate (all points on a line)".into());
        return out;
    };
    let (cx, cy) = (-sol.x / 2.0, -sol.y / 2.0);
    let r2 = cx * cx + cy * cy - sol.z;
    if !(r2.is_finite() && r2 > 0.0) {
        out.reason = Some("no circle fits the cross-section".into());
        return out;
    }
    let r = r2.sqrt();
    out.radius_mm = r;
    let mut res: Vec<f64> = xy
        .par_iter()
        .map(|&(x, y)| ((x - cx).hypot(y - cy) - r).abs())
        .collect();
    let mid = res.len() / 2;
    // The median (a serial selection) beside the coverage bins (parallel): independent.
    let (median, bins) = rayon::join(
        || *res.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1,
        || coverage_bins(&xy, cx, cy),
    );
    out.residual_ratio = median / r;
    out.coverage_deg = bins.iter().filter(|&&b| b).count() as f64 * 5.0;
    out.reason = if r < p.min_radius_mm || r > p.max_radius_mm {
        Some(format!(
            "cross-section radius {r:.1} mm, outside finger.min_radius_mm..max_radius_mm = {}..{}",
            p.min_radius_mm, p.max_radius_mm
        ))
    } else if out.residual_ratio > p.max_residual_ratio {
        Some(format!(
            "the cross-section is not round: median residual {:.2} of the radius, more than \
             finger.max_residual_ratio = {}",
            out.residual_ratio, p.max_residual_ratio
        ))
    } else if out.coverage_deg < p.min_coverage_deg {
        Some(format!(
            "the points cover {:.0}° around the axis, less than finger.min_coverage_deg = {}",
            out.coverage_deg, p.min_coverage_deg
        ))
    } else {
        None
    };
    out.is_finger = out.reason.is_none();
    out
}

/// Bins of the angle around (cx, cy), 5° each, that hold a point: bin ⌊(atan2(y − cy, x − cx) +
/// π) / 2π · 72⌋ (capped at 71). Neighbouring points mostly share a bin, so a point strictly
/// inside its predecessor's bin — by a margin (1e-9 of its distance) far above the rounding
/// of `atan2` and of the bin's edges — is known to fall there without the `atan2`; every other
/// point takes the formula. The same bins as the formula for every point (test).
fn coverage_bins(xy: &[(f64, f64)], cx: f64, cy: f64) -> [bool; 72] {
    use std::f64::consts::{PI, TAU};
    let bin = |dx: f64, dy: f64| {
        let t = dy.atan2(dx) + PI;
        ((t / TAU * 72.0) as usize).min(71)
    };
    // Bin k's edges as directions: the angles −π + k·5° and −π + (k + 1)·5°.
    let edge: Vec<(f64, f64)> = (0..=72)
        .map(|k| {
            let a = -PI + k as f64 * TAU / 72.0;
            (a.cos(), a.sin())
        })
        .collect();
    let inside = |k: usize, dx: f64, dy: f64| {
        let m = 1e-9 * (dx.abs() + dy.abs());
        let ((ax, ay), (bx, by)) = (edge[k], edge[k + 1]);
        ax * dy - ay * dx > m && dx * by - dy * bx > m
    };
    xy.par_chunks(4096)
        .fold(
            || [false; 72],
            |mut bins, chunk| {
                let mut last: Option<usize> = None;
                for &(x, y) in chunk {
                    let (dx, dy) = (x - cx, y - cy);
                    if last.is_some_and(|k| inside(k, dx, dy)) {
                        continue;
                    }
                    let k = bin(dx, dy);
                    bins[k] = true;
                    last = Some(k);
                }
                bins
            },
        )
        .reduce(
            || [false; 72],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x |= y;
                }
                a
            },
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The visible half of an elliptic cylinder with a cap: a finger.
    fn finger_cloud() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..200 {
            let y = -30.0 + 38.0 * i as f64 / 199.0;
            let scale = if y > 0.0 {
                (1.0 - (y / 8.0).powi(2)).max(0.0).sqrt()
            } else {
                1.0
            };
            for j in 0..60 {
                let t = std::f64::consts::PI * (0.1 + 0.8 * j as f64 / 59.0);
                pts.push([
                    (8.0 * scale * t.cos()) as f32,
                    y as f32,
                    (6.5 * scale * t.sin()) as f32,
                ]);
            }
        }
        pts
    }

    #[test]
    fn a_finger_passes() {
        let c = check_finger(&finger_cloud(), &FingerParams::default());
        assert!(c.is_finger, "{c:#?}");
        assert!(c.axis[1].abs() > 0.99, "{c:#?}");
        assert!(c.radius_mm > 6.0 && c.radius_mm < 9.0, "{c:#?}");
    }

    #[test]
    fn a_sphere_a_plate_and_a_long_object_are_refused() {
        let p = FingerParams::default();
        // The cap of a 10 mm sphere facing +Z.
        let sphere = crate::algo::test_shapes::fibonacci_sphere(20_000, 10.0)
            .into_iter()
            .filter(|q| q[2] > 0.0)
            .collect::<Vec<_>>();
        let c = check_finger(&sphere, &p);
        assert!(!c.is_finger, "{c:#?}");
        assert!(c.reason.as_ref().unwrap().contains("finger."), "{c:#?}");
        let plate: Vec<[f32; 3]> = (0..10_000)
            .map(|i| {
                [
                    (i % 100) as f32 * 0.3,
                    (i / 100) as f32 * 0.3,
                    0.01 * (i % 7) as f32,
                ]
            })
            .collect();
        let c = check_finger(&plate, &p);
        assert!(!c.is_finger, "{c:#?}");
        let long: Vec<[f32; 3]> = finger_cloud()
            .into_iter()
            .map(|q| [q[0], q[1] * 5.0, q[2]])
            .collect();
        let c = check_finger(&long, &p);
        assert!(
            c.reason.as_ref().unwrap().contains("max_extent_mm"),
            "{c:#?}"
        );
    }

    /// The shortcut bins are the formula's for every point: a finger's cross-section in
    /// camera order, points on the bins' edges (±0 on the −x axis included), a cloud in random
    /// order and NaN.
    #[test]
    fn coverage_bins_equal_the_formula_for_every_point() {
        use std::f64::consts::{PI, TAU};
        let formula = |xy: &[(f64, f64)], cx: f64, cy: f64| {
            let mut bins = [false; 72];
            for &(x, y) in xy {
                let t = (y - cy).atan2(x - cx) + PI;
                bins[((t / TAU * 72.0) as usize).min(71)] = true;
            }
            bins
        };
        let section: Vec<(f64, f64)> = finger_cloud()
            .iter()
            .map(|q| (q[0] as f64, q[2] as f64))
            .collect();
        let edges: Vec<(f64, f64)> = (0..=72)
            .flat_map(|k| {
                let a = -PI + k as f64 * TAU / 72.0;
                [(a.cos(), a.sin()), (a.cos() * 3.0, a.sin() * 3.0 + 1e-17)]
            })
            .chain([(-1.0, 0.0), (-1.0, -0.0), (0.0, 0.0), (f64::NAN, 1.0)])
            .collect();
        let mut s = 12345u64;
        let random: Vec<(f64, f64)> = (0..50_000)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let a = (s >> 11) as f64 / (1u64 << 53) as f64 * TAU;
                (a.cos() * 7.0, a.sin() * 7.0)
            })
            .collect();
        for (name, xy, c) in [
            ("section", &section, (0.0, 0.0)),
            ("section, off centre", &section, (0.3, -6.0)),
            ("edges", &edges, (0.0, 0.0)),
            ("random", &random, (0.0, 0.0)),
        ] {
            assert_eq!(coverage_bins(xy, c.0, c.1), formula(xy, c.0, c.1), "{name}");
        }
        // Not all bins in the section: the comparison is not of two full sets.
        assert!(formula(&section, 0.3, -6.0).iter().any(|b| !b));
    }
}
