//! The thesis's base shape (§3.5): the convex hull of the scan, without the faces that close the
//! open scan, refined to the base grid and with every point projected onto it.
//!
//! The hull comes from Quickhull (Barber, Dobkin & Huhdanpaa 1996) in the `chull` crate. Only
//! points that are outermost in their cell of the base grid are given to it (a point below its
//! cell's highest one is inside the hull of its neighbours' highest points to within micrometres),
//! which cuts its input ~20-fold: measured 3.8 s for all 181,854 points of the default scan, 0.13 s
//! for its 9,848 candidates. Faces whose centre lies farther than `max_gap_mm` from the scanned
//! surface are the ones that close the scan (across its open back, over its cut end) and are
//! dropped. The hull is then "refined" by resampling it on the base grid: each grid vertex's
//! height ray (from the axis on the body, from the cap's centre on the tip: `CylFrame::base_ray`)
//! meets the (convex, axis-enclosing) hull once. Points project onto it along the same rays, as
//! they do onto the smoothed base.

use super::base::BaseSurface;
use super::error::AlgoError;
use super::knn::KnnIndex;
use nalgebra::Vector3;

/// Largest distance from a hull face's centre to the scan for the face to be kept, mm.
const MAX_GAP_MM: f64 = 0.5;

/// Radius of the hull along each base-grid vertex's height ray (NaN where no kept face is hit).
pub fn hull_radius(points: &[[f32; 3]], base: &BaseSurface) -> Result<Vec<f64>, AlgoError> {
    let g = &base.grid;
    let frame = &base.frame;
    // Candidates: the outermost point of each base cell.
    let mut best: Vec<Option<(f64, usize)>> = vec![None; g.nu * g.nv];
    for (i, p) in points.iter().enumerate() {
        let c = frame.to_base(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let (u, w) = g.cell(c[0], c[1]);
        if !(u >= -0.5 && w >= -0.5) {
            continue;
        }
        let k = (w.round() as usize).min(g.nv - 1) * g.nu + (u.round() as usize).min(g.nu - 1);
        if best[k].is_none_or(|b| c[2] > b.0) {
            best[k] = Some((c[2], i));
        }
    }
    let cand: Vec<Vec<f64>> = best
        .iter()
        .flatten()
        .map(|&(_, i)| points[i].iter().map(|&v| v as f64).collect())
        .collect();
    // chull's round-off check can refuse near-coplanar input (a scan's grid of points on a
    // smooth surface) depending on its internal iteration order, which varies from run to run:
    // 3 of 60 runs of the ridged-cylinder test failed. A coarser tolerance, still far below
    // the scan's micrometre-scale ridges, accepts it (0 of 150 runs failed).
    let mut hull = Err(chull::ErrorKind::Empty);
    for eps in [1e-9, 1e-7, 1e-5] {
        hull = chull::ConvexHull::try_new(&cand, eps, None);
        if hull.is_ok() {
            break;
        }
    }
    let hull = hull.map_err(|e| AlgoError::Degenerate(format!("convex hull failed: {e:?}")))?;
    let (verts, idx) = hull.vertices_indices();
    let vx: Vec<Vector3<f64>> = verts
        .iter()
        .map(|v| Vector3::new(v[0], v[1], v[2]))
        .collect();
    // The scanned surface, for the gap test: the base grid's vertices.
    let surface: Vec<[f32; 3]> = base
        .mesh
        .verts
        .iter()
        .filter(|v| v[0].is_finite())
        .map(|v| [v[0] as f32, v[1] as f32, v[2] as f32])
        .collect();
    let near = KnnIndex::new(&surface)?;
    let mut radius = vec![f64::NAN; g.nu * g.nv];
    for tri in idx.chunks_exact(3) {
        let (a, b, c) = (vx[tri[0]], vx[tri[1]], vx[tri[2]]);
        let centre = (a + b + c) / 3.0;
        let q = [centre.x as f32, centre.y as f32, centre.z as f32];
        let gap = near
            .nearest(&q, 1)
            .first()
            .map_or(f32::INFINITY, |r| r.1.sqrt());
        if gap as f64 > MAX_GAP_MM {
            continue;
        }
        // Grid vertices whose (θ, v) fall within the face's bounding box in base coordinates.
        let cyl = [a, b, c].map(|p| frame.to_base(&p));
        let (t0, t1) = (
            cyl.iter().map(|c| c[0]).fold(f64::INFINITY, f64::min),
            cyl.iter().map(|c| c[0]).fold(f64::NEG_INFINITY, f64::max),
        );
        if t1 - t0 > std::f64::consts::PI {
            continue; // straddles the back seam θ = ±π, never on the scanned side
        }
        let (y0, y1) = (
            cyl.iter().map(|c| c[1]).fold(f64::INFINITY, f64::min),
            cyl.iter().map(|c| c[1]).fold(f64::NEG_INFINITY, f64::max),
        );
        let (i0, w0) = g.cell(t0, y0);
        let (i1, w1) = g.cell(t1, y1);
        let (i0, i1) = (
            i0.floor().max(0.0) as usize,
            (i1.ceil().max(0.0) as usize).min(g.nu - 1),
        );
        let (w0, w1) = (
            w0.floor().max(0.0) as usize,
            (w1.ceil().max(0.0) as usize).min(g.nv - 1),
        );
        for j in w0..=w1 {
            for i in i0..=i1 {
                let k = j * g.nu + i;
                if !base.radius[k].is_finite() {
                    continue;
                }
                let (th, v) = (g.theta0 + i as f64 * g.dtheta, g.y0 + j as f64 * g.dy);
                let (o, d) = frame.base_ray(th, v);
                if let Some(t) = ray_triangle(&o, &d, &a, &b, &c) {
                    radius[k] = t;
                }
            }
        }
    }
    Ok(radius)
}

/// Möller–Trumbore ray/triangle intersection: the ray parameter, if it hits (either side).
fn ray_triangle(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Option<f64> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-14 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(&p) * inv;
    if !(-1e-9..=1.0 + 1e-9).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    if v < -1e-9 || u + v > 1.0 + 1e-9 {
        return None;
    }
    let t = e2.dot(&q) * inv;
    (t > 0.0).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::base::{BaseParams, surface_base};

    /// The hull of a ridged cylinder (ridges as bumps along the axis) touches the ridge crests:
    /// its radius is the crest radius r + A, not the smoothed base's r.
    #[test]
    fn hull_of_a_ridged_cylinder_rides_on_the_crests() {
        let (r, a) = (7.0, 0.03);
        let mut pts = Vec::new();
        for i in 0..400 {
            for j in 0..600 {
                let th = (i as f64 / 400.0 - 0.5) * 3.0; // ±86°
                let y = j as f64 * 0.05;
                let rr = r + a * (std::f64::consts::TAU * y / 0.47).cos();
                pts.push([(rr * th.sin()) as f32, y as f32, (rr * th.cos()) as f32]);
            }
        }
        let base = surface_base(
            &pts,
            &BaseParams::default(),
            crate::algo::base::FrameShape::Cylinder,
        )
        .unwrap();
        let hr = hull_radius(&pts, &base).unwrap();
        let inner: Vec<f64> = (0..hr.len())
            .filter(|&k| {
                let (i, j) = (k % base.grid.nu, k / base.grid.nu);
                i > 8 && j > 8 && i + 8 < base.grid.nu && j + 8 < base.grid.nv
            })
            .map(|k| hr[k])
            .collect();
        let valid: Vec<f64> = inner.iter().copied().filter(|v| v.is_finite()).collect();
        assert!(
            valid.len() as f64 > 0.95 * inner.len() as f64,
            "{} of {}",
            valid.len(),
            inner.len()
        );
        // Between crests the hull is a chord, at most r·(1 − cos(Δθ/2)) below the crest radius.
        for v in valid {
            assert!(v <= r + a + 1e-3 && v >= r + a - 0.01, "hull radius {v}");
        }
    }
}
