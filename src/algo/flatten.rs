//! Flattening a mesh to the plane while keeping geodesic distances (Zigelman, Kimmel & Kiryati,
//! "Texture mapping using surface flattening via multidimensional scaling", IEEE TVCG 8(2), 2002,
//! as the thesis uses it), made fast with landmarks and refined by stress majorisation.
//!
//! 1. Landmarks by farthest-point sampling (Euclidean, cheap) among the vertices deeper than
//!    `rim_mm` below the mesh's boundary — farthest points would otherwise all sit on the scan's
//!    rim, its least reliable part — then fast-marching distances from each landmark to every
//!    vertex, in parallel.
//! 2. Landmark MDS (de Silva & Tenenbaum, "Sparse multidimensional scaling using landmark
//!    points", 2004): classical MDS on the landmarks' squared distances, and every vertex placed
//!    by distance-based triangulation from its distances to the landmarks.
//! 3. Stress majorisation (SMACOF, de Leeuw 1977) over a sparse set of pairs — every vertex with
//!    every landmark (geodesic distance) and with its mesh neighbours (edge length) — weighted
//!    `w = d⁻²` so short distances, which decide minutiae neighbourhoods, dominate, and scaled
//!    down linearly within the rim (to 0.05 at the boundary). Each sweep is a Guttman update of
//!    every vertex against the others' current positions (Jacobi form).
//!
//! Scale is kept: millimetres in, millimetres out.

use super::error::AlgoError;
use super::geodesic::FastMarching;
use super::mesh::TriMesh;
use nalgebra::{DMatrix, SymmetricEigen};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlattenParams {
    /// Landmarks for MDS.
    pub landmarks: usize,
    /// Stress-majorisation sweeps after MDS (0 = plain landmark MDS).
    pub smacof_sweeps: usize,
    /// The scan's rim — where views graze and the base is extrapolated, so its geodesics are
    /// the least reliable — is this many finger radii deep: landmarks are chosen deeper, and
    /// stress pairs within it are weighted down linearly toward the rim (0 = trust the rim).
    pub rim_radii: f64,
}

/// Weight of a stress pair at the very rim, relative to one in the interior.
const RIM_WEIGHT: f64 = 0.05;

impl Default for FlattenParams {
    fn default() -> Self {
        FlattenParams {
            landmarks: 24,
            smacof_sweeps: 90,
            rim_radii: 0.7,
        }
    }
}

/// A flattened mesh with its diagnostics.
#[derive(Clone, Debug)]
pub struct Flattening {
    /// 2D position of every vertex, mm.
    pub uv: Vec<[f64; 2]>,
    pub landmarks: Vec<u32>,
    /// Weighted normalised stress Σw(d₂D − d)² / Σw d² over the pair set, after MDS and after
    /// the refinement.
    pub stress_mds: f64,
    pub stress_final: f64,
}

/// Vertices reachable from the first vertex of the first triangle (the component flattened).
fn check(mesh: &TriMesh, p: &FlattenParams) -> Result<(), AlgoError> {
    // Every landmark's distances cover the whole grid, used or not.
    let distances = p.landmarks as u64 * mesh.verts.len() as u64;
    if distances > crate::limits::MAX_LANDMARK_DISTANCES {
        return Err(AlgoError::TooMuchWork(format!(
            "unwrap.flatten.landmarks = {} over {} vertices is {distances} geodesic distances, \
             more than the limit of {} (fewer landmarks, or a coarser unwrap.base.cell_mm)",
            p.landmarks,
            mesh.verts.len(),
            crate::limits::MAX_LANDMARK_DISTANCES
        )));
    }
    if mesh.tris.is_empty() {
        return Err(AlgoError::Degenerate("the mesh has no triangles".into()));
    }
    if p.landmarks < 3 {
        return Err(AlgoError::Degenerate(
            "at least 3 landmarks are needed".into(),
        ));
    }
    Ok(())
}

/// Flattens `mesh` (one connected component; vertices not in any triangle get NaN). `rim_mm` is
/// the depth of the scan's unreliable rim ([`FlattenParams::rim_radii`] times the finger's
/// radius; 0 trusts the whole mesh).
pub fn flatten_mesh(
    mesh: &TriMesh,
    p: &FlattenParams,
    rim_mm: f64,
) -> Result<Flattening, AlgoError> {
    check(mesh, p)?;
    let used: Vec<u32> = (0..mesh.verts.len() as u32)
        .filter(|&v| !mesh.vert_tris[v as usize].is_empty())
        .collect();
    // Depth below the scan's rim (geodesic distance to the mesh boundary): landmarks come from
    // deeper than `rim_mm`, and pairs shallower are down-weighted.
    let depth: Option<Vec<f64>> = (rim_mm > 0.0).then(|| {
        FastMarching::new(mesh)
            .distances(&mesh.boundary_vertices())
            .to_vec()
    });
    let candidates: Vec<u32> = match &depth {
        Some(d) => {
            let inner: Vec<u32> = used
                .iter()
                .copied()
                .filter(|&v| d[v as usize] >= rim_mm)
                .collect();
            // A scan too small to have an interior keeps every vertex as a candidate.
            if inner.len() >= p.landmarks {
                inner
            } else {
                used.clone()
            }
        }
        None => used.clone(),
    };
    let landmarks = farthest_points(mesh, &candidates, p.landmarks.min(candidates.len()));
    let rows: Vec<Vec<f64>> = landmarks
        .par_iter()
        .map(|&l| FastMarching::new(mesh).distances(&[l]).to_vec())
        .collect();
    if rows
        .iter()
        .any(|r| used.iter().any(|&v| !r[v as usize].is_finite()))
    {
        return Err(AlgoError::Degenerate("the mesh is not connected".into()));
    }
    let mut uv = landmark_mds(&rows, &landmarks, mesh.verts.len(), &used)?;
    let mut pairs = Pairs::new(mesh, &used, &landmarks, &rows);
    if let Some(d) = &depth {
        // Linear from 1 at `rim_mm` deep to RIM_WEIGHT at the rim, by the shallower end.
        let w = |v: usize| (d[v] / rim_mm).clamp(RIM_WEIGHT, 1.0);
        for i in 0..mesh.verts.len() {
            for k in pairs.start[i]..pairs.start[i + 1] {
                pairs.weight[k] *= w(i).min(w(pairs.other[k] as usize));
            }
        }
    }
    let stress_mds = pairs.stress(&uv);
    for _ in 0..p.smacof_sweeps {
        uv = pairs.guttman_sweep(&uv);
    }
    let stress_final = pairs.stress(&uv);
    Ok(Flattening {
        uv,
        landmarks,
        stress_mds,
        stress_final,
    })
}

/// Farthest-point sampling by straight-line distance, from the vertex farthest from the
/// centroid.
fn farthest_points(mesh: &TriMesh, used: &[u32], n: usize) -> Vec<u32> {
    let c = used
        .iter()
        .fold(nalgebra::Vector3::zeros(), |a, &v| a + mesh.vertex(v))
        / used.len() as f64;
    let first = *used
        .iter()
        .max_by(|&&a, &&b| {
            (mesh.vertex(a) - c)
                .norm()
                .total_cmp(&(mesh.vertex(b) - c).norm())
        })
        .unwrap();
    let mut chosen = vec![first];
    let mut dmin: Vec<f64> = used
        .iter()
        .map(|&v| (mesh.vertex(v) - mesh.vertex(first)).norm())
        .collect();
    while chosen.len() < n {
        let (k, _) = dmin
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        let v = used[k];
        chosen.push(v);
        let pv = mesh.vertex(v);
        dmin.par_iter_mut()
            .zip(used.par_iter())
            .for_each(|(d, &u)| *d = d.min((mesh.vertex(u) - pv).norm()));
    }
    chosen
}

/// Landmark MDS to 2D.
fn landmark_mds(
    rows: &[Vec<f64>],
    landmarks: &[u32],
    n: usize,
    used: &[u32],
) -> Result<Vec<[f64; 2]>, AlgoError> {
    let l = landmarks.len();
    let d2 = DMatrix::from_fn(l, l, |i, j| {
        let d = 0.5 * (rows[i][landmarks[j] as usize] + rows[j][landmarks[i] as usize]);
        d * d
    });
    // Double centring: B = −½ J D² J.
    let col_mean: Vec<f64> = (0..l).map(|j| d2.column(j).mean()).collect();
    let all_mean = col_mean.iter().sum::<f64>() / l as f64;
    let b = DMatrix::from_fn(l, l, |i, j| {
        -0.5 * (d2[(i, j)] - col_mean[i] - col_mean[j] + all_mean)
    });
    let e = SymmetricEigen::new(b);
    let mut order: Vec<usize> = (0..l).collect();
    order.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
    let (i1, i2) = (order[0], order[1]);
    let (l1, l2) = (e.eigenvalues[i1], e.eigenvalues[i2]);
    if !(l1 > 0.0 && l2 > 1e-9 * l1) {
        return Err(AlgoError::Degenerate(
            "the landmarks do not span two dimensions".into(),
        ));
    }
    let (v1, v2) = (
        e.eigenvectors.column(i1).into_owned(),
        e.eigenvectors.column(i2).into_owned(),
    );
    // x_v = −½ L♯ (δ_v − δ̄), with L♯ rows v_k/√λ_k.
    let mut uv = vec![[f64::NAN; 2]; n];
    let place: Vec<(u32, [f64; 2])> = used
        .par_iter()
        .map(|&v| {
            let (mut x, mut y) = (0.0, 0.0);
            for k in 0..l {
                let delta = rows[k][v as usize].powi(2) - col_mean[k];
                x += v1[k] * delta;
                y += v2[k] * delta;
            }
            (v, [-0.5 * x / l1.sqrt(), -0.5 * y / l2.sqrt()])
        })
        .collect();
    for (v, p) in place {
        uv[v as usize] = p;
    }
    Ok(uv)
}

/// The sparse pair set of the stress, in compressed rows (symmetric: each pair is in both rows).
struct Pairs {
    start: Vec<usize>,
    other: Vec<u32>,
    dist: Vec<f64>,
    weight: Vec<f64>,
}

impl Pairs {
    fn new(mesh: &TriMesh, used: &[u32], landmarks: &[u32], rows: &[Vec<f64>]) -> Pairs {
        let n = mesh.verts.len();
        let mut lists: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
        for &v in used {
            let pv = mesh.vertex(v);
            let mut nb: Vec<u32> = mesh.vert_tris[v as usize]
                .iter()
                .flat_map(|&t| mesh.tris[t as usize])
                .filter(|&w| w != v)
                .collect();
            nb.sort_unstable();
            nb.dedup();
            for w in nb {
                lists[v as usize].push((w, (mesh.vertex(w) - pv).norm()));
            }
        }
        for (k, &l) in landmarks.iter().enumerate() {
            for &v in used {
                if v == l {
                    continue;
                }
                let d = rows[k][v as usize];
                lists[v as usize].push((l, d));
                lists[l as usize].push((v, d));
            }
        }
        let mut p = Pairs {
            start: vec![0],
            other: Vec::new(),
            dist: Vec::new(),
            weight: Vec::new(),
        };
        for list in lists {
            for (w, d) in list {
                if d > 1e-12 {
                    p.other.push(w);
                    p.dist.push(d);
                    p.weight.push(1.0 / (d * d));
                }
            }
            p.start.push(p.other.len());
        }
        p
    }

    fn stress(&self, uv: &[[f64; 2]]) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..uv.len() {
            for k in self.start[i]..self.start[i + 1] {
                let j = self.other[k] as usize;
                let e = ((uv[i][0] - uv[j][0]).hypot(uv[i][1] - uv[j][1])) - self.dist[k];
                num += self.weight[k] * e * e;
                den += self.weight[k] * self.dist[k] * self.dist[k];
            }
        }
        if den > 0.0 { num / den } else { 0.0 }
    }

    /// x_i ← Σⱼ wᵢⱼ (xⱼ + dᵢⱼ·(xᵢ − xⱼ)/‖xᵢ − xⱼ‖) / Σⱼ wᵢⱼ.
    fn guttman_sweep(&self, uv: &[[f64; 2]]) -> Vec<[f64; 2]> {
        (0..uv.len())
            .into_par_iter()
            .map(|i| {
                let (s, e) = (self.start[i], self.start[i + 1]);
                if s == e {
                    return uv[i];
                }
                let (mut x, mut y, mut wsum) = (0.0, 0.0, 0.0);
                for k in s..e {
                    let j = self.other[k] as usize;
                    let (dx, dy) = (uv[i][0] - uv[j][0], uv[i][1] - uv[j][1]);
                    // sqrt, not hypot: no overflow is possible at these magnitudes, and glibc's
                    // hypot was a quarter of the whole unwrap's instructions here.
                    let r = (dx * dx + dy * dy).sqrt().max(1e-12);
                    let w = self.weight[k];
                    x += w * (uv[j][0] + self.dist[k] * dx / r);
                    y += w * (uv[j][1] + self.dist[k] * dy / r);
                    wsum += w;
                }
                [x / wsum, y / wsum]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_mesh(nu: usize, nv: usize, f: impl Fn(f64, f64) -> [f64; 3]) -> TriMesh {
        let verts = (0..nu * nv)
            .map(|k| f((k % nu) as f64, (k / nu) as f64))
            .collect();
        TriMesh::grid(nu, nv, verts)
    }

    /// Relative error of all-pairs distances between a sample of vertices, against `truth`.
    /// Mean relative error over pairs whose true distance is below `max_mm`.
    fn distortion(
        f: &Flattening,
        sample: &[usize],
        truth: impl Fn(usize, usize) -> f64,
        max_mm: f64,
    ) -> f64 {
        let (mut sum, mut n) = (0.0, 0);
        for (a, &i) in sample.iter().enumerate() {
            for &j in &sample[a + 1..] {
                let d2 = (f.uv[i][0] - f.uv[j][0]).hypot(f.uv[i][1] - f.uv[j][1]);
                let t = truth(i, j);
                if t >= max_mm {
                    continue;
                }
                sum += (d2 - t).abs() / t;
                n += 1;
            }
        }
        sum / n as f64
    }

    /// A flat sheet flattens with no distortion beyond the geodesic solver's.
    #[test]
    fn flat_sheet_has_no_distortion() {
        let (nu, nv, h) = (41, 31, 0.25);
        let m = grid_mesh(nu, nv, |i, j| {
            [i * h, j * h * 0.8 + 0.1 * i * h, 0.3 * i * h]
        });
        let f = flatten_mesh(&m, &FlattenParams::default(), 0.0).unwrap();
        let sample: Vec<usize> = (0..nu * nv).step_by(23).collect();
        let e = distortion(
            &f,
            &sample,
            |i, j| (m.vertex(i as u32) - m.vertex(j as u32)).norm(),
            f64::INFINITY,
        );
        // Measured 0.015% (0.5% with the planar-wavefront fast marching).
        assert!(e < 0.001, "mean relative distortion {e}");
    }

    /// A cylinder patch (developable) flattens isometrically, before and after refinement
    /// (measured 0.0033% / 0.0036%; 0.5% with the planar-wavefront fast marching).
    #[test]
    fn cylinder_patch_flattens_near_isometrically() {
        let (r, nu, nv) = (7.0, 61, 61);
        let (dth, dy) = (0.035, 0.3); // 120° × 18 mm
        let m = grid_mesh(nu, nv, |i, j| {
            let th = (i - 30.0) * dth;
            [r * th.sin(), j * dy, r * th.cos()]
        });
        let truth = |i: usize, j: usize| {
            let (ai, aj) = ((i % nu) as f64 * dth * r, (j % nu) as f64 * dth * r);
            let (yi, yj) = ((i / nu) as f64 * dy, (j / nu) as f64 * dy);
            (ai - aj).hypot(yi - yj)
        };
        let sample: Vec<usize> = (0..nu * nv).step_by(29).collect();
        for sweeps in [0, 90] {
            let f = flatten_mesh(
                &m,
                &FlattenParams {
                    smacof_sweeps: sweeps,
                    ..Default::default()
                },
                0.0,
            )
            .unwrap();
            let e = distortion(&f, &sample, truth, f64::INFINITY);
            assert!(e < 0.0005, "{sweeps} sweeps: distortion {e}");
        }
    }

    /// On a spherical cap (not developable, like a fingertip) plain MDS spreads the unavoidable
    /// distortion evenly; the d⁻²-weighted stress refinement moves it out of short distances.
    #[test]
    fn refinement_beats_plain_mds_on_local_distances_of_a_sphere_cap() {
        let (r, n) = (8.0, 61);
        let m = grid_mesh(n, n, |i, j| {
            let (lon, lat) = ((i - 30.0) * 0.028, (j - 30.0) * 0.028); // ±48°
            [
                r * lat.cos() * lon.sin(),
                r * lat.sin(),
                r * lat.cos() * lon.cos(),
            ]
        });
        let truth = |i: usize, j: usize| {
            let (a, b) = (m.vertex(i as u32) / r, m.vertex(j as u32) / r);
            r * a.dot(&b).clamp(-1.0, 1.0).acos()
        };
        let sample: Vec<usize> = (0..n * n).step_by(7).collect();
        let plain = flatten_mesh(
            &m,
            &FlattenParams {
                smacof_sweeps: 0,
                ..Default::default()
            },
            0.0,
        )
        .unwrap();
        let refined = flatten_mesh(&m, &FlattenParams::default(), 0.0).unwrap();
        let (l0, l1) = (
            distortion(&plain, &sample, truth, 3.0),
            distortion(&refined, &sample, truth, 3.0),
        );
        // Measured: 4.0% → 3.4% with 60 sweeps (2.9% at 200).
        assert!(
            l1 < 0.9 * l0,
            "local distortion: refined {l1}, plain MDS {l0}"
        );
        assert!(refined.stress_final < refined.stress_mds);
    }
}
