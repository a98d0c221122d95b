//! Merging the cameras' organised point grids into one cloud without doubled layers.
//!
//! Where cameras overlap, each surface patch is kept from the one camera that sees it best (the
//! smallest angle between its viewing ray and the surface normal, which sets both lateral
//! resolution and depth precision). A point of camera `i` is dropped when another camera `j`
//! projects it onto a pixel whose own point lies within `overlap_tolerance_mm` (so it is the same
//! surface, not an occluded one) and `j` views that pixel more squarely. The normals used for the
//! choice are taken over ±`normal_span_px` pixels, wide enough to average out the ridge slopes
//! (up to ~20°) that would otherwise make the choice flicker at ridge scale along a seam.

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

/// Outward unit normals and view cosines of an organised grid (NaN normal where undefined).
pub fn grid_normals(
    points: &CameraPoints,
    camera_centre: &Vector3<f64>,
    span: u32,
) -> Vec<[f32; 4]> {
    let (w, h) = (points.width as usize, points.height as usize);
    let k = span.max(1) as usize;
    let mut out = vec![[f32::NAN; 4]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        for (col, o) in out.iter_mut().enumerate() {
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
    });
    out
}

/// Replaces each valid view cosine by its mean over a (2r+1)² window of valid pixels (a
/// separable box filter that skips holes), so the camera ranking varies smoothly and the seams
/// between cameras are clean lines rather than ridge-scale interleaving.
fn smooth_view_cosines(n: &mut [[f32; 4]], w: usize, r: usize) {
    let h = n.len() / w;
    let valid = |v: f32| v.is_finite();
    // Row pass: running sums of (value, count).
    let mut tmp = vec![(0f32, 0f32); n.len()];
    tmp.par_chunks_mut(w).enumerate().for_each(|(row, out)| {
        let src = &n[row * w..(row + 1) * w];
        let (mut s, mut c) = (0f32, 0f32);
        let add = |s: &mut f32, c: &mut f32, v: f32, sign: f32| {
            if valid(v) {
                *s += sign * v;
                *c += sign;
            }
        };
        for v in &src[..r.min(w)] {
            add(&mut s, &mut c, v[3], 1.0);
        }
        for x in 0..w {
            if x + r < w {
                add(&mut s, &mut c, src[x + r][3], 1.0);
            }
            if x > r {
                add(&mut s, &mut c, src[x - r - 1][3], -1.0);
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
            if p[3].is_finite() {
                p[3] = if c[x] > 0.5 { s[x] / c[x] } else { f32::NAN };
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
    let t0 = std::time::Instant::now();
    // The views at once: each view's smoothing has serial stretches the others can fill.
    let normals: Vec<Vec<[f32; 4]>> = views
        .par_iter()
        .map(|v| {
            let mut n = grid_normals(v.points, &v.camera.centre_mm(), params.normal_span_px);
            smooth_view_cosines(
                &mut n,
                v.points.width as usize,
                params.normal_span_px as usize,
            );
            n
        })
        .collect();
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
            offered: view.points.valid(),
            ..MergeCounts::default()
        };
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
                    if !view.points.points[i][0].is_finite() {
                        continue;
                    }
                    let q = normals[ci][i][3];
                    if !q.is_finite() {
                        no_normal += 1;
                    } else if better_elsewhere(views, &normals, ci, i, q, tol2) {
                        elsewhere += 1;
                    } else {
                        kept.push(i as u32);
                    }
                }
                (kept, no_normal, elsewhere)
            })
            .collect();
        c.no_normal_stencil = per_row.iter().map(|r| r.1).sum();
        c.seen_better_elsewhere = per_row.iter().map(|r| r.2).sum();
        let kept: Vec<Vec<u32>> = per_row.into_iter().map(|r| r.0).collect();
        c.kept = kept.iter().map(Vec::len).sum();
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
            .map(|o| {
                let n = normals[o.0 as usize][o.1 as usize];
                [n[0], n[1], n[2]]
            })
            .collect(),
    );
    cloud.colors = Some(
        kept_all
            .par_iter()
            .map(|o| {
                let (v, i) = view_of(o);
                let g = (v.texture[i] / v.full_scale * 255.0)
                    .round()
                    .clamp(0.0, 255.0) as u8;
                [g, g, g]
            })
            .collect(),
    );
    cloud.origin = Some(kept_all);
    t_gather += t1.elapsed();
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "merge {} views: normals and cosine smoothing {:.1} ms, ranking {:.1} ms, gathering {:.1} ms",
        views.len(),
        ms(t_normals),
        ms(t_rank),
        ms(t_gather)
    );
    (cloud, counts)
}

/// Whether another view sees point `i` of view `ci` as the same surface, more squarely.
fn better_elsewhere(
    views: &[MergeView],
    normals: &[Vec<[f32; 4]>],
    ci: usize,
    i: usize,
    q: f32,
    tol2: f32,
) -> bool {
    let p = views[ci].points.points[i];
    let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    views.iter().enumerate().any(|(cj, other)| {
        if cj == ci {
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
        let pj = other.points.points[j];
        let qj = normals[cj][j][3];
        if !pj[0].is_finite() || !qj.is_finite() {
            return false;
        }
        let d2 = (0..3).map(|k| (pj[k] - p[k]).powi(2)).sum::<f32>();
        d2 < tol2 && (qj > q || (qj == q && cj < ci))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let views: Vec<MergeView> = cams
            .iter()
            .zip(&grids)
            .map(|(c, g)| MergeView {
                camera: c,
                points: g,
                texture: &tex,
                full_scale: 255.0,
            })
            .collect();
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
    }
}
