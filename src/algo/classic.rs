//! The earlier unwrapping methods the thesis (chapter 2) compares against, on the same stage
//! interface as `surface`: each gives a raw 2D position per base grid vertex (the smoothed base
//! of [`super::base`], a cylindrical height field r(θ, y)); [`super::unwrap`] then orients the map
//! and carries every cloud point through its base cell.
//!
//! - [`equidistant`] — Chen, Parziale, Diaz-Santana & Jain, "3D touchless fingerprints:
//!   compatibility with legacy rolled images" (Biometrics Symposium 2006): slices orthogonal to
//!   the fitted axis, each unfolded by arc length. Choices made here (the paper is not at hand):
//!   the slices are the base grid's rows (constant y); each is unfolded from the pad's centre
//!   meridian θ = 0 outward, so the small closed slices near the tip are cut at the back, where
//!   there is no scan; and the slices are stacked by the arc length between them along that
//!   meridian, which equals their axial spacing on the cylindrical body and does not crush the
//!   tip, where the surface turns toward the axis.
//! - [`sphere`] — Wang, Lau & Hassebrook, "Fit-sphere unwrapping and performance analysis of 3D
//!   fingerprints" (Applied Optics 49(4), 2010): a least-squares sphere (centre c, radius R) is
//!   fitted to the base, every vertex is mapped to the sphere by its direction from c, and the
//!   sphere is unwrapped about the pad's centre direction d₀ with the azimuthal equidistant map
//!   (α the angle from d₀, β the azimuth): ρ = ‖q − c‖·α. The distance-controlling correction
//!   here is that per-vertex radius ‖q − c‖ in place of R: on a sphere it is the exact
//!   equidistant map (distances from d₀ preserved, tested), and off it neighbouring vertices keep
//!   their radial spacing.
//! - [`springs`] — Fatehpuria, Lau & Hassebrook, "Acquiring a 2D rolled equivalent fingerprint
//!   image from a non-contact 3D finger scan" (SPIE 6202, 2006): a mass–spring system over the
//!   base grid's neighbourhood graph (structural and shear springs, rest lengths the 3D edge
//!   lengths), relaxed from the `equidistant` flattening by parallel Jacobi position updates
//!   until the spring energy stops changing.

use super::base::BaseSurface;
use super::error::AlgoError;
use nalgebra::{Matrix4, Vector3, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// World position of base vertex `k` (NaN off the scan).
fn vertex(base: &BaseSurface, k: usize) -> Option<Vector3<f64>> {
    let v = base.mesh.verts[k];
    v[0].is_finite().then(|| Vector3::from(v))
}

/// Equidistant slicing: (arc length along the slice from θ = 0, arc length between slices
/// along the centre meridian) per base vertex; NaN off the scan.
pub fn equidistant(base: &BaseSurface) -> Vec<[f64; 2]> {
    let g = &base.grid;
    let (nu, nv) = (g.nu, g.nv);
    let i0 = ((-g.theta0 / g.dtheta).round().max(0.0) as usize).min(nu - 1);
    // Stacking: arc length along the meridian (bridging holes with the axial spacing).
    let mut v = vec![0.0; nv];
    let meridian = |j: usize| {
        (0..nu)
            .flat_map(|d| [i0 + d, i0.wrapping_sub(d)])
            .filter(|&i| i < nu)
            .find_map(|i| vertex(base, j * nu + i))
    };
    let axis = base.frame.axis;
    for j in 1..nv {
        let step = match (meridian(j - 1), meridian(j)) {
            // The axial step and the change of radius: the length of the meridian's own curve
            // (a wander between columns across a hole is not slice spacing).
            (Some(a), Some(b)) => {
                let along = (b - a).dot(&axis);
                let dr = base.frame.to_cyl(&b)[2] - base.frame.to_cyl(&a)[2];
                along.hypot(dr)
            }
            _ => g.dy,
        };
        v[j] = v[j - 1] + step;
    }
    let mut out = vec![[f64::NAN; 2]; nu * nv];
    out.par_chunks_mut(nu).enumerate().for_each(|(j, row)| {
        let p = |i: usize| vertex(base, j * nu + i);
        // Outward from i0 in both directions; a hole is bridged by the last radius's arc.
        for dir in [1isize, -1] {
            let mut s = 0.0;
            let mut last: Option<(usize, Vector3<f64>)> = None;
            let mut i = i0 as isize;
            while i >= 0 && (i as usize) < nu {
                let iu = i as usize;
                if let Some(q) = p(iu) {
                    if let Some((li, lq)) = last {
                        let gap = iu.abs_diff(li);
                        s += if gap == 1 {
                            (q - lq).norm()
                        } else {
                            let r = 0.5 * (base.frame.to_cyl(&q)[2] + base.frame.to_cyl(&lq)[2]);
                            r * g.dtheta * gap as f64
                        };
                    }
                    row[iu] = [dir as f64 * s, v[j]];
                    last = Some((iu, q));
                }
                i += dir;
            }
        }
    });
    out
}

/// The fitted sphere of the `sphere` method.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SphereFit {
    pub centre_mm: [f64; 3],
    pub radius_mm: f64,
    /// The unit direction from the centre that maps to the print's origin (the pad's middle).
    pub pole: [f64; 3],
    /// Unit tangent at the pole along which β = 0 (the θ direction there).
    pub e1: [f64; 3],
}

impl SphereFit {
    /// The azimuthal equidistant map of a world point: ρ = ‖q − c‖·α at azimuth β.
    pub fn map(&self, q: &Vector3<f64>) -> [f64; 2] {
        let c = Vector3::from(self.centre_mm);
        let (pole, e1) = (Vector3::from(self.pole), Vector3::from(self.e1));
        let e2 = pole.cross(&e1);
        let d = q - c;
        let r = d.norm();
        let u = d / r;
        let alpha = u.dot(&pole).clamp(-1.0, 1.0).acos();
        let beta = u.dot(&e2).atan2(u.dot(&e1));
        [r * alpha * beta.cos(), r * alpha * beta.sin()]
    }
}

/// Least-squares sphere through points (algebraic fit: |p|² = 2c·p + (R² − |c|²)).
pub fn fit_sphere(
    points: impl Iterator<Item = Vector3<f64>>,
) -> Result<(Vector3<f64>, f64), AlgoError> {
    let (mut a, mut b) = (Matrix4::<f64>::zeros(), Vector4::<f64>::zeros());
    let mut n = 0;
    for p in points {
        let row = Vector4::new(2.0 * p.x, 2.0 * p.y, 2.0 * p.z, 1.0);
        a += row * row.transpose();
        b += row * p.norm_squared();
        n += 1;
    }
    let x =
        a.lu().solve(&b).filter(|_| n >= 4).ok_or_else(|| {
            AlgoError::Degenerate("no sphere fits the base (coplanar points)".into())
        })?;
    let c = Vector3::new(x[0], x[1], x[2]);
    let r2 = x[3] + c.norm_squared();
    if !(r2 > 0.0 && r2.is_finite()) {
        return Err(AlgoError::Degenerate("the sphere fit has no radius".into()));
    }
    Ok((c, r2.sqrt()))
}

/// Fit-sphere unwrapping of the base vertices.
pub fn sphere(base: &BaseSurface) -> Result<(Vec<[f64; 2]>, SphereFit), AlgoError> {
    let n = base.mesh.verts.len();
    let (c, r) = fit_sphere((0..n).filter_map(|k| vertex(base, k)))?;
    // The pole: toward the base vertex nearest the middle of the scan at θ = 0.
    let g = &base.grid;
    let i0 = ((-g.theta0 / g.dtheta).round().max(0.0) as usize).min(g.nu - 1);
    let mid = (0..g.nv)
        .flat_map(|d| [g.nv / 2 + d, (g.nv / 2).wrapping_sub(d)])
        .filter(|&j| j < g.nv)
        .find_map(|j| vertex(base, j * g.nu + i0))
        .ok_or_else(|| AlgoError::Degenerate("the base has no centre meridian".into()))?;
    let pole = (mid - c).normalize();
    let ex = base.frame.ex;
    let e1 = (ex - pole * ex.dot(&pole))
        .try_normalize(1e-9)
        .ok_or_else(|| AlgoError::Degenerate("the sphere's pole lies along θ".into()))?;
    let fit = SphereFit {
        centre_mm: c.into(),
        radius_mm: r,
        pole: pole.into(),
        e1: e1.into(),
    };
    let uv = (0..n)
        .into_par_iter()
        .map(|k| vertex(base, k).map_or([f64::NAN; 2], |q| fit.map(&q)))
        .collect();
    Ok((uv, fit))
}

/// `[unwrap.springs]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpringParams {
    /// Most relaxation sweeps.
    pub max_iterations: usize,
    /// Stop when the relative energy change over 10 sweeps falls below this.
    pub tolerance: f64,
    /// Step toward each vertex's rest position per sweep (0 < ω ≤ 1).
    pub step: f64,
    /// Fraction of each mass's velocity kept from one sweep to the next (0: plain relaxation).
    pub damping: f64,
}

impl Default for SpringParams {
    fn default() -> Self {
        SpringParams {
            max_iterations: 3000,
            tolerance: 1e-3,
            step: 0.5,
            damping: 0.9,
        }
    }
}

/// How the spring relaxation went (report.json).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Relaxation {
    pub iterations: usize,
    pub converged: bool,
    /// Normalised energy Σ(d − L)² / ΣL² of the initial flattening and of the result.
    pub energy_initial: f64,
    pub energy_final: f64,
}

/// Relaxes a mass–spring system over the base grid's graph (4-neighbour structural and
/// diagonal shear springs between vertices on the scan) from `init`.
pub fn springs(
    base: &BaseSurface,
    init: &[[f64; 2]],
    p: &SpringParams,
) -> (Vec<[f64; 2]>, Relaxation) {
    let g = &base.grid;
    let (nu, nv) = (g.nu, g.nv);
    let ok = |k: usize| base.mesh.verts[k][0].is_finite() && init[k][0].is_finite();
    // Neighbour lists with rest lengths.
    let nbrs: Vec<Vec<(u32, f64)>> = (0..nu * nv)
        .into_par_iter()
        .map(|k| {
            if !ok(k) {
                return Vec::new();
            }
            let (i, j) = ((k % nu) as isize, (k / nu) as isize);
            let pk = Vector3::from(base.mesh.verts[k]);
            let mut out = Vec::with_capacity(8);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (-1, -1),
                (1, -1),
                (-1, 1),
            ] {
                let (a, b) = (i + di, j + dj);
                if a < 0 || b < 0 || a >= nu as isize || b >= nv as isize {
                    continue;
                }
                let m = b as usize * nu + a as usize;
                if ok(m) {
                    let l = (Vector3::from(base.mesh.verts[m]) - pk).norm();
                    out.push((m as u32, l));
                }
            }
            out
        })
        .collect();
    let energy = |x: &[[f64; 2]]| {
        let (e, l2) = nbrs
            .par_iter()
            .enumerate()
            .map(|(k, nb)| {
                nb.iter().fold((0.0, 0.0), |(e, l2), &(m, l)| {
                    let d = (x[k][0] - x[m as usize][0]).hypot(x[k][1] - x[m as usize][1]);
                    (e + (d - l) * (d - l), l2 + l * l)
                })
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        if l2 > 0.0 { e / l2 } else { 0.0 }
    };
    let mut x = init.to_vec();
    // Velocities: the masses carry momentum (damped by `p.damping`), which removes the smooth,
    // global part of a distortion in far fewer sweeps than plain relaxation.
    let mut vel = vec![[0.0f64; 2]; x.len()];
    let e0 = energy(&x);
    let (mut e_prev, mut e) = (e0, e0);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < p.max_iterations {
        let force: Vec<[f64; 2]> = nbrs
            .par_iter()
            .enumerate()
            .map(|(k, nb)| {
                if nb.is_empty() {
                    return [0.0; 2];
                }
                // Where each spring alone would put this vertex, averaged.
                let (mut tx, mut ty) = (0.0, 0.0);
                for &(m, l) in nb {
                    let xm = x[m as usize];
                    let (dx, dy) = (x[k][0] - xm[0], x[k][1] - xm[1]);
                    let d = dx.hypot(dy).max(1e-12);
                    tx += xm[0] + l * dx / d;
                    ty += xm[1] + l * dy / d;
                }
                let n = nb.len() as f64;
                [p.step * (tx / n - x[k][0]), p.step * (ty / n - x[k][1])]
            })
            .collect();
        x.par_iter_mut()
            .zip(vel.par_iter_mut())
            .zip(force.par_iter())
            .for_each(|((xk, vk), f)| {
                for c in 0..2 {
                    vk[c] = p.damping * vk[c] + f[c];
                    xk[c] += vk[c];
                }
            });
        iterations += 1;
        if iterations % 10 == 0 {
            e = energy(&x);
            if (e_prev - e).abs() <= p.tolerance * e_prev.max(1e-300) {
                converged = true;
                break;
            }
            e_prev = e;
        }
    }
    if iterations % 10 != 0 {
        e = energy(&x);
    }
    (
        x,
        Relaxation {
            iterations,
            converged,
            energy_initial: e0,
            energy_final: e,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::unwrap::{Method, UnwrapParams, unwrap_cloud};

    /// A smooth cylinder patch (R = 8 mm about the Y axis, θ ∈ ±1.1 rad, y ∈ [0, 24] mm) sampled
    /// every 0.1 mm, and the 10 × 10 grid of (θ, y) test points inside it.
    fn cylinder_patch() -> (Vec<[f32; 3]>, Vec<(f64, f64)>) {
        let r = 8.0;
        let mut pts = Vec::new();
        let (nt, ny) = ((2.2 * r / 0.1) as usize, 240);
        for j in 0..=ny {
            for i in 0..=nt {
                let th = -1.1 + 2.2 * i as f64 / nt as f64;
                let y = 24.0 * j as f64 / ny as f64;
                pts.push([(r * th.sin()) as f32, y as f32, (r * th.cos()) as f32]);
            }
        }
        let grid = (0..10)
            .flat_map(|a| {
                (0..10).map(move |b| (-0.8 + 1.6 * a as f64 / 9.0, 3.0 + 18.0 * b as f64 / 9.0))
            })
            .collect();
        (pts, grid)
    }

    /// Mean relative error of all pairwise print distances against the true ones.
    fn all_pairs_error(mapped: &[[f64; 2]], truth: impl Fn(usize, usize) -> f64) -> f64 {
        let (mut sum, mut n) = (0.0, 0);
        for a in 0..mapped.len() {
            for b in a + 1..mapped.len() {
                let d2 = (mapped[a][0] - mapped[b][0]).hypot(mapped[a][1] - mapped[b][1]);
                let d = truth(a, b);
                sum += (d2 - d).abs() / d;
                n += 1;
            }
        }
        sum / n as f64
    }

    fn unwrap_patch(method: Method) -> (f64, crate::algo::unwrap::Unwrapped) {
        let (pts, grid) = cylinder_patch();
        let p = UnwrapParams {
            method,
            ..UnwrapParams::default()
        };
        let un = unwrap_cloud(&pts, &p).unwrap();
        let r = 8.0;
        let mapped: Vec<[f64; 2]> = grid
            .iter()
            .map(|&(th, y)| un.map_world(&Vector3::new(r * th.sin(), y, r * th.cos())))
            .collect();
        assert!(
            mapped.iter().all(|m| m[0].is_finite()),
            "{method:?}: unmapped test points"
        );
        // The cylinder is developable: its true flattening is (R·θ, y).
        let e = all_pairs_error(&mapped, |a, b| {
            let (ga, gb) = (grid[a], grid[b]);
            (r * (ga.0 - gb.0)).hypot(ga.1 - gb.1)
        });
        (e, un)
    }

    #[test]
    fn equidistant_is_near_isometric_on_a_cylinder_patch() {
        let (e, _) = unwrap_patch(Method::Equidistant);
        assert!(e <= 0.005, "all-pairs error {:.3}%", e * 100.0);
    }

    #[test]
    fn springs_relax_to_near_isometry_on_a_cylinder_patch() {
        let (e, un) = unwrap_patch(Method::Springs);
        let r = un.relaxation.unwrap();
        assert!(e <= 0.005, "all-pairs error {:.3}%, {r:?}", e * 100.0);
        assert!(r.energy_final <= r.energy_initial + 1e-12, "{r:?}");
    }

    /// From a flattening stretched 10% across, the springs pull the cylinder patch back to its
    /// isometric (R·θ, y) map: the relaxation works, not just the equidistant start.
    #[test]
    fn springs_undo_a_stretched_start() {
        let (pts, _) = cylinder_patch();
        let base = crate::algo::base::surface_base(
            &pts,
            &Default::default(),
            crate::algo::base::FrameShape::Cylinder,
        )
        .unwrap();
        let mut init = equidistant(&base);
        for v in init.iter_mut() {
            v[0] *= 1.1;
        }
        let (x, r) = springs(&base, &init, &SpringParams::default());
        assert!(r.energy_final < 0.01 * r.energy_initial, "{r:?}");
        let eq = equidistant(&base);
        // Distances between far-apart vertices along a slice match the isometric map's.
        let g = &base.grid;
        let j = g.nv / 2;
        let (a, b) = (j * g.nu + g.nu / 5, j * g.nu + 4 * g.nu / 5);
        let d = |m: &[[f64; 2]]| (m[a][0] - m[b][0]).hypot(m[a][1] - m[b][1]);
        let (got, want) = (d(&x), d(&eq));
        assert!(
            (got - want).abs() / want < 0.01,
            "slice width {got:.3} mm, isometric {want:.3} mm, {r:?}"
        );
    }

    /// On a sphere cap the fit finds the sphere, and the map is the azimuthal equidistant one it
    /// claims: every pairwise print distance matches the analytic map's (R·α, β) about the pole.
    #[test]
    fn sphere_on_a_sphere_cap_is_the_analytic_equidistant_map() {
        let r = 10.0;
        let mut pts = Vec::new();
        // A cap about +Z of half-angle 60°, sampled on a fine (α, β) lattice.
        for i in 1..=300 {
            let alpha = 60f64.to_radians() * i as f64 / 300.0;
            let m = ((2.0 * std::f64::consts::PI * r * alpha.sin()) / 0.08).ceil() as usize;
            for k in 0..m {
                let beta = 2.0 * std::f64::consts::PI * k as f64 / m as f64;
                pts.push([
                    (r * alpha.sin() * beta.cos()) as f32,
                    (r * alpha.sin() * beta.sin()) as f32,
                    (r * alpha.cos()) as f32,
                ]);
            }
        }
        let p = UnwrapParams {
            method: Method::Sphere,
            ..UnwrapParams::default()
        };
        let un = unwrap_cloud(&pts, &p).unwrap();
        let fit = un.sphere.unwrap();
        let c = Vector3::from(fit.centre_mm);
        // The base is the cap smoothed in the cylindrical frame, which lowers it by up to a
        // tenth of a millimetre: the fit is that close to the true sphere.
        assert!(c.norm() < 0.1 && (fit.radius_mm - r).abs() < 0.1, "{fit:?}");
        let exact = fit;
        let test: Vec<Vector3<f64>> = (0..8)
            .flat_map(|a| {
                (0..8).map(move |b| {
                    let (alpha, beta) = (
                        0.7 * (a as f64 + 0.5) / 8.0,
                        std::f64::consts::TAU * b as f64 / 8.0,
                    );
                    Vector3::new(
                        r * alpha.sin() * beta.cos(),
                        r * alpha.sin() * beta.sin(),
                        r * alpha.cos(),
                    )
                })
            })
            .collect();
        let mapped: Vec<[f64; 2]> = test.iter().map(|q| un.map_world(q)).collect();
        let want: Vec<[f64; 2]> = test.iter().map(|q| exact.map(q)).collect();
        let e = all_pairs_error(&mapped, |a, b| {
            (want[a][0] - want[b][0]).hypot(want[a][1] - want[b][1])
        });
        assert!(
            e <= 0.005,
            "all-pairs error against the analytic map {:.3}%",
            e * 100.0
        );
    }
}
