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

/// The smallest eigenvalue of a symmetric 3 × 3 matrix with its unit eigenvector, and the
/// middle eigenvalue, in closed form: the eigenvalues by Smith's trigonometric solution of the
/// characteristic cubic ("Eigenvalues of a symmetric 3 × 3 matrix", CACM 4(4), 1961), the
/// eigenvector as the longest cross product of two rows of A − λ₀I. Several times faster than
/// the iterative [`SymmetricEigen`], and within 1e-9 of it (the unit test) wherever it answers:
/// `None` — take the iterative solver — where the closed form loses digits, that is where λ₀ and
/// λ₁ are within 1e-6 of the matrix's spread (the eigenvector is ill-conditioned there), where
/// λ₁ is within 1e-6 of the spread of [`PLANARITY`]·λ₀ (so the planarity test cannot flip
/// between the two), or where the spread is under 1e-3 of the mean eigenvalue (nearly a multiple
/// of the identity).
fn smallest_eigen(a: &Matrix3<f64>) -> Option<(Vector3<f64>, f64, f64)> {
    let q = a.trace() / 3.0;
    let off = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let p2 =
        (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * off;
    let p = (p2 / 6.0).sqrt();
    // Nearly a multiple of the identity (or not finite): A − qI would be mostly rounding.
    if !p.is_finite() || p <= 1e-3 * q.abs() {
        return None;
    }
    let b = (a - Matrix3::identity() * q) / p;
    let r = (0.5 * b.determinant()).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l_max = q + 2.0 * p * phi.cos();
    let l0 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let l1 = 3.0 * q - l_max - l0;
    let tol = 1e-6 * p;
    if !(l0.is_finite() && l1.is_finite()) || l1 - l0 < tol || (l1 - PLANARITY * l0).abs() < tol {
        return None;
    }
    let m = a - Matrix3::identity() * l0;
    let (r0, r1, r2) = (
        m.row(0).transpose(),
        m.row(1).transpose(),
        m.row(2).transpose(),
    );
    let v = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)]
        .into_iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    let n = v.try_normalize(1e-300)?;
    Some((n, l0, l1))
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
            let (mut n, l0, l1) = smallest_eigen(&cov).unwrap_or_else(|| {
                let e = sorted_eigen(cov, c);
                (e.axes[0], e.eigenvalues[0], e.eigenvalues[1])
            });
            let flip = match p.orientation {
                Orientation::Outward => n.dot(&axis.outward(&pi)) < 0.0,
                Orientation::Viewpoint { point_mm, away } => {
                    (n.dot(&(Vector3::from(point_mm) - pi)) < 0.0) != away
                }
            };
            if flip {
                n = -n;
            }
            let planar = l1 > PLANARITY * l0;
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

    /// The closed-form eigen-solution against nalgebra's iterative one, on the covariances of
    /// neighbourhoods of every kind: flat, noisy, curved, stripe-like, isotropic, far from the
    /// origin, tiny and huge.
    #[test]
    fn closed_form_eigen_follows_the_iterative_solver() {
        let mut uniform = crate::algo::test_shapes::uniform(0x9e3779b97f4a7c15u64);
        let mut rnd = || uniform() - 0.5;
        let (mut answered, mut fell_back) = (0, 0);
        for case in 0..20000 {
            // Axes' spreads: flat patches, stripes, near-isotropic blobs, near-planar ties.
            let spread = match case % 5 {
                0 => [1.0, 0.8, 1e-3],
                1 => [1.0, 1.0, 1e-6],
                2 => [1.0, 0.05, 0.04],
                3 => [1.0, 0.999, 0.998],
                _ => [1.0, 0.5 + rnd(), 0.3 * (0.5 + rnd())],
            };
            let scale = 10f64.powf(8.0 * rnd());
            let rot = nalgebra::Rotation3::from_euler_angles(7.0 * rnd(), 7.0 * rnd(), 7.0 * rnd());
            let centre = Vector3::new(rnd(), rnd(), rnd()) * 100.0 * scale;
            let pts: Vec<[f64; 3]> = (0..10)
                .map(|_| {
                    let local =
                        Vector3::new(spread[0] * rnd(), spread[1] * rnd(), spread[2] * rnd());
                    let p = rot * local * scale + centre;
                    [p.x, p.y, p.z]
                })
                .collect();
            let c = pts
                .iter()
                .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p))
                / 10.0;
            let mut cov = Matrix3::zeros();
            for p in &pts {
                let d = Vector3::from(*p) - c;
                cov += d * d.transpose();
            }
            let want = sorted_eigen(cov, c);
            let Some((n, l0, l1)) = smallest_eigen(&cov) else {
                fell_back += 1;
                continue;
            };
            answered += 1;
            let top = want.eigenvalues[2];
            assert!(
                (l0 - want.eigenvalues[0]).abs() <= 1e-9 * top,
                "case {case}"
            );
            assert!(
                (l1 - want.eigenvalues[1]).abs() <= 1e-9 * top,
                "case {case}"
            );
            assert!(
                (n.dot(&want.axes[0]).abs() - 1.0).abs() < 1e-9 && (n.norm() - 1.0).abs() < 1e-12,
                "case {case}: {n:?} vs {:?}",
                want.axes[0]
            );
            assert_eq!(
                l1 > PLANARITY * l0,
                want.eigenvalues[1] > PLANARITY * want.eigenvalues[0],
                "case {case}"
            );
        }
        // The ties (case 3) fall back; the rest are answered in closed form.
        assert!(
            answered > 14000 && fell_back > 0,
            "{answered} answered, {fell_back} not"
        );
    }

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
