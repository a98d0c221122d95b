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
    /// Momentum of the sweeps: each sweep starts from its last position pushed on by this
    /// fraction of the last step (Nesterov's extrapolation with a constant factor; 0 = plain
    /// Guttman sweeps).
    pub smacof_momentum: f64,
    /// The scan's rim — where views graze and the base is extrapolated, so its geodesics are
    /// the least reliable — is this many finger radii deep: landmarks are chosen deeper, and
    /// stress pairs within it are weighted down linearly toward the rim (0 = trust the rim).
    pub rim_radii: f64,
    /// Flatten a grid mesh on every `coarsen`-th vertex in both directions and interpolate the
    /// rest (1 flattens every vertex; [`flatten_grid`]).
    pub coarsen: usize,
}

/// Weight of a stress pair at the very rim, relative to one in the interior.
const RIM_WEIGHT: f64 = 0.05;

impl Default for FlattenParams {
    fn default() -> Self {
        FlattenParams {
            landmarks: 24,
            smacof_sweeps: 25,
            smacof_momentum: 0.75,
            rim_radii: 0.7,
            coarsen: 1,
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
    let t0 = std::time::Instant::now();
    let used: Vec<u32> = (0..mesh.verts.len() as u32)
        .filter(|&v| !mesh.vert_tris[v as usize].is_empty())
        .collect();
    // Depth below the scan's rim (geodesic distance to the mesh boundary): landmarks come from
    // deeper than `rim_mm`, and pairs shallower are down-weighted.
    let corners = super::geodesic::Corners::new(mesh);
    let depth: Option<Vec<f64>> = (rim_mm > 0.0).then(|| {
        FastMarching::sharing(mesh, &corners)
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
    let t_depth = t0.elapsed();
    let landmarks = farthest_points(mesh, &candidates, p.landmarks.min(candidates.len()));
    let rows: Vec<Vec<f64>> = landmarks
        .par_iter()
        .map(|&l| {
            FastMarching::sharing(mesh, &corners)
                .distances(&[l])
                .to_vec()
        })
        .collect();
    if rows
        .iter()
        .any(|r| used.iter().any(|&v| !r[v as usize].is_finite()))
    {
        return Err(AlgoError::Degenerate("the mesh is not connected".into()));
    }
    let t_march = t0.elapsed();
    let uv = landmark_mds(&rows, &landmarks, mesh.verts.len(), &used)?;
    let mut pairs = Pairs::new(mesh, &used, &landmarks, &rows);
    if let Some(d) = &depth {
        // Linear from 1 at `rim_mm` deep to RIM_WEIGHT at the rim, by the shallower end.
        // Each pair's factor on its own (in parallel blocks, each finding its first pair's row).
        let w = |v: usize| (d[v] / rim_mm).clamp(RIM_WEIGHT, 1.0);
        const CHUNK: usize = 4096;
        let (start, other) = (&pairs.start, &pairs.other);
        pairs
            .weight
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, ws)| {
                let k0 = c * CHUNK;
                let mut i = start.partition_point(|&s| s <= k0) - 1;
                for (k, wk) in (k0..).zip(ws.iter_mut()) {
                    while start[i + 1] <= k {
                        i += 1;
                    }
                    *wk *= w(i).min(w(other[k] as usize));
                }
            });
    }
    let stress_mds = pairs.stress(&uv);
    let t_pairs = t0.elapsed();
    let sweeper = Sweeper::new(&pairs, crate::simd::detected());
    let uv = refine(&sweeper, uv, stress_mds, p.smacof_sweeps, p.smacof_momentum);
    let stress_final = pairs.stress(&uv);
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "flatten {} vertices, {} pairs: rim depth {:.1} ms, landmark marches {:.1} ms, MDS and \
         pairs {:.1} ms, {} sweeps {:.1} ms",
        used.len(),
        pairs.other.len(),
        ms(t_depth),
        ms(t_march - t_depth),
        ms(t_pairs - t_march),
        p.smacof_sweeps,
        ms(t0.elapsed() - t_pairs)
    );
    Ok(Flattening {
        uv,
        landmarks,
        stress_mds,
        stress_final,
    })
}

/// `sweeps` Guttman sweeps from `uv`, each started from the last position pushed on by
/// `momentum` times the last step (Nesterov's extrapolation with a constant factor): a Jacobi
/// sweep is a local average, slow at the smooth, long-wavelength part of the layout, which the
/// push moves ~1/(1 − momentum) times faster. 0 runs plain sweeps.
///
/// Two guards, because a push can also feed an oscillation. Vertices locked together by a
/// short, heavily weighted pair swap their separation error back and forth under Jacobi sweeps;
/// pushed on, it grows (the hull of a blunt tapered finger diverged). So a vertex whose step
/// reverses has its factor halved; and every [`CHECK_SWEEPS`] sweeps the stress is compared with
/// the last check's (the first against `stress`, `uv`'s own): if it rose, the layout goes back to
/// that check and the remaining sweeps run plain.
fn refine(
    sweeper: &Sweeper,
    uv: Vec<[f64; 2]>,
    stress: f64,
    sweeps: usize,
    momentum: f64,
) -> Vec<[f64; 2]> {
    refine_with(sweeper, uv, stress, sweeps, momentum, true)
}

/// Sweeps between the momentum's stress checks ([`refine`]).
const CHECK_SWEEPS: usize = 8;

/// [`refine`], its guards optional (off only in the test that shows what they prevent).
fn refine_with(
    sweeper: &Sweeper,
    mut uv: Vec<[f64; 2]>,
    stress: f64,
    sweeps: usize,
    momentum: f64,
    guarded: bool,
) -> Vec<[f64; 2]> {
    // Per vertex: its last step x_k − x_{k−1}, and its factor (all 0: plain sweeps).
    let mut step = vec![[0.0f64; 2]; uv.len()];
    let mut factor = vec![momentum.max(0.0); uv.len()];
    let mut pushed = momentum > 0.0;
    let mut checked = (uv.clone(), stress);
    for k in 1..=sweeps {
        let next = if pushed {
            let ahead: Vec<[f64; 2]> = uv
                .iter()
                .zip(&step)
                .zip(&factor)
                .map(|((x, s), b)| [x[0] + b * s[0], x[1] + b * s[1]])
                .collect();
            let next = sweeper.sweep(&ahead);
            for (((n, x), s), b) in next.iter().zip(&uv).zip(&mut step).zip(&mut factor) {
                let new = [n[0] - x[0], n[1] - x[1]];
                if guarded && new[0] * s[0] + new[1] * s[1] < 0.0 {
                    *b *= 0.5;
                }
                *s = new;
            }
            next
        } else {
            sweeper.sweep(&uv)
        };
        uv = next;
        if guarded && pushed && (k % CHECK_SWEEPS == 0 || k == sweeps) {
            let stress = sweeper.pairs.stress(&uv);
            // A NaN stress (a vertex gone to infinity) fails the check too.
            if stress.is_finite() && stress <= checked.1 {
                checked = (uv.clone(), stress);
            } else {
                tracing::debug!(
                    "flatten: the stress rose under momentum by sweep {k} ({:.3e} → {stress:.3e}); \
                     plain sweeps from sweep {}",
                    checked.1,
                    k - (k - 1) % CHECK_SWEEPS - 1
                );
                uv = checked.0.clone();
                pushed = false;
            }
        }
    }
    uv
}

/// Flattens a grid mesh (`nu × nv` vertices, row-major, as [`TriMesh::grid`] builds it) on its
/// every `p.coarsen`-th vertex in both directions, and places the other vertices by bilinear
/// interpolation over the coarse cells (the nearest valid one, extended, for a vertex outside
/// every valid coarse cell).
///
/// The meshes the unwrap flattens are a *smoothed* base surface (σ ≥ the cell), so the map to the
/// plane is smooth at the coarse scale: its bilinear interpolation over a coarse cell of side h
/// errs by about h²/8 times its second derivative (~1/8 mm⁻¹ on a finger), 0.4 µm at h = 0.5 mm.
/// The landmark marches and the stress sweeps, most of the flattening's time, run on `coarsen²`
/// times fewer vertices. What is lost is the solve's own resolution: fast marching on the coarse
/// mesh errs more, and on small fingers that shows (docs/algorithms.md: +0.2 points of all-pairs
/// distortion on the child's finger at 2), which is why the default is 1.
/// A vertex more than one coarse cell from any valid one gets NaN (it is left unmapped).
/// `landmarks` are returned as fine vertex indices, the stresses are those of the coarse pairs.
pub fn flatten_grid(
    mesh: &TriMesh,
    nu: usize,
    nv: usize,
    p: &FlattenParams,
    rim_mm: f64,
) -> Result<Flattening, AlgoError> {
    let s = p.coarsen.max(1);
    // Coarse grid size (0 for an empty grid).
    let (nuc, nvc) = (nu.saturating_sub(1) / s + 1, nv.saturating_sub(1) / s + 1);
    // Nothing to coarsen, a coarse grid without a cell, or not a grid of that size: every
    // vertex.
    if s == 1 || nuc < 2 || nvc < 2 || mesh.verts.len() != nu * nv {
        return flatten_mesh(mesh, p, rim_mm);
    }
    let fine = |i: usize, j: usize| j * nu + i;
    let verts: Vec<[f64; 3]> = (0..nuc * nvc)
        .map(|k| {
            let f = fine(k % nuc * s, k / nuc * s);
            if mesh.vert_tris[f].is_empty() {
                [f64::NAN; 3]
            } else {
                mesh.verts[f]
            }
        })
        .collect();
    let coarse = TriMesh::grid(nuc, nvc, verts).largest_component();
    let fc = flatten_mesh(&coarse, p, rim_mm)?;
    let on = |i: usize, j: usize| !coarse.vert_tris[j * nuc + i].is_empty();
    // Each fine vertex bilinearly from the four corners of its coarse cell: the home cell, else
    // the valid cell within one of it whose nearest point is closest (extended beyond it).
    let uv: Vec<[f64; 2]> = (0..nu * nv)
        .into_par_iter()
        .map(|f| {
            const UNMAPPED: [f64; 2] = [f64::NAN; 2];
            if mesh.vert_tris[f].is_empty() {
                return UNMAPPED;
            }
            let (i, j) = (f % nu, f / nu);
            // Fine vertex (i, j) in coarse cell units.
            let (x, y) = (i as f64 / s as f64, j as f64 / s as f64);
            let home = |c: f64, n: usize| (c.floor() as usize).min(n - 2);
            let (hi, hj) = (home(x, nuc), home(y, nvc));
            let gap = |v: f64, lo: usize| (lo as f64 - v).max(v - (lo + 1) as f64).max(0.0);
            let mut best: Option<(f64, usize, usize)> = None;
            for cj in hj.saturating_sub(1)..=(hj + 1).min(nvc - 2) {
                for ci in hi.saturating_sub(1)..=(hi + 1).min(nuc - 2) {
                    if !(on(ci, cj) && on(ci + 1, cj) && on(ci, cj + 1) && on(ci + 1, cj + 1)) {
                        continue;
                    }
                    let d = gap(x, ci).hypot(gap(y, cj));
                    if best.is_none_or(|b| d < b.0) {
                        best = Some((d, ci, cj));
                    }
                }
            }
            let Some((_, ci, cj)) = best else {
                return UNMAPPED;
            };
            let (a, b) = (x - ci as f64, y - cj as f64);
            let k = cj * nuc + ci;
            let c = [k, k + 1, k + nuc, k + nuc + 1].map(|c| fc.uv[c]);
            let w = [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b];
            [0, 1].map(|d| (0..4).map(|n| w[n] * c[n][d]).sum::<f64>())
        })
        .collect();
    let landmarks: Vec<u32> = fc
        .landmarks
        .iter()
        .map(|&l| fine(l as usize % nuc * s, l as usize / nuc * s) as u32)
        .collect();
    Ok(Flattening {
        uv,
        landmarks,
        stress_mds: fc.stress_mds,
        stress_final: fc.stress_final,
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
    /// [`Pairs::new_reference`]'s pairs, each row built on its own, rows in parallel: a row's
    /// pairs are its mesh neighbours (by index, edge lengths), then per landmark in turn either
    /// that landmark at the row's geodesic distance or — in the landmark's own row — every
    /// other used vertex at its distance, exactly the order the reference's visit appends them
    /// in (unit test: every array bit for bit).
    fn new(mesh: &TriMesh, used: &[u32], landmarks: &[u32], rows: &[Vec<f64>]) -> Pairs {
        let n = mesh.verts.len();
        let kept = |d: f64| d > 1e-12;
        let mut in_use = vec![false; n];
        for &v in used {
            in_use[v as usize] = true;
        }
        let neighbours = |v: u32, nb: &mut Vec<u32>| {
            nb.clear();
            nb.extend(
                mesh.vert_tris[v as usize]
                    .iter()
                    .flat_map(|&t| mesh.tris[t as usize])
                    .filter(|&w| w != v),
            );
            nb.sort_unstable();
            nb.dedup();
        };
        // Every pair of row r, in order, to `emit(other, distance)` (kept or not).
        let row_pairs = |r: u32, nb: &mut Vec<u32>, emit: &mut dyn FnMut(u32, f64)| {
            let r_used = in_use[r as usize];
            if r_used {
                let pr = mesh.vertex(r);
                neighbours(r, nb);
                for &w in nb.iter() {
                    emit(w, (mesh.vertex(w) - pr).norm());
                }
            }
            for (k, &l) in landmarks.iter().enumerate() {
                if l == r {
                    for &v in used {
                        if v != r {
                            emit(v, rows[k][v as usize]);
                        }
                    }
                } else if r_used {
                    emit(l, rows[k][r as usize]);
                }
            }
        };
        let counts: Vec<usize> = (0..n as u32)
            .into_par_iter()
            .map_init(Vec::new, |nb, r| {
                let mut c = 0;
                row_pairs(r, nb, &mut |_, d| c += kept(d) as usize);
                c
            })
            .collect();
        let mut start = vec![0usize; n + 1];
        for i in 0..n {
            start[i + 1] = start[i] + counts[i];
        }
        let total = start[n];
        let (mut other, mut dist, mut weight) =
            (vec![0u32; total], vec![0.0; total], vec![0.0; total]);
        // Contiguous groups of rows, each filling its own part of the arrays.
        const GROUP: usize = 256;
        let mut parts = Vec::with_capacity(n.div_ceil(GROUP));
        let (mut o, mut d, mut w) = (&mut other[..], &mut dist[..], &mut weight[..]);
        for g0 in (0..n).step_by(GROUP) {
            let g1 = (g0 + GROUP).min(n);
            let len = start[g1] - start[g0];
            let (o1, o2) = std::mem::take(&mut o).split_at_mut(len);
            let (d1, d2) = std::mem::take(&mut d).split_at_mut(len);
            let (w1, w2) = std::mem::take(&mut w).split_at_mut(len);
            parts.push((g0..g1, o1, d1, w1));
            (o, d, w) = (o2, d2, w2);
        }
        parts
            .into_par_iter()
            .for_each_init(Vec::new, |nb, (rs, o, d, w)| {
                let mut k = 0;
                for r in rs {
                    row_pairs(r as u32, nb, &mut |x, dx| {
                        if kept(dx) {
                            o[k] = x;
                            d[k] = dx;
                            w[k] = 1.0 / (dx * dx);
                            k += 1;
                        }
                    });
                }
            });
        Pairs {
            start,
            other,
            dist,
            weight,
        }
    }

    /// The pairs as first built, in one serial visit (the definition [`Pairs::new`] is tested
    /// against).
    #[cfg(test)]
    fn new_reference(mesh: &TriMesh, used: &[u32], landmarks: &[u32], rows: &[Vec<f64>]) -> Pairs {
        let n = mesh.verts.len();
        // Every pair (row, other, distance) in each row's order: the row's mesh neighbours (by
        // index, edge lengths), then the landmarks in turn (geodesic distances; a landmark's
        // row takes every vertex when its turn comes). Visited twice — to count each row, then
        // to fill it in place — so the pairs are held once, never in per-row lists or in arrays
        // grown by doubling: this is the flattening's heap peak, and the unwrap holds its
        // per-point coordinates through it.
        let visit = |emit: &mut dyn FnMut(u32, u32, f64)| {
            let mut nb: Vec<u32> = Vec::new();
            for &v in used {
                let pv = mesh.vertex(v);
                nb.clear();
                nb.extend(
                    mesh.vert_tris[v as usize]
                        .iter()
                        .flat_map(|&t| mesh.tris[t as usize])
                        .filter(|&w| w != v),
                );
                nb.sort_unstable();
                nb.dedup();
                for &w in &nb {
                    emit(v, w, (mesh.vertex(w) - pv).norm());
                }
            }
            for (k, &l) in landmarks.iter().enumerate() {
                for &v in used {
                    if v == l {
                        continue;
                    }
                    let d = rows[k][v as usize];
                    emit(v, l, d);
                    emit(l, v, d);
                }
            }
        };
        let kept = |d: f64| d > 1e-12;
        let mut start = vec![0usize; n + 1];
        visit(&mut |row, _, d| {
            if kept(d) {
                start[row as usize + 1] += 1;
            }
        });
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let total = start[n];
        let mut p = Pairs {
            other: vec![0; total],
            dist: vec![0.0; total],
            weight: vec![0.0; total],
            start,
        };
        let mut next = p.start[..n].to_vec();
        visit(&mut |row, w, d| {
            if kept(d) {
                let k = &mut next[row as usize];
                p.other[*k] = w;
                p.dist[*k] = d;
                p.weight[*k] = 1.0 / (d * d);
                *k += 1;
            }
        });
        p
    }

    /// Normalised stress: Σ w (|x_i − x_j| − d)² / Σ w d². The lengths by `sqrt`, not `hypot`
    /// (no overflow is possible at these magnitudes, and glibc's `hypot` made the two stress
    /// figures cost as much as a tenth of the unwrap), summed per block of rows in parallel and
    /// then over the blocks in order: the same value on every run and thread count, within
    /// 1e-12 of [`Pairs::stress_reference`] (test).
    fn stress(&self, uv: &[[f64; 2]]) -> f64 {
        const ROWS: usize = 512;
        let n = self.start.len() - 1;
        let blocks: Vec<(f64, f64)> = (0..n.div_ceil(ROWS))
            .into_par_iter()
            .map(|b| {
                let (mut num, mut den) = (0.0, 0.0);
                for i in b * ROWS..((b + 1) * ROWS).min(n) {
                    for k in self.start[i]..self.start[i + 1] {
                        let j = self.other[k] as usize;
                        let (dx, dy) = (uv[i][0] - uv[j][0], uv[i][1] - uv[j][1]);
                        let e = (dx * dx + dy * dy).sqrt() - self.dist[k];
                        num += self.weight[k] * e * e;
                        den += self.weight[k] * self.dist[k] * self.dist[k];
                    }
                }
                (num, den)
            })
            .collect();
        let (num, den) = blocks
            .iter()
            .fold((0.0, 0.0), |(a, b), (n, d)| (a + n, b + d));
        if den > 0.0 { num / den } else { 0.0 }
    }

    /// The stress as first written, row by row (what [`Pairs::stress`] must equal).
    #[cfg(test)]
    fn stress_reference(&self, uv: &[[f64; 2]]) -> f64 {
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

    /// x_i ← Σⱼ wᵢⱼ (xⱼ + dᵢⱼ·(xᵢ − xⱼ)/‖xᵢ − xⱼ‖) / Σⱼ wᵢⱼ — the definition, pair by pair
    /// (the reference the fast [`Sweeper`] is tested against).
    #[cfg(test)]
    fn guttman_sweep_reference(&self, uv: &[[f64; 2]]) -> Vec<[f64; 2]> {
        (0..uv.len())
            .map(|i| {
                let (s, e) = (self.start[i], self.start[i + 1]);
                if s == e {
                    return uv[i];
                }
                let (mut x, mut y, mut wsum) = (0.0, 0.0, 0.0);
                for k in s..e {
                    let j = self.other[k] as usize;
                    let (dx, dy) = (uv[i][0] - uv[j][0], uv[i][1] - uv[j][1]);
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

/// The Guttman sweep, arranged for speed: per pair the weight and w·d are stored (one division
/// per pair instead of two), each row's Σw once, and the row's sum in four independent lanes so
/// the square roots and divisions run four at a time (AVX2) or two (SSE2). `sqrt`, not `hypot`:
/// no overflow is possible at these magnitudes, and glibc's hypot was a quarter of the whole
/// unwrap's instructions. Against the pair-by-pair definition the rounding differs (a different
/// association of the same terms): after 90 sweeps the vertices agree within 1e-9 mm (test).
struct Sweeper<'a> {
    pairs: &'a Pairs,
    wd: Vec<f64>,
    wsum: Vec<f64>,
    level: crate::simd::Level,
}

impl<'a> Sweeper<'a> {
    fn new(pairs: &'a Pairs, level: crate::simd::Level) -> Sweeper<'a> {
        let n = pairs.start.len() - 1;
        Sweeper {
            wd: pairs
                .weight
                .iter()
                .zip(&pairs.dist)
                .map(|(w, d)| w * d)
                .collect(),
            wsum: (0..n)
                .map(|i| {
                    pairs.weight[pairs.start[i]..pairs.start[i + 1]]
                        .iter()
                        .sum()
                })
                .collect(),
            pairs,
            level,
        }
    }

    fn sweep(&self, uv: &[[f64; 2]]) -> Vec<[f64; 2]> {
        let p = self.pairs;
        (0..uv.len())
            .into_par_iter()
            .map(|i| {
                let (s, e) = (p.start[i], p.start[i + 1]);
                if s == e {
                    return uv[i];
                }
                let (x, y) = sweep_row(
                    self.level,
                    uv,
                    uv[i],
                    &p.other[s..e],
                    &p.weight[s..e],
                    &self.wd[s..e],
                );
                [x / self.wsum[i], y / self.wsum[i]]
            })
            .collect()
    }
}

/// Σ w·xⱼ + (w·d/r)·(xᵢ − xⱼ) over one row's pairs, in four lanes: pair k goes to lane k mod 4
/// (the remainder to lane 0), each lane's operations in the same order at every level, and the
/// lanes summed as (0 + 1) + (2 + 3).
fn sweep_row(
    level: crate::simd::Level,
    uv: &[[f64; 2]],
    xi: [f64; 2],
    other: &[u32],
    w: &[f64],
    wd: &[f64],
) -> (f64, f64) {
    let n = other.len().min(w.len()).min(wd.len());
    let body = n / 4 * 4;
    let (mut ax, mut ay) = ([0.0f64; 4], [0.0f64; 4]);
    #[cfg(target_arch = "x86_64")]
    {
        if level == crate::simd::Level::Avx2 && std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe {
                sweep_lanes_avx2(
                    uv,
                    xi,
                    &other[..body],
                    &w[..body],
                    &wd[..body],
                    &mut ax,
                    &mut ay,
                )
            };
        } else {
            sweep_lanes_sse2(
                uv,
                xi,
                &other[..body],
                &w[..body],
                &wd[..body],
                &mut ax,
                &mut ay,
            );
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = level;
        for k in 0..body {
            let (x, y) = pair_term(uv[other[k] as usize], xi, w[k], wd[k]);
            ax[k % 4] += x;
            ay[k % 4] += y;
        }
    }
    for k in body..n {
        let (x, y) = pair_term(uv[other[k] as usize], xi, w[k], wd[k]);
        ax[0] += x;
        ay[0] += y;
    }
    (
        (ax[0] + ax[1]) + (ax[2] + ax[3]),
        (ay[0] + ay[1]) + (ay[2] + ay[3]),
    )
}

/// One pair's term w·xⱼ + (w·d/r)·(xᵢ − xⱼ), as each vector lane computes it.
#[inline(always)]
fn pair_term(q: [f64; 2], xi: [f64; 2], w: f64, wd: f64) -> (f64, f64) {
    let (dx, dy) = (xi[0] - q[0], xi[1] - q[1]);
    let r = (dx * dx + dy * dy).sqrt().max(1e-12);
    let f = wd / r;
    (w * q[0] + f * dx, w * q[1] + f * dy)
}

/// The four lanes as two SSE2 pairs (lanes 0–1, 2–3). `other.len()` is a multiple of 4.
#[cfg(target_arch = "x86_64")]
fn sweep_lanes_sse2(
    uv: &[[f64; 2]],
    xi: [f64; 2],
    other: &[u32],
    w: &[f64],
    wd: &[f64],
    ax: &mut [f64; 4],
    ay: &mut [f64; 4],
) {
    use std::arch::x86_64::*;
    // SAFETY: SSE2 is part of the x86-64 baseline; loads and stores go through checked
    // slices and arrays of exactly two lanes.
    unsafe {
        let (x0, y0) = (_mm_set1_pd(xi[0]), _mm_set1_pd(xi[1]));
        let tiny = _mm_set1_pd(1e-12);
        let mut acc = [
            _mm_loadu_pd(ax[0..2].as_ptr()),
            _mm_loadu_pd(ax[2..4].as_ptr()),
            _mm_loadu_pd(ay[0..2].as_ptr()),
            _mm_loadu_pd(ay[2..4].as_ptr()),
        ];
        for c in (0..other.len()).step_by(4) {
            for h in 0..2 {
                let k = c + 2 * h;
                let (p, q) = (uv[other[k] as usize], uv[other[k + 1] as usize]);
                let px = _mm_set_pd(q[0], p[0]);
                let py = _mm_set_pd(q[1], p[1]);
                let dx = _mm_sub_pd(x0, px);
                let dy = _mm_sub_pd(y0, py);
                let r = _mm_sqrt_pd(_mm_add_pd(_mm_mul_pd(dx, dx), _mm_mul_pd(dy, dy)));
                let f = _mm_div_pd(_mm_loadu_pd(wd[k..k + 2].as_ptr()), _mm_max_pd(r, tiny));
                let wk = _mm_loadu_pd(w[k..k + 2].as_ptr());
                acc[h] = _mm_add_pd(acc[h], _mm_add_pd(_mm_mul_pd(wk, px), _mm_mul_pd(f, dx)));
                acc[2 + h] = _mm_add_pd(
                    acc[2 + h],
                    _mm_add_pd(_mm_mul_pd(wk, py), _mm_mul_pd(f, dy)),
                );
            }
        }
        _mm_storeu_pd(ax[0..2].as_mut_ptr(), acc[0]);
        _mm_storeu_pd(ax[2..4].as_mut_ptr(), acc[1]);
        _mm_storeu_pd(ay[0..2].as_mut_ptr(), acc[2]);
        _mm_storeu_pd(ay[2..4].as_mut_ptr(), acc[3]);
    }
}

/// The four lanes in one AVX2 register each, the same operations as [`sweep_lanes_sse2`]
/// (no FMA). `other.len()` is a multiple of 4.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sweep_lanes_avx2(
    uv: &[[f64; 2]],
    xi: [f64; 2],
    other: &[u32],
    w: &[f64],
    wd: &[f64],
    ax: &mut [f64; 4],
    ay: &mut [f64; 4],
) {
    use std::arch::x86_64::*;
    let (x0, y0) = (_mm256_set1_pd(xi[0]), _mm256_set1_pd(xi[1]));
    let tiny = _mm256_set1_pd(1e-12);
    // SAFETY: loads and stores go through checked slices and arrays of exactly four lanes.
    let (mut sx, mut sy) = unsafe { (_mm256_loadu_pd(ax.as_ptr()), _mm256_loadu_pd(ay.as_ptr())) };
    for c in (0..other.len()).step_by(4) {
        let q = [
            uv[other[c] as usize],
            uv[other[c + 1] as usize],
            uv[other[c + 2] as usize],
            uv[other[c + 3] as usize],
        ];
        let px = _mm256_set_pd(q[3][0], q[2][0], q[1][0], q[0][0]);
        let py = _mm256_set_pd(q[3][1], q[2][1], q[1][1], q[0][1]);
        let dx = _mm256_sub_pd(x0, px);
        let dy = _mm256_sub_pd(y0, py);
        let r = _mm256_sqrt_pd(_mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)));
        // SAFETY: as above.
        let (wdk, wk) = unsafe {
            (
                _mm256_loadu_pd(wd[c..c + 4].as_ptr()),
                _mm256_loadu_pd(w[c..c + 4].as_ptr()),
            )
        };
        let f = _mm256_div_pd(wdk, _mm256_max_pd(r, tiny));
        sx = _mm256_add_pd(
            sx,
            _mm256_add_pd(_mm256_mul_pd(wk, px), _mm256_mul_pd(f, dx)),
        );
        sy = _mm256_add_pd(
            sy,
            _mm256_add_pd(_mm256_mul_pd(wk, py), _mm256_mul_pd(f, dy)),
        );
    }
    // SAFETY: as above.
    unsafe {
        _mm256_storeu_pd(ax.as_mut_ptr(), sx);
        _mm256_storeu_pd(ay.as_mut_ptr(), sy);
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

    /// A grid on a cylinder of radius 7 mm, 2° (0.035 rad) × 0.3 mm a cell, `nu` vertices
    /// around (centred on column 30): each vertex's position, and the true distance between two
    /// vertices (row-major indices) on the unrolled plane.
    fn cylinder_patch(
        nu: usize,
    ) -> (
        impl Fn(f64, f64) -> [f64; 3] + Copy,
        impl Fn(usize, usize) -> f64 + Copy,
    ) {
        let (r, dth, dy) = (7.0, 0.035, 0.3);
        let point = move |i: f64, j: f64| {
            let th = (i - 30.0) * dth;
            [r * th.sin(), j * dy, r * th.cos()]
        };
        let truth = move |i: usize, j: usize| {
            let (ai, aj) = ((i % nu) as f64 * dth * r, (j % nu) as f64 * dth * r);
            let (yi, yj) = ((i / nu) as f64 * dy, (j / nu) as f64 * dy);
            (ai - aj).hypot(yi - yj)
        };
        (point, truth)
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

    /// The fast sweep (every SIMD level this CPU runs) follows the pair-by-pair definition
    /// through 90 sweeps on a doubly curved mesh within 1e-9 mm, and the levels agree bit for bit.
    #[test]
    fn fast_sweep_follows_the_definition_and_levels_agree_bit_for_bit() {
        let (r, n) = (8.0, 41);
        let m = grid_mesh(n, n, |i, j| {
            let (lon, lat) = ((i - 20.0) * 0.04, (j - 20.0) * 0.04);
            [
                r * lat.cos() * lon.sin(),
                r * lat.sin(),
                r * lat.cos() * lon.cos(),
            ]
        });
        let used: Vec<u32> = (0..m.verts.len() as u32).collect();
        let landmarks = farthest_points(&m, &used, 24);
        let rows: Vec<Vec<f64>> = landmarks
            .iter()
            .map(|&l| FastMarching::new(&m).distances(&[l]).to_vec())
            .collect();
        let start = landmark_mds(&rows, &landmarks, m.verts.len(), &used).unwrap();
        let pairs = Pairs::new(&m, &used, &landmarks, &rows);
        // The rows built in parallel are the serial visit's, bit for bit (all vertices used,
        // and a third of them left out).
        let same_pairs = |a: &Pairs, b: &Pairs| {
            assert_eq!(a.start, b.start);
            assert_eq!(a.other, b.other);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.dist), bits(&b.dist));
            assert_eq!(bits(&a.weight), bits(&b.weight));
        };
        same_pairs(&pairs, &Pairs::new_reference(&m, &used, &landmarks, &rows));
        // The blocked stress equals the row-by-row sums within 1e-12 (several blocks; and with
        // rows left empty by vertices outside `used`).
        let stress_close = |p: &Pairs, uv: &[[f64; 2]]| {
            let (fast, reference) = (p.stress(uv), p.stress_reference(uv));
            assert!(reference > 0.0);
            assert!(
                (fast - reference).abs() <= 1e-12 * reference,
                "{fast:e} vs {reference:e}"
            );
        };
        assert!(
            pairs.start.len() > 2 * 512 + 1,
            "{} rows",
            pairs.start.len() - 1
        );
        stress_close(&pairs, &start);
        let half: Vec<u32> = used.iter().copied().filter(|v| v % 3 != 1).collect();
        let half_pairs = Pairs::new(&m, &half, &landmarks, &rows);
        same_pairs(
            &half_pairs,
            &Pairs::new_reference(&m, &half, &landmarks, &rows),
        );
        stress_close(&half_pairs, &start);
        let mut reference = start.clone();
        for _ in 0..90 {
            reference = pairs.guttman_sweep_reference(&reference);
        }
        let mut results = Vec::new();
        for level in crate::simd::available() {
            let sweeper = Sweeper::new(&pairs, level);
            let mut uv = start.clone();
            for _ in 0..90 {
                uv = sweeper.sweep(&uv);
            }
            let worst = uv
                .iter()
                .zip(&reference)
                .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
                .fold(0.0, f64::max);
            assert!(worst <= 1e-9, "{level:?}: {worst} mm from the definition");
            results.push(uv);
        }
        for uv in &results[1..] {
            assert!(
                uv.iter()
                    .zip(&results[0])
                    .all(|(a, b)| a[0].to_bits() == b[0].to_bits()
                        && a[1].to_bits() == b[1].to_bits()),
                "SIMD levels differ"
            );
        }
        // The sweeps moved the vertices (the comparison is not of an unchanged start).
        let moved = start
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a[0] - b[0]).abs())
            .fold(0.0, f64::max);
        assert!(moved > 1e-4, "moved {moved}");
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
    /// with the default sweeps (measured 0.0033% / 0.0037%; 0.5% with the planar-wavefront fast
    /// marching).
    #[test]
    fn cylinder_patch_flattens_near_isometrically() {
        let (nu, nv) = (61, 61); // 120° × 18 mm
        let (point, truth) = cylinder_patch(nu);
        let m = grid_mesh(nu, nv, point);
        let sample: Vec<usize> = (0..nu * nv).step_by(29).collect();
        for sweeps in [0, FlattenParams::default().smacof_sweeps] {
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

    /// Radius of [`sphere_cap`]'s sphere, mm.
    const CAP_RADIUS: f64 = 8.0;

    /// A 61 × 61 grid on a sphere (not developable, like a fingertip), ±48° in longitude and
    /// latitude.
    fn sphere_cap() -> TriMesh {
        let r = CAP_RADIUS;
        grid_mesh(61, 61, |i, j| {
            let (lon, lat) = ((i - 30.0) * 0.028, (j - 30.0) * 0.028);
            [
                r * lat.cos() * lon.sin(),
                r * lat.sin(),
                r * lat.cos() * lon.cos(),
            ]
        })
    }

    /// The great-circle distance between vertices `i` and `j` of [`sphere_cap`].
    fn cap_geodesic(m: &TriMesh, i: usize, j: usize) -> f64 {
        let (a, b) = (
            m.vertex(i as u32) / CAP_RADIUS,
            m.vertex(j as u32) / CAP_RADIUS,
        );
        CAP_RADIUS * a.dot(&b).clamp(-1.0, 1.0).acos()
    }

    /// The sweeps' momentum: the default 25 sweeps at 0.75 bring a spherical cap's local
    /// distortion to what 90 plain sweeps reach, which 25 plain sweeps do not (measured on the
    /// finger family: within 0.011 points of 90 plain sweeps on all 15 cases).
    #[test]
    fn momentum_reaches_ninety_plain_sweeps_in_twenty_five() {
        let m = sphere_cap();
        let truth = |i: usize, j: usize| cap_geodesic(&m, i, j);
        let sample: Vec<usize> = (0..m.verts.len()).step_by(7).collect();
        let local = |sweeps: usize, momentum: f64| {
            let p = FlattenParams {
                smacof_sweeps: sweeps,
                smacof_momentum: momentum,
                ..Default::default()
            };
            let f = flatten_mesh(&m, &p, 0.0).unwrap();
            (distortion(&f, &sample, truth, 3.0), f.stress_final)
        };
        let d = FlattenParams::default();
        assert_eq!((d.smacof_sweeps, d.smacof_momentum), (25, 0.75));
        let (fast, plain_short, plain_long) = (local(25, 0.75), local(25, 0.0), local(90, 0.0));
        // Measured: local 3.108% (stress 1.278e-3) against 3.107% (1.276e-3) after 90 plain
        // sweeps and 3.431% (1.578e-3) after 25.
        assert!(
            fast.0 < 1.01 * plain_long.0 && fast.0 < 0.95 * plain_short.0,
            "local distortion: momentum {}, 25 plain {}, 90 plain {}",
            fast.0,
            plain_short.0,
            plain_long.0
        );
        assert!(
            fast.1 < plain_short.1,
            "stress {} vs {}",
            fast.1,
            plain_short.1
        );
    }

    /// A mesh whose rows come in pairs 0.05 / 0.005 mm apart (heavily weighted short edges,
    /// like a hull's near-coincident vertices): momentum without its guards diverges there,
    /// with them the stress ends below MDS's and near 25 plain sweeps'.
    #[test]
    fn momentum_guards_hold_on_short_heavy_pairs() {
        for gap in [0.1, 0.01] {
            let m = grid_mesh(41, 41, |i, j| {
                let y = 0.5 * ((j / 2.0).floor() + if j % 2.0 == 1.0 { gap } else { 0.0 });
                let x = 0.5 * i;
                [x, y, 0.02 * (x * x + y * y)]
            });
            let used: Vec<u32> = (0..m.verts.len() as u32).collect();
            let corners = crate::algo::geodesic::Corners::new(&m);
            let landmarks = farthest_points(&m, &used, 24);
            let rows: Vec<Vec<f64>> = landmarks
                .iter()
                .map(|&l| FastMarching::sharing(&m, &corners).distances(&[l]).to_vec())
                .collect();
            let uv = landmark_mds(&rows, &landmarks, m.verts.len(), &used).unwrap();
            let pairs = Pairs::new(&m, &used, &landmarks, &rows);
            let sweeper = Sweeper::new(&pairs, crate::simd::detected());
            let mds = pairs.stress(&uv);
            let run = |momentum, guarded| {
                pairs.stress(&refine_with(
                    &sweeper,
                    uv.clone(),
                    mds,
                    25,
                    momentum,
                    guarded,
                ))
            };
            let (unguarded, guarded, plain) = (run(0.75, false), run(0.75, true), run(0.0, false));
            // Measured: MDS 2.4e-5 / 3.1e-5; unguarded 6e6 / 2e8; guarded 1.66e-5 / 2.88e-5
            // against 1.57e-5 / 2.87e-5 plain.
            assert!(
                unguarded.is_nan() || unguarded > 10.0 * mds,
                "gap {gap}: unguarded {unguarded:e}, MDS {mds:e}"
            );
            assert!(
                guarded < mds && guarded < 1.1 * plain,
                "gap {gap}: guarded {guarded:e}, MDS {mds:e}, plain {plain:e}"
            );
        }
    }

    /// On a spherical cap (not developable, like a fingertip) plain MDS spreads the unavoidable
    /// distortion evenly; the d⁻²-weighted stress refinement moves it out of short distances.
    #[test]
    fn refinement_beats_plain_mds_on_local_distances_of_a_sphere_cap() {
        let m = sphere_cap();
        let truth = |i: usize, j: usize| cap_geodesic(&m, i, j);
        let sample: Vec<usize> = (0..m.verts.len()).step_by(7).collect();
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
        // Measured: 4.0% → 3.1% with the default sweeps (2.9% after 200 plain ones).
        assert!(
            l1 < 0.9 * l0,
            "local distortion: refined {l1}, plain MDS {l0}"
        );
        assert!(refined.stress_final < refined.stress_mds);
    }

    /// Flattening a grid mesh on every 2nd or 3rd vertex and interpolating the rest stays
    /// near isometric on a cylinder patch, measured on vertices off the coarse grid (62 columns:
    /// at 3 the last is extrapolated); the coarse solve's error grows with the coarse cell
    /// (measured 0.0037%, 0.022%, 0.067% at 1, 2, 3). With a hole, every vertex that has a
    /// triangle is still placed and no other; the geodesics then detour around the hole (0.47% at
    /// 1 against the unrolled plane, 0.69% at 2 and 3), so only the growth is bounded there.
    #[test]
    fn coarsened_grid_flattening_interpolates_isometrically() {
        let (nu, nv) = (62, 61); // 122° × 18 mm
        let (point, truth) = cylinder_patch(nu);
        // Off the stride-2 and stride-3 grids.
        let sample: Vec<usize> = (0..nu * nv)
            .filter(|k| k % 6 == 1 && (k / nu) % 6 == 1)
            .collect();
        let whole = grid_mesh(nu, nv, point);
        let holed = grid_mesh(nu, nv, |i, j| {
            if (i - 20.0).hypot(j - 40.0) < 4.5 {
                [f64::NAN; 3]
            } else {
                point(i, j)
            }
        });
        // A grid narrower than one coarse cell is flattened whole, not indexed out of range.
        let narrow = grid_mesh(4, nv, point);
        let f = flatten_grid(
            &narrow,
            4,
            nv,
            &FlattenParams {
                coarsen: 4,
                landmarks: 6,
                ..Default::default()
            },
            0.0,
        )
        .unwrap();
        assert!(f.uv.iter().flatten().all(|c| c.is_finite()));
        for coarsen in [1, 2, 3] {
            let p = FlattenParams {
                coarsen,
                ..Default::default()
            };
            for (name, m) in [("whole", &whole), ("holed", &holed)] {
                let f = flatten_grid(m, nu, nv, &p, 0.0).unwrap();
                for v in 0..nu * nv {
                    let placed = f.uv[v].iter().all(|c| c.is_finite());
                    assert_eq!(
                        placed,
                        !m.vert_tris[v].is_empty(),
                        "{name}, coarsen {coarsen}: vertex {v}"
                    );
                }
                let sample: Vec<usize> = sample
                    .iter()
                    .copied()
                    .filter(|&v| !m.vert_tris[v].is_empty())
                    .collect();
                let e = distortion(&f, &sample, truth, f64::INFINITY);
                let bound = if name == "whole" { 0.001 } else { 0.01 };
                assert!(e < bound, "{name}, coarsen {coarsen}: distortion {e}");
                assert!(
                    f.landmarks
                        .iter()
                        .all(|&l| !m.vert_tris[l as usize].is_empty()),
                    "{name}: a landmark off the mesh"
                );
            }
        }
    }
}
