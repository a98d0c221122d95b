//! Normals by principal component analysis of each neighbourhood (Hoppe et al. 1992; thesis
//! §3.2), oriented consistently.
//!
//! The normal is the eigenvector of the neighbourhood's covariance with the smallest eigenvalue.
//! Orientation: `Outward` points away from the finger's axis (the cloud's principal direction
//! through its centroid), which is right for any closed-ish finger surface; `Viewpoint` is the
//! thesis's rule (eq. 3.3) — every normal turned to the side of a given point, or away from it.

use super::error::AlgoError;
use super::knn::Neighbours;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How normals are oriented.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Orientation {
    /// Away from the cloud's principal axis (see [`Axis::outward`]).
    Outward,
    /// Toward (`away = false`) or away from (`away = true`) a point, mm.
    Viewpoint { point_mm: [f64; 3], away: bool },
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormalParams {
    pub orientation: Orientation,
}

impl Default for NormalParams {
    fn default() -> Self {
        NormalParams {
            orientation: Orientation::Outward,
        }
    }
}

/// Principal axes of a point set.
#[derive(Clone, Copy, Debug)]
pub struct Pca {
    pub centroid: Vector3<f64>,
    /// Ascending.
    pub eigenvalues: [f64; 3],
    /// Unit eigenvectors matching `eigenvalues`.
    pub axes: [Vector3<f64>; 3],
}

/// PCA of points (covariance eigen-decomposition, ascending eigenvalues).
pub fn pca(points: impl Iterator<Item = [f64; 3]> + Clone) -> Pca {
    let mut n = 0f64;
    let mut c = Vector3::zeros();
    for p in points.clone() {
        c += Vector3::from(p);
        n += 1.0;
    }
    c /= n.max(1.0);
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::from(p) - c;
        cov += d * d.transpose();
    }
    cov /= n.max(1.0);
    sorted_eigen(cov, c)
}

fn sorted_eigen(cov: Matrix3<f64>, centroid: Vector3<f64>) -> Pca {
    let e = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    Pca {
        centroid,
        eigenvalues: order.map(|i| e.eigenvalues[i]),
        axes: order.map(|i| e.eigenvectors.column(i).into_owned()),
    }
}

/// The finger axis: a line through the centroid along the principal direction, and the part of
/// it that lies at least one mean radius inside the cloud's ends.
#[derive(Clone, Copy, Debug)]
pub struct Axis {
    pub origin: Vector3<f64>,
    pub direction: Vector3<f64>,
    /// Axis parameters of the inner segment.
    pub inner: [f64; 2],
    /// Mean distance of the points from the axis line, mm.
    pub mean_radius_mm: f64,
}

impl Axis {
    pub fn of_cloud(points: &[[f32; 3]]) -> Axis {
        let p = pca(points
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]));
        let (o, dir) = (p.centroid, p.axes[2]);
        let (mut lo, mut hi, mut r) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for q in points {
            let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - o;
            let tau = d.dot(&dir);
            lo = lo.min(tau);
            hi = hi.max(tau);
            r += (d - dir * tau).norm();
        }
        let r = r / points.len().max(1) as f64;
        let (a, b) = (lo + r, hi - r);
        let inner = if a <= b { [a, b] } else { [0.5 * (lo + hi); 2] };
        Axis {
            origin: o,
            direction: dir,
            inner,
            mean_radius_mm: r,
        }
    }

    /// Direction from the nearest point of the inner axis segment to `p` — outward everywhere on
    /// a finger, including round the tip, where the radial direction from the infinite line
    /// would be undefined.
    pub fn outward(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let d = p - self.origin;
        let tau = d.dot(&self.direction).clamp(self.inner[0], self.inner[1]);
        (d - self.direction * tau).normalize()
    }
}

/// A neighbourhood is a surface patch when its middle spread exceeds its smallest this many
/// times (eigenvalue ratio; a flat patch with noise has a ratio of (extent/noise)²).
const PLANARITY: f64 = 4.0;

/// Estimates a unit normal per point from its neighbourhood.
pub fn estimate_normals(
    points: &[[f32; 3]],
    nb: &Neighbours,
    p: &NormalParams,
) -> Result<Vec<[f32; 3]>, AlgoError> {
    if nb.len() != points.len() {
        return Err(AlgoError::Degenerate(
            "neighbour lists do not match the cloud".into(),
        ));
    }
    let axis = Axis::of_cloud(points);
    let v = |i: usize| {
        let q = points[i];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    // Pass 1: PCA normal per point, and whether its neighbourhood is a surface patch at all.
    // Where the sampling is stripe-like (the dark ridge flanks at the edge of the lit region
    // leave single rows of points), the two smallest spreads are alike and the "normal" could
    // lie anywhere across the stripe.
    let first: Vec<([f32; 3], bool)> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let pi = v(i);
            let idx = nb.of(i);
            let mut c = pi;
            for &j in idx {
                c += v(j as usize);
            }
            c /= (idx.len() + 1) as f64;
            let mut cov = (pi - c) * (pi - c).transpose();
            for &j in idx {
                let d = v(j as usize) - c;
                cov += d * d.transpose();
            }
            let e = sorted_eigen(cov, c);
            let mut n = e.axes[0];
            let flip = match p.orientation {
                Orientation::Outward => n.dot(&axis.outward(&pi)) < 0.0,
                Orientation::Viewpoint { point_mm, away } => {
                    (n.dot(&(Vector3::from(point_mm) - pi)) < 0.0) != away
                }
            };
            if flip {
                n = -n;
            }
            let planar = e.eigenvalues[1] > PLANARITY * e.eigenvalues[0];
            ([n.x as f32, n.y as f32, n.z as f32], planar)
        })
        .collect();
    // Pass 2: a non-planar neighbourhood grows ring by ring through the neighbour graph (up to
    // four rings) until it spans a patch, and takes that patch's normal.
    let out: Vec<[f32; 3]> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            if first[i].1 {
                return first[i].0;
            }
            let mut set: Vec<u32> = std::iter::once(i as u32)
                .chain(nb.of(i).iter().copied())
                .collect();
            let mut frontier = set.clone();
            for _ in 0..3 {
                let mut next = Vec::new();
                for &f in &frontier {
                    for &j in nb.of(f as usize) {
                        if !set.contains(&j) && !next.contains(&j) {
                            next.push(j);
                        }
                    }
                }
                set.extend_from_slice(&next);
                frontier = next;
                let e = pca(set.iter().map(|&j| {
                    let q = points[j as usize];
                    [q[0] as f64, q[1] as f64, q[2] as f64]
                }));
                if e.eigenvalues[1] > PLANARITY * e.eigenvalues[0] {
                    let mut n = e.axes[0];
                    let old = first[i].0;
                    let pi = v(i);
                    let flip = match p.orientation {
                        Orientation::Outward => n.dot(&axis.outward(&pi)) < 0.0,
                        Orientation::Viewpoint { .. } => {
                            n.dot(&Vector3::new(old[0] as f64, old[1] as f64, old[2] as f64)) < 0.0
                        }
                    };
                    if flip {
                        n = -n;
                    }
                    return [n.x as f32, n.y as f32, n.z as f32];
                }
            }
            first[i].0
        })
        .collect();
    Ok(out)
}

/// The thesis's neighbourhood-size criterion (§3.2, fig. 3.2): the variance of the dot product
/// between each point's normal and its neighbours' normals. Too small a k is dominated by noise;
/// too large a k smooths across ridges.
pub fn normal_variation(normals: &[[f32; 3]], nb: &Neighbours) -> f64 {
    let (mut sum, mut sq, mut n) = (0.0, 0.0, 0usize);
    for i in 0..normals.len() {
        for &j in nb.of(i) {
            let d = (0..3)
                .map(|c| normals[i][c] as f64 * normals[j as usize][c] as f64)
                .sum::<f64>();
            sum += d;
            sq += d * d;
            n += 1;
        }
    }
    let m = sum / n.max(1) as f64;
    sq / n.max(1) as f64 - m * m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::knn::{KnnParams, find_neighbours};

    #[test]
    fn plane_gives_a_constant_normal() {
        // A tilted planar patch inside a 3D cloud (a box face), the rest of the box far away.
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push([i as f32 * 0.1, j as f32 * 0.1, 2.0 + 0.3 * i as f32 * 0.1]);
            }
        }
        pts.extend((0..50).map(|i| {
            [
                1.0 + (i % 5) as f32 * 0.5,
                1.0 + (i / 5) as f32 * 0.3,
                -20.0,
            ]
        }));
        let nb = find_neighbours(&pts, &KnnParams { k: 9 }).unwrap();
        let params = NormalParams {
            orientation: Orientation::Viewpoint {
                point_mm: [2.0, 2.0, 50.0],
                away: false,
            },
        };
        let n = estimate_normals(&pts, &nb, &params).unwrap();
        let want = Vector3::new(-0.3, 0.0, 1.0).normalize();
        for ni in &n[..1600] {
            let got = Vector3::new(ni[0] as f64, ni[1] as f64, ni[2] as f64);
            assert!((got - want).norm() < 1e-4, "{got:?}");
        }
    }

    #[test]
    fn sphere_normals_are_unit_radial_and_outward() {
        let pts = crate::algo::test_shapes::fibonacci_sphere(4000, 8.0);
        let nb = find_neighbours(&pts, &KnnParams::default()).unwrap();
        let n = estimate_normals(&pts, &nb, &NormalParams::default()).unwrap();
        for (p, ni) in pts.iter().zip(&n) {
            let r = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64).normalize();
            let g = Vector3::new(ni[0] as f64, ni[1] as f64, ni[2] as f64);
            assert!((g.norm() - 1.0).abs() < 1e-5);
            assert!(
                g.dot(&r) > 0.999,
                "normal {g:?} at {p:?} is not outward radial"
            );
        }
    }
}
