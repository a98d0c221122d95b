//! Merging the cameras' organised point grids into one cloud without doubled layers.
//!
//! Where cameras overlap, each surface patch is kept from the one camera that sees it best (the
//! smallest angle between its viewing ray and the surface normal, which sets both lateral
//! resolution and depth precision). A point of camera `i` is dropped when another camera `j`
//! projects it onto a pixel whose own point lies within `overlap_tolerance_mm` (so it is the same
//! surface, not an occluded one) and `j` views that pixel more squarely. The normals used for the
//! choice are taken over ±`normal_span_px` pixels, wide enough to average out the ridge slopes
//! (up to ~20°) that would otherwise make the choice flicker at ridge scale along a seam.
//! Projections that cannot change the outcome are skipped (`CosineGrids`).

use super::camera::Pinhole;
use super::triangulate::CameraPoints;
use crate::types::PointCloud;
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MergeParams {
    /// Two cameras' points closer than this are the same surface, mm.
    pub overlap_tolerance_mm: f64,
    /// Half-width of the grid stencil for the normals that rank cameras, pixels.
    pub normal_span_px: u32,
    /// Keep every `stride`-th pixel of each grid in both directions (1 keeps all).
    pub stride: u32,
}

impl Default for MergeParams {
    fn default() -> Self {
        MergeParams {
            overlap_tolerance_mm: 0.2,
            normal_span_px: 10,
            stride: 1,
        }
    }
}

/// One camera's contribution.
pub struct MergeView<'a> {
    pub camera: &'a Pinhole,
    pub points: &'a CameraPoints,
    /// Per-pixel texture in DN, for the cloud's colour.
    pub texture: &'a [f32],
    /// Full scale of the texture (255 for 8-bit frames).
    pub full_scale: f32,
}

/// One view's outward unit normals and view cosines, per pixel as two planes (NaN where
/// undefined), and its count of valid points. The ranking and the cosine grids read only the
/// cosines, a quarter of the bytes of the normals with them.
pub struct ViewNormals {
    pub dir: Vec<[f32; 3]>,
    pub cos: Vec<f32>,
    /// Pixels with a point (a finite x), the view's offered points.
    pub valid: usize,
}

/// Outward unit normals and view cosines of an organised grid (NaN normal where undefined).
///
/// Per pixel, the normal is the cross product of the grid's two differences across the widest
/// symmetric stencil (up to `span` pixels each way) whose ends are both valid, oriented toward
/// the camera; the view cosine is its dot product with the unit direction to the camera centre.
/// Each row is done in two passes: the stencils (scalar: a search, mostly ending at its first
/// try) write the differences and view vectors as columns of numbers, and the arithmetic then
/// runs over those columns with no branch, vectorised and dispatched at run time
/// ([`crate::simd`]). The same operations in the same order as [`grid_normals_reference`], so
/// the same bits at every level (unit test).
pub fn grid_normals(points: &CameraPoints, camera_centre: &Vector3<f64>, span: u32) -> ViewNormals {
    grid_normals_at(crate::simd::detected(), points, camera_centre, span)
}

fn grid_normals_at(
    level: crate::simd::Level,
    points: &CameraPoints,
    camera_centre: &Vector3<f64>,
    span: u32,
) -> ViewNormals {
    let (w, h) = (points.width as usize, points.height as usize);
    let k = span.max(1) as usize;
    // Zeroed, so fresh pages with no fill pass over them: each row writes all of its pixels.
    let mut dir = vec![[0f32; 3]; w * h];
    let mut cos = vec![0f32; w * h];
    let at = |i: usize| {
        let p = points.points[i];
        [p[0] as f64, p[1] as f64, p[2] as f64]
    };
    let valid = |i: usize| points.points[i][0].is_finite();
    let valid_per_row: Vec<usize> = dir
        .par_chunks_mut(w.max(1))
        .zip(cos.par_chunks_mut(w.max(1)))
        .enumerate()
        .map_init(
            || NormalRows::new(w),
            |rows, (row, (dir, cos))| {
                dir.fill([f32::NAN; 3]);
                cos.fill(f32::NAN);
                rows.cols.clear();
                let mut valid_here = 0;
                for col in 0..w {
                    let i = row * w + col;
                    if !valid(i) {
                        continue;
                    }
                    valid_here += 1;
                    // The widest symmetric stencil up to k whose ends are both valid.
                    let du = (1..=k)
                        .rev()
                        .find(|&d| col >= d && col + d < w && valid(i - d) && valid(i + d));
                    let dv = (1..=k)
                        .rev()
                        .find(|&d| row >= d && row + d < h && valid(i - d * w) && valid(i + d * w));
                    let (Some(du), Some(dv)) = (du, dv) else {
                        continue;
                    };
                    let n = rows.cols.len();
                    let (p, (u0, u1), (v0, v1)) = (
                        at(i),
                        (at(i - du), at(i + du)),
                        (at(i - dv * w), at(i + dv * w)),
                    );
                    for c in 0..3 {
                        rows.du[c][n] = u1[c] - u0[c];
                        rows.dv[c][n] = v1[c] - v0[c];
                        rows.view[c][n] = camera_centre[c] - p[c];
                    }
                    rows.cols.push(col as u32);
                }
                normals_from_columns(level, rows, rows.cols.len());
                for (j, &col) in rows.cols.iter().enumerate() {
                    let o = &rows.out;
                    dir[col as usize] = [o[0][j], o[1][j], o[2][j]];
                    cos[col as usize] = o[3][j];
                }
                valid_here
            },
        )
        .collect();
    ViewNormals {
        dir,
        cos,
        valid: valid_per_row.iter().sum(),
    }
}

/// One row's stencil results as columns (x, y, z apart), and the normals made from them.
struct NormalRows {
    cols: Vec<u32>,
    du: [Vec<f64>; 3],
    dv: [Vec<f64>; 3],
    view: [Vec<f64>; 3],
    out: [Vec<f32>; 4],
}

impl NormalRows {
    fn new(w: usize) -> NormalRows {
        let col = || vec![0.0; w];
        let col32 = || vec![0.0f32; w];
        NormalRows {
            cols: Vec::with_capacity(w),
            du: [col(), col(), col()],
            dv: [col(), col(), col()],
            view: [col(), col(), col()],
            out: [col32(), col32(), col32(), col32()],
        }
    }
}

crate::simd::dispatch! {
    /// [`normals_from_columns_body`] compiled for `level` (identical results at every level).
    fn normals_from_columns(rows: &mut NormalRows, n: usize) => normals_from_columns_body
}

/// The normal and view cosine of each of the first `n` columns: nalgebra's `cross`,
/// `try_normalize(1e-12)`, `normalize` and `dot` written out (the same operations in the same
/// order; NaN where the cross product is shorter than 1e-12), branch-free so it vectorises.
#[inline(always)]
fn normals_from_columns_body(rows: &mut NormalRows, n: usize) {
    let [ux, uy, uz] = &rows.du;
    let [vx, vy, vz] = &rows.dv;
    let [wx, wy, wz] = &rows.view;
    let (ux, uy, uz, vx, vy, vz) = (&ux[..n], &uy[..n], &uz[..n], &vx[..n], &vy[..n], &vz[..n]);
    let (wx, wy, wz) = (&wx[..n], &wy[..n], &wz[..n]);
    let [ox, oy, oz, oq] = &mut rows.out;
    let (ox, oy, oz, oq) = (&mut ox[..n], &mut oy[..n], &mut oz[..n], &mut oq[..n]);
    for j in 0..n {
        let cx = uy[j] * vz[j] - uz[j] * vy[j];
        let cy = uz[j] * vx[j] - ux[j] * vz[j];
        let cz = ux[j] * vy[j] - uy[j] * vx[j];
        let len = (cx * cx + cy * cy + cz * cz).sqrt();
        let (nx, ny, nz) = (cx / len, cy / len, cz / len);
        let vlen = (wx[j] * wx[j] + wy[j] * wy[j] + wz[j] * wz[j]).sqrt();
        let (ex, ey, ez) = (wx[j] / vlen, wy[j] / vlen, wz[j] / vlen);
        let flip = nx * ex + ny * ey + nz * ez < 0.0;
        let (nx, ny, nz) = if flip { (-nx, -ny, -nz) } else { (nx, ny, nz) };
        let q = nx * ex + ny * ey + nz * ez;
        // `try_normalize`'s refusal, written as it is (a NaN length passes it and makes NaNs).
        let ok = len > 1e-12 || len.is_nan();
        ox[j] = if ok { nx as f32 } else { f32::NAN };
        oy[j] = if ok { ny as f32 } else { f32::NAN };
        oz[j] = if ok { nz as f32 } else { f32::NAN };
        oq[j] = if ok { q as f32 } else { f32::NAN };
    }
}

/// The normals as first written, pixel by pixel with nalgebra (what [`grid_normals`] must
/// reproduce bit for bit).
#[cfg(test)]
fn grid_normals_reference(
    points: &CameraPoints,
    camera_centre: &Vector3<f64>,
    span: u32,
) -> Vec<[f32; 4]> {
    let (w, h) = (points.width as usize, points.height as usize);
    let k = span.max(1) as usize;
    let mut out = vec![[f32::NAN; 4]; w * h];
    for row in 0..h {
        for col in 0..w {
            let o = &mut out[row * w + col];
            let i = row * w + col;
            let Some(p) = points.get(i) else { continue };
            // The widest symmetric stencil up to k whose ends are both valid.
            let pick = |a: Option<usize>, b: Option<usize>| match (
                a.and_then(|a| points.get(a)),
                b.and_then(|b| points.get(b)),
            ) {
                (Some(x), Some(y)) => Some(y - x),
                _ => None,
            };
            let du = (1..=k)
                .rev()
                .find_map(|d| pick((col >= d).then(|| i - d), (col + d < w).then(|| i + d)));
            let dv = (1..=k).rev().find_map(|d| {
                pick(
                    (row >= d).then(|| i - d * w),
                    (row + d < h).then(|| i + d * w),
                )
            });
            let (Some(du), Some(dv)) = (du, dv) else {
                continue;
            };
            let Some(mut n) = du.cross(&dv).try_normalize(1e-12) else {
                continue;
            };
            let view = (camera_centre - p).normalize();
            if n.dot(&view) < 0.0 {
                n = -n;
            }
            *o = [n.x as f32, n.y as f32, n.z as f32, n.dot(&view) as f32];
        }
    }
    out
}

/// Replaces each valid view cosine by its mean over a (2r+1)² window of valid pixels (a
/// separable box filter that skips holes), so the camera ranking varies smoothly and the seams
/// between cameras are clean lines rather than ridge-scale interleaving.
fn smooth_view_cosines(n: &mut [f32], w: usize, r: usize) {
    let h = n.len() / w.max(1);
    let valid = |v: f32| v.is_finite();
    // Row pass: running sums of (value, count).
    let mut tmp = vec![(0f32, 0f32); n.len()];
    tmp.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(row, out)| {
            let src = &n[row * w..(row + 1) * w];
            let (mut s, mut c) = (0f32, 0f32);
            let add = |s: &mut f32, c: &mut f32, v: f32, sign: f32| {
                if valid(v) {
                    *s += sign * v;
                    *c += sign;
                }
            };
            for v in &src[..r.min(w)] {
                add(&mut s, &mut c, *v, 1.0);
            }
            for x in 0..w {
                if x + r < w {
                    add(&mut s, &mut c, src[x + r], 1.0);
                }
                if x > r {
                    add(&mut s, &mut c, src[x - r - 1], -1.0);
                }
                out[x] = (s, c);
            }
        });
    // Column pass on the row sums, every column's running sum advanced a row at a time (the
    // same additions per column, in the same order, as walking each column down — but over
    // contiguous rows), written back where the pixel itself is valid.
    let (mut s, mut c) = (vec![0f32; w], vec![0f32; w]);
    for y in 0..r.min(h) {
        for (x, t) in tmp[y * w..(y + 1) * w].iter().enumerate() {
            s[x] += t.0;
            c[x] += t.1;
        }
    }
    for y in 0..h {
        if y + r < h {
            for (x, t) in tmp[(y + r) * w..(y + r + 1) * w].iter().enumerate() {
                s[x] += t.0;
                c[x] += t.1;
            }
        }
        if y > r {
            for (x, t) in tmp[(y - r - 1) * w..(y - r) * w].iter().enumerate() {
                s[x] -= t.0;
                c[x] -= t.1;
            }
        }
        for (x, p) in n[y * w..(y + 1) * w].iter_mut().enumerate() {
            if p.is_finite() {
                *p = if c[x] > 0.5 { s[x] / c[x] } else { f32::NAN };
            }
        }
    }
}

/// Where one view's triangulated points went in the merge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct MergeCounts {
    /// Triangulated points offered.
    pub offered: usize,
    pub kept: usize,
    /// Skipped by `stride`.
    pub stride: usize,
    /// No normal: the grid stencil around the point lacks a valid pair of neighbours in a
    /// direction (isolated points, one-pixel slivers).
    pub no_normal_stencil: usize,
    /// The same surface is kept from a camera that views it more squarely.
    pub seen_better_elsewhere: usize,
}

/// Merges the views into one cloud with normals, gray colours and per-point origins; also returns
/// each view's counts, so no point is dropped without a cause.
pub fn merge_views(views: &[MergeView], params: &MergeParams) -> (PointCloud, Vec<MergeCounts>) {
    merge(views, params, true)
}

/// [`merge_views`] without its pre-filter: every point is projected into every other camera.
/// The reference the fast path is tested against (the same cloud, bit for bit).
pub fn merge_views_exhaustive(
    views: &[MergeView],
    params: &MergeParams,
) -> (PointCloud, Vec<MergeCounts>) {
    merge(views, params, false)
}

fn merge(
    views: &[MergeView],
    params: &MergeParams,
    prefilter: bool,
) -> (PointCloud, Vec<MergeCounts>) {
    let t0 = std::time::Instant::now();
    // The views at once: each view's smoothing has serial stretches the others can fill.
    let normals: Vec<ViewNormals> = views
        .par_iter()
        .map(|v| {
            let mut n = grid_normals(v.points, &v.camera.centre_mm(), params.normal_span_px);
            smooth_view_cosines(
                &mut n.cos,
                v.points.width as usize,
                params.normal_span_px as usize,
            );
            n
        })
        .collect();
    let grids: Option<CosineGrids> =
        prefilter.then(|| CosineGrids::new(views, &normals, params.overlap_tolerance_mm as f32));
    let t_normals = t0.elapsed();
    let (mut t_rank, mut t_gather) = (std::time::Duration::ZERO, std::time::Duration::ZERO);
    let stride = params.stride.max(1) as usize;
    let tol2 = (params.overlap_tolerance_mm * params.overlap_tolerance_mm) as f32;
    let mut cloud = PointCloud {
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
        origin: Some(Vec::new()),
        ..PointCloud::default()
    };
    let mut counts = Vec::with_capacity(views.len());
    let mut kept_all: Vec<(u16, u32)> = Vec::new();
    for (ci, view) in views.iter().enumerate() {
        let w = view.points.width as usize;
        let mut c = MergeCounts {
            offered: normals[ci].valid,
            ..MergeCounts::default()
        };
        let cos = &normals[ci].cos;
        let t1 = std::time::Instant::now();
        // One pass per row: the kept pixels and the two counted causes.
        let per_row: Vec<(Vec<u32>, usize, usize)> = (0..view.points.height as usize)
            .into_par_iter()
            .map(|row| {
                let (mut kept, mut no_normal, mut elsewhere) = (Vec::new(), 0usize, 0usize);
                if row % stride != 0 {
                    return (kept, 0, 0);
                }
                for col in (0..w).step_by(stride) {
                    let i = row * w + col;
                    let q = cos[i];
                    if !q.is_finite() {
                        // A hole, or a point without a normal. Told apart here only when
                        // `stride` skips pixels: with every pixel taken, the points without a
                        // normal are the valid ones not ranked (counted below), and the
                        // points' plane is not read where there is no cosine.
                        if stride > 1 && view.points.points[i][0].is_finite() {
                            no_normal += 1;
                        }
                    } else if better_elsewhere(views, &normals, grids.as_ref(), ci, i, q, tol2) {
                        elsewhere += 1;
                    } else {
                        kept.push(i as u32);
                    }
                }
                (kept, no_normal, elsewhere)
            })
            .collect();
        c.seen_better_elsewhere = per_row.iter().map(|r| r.2).sum();
        let per_row_no_normal: usize = per_row.iter().map(|r| r.1).sum();
        let kept: Vec<Vec<u32>> = per_row.into_iter().map(|r| r.0).collect();
        c.kept = kept.iter().map(Vec::len).sum();
        // A finite cosine implies a point (its view vector is finite), so with every pixel
        // taken each valid point is kept, seen better elsewhere, or without a normal.
        c.no_normal_stencil = if stride > 1 {
            per_row_no_normal
        } else {
            c.offered - c.kept - c.seen_better_elsewhere
        };
        c.stride = c.offered - c.kept - c.no_normal_stencil - c.seen_better_elsewhere;
        counts.push(c);
        t_rank += t1.elapsed();
        kept_all.extend(kept.into_iter().flatten().map(|i| (ci as u16, i)));
    }
    // Every kept point's attributes, in view then pixel order, filled in parallel.
    let t1 = std::time::Instant::now();
    let view_of = |o: &(u16, u32)| (&views[o.0 as usize], o.1 as usize);
    cloud.points = kept_all
        .par_iter()
        .map(|o| {
            let (v, i) = view_of(o);
            v.points.points[i]
        })
        .collect();
    cloud.normals = Some(
        kept_all
            .par_iter()
            .map(|o| normals[o.0 as usize].dir[o.1 as usize])
            .collect(),
    );
    cloud.colors = Some(
        kept_all
            .par_iter()
            .map(|o| {
                let (v, i) = view_of(o);
                let g =
                    super::round_f32(v.texture[i] / v.full_scale * 255.0).clamp(0.0, 255.0) as u8;
                [g, g, g]
            })
            .collect(),
    );
    cloud.origin = Some(kept_all);
    t_gather += t1.elapsed();
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "merge {} views: normals, cosine smoothing and cosine grids {:.1} ms, ranking {:.1} ms, \
         gathering {:.1} ms",
        views.len(),
        ms(t_normals),
        ms(t_rank),
        ms(t_gather)
    );
    (cloud, counts)
}

/// Per view, the greatest view cosine of its points in each cell of a box grid over all views'
/// points, dilated by one cell: every point of the view within the overlap tolerance of a
/// position (cells ≥ 2 × the tolerance) is counted in that position's cell. A point whose
/// cosine is above that maximum, for a view, cannot be seen better by it: the projection into
/// that view is skipped, and the outcome is the exhaustive one's.
struct CosineGrids {
    min: [f32; 3],
    inv_cell: f32,
    dims: [usize; 3],
    /// Per view, `dims` cells, x fastest; −∞ where the view has no point near.
    max: Vec<Vec<f32>>,
}

/// Cells per view grid at most (4 MB of f32): a larger extent gets larger cells.
const MAX_GRID_CELLS: f64 = 1_048_576.0;

impl CosineGrids {
    fn new(views: &[MergeView], normals: &[ViewNormals], tol_mm: f32) -> CosineGrids {
        let usable = |v: usize, i: usize| {
            let p = views[v].points.points[i];
            (normals[v].cos[i].is_finite() && p.iter().all(|c| c.is_finite())).then_some(p)
        };
        // The bounds from every 8th pixel of every 8th row, widened by a cell: the grid need not
        // hold every point (one outside is counted in the nearest cell, which only widens what
        // that cell may beat, and a point tested outside the grid is always projected).
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for (v, view) in views.iter().enumerate() {
            let w = view.points.width as usize;
            for row in (0..view.points.height as usize).step_by(8) {
                for i in (row * w..(row + 1) * w).step_by(8) {
                    if let Some(p) = usable(v, i) {
                        for k in 0..3 {
                            lo[k] = lo[k].min(p[k]);
                            hi[k] = hi[k].max(p[k]);
                        }
                    }
                }
            }
        }
        if lo[0] > hi[0] {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let mut cell = 2.0 * tol_mm.max(1e-3) as f64;
        let lo = lo.map(|c| c - cell as f32);
        // Extent in f64: a cloud with far outliers (up to f32's range) must not overflow it or
        // the cell count.
        let ext: Vec<f64> = (0..3).map(|k| hi[k] as f64 - lo[k] as f64 + cell).collect();
        let count = |c: f64| ext.iter().map(|e| (e / c).floor() + 1.0).product::<f64>();
        while count(cell) > MAX_GRID_CELLS {
            cell *= 1.5;
        }
        let inv_cell = (1.0 / cell) as f32;
        let dims = [0, 1, 2].map(|k| ((ext[k] / cell).floor() as usize + 1).max(1));
        let mut g = CosineGrids {
            min: lo,
            inv_cell,
            dims,
            max: Vec::new(),
        };
        // Each view's pixels in parallel chunks, each into a grid of its own, the grids then
        // combined: a greatest value does not depend on the order it is taken in (no NaN is
        // ever compared: only finite cosines are entered), so these are the grids of one pass.
        let cells = dims[0] * dims[1] * dims[2];
        g.max = (0..views.len())
            .into_par_iter()
            .map(|v| {
                let mut m = views[v]
                    .points
                    .points
                    .par_chunks(64 * 1024)
                    .zip(normals[v].cos.par_chunks(64 * 1024))
                    .fold(
                        || vec![f32::NEG_INFINITY; cells],
                        |mut m, (ps, qs)| {
                            for (p, &q) in ps.iter().zip(qs) {
                                if q.is_finite() && p.iter().all(|c| c.is_finite()) {
                                    let c = g.clamped_cell(*p);
                                    m[c] = m[c].max(q);
                                }
                            }
                            m
                        },
                    )
                    .reduce_with(|mut a, b| {
                        a.iter_mut().zip(&b).for_each(|(x, y)| *x = x.max(*y));
                        a
                    })
                    .unwrap_or_else(|| vec![f32::NEG_INFINITY; cells]);
                dilate(&mut m, dims);
                m
            })
            .collect();
        g
    }

    /// `p` in cell units along each axis (not floored: out of range outside the grid).
    ///
    /// The cell along an axis is the floor of this, but [`CosineGrids::cell`] and
    /// [`CosineGrids::clamped_cell`] take it only where it is ≥ 0 (or clamp it to 0), and there
    /// the conversion to an integer, which truncates, floors: the same cells as `f32::floor`
    /// (which is a libm call on baseline x86-64, three per point), for every input.
    fn coords(&self, p: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| (p[k] - self.min[k]) * self.inv_cell)
    }

    /// The cell holding `p`, None outside the grid. (floor(x) ≥ 0 ⇔ x ≥ 0, and for those
    /// floor(x) < n ⇔ x < n.)
    fn cell(&self, p: [f32; 3]) -> Option<usize> {
        let c = self.coords(p);
        let inside = (0..3).all(|k| c[k] >= 0.0 && c[k] < self.dims[k] as f32);
        inside.then(|| self.index(c.map(|v| v as usize)))
    }

    /// The cell holding `p`, or the nearest one.
    fn clamped_cell(&self, p: [f32; 3]) -> usize {
        let c = self.coords(p);
        self.index([0, 1, 2].map(|k| (c[k].max(0.0) as usize).min(self.dims[k] - 1)))
    }

    fn index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// Whether view `v` may have a point within the tolerance of a point in `cell`
    /// ([`CosineGrids::cell`], found once for all views) whose cosine is ≥ `q`.
    fn may_beat(&self, v: usize, cell: Option<usize>, q: f32) -> bool {
        cell.is_none_or(|c| self.max[v][c] >= q)
    }
}

/// Greatest value over each cell's 3 × 3 × 3 neighbourhood, in place (three separable passes).
fn dilate(m: &mut [f32], dims: [usize; 3]) {
    let stride = [1, dims[0], dims[0] * dims[1]];
    let mut line = Vec::new();
    for axis in 0..3 {
        let (n, s) = (dims[axis], stride[axis]);
        if n < 2 {
            continue;
        }
        // Each line along `axis` once, from its first cell: the cells whose index along `axis`
        // is 0, i.e. `block` + `within` for every block of n · s cells and every `within` < s.
        let len = m.len();
        let starts = (0..len)
            .step_by(n * s)
            .flat_map(|block| (block..block + s).take_while(move |&i| i < len));
        for start in starts {
            line.clear();
            line.extend((0..n).map(|t| m[start + t * s]));
            for t in 0..n {
                let a = line[t.saturating_sub(1)].max(line[(t + 1).min(n - 1)]);
                m[start + t * s] = line[t].max(a);
            }
        }
    }
}

/// Whether another view sees point `i` of view `ci` as the same surface, more squarely.
fn better_elsewhere(
    views: &[MergeView],
    normals: &[ViewNormals],
    grids: Option<&CosineGrids>,
    ci: usize,
    i: usize,
    q: f32,
    tol2: f32,
) -> bool {
    let p = views[ci].points.points[i];
    let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let cell = grids.map(|g| g.cell(p));
    views.iter().enumerate().any(|(cj, other)| {
        if cj == ci || grids.is_some_and(|g| !g.may_beat(cj, cell.flatten(), q)) {
            return false;
        }
        let Some([u, v]) = other.camera.project(&pv) else {
            return false;
        };
        let (col, row) = (super::round_f64(u), super::round_f64(v));
        if col < 0.0
            || row < 0.0
            || col >= other.points.width as f64
            || row >= other.points.height as f64
        {
            return false;
        }
        let j = row as usize * other.points.width as usize + col as usize;
        let qj = normals[cj].cos[j];
        if !qj.is_finite() {
            return false; // no point there, or no normal (a finite cosine implies a point)
        }
        let pj = other.points.points[j];
        let d2 = (0..3).map(|k| (pj[k] - p[k]).powi(2)).sum::<f32>();
        d2 < tol2 && (qj > q || (qj == q && cj < ci))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two-pass normals equal the pixel-by-pixel definition bit for bit at every SIMD
    /// level: a ridged surface with scattered holes, a missing block, a row of repeated points
    /// (a zero cross product, refused) and the borders, at stencils of 1, 3 and 10 pixels.
    #[test]
    fn grid_normals_equal_the_pixel_by_pixel_definition_bit_for_bit() {
        let (w, h) = (97usize, 61usize);
        let mut rnd = crate::algo::test_shapes::uniform(0x2545_f491_4f6c_dd1du64);
        let points: Vec<[f32; 3]> = (0..w * h)
            .map(|i| {
                let (c, r) = ((i % w) as f64, (i / w) as f64);
                let hole = rnd() < 0.12 || ((30.0..40.0).contains(&c) && (20.0..26.0).contains(&r));
                if hole {
                    return [f32::NAN; 3];
                }
                // Row 45 repeats one point: its horizontal differences are zero.
                let x = if r == 45.0 { 0.0 } else { c * 0.05 };
                let z = 40.0 + 0.3 * (x * 9.0).sin() + 0.01 * r + 0.002 * rnd();
                [x as f32, (r * 0.05) as f32, z as f32]
            })
            .collect();
        let cp = CameraPoints {
            width: w as u32,
            height: h as u32,
            points,
        };
        let centre = Vector3::new(1.0, 2.0, 140.0);
        for span in [1, 3, 10] {
            let want = grid_normals_reference(&cp, &centre, span);
            let defined = want.iter().filter(|n| n[3].is_finite()).count();
            assert!(defined > w * h / 3, "span {span}: {defined} normals");
            for level in crate::simd::available() {
                let got = grid_normals_at(level, &cp, &centre, span);
                assert_eq!(got.valid, cp.valid(), "span {span}");
                for (i, r) in want.iter().enumerate() {
                    let g = got.dir[i];
                    assert_eq!(
                        [g[0], g[1], g[2], got.cos[i]].map(f32::to_bits),
                        r.map(f32::to_bits),
                        "span {span}, {}: pixel {i}",
                        level.name()
                    );
                }
            }
        }
    }

    fn cam(x: f64) -> Pinhole {
        let (rotation, translation_mm) = Pinhole::look_at(
            Vector3::new(x, 0.0, 100.0),
            Vector3::zeros(),
            Vector3::new(0.0, 1.0, 0.0),
        )
        .unwrap();
        Pinhole {
            width: 80,
            height: 60,
            fx: 800.0,
            fy: 800.0,
            cx: 39.5,
            cy: 29.5,
            distortion: Default::default(),
            rotation,
            translation_mm,
        }
    }

    /// The views of `cams` with their point grids and one texture.
    fn views_of<'a>(
        cams: &'a [Pinhole],
        grids: &'a [CameraPoints],
        tex: &'a [f32],
    ) -> Vec<MergeView<'a>> {
        cams.iter()
            .zip(grids)
            .map(|(c, g)| MergeView {
                camera: c,
                points: g,
                texture: tex,
                full_scale: 255.0,
            })
            .collect()
    }

    /// Two cameras see the same plane z = 0: every plane point is kept once, from the camera that
    /// sees it more squarely, so no two merged points coincide.
    #[test]
    fn overlapping_views_give_a_single_layer() {
        let cams = [cam(-20.0), cam(30.0)];
        let grids: Vec<CameraPoints> = cams
            .iter()
            .map(|c| {
                let rays = crate::algo::camera::RayTable::new(c);
                let points = (0..rays.dirs.len())
                    .map(|i| {
                        let d = rays.dir(i);
                        let p = rays.origin_mm + d * (-rays.origin_mm.z / d.z);
                        [p.x as f32, p.y as f32, p.z as f32]
                    })
                    .collect();
                CameraPoints {
                    width: c.width,
                    height: c.height,
                    points,
                }
            })
            .collect();
        let tex = vec![100.0; 80 * 60];
        let views = views_of(&cams, &grids, &tex);
        let (cloud, counts) = merge_views(
            &views,
            &MergeParams {
                normal_span_px: 2,
                ..Default::default()
            },
        );
        let origin = cloud.origin.as_ref().unwrap();
        let from = |c| origin.iter().filter(|o| o.0 == c).count();
        for (ci, c) in counts.iter().enumerate() {
            assert_eq!(c.kept, from(ci as u16));
            assert_eq!(c.offered, 80 * 60, "every plane pixel triangulates");
            assert_eq!(
                c.offered,
                c.kept + c.stride + c.no_normal_stencil + c.seen_better_elsewhere
            );
        }
        assert!(counts[1].seen_better_elsewhere > 0);
        assert!(from(0) > 0 && from(1) > 0 && cloud.len() < 2 * 80 * 60);
        // The plane's normal is +Z: camera 0 (20 mm off-axis) views it more squarely than camera 1
        // (30 mm), so camera 1 keeps only what camera 0 cannot see.
        for (p, o) in cloud.points.iter().zip(origin) {
            if o.0 == 1 {
                let seen_by_0 = cams[0]
                    .project(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                    .is_some_and(|[u, v]| u > 2.0 && v > 2.0 && u < 77.0 && v < 57.0);
                assert!(!seen_by_0, "doubled point {p:?}");
            }
        }
        for n in cloud.normals.as_ref().unwrap() {
            assert!((n[2] - 1.0).abs() < 1e-4, "{n:?}");
        }
        // The pre-filter's outcome is the exhaustive merge's, also with a stray point a
        // kilometre off, for which the cosine grids' cells grow to keep their count bounded.
        let mut grids = grids;
        grids[0].points[8 * 80 + 8] = [1e6, -1e6, 3e5]; // a pixel the bounds sample
        let views = views_of(&cams, &grids, &tex);
        let params = MergeParams {
            normal_span_px: 2,
            ..Default::default()
        };
        let (fast, fast_counts) = merge_views(&views, &params);
        let (slow, slow_counts) = merge_views_exhaustive(&views, &params);
        assert_eq!(fast_counts, slow_counts);
        assert_eq!(fast.origin, slow.origin);
        assert!(slow_counts[1].seen_better_elsewhere > 0);
        let normals: Vec<_> = views
            .iter()
            .map(|v| grid_normals(v.points, &v.camera.centre_mm(), 2))
            .collect();
        let g = CosineGrids::new(&views, &normals, 0.2);
        let cells = g.dims.iter().product::<usize>();
        assert!(cells as f64 <= MAX_GRID_CELLS, "{:?}", g.dims);
        assert!(g.inv_cell < 0.01, "cells of {} mm", 1.0 / g.inv_cell);
    }
}
