//! Curvature by a least-squares quadric in each point's local frame (thesis §3.3, corrected).
//!
//! In the frame (x, y along two tangents, z along the outward normal) the neighbourhood is fitted
//! with `z = a x² + b xy + c y² + d x + e y + f`. The linear and constant terms (which the thesis
//! leaves out) absorb an imperfect normal and noise at the centre point. At the origin the first
//! fundamental form is `I = [[1 + d², de], [de, 1 + e²]]` and the second
//! `II = [[2a, b], [b, 2c]] / √(1 + d² + e²)` — the thesis writes `[[a, b], [b, c]]`, which halves
//! every curvature — and the shape operator is `W = I⁻¹·II`. Its eigenvalues are the principal
//! curvatures. Sign convention: positive where the surface bends away from its outward normal
//! (convex: a ridge crest, or a sphere seen from outside, has H = +1/r); the thesis's "H < 0 is a
//! ridge" is the same surface with the opposite sign.

use super::error::AlgoError;
use super::knn::Neighbours;
use nalgebra::{Matrix2, Matrix6, Vector2, Vector3, Vector6};
use rayon::prelude::*;

/// Principal curvatures (κ₁ ≥ κ₂, 1/mm) and the direction of κ₁ (unit, world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Curvature {
    pub k1: f32,
    pub k2: f32,
    pub dir1: [f32; 3],
}

impl Curvature {
    /// Mean curvature H = (κ₁ + κ₂)/2.
    pub fn mean(&self) -> f32 {
        0.5 * (self.k1 + self.k2)
    }

    /// Gaussian curvature K = κ₁κ₂.
    pub fn gaussian(&self) -> f32 {
        self.k1 * self.k2
    }
}

/// Fits the quadric at every point over its neighbours. Needs at least 6 neighbours.
pub fn estimate_curvature(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    nb: &Neighbours,
) -> Result<Vec<Curvature>, AlgoError> {
    if nb.k < 6 {
        return Err(AlgoError::TooFewPoints {
            need: 6,
            got: nb.k,
            why: "neighbours for a quadric fit",
        });
    }
    if normals.len() != points.len() || nb.len() != points.len() {
        return Err(AlgoError::Degenerate(
            "normals or neighbours do not match the cloud".into(),
        ));
    }
    let v = |i: usize| {
        let q = points[i];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    Ok((0..points.len())
        .into_par_iter()
        .map(|i| {
            let n = Vector3::new(
                normals[i][0] as f64,
                normals[i][1] as f64,
                normals[i][2] as f64,
            );
            let t1 = if n.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            let t1 = (t1 - n * t1.dot(&n)).normalize();
            let t2 = n.cross(&t1);
            let pi = v(i);
            let mut ata = Matrix6::zeros();
            let mut atb = Vector6::zeros();
            // Scale coordinates by the neighbourhood size so the normal equations stay
            // well conditioned at any point spacing.
            let h = nb.dist2[(i + 1) * nb.k - 1].sqrt().max(1e-6) as f64;
            for &j in std::iter::once(&(i as u32)).chain(nb.of(i)) {
                let d = v(j as usize) - pi;
                let (x, y, z) = (d.dot(&t1) / h, d.dot(&t2) / h, d.dot(&n) / h);
                let row = Vector6::new(x * x, x * y, y * y, x, y, 1.0);
                ata += row * row.transpose();
                atb += row * z;
            }
            let Some(c) = ata.lu().solve(&atb) else {
                return Curvature {
                    k1: f32::NAN,
                    k2: f32::NAN,
                    dir1: [f32::NAN; 3],
                };
            };
            // Undo the scaling: z/h = a (x/h)² … ⇒ a_true = a/h, d_true = d.
            let (a, b, cc, d, e) = (c[0] / h, c[1] / h, c[2] / h, c[3], c[4]);
            let g = (1.0 + d * d + e * e).sqrt();
            let first = Matrix2::new(1.0 + d * d, d * e, d * e, 1.0 + e * e);
            let second = Matrix2::new(2.0 * a, b, b, 2.0 * cc) / g;
            let w = first.try_inverse().unwrap_or(Matrix2::identity()) * second;
            // Eigenvalues of the 2×2 shape operator (real for a symmetric pair of forms).
            let (tr, det) = (w.trace(), w.determinant());
            let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
            let (l1, l2) = (0.5 * tr + disc, 0.5 * tr - disc);
            // Convex-positive: the surface bends toward −z, so negate; κ₁ is the larger.
            let (k1, k2, lam) = if -l2 >= -l1 {
                (-l2, -l1, l2)
            } else {
                (-l1, -l2, l1)
            };
            let ev = if w[(0, 1)].abs() > 1e-12 {
                Vector2::new(w[(0, 1)], lam - w[(0, 0)])
            } else if (w[(0, 0)] - lam).abs() <= (w[(1, 1)] - lam).abs() {
                Vector2::new(1.0, 0.0)
            } else {
                Vector2::new(0.0, 1.0)
            };
            let dir = (t1 * ev.x + t2 * ev.y).normalize();
            Curvature {
                k1: k1 as f32,
                k2: k2 as f32,
                dir1: [dir.x as f32, dir.y as f32, dir.z as f32],
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::knn::{KnnParams, find_neighbours};
    use crate::algo::normals::{NormalParams, estimate_normals};

    fn curvatures(pts: &[[f32; 3]], k: usize) -> Vec<Curvature> {
        let nb = find_neighbours(pts, &KnnParams { k }).unwrap();
        let n = estimate_normals(pts, &nb, &NormalParams::default()).unwrap();
        estimate_curvature(pts, &n, &nb).unwrap()
    }

    #[test]
    fn sphere_has_mean_curvature_one_over_r() {
        for r in [2.0, 8.0] {
            let n = 6000;
            let pts = crate::algo::test_shapes::fibonacci_sphere(n, r);
            let c = curvatures(&pts, 12);
            let mean_h = c.iter().map(|c| c.mean() as f64).sum::<f64>() / n as f64;
            assert!(
                (mean_h * r - 1.0).abs() < 0.02,
                "r = {r}: H = {mean_h}, want {}",
                1.0 / r
            );
            let worst = c
                .iter()
                .map(|c| (c.mean() as f64 * r - 1.0).abs())
                .fold(0.0, f64::max);
            assert!(worst < 0.05, "r = {r}: worst relative error {worst}");
            assert!(
                c.iter()
                    .all(|c| (c.gaussian() as f64 * r * r - 1.0).abs() < 0.1)
            );
        }
    }

    #[test]
    fn cylinder_has_one_principal_direction() {
        let r = 7.0;
        let mut pts = Vec::new();
        // 270° of a long cylinder (its axis is the cloud's principal direction).
        for i in 0..120 {
            for j in 0..200 {
                let a = i as f64 / 120.0 * std::f64::consts::PI * 1.5;
                pts.push([
                    (r * a.cos()) as f32,
                    (j as f64 * 0.3) as f32,
                    (r * a.sin()) as f32,
                ]);
            }
        }
        let c = curvatures(&pts, 12);
        for (k, (p, c)) in pts.iter().zip(&c).enumerate() {
            let (i, j) = (k / 200, k % 200);
            if !(3..117).contains(&i) || !(3..197).contains(&j) {
                continue; // the cut edges
            }
            assert!((c.k1 as f64 * r - 1.0).abs() < 0.03, "k1 {} at {p:?}", c.k1);
            assert!((c.k2 as f64 * r).abs() < 0.03, "k2 {}", c.k2);
            assert!(
                c.dir1[1].abs() < 0.05,
                "κ₁ should run around the cylinder: {:?}",
                c.dir1
            );
        }
    }
}
