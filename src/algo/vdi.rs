//! Acceptance figures of an optical 3D measuring system after VDI/VDE 2634 part 2: least-squares
//! (geometric) sphere and plane fits to a measured cloud and the standard's characteristics —
//! probing error form (PF: range of the radial deviations from the best-fit sphere), probing
//! error size (PS: fitted minus certified diameter), sphere-spacing error (SD: fitted minus
//! certified centre distance of a ball bar) and flatness measurement error (F: range of the
//! signed distances from the best-fit plane). As the standard allows, up to 0.3% of the points
//! (those deviating most) are left out of a range.

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// Fraction of points a range may leave out (VDI/VDE 2634-2: at most 0.3%).
pub const DISCARD_FRACTION: f64 = 0.003;

/// Fewest points a fit accepts.
pub const MIN_POINTS: usize = 20;

/// A best-fit sphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SphereFit {
    pub centre: Vector3<f64>,
    pub radius: f64,
    /// RMS of the radial deviations, mm.
    pub rms_mm: f64,
    /// Range of the radial deviations after the discard, mm (PF).
    pub form_mm: f64,
    pub points: usize,
}

/// A best-fit plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaneFit {
    pub point: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub rms_mm: f64,
    /// Range of the signed distances after the discard, mm (F).
    pub flatness_mm: f64,
    pub points: usize,
}

/// Range of `dev` once the `DISCARD_FRACTION` of values farthest from the median are left out.
pub fn robust_range(dev: &[f64]) -> f64 {
    if dev.is_empty() {
        return f64::NAN;
    }
    let mut sorted = dev.to_vec();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let mut by_distance = sorted;
    by_distance.sort_by(|a, b| (a - median).abs().total_cmp(&(b - median).abs()));
    let keep = dev.len() - (dev.len() as f64 * DISCARD_FRACTION).floor() as usize;
    let kept = &by_distance[..keep];
    let (lo, hi) = kept
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    hi - lo
}

/// The geometric least-squares sphere: an algebraic fit to start, then Gauss–Newton on the
/// radial distances. `None` with fewer than [`MIN_POINTS`] points or a degenerate spread.
pub fn fit_sphere(points: &[Vector3<f64>]) -> Option<SphereFit> {
    if points.len() < MIN_POINTS {
        return None;
    }
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    // |p|² + D·p + G = 0 in centred coordinates: normal equations of [x y z 1]·[D G] = −|p|².
    let (mut a, mut b) = (Matrix4::<f64>::zeros(), Vector4::<f64>::zeros());
    for p in points {
        let q = p - mean;
        let row = Vector4::new(q.x, q.y, q.z, 1.0);
        a += row * row.transpose();
        b -= row * q.norm_squared();
    }
    let x = a.lu().solve(&b)?;
    let mut c = Vector3::new(-0.5 * x[0], -0.5 * x[1], -0.5 * x[2]);
    let mut r = (c.norm_squared() - x[3]).max(0.0).sqrt();
    if !(r.is_finite() && r > 0.0) {
        return None;
    }
    for _ in 0..20 {
        let (mut jtj, mut jtr) = (Matrix4::<f64>::zeros(), Vector4::<f64>::zeros());
        for p in points {
            let d = p - mean - c;
            let n = d.norm().max(1e-12);
            let res = n - r;
            let j = Vector4::new(-d.x / n, -d.y / n, -d.z / n, -1.0);
            jtj += j * j.transpose();
            jtr += j * res;
        }
        let step = jtj.lu().solve(&(-jtr))?;
        c += Vector3::new(step[0], step[1], step[2]);
        r += step[3];
        if step.norm() < 1e-12 {
            break;
        }
    }
    let dev: Vec<f64> = points.iter().map(|p| (p - mean - c).norm() - r).collect();
    let rms = (dev.iter().map(|d| d * d).sum::<f64>() / dev.len() as f64).sqrt();
    Some(SphereFit {
        centre: c + mean,
        radius: r,
        rms_mm: rms,
        form_mm: robust_range(&dev),
        points: points.len(),
    })
}

/// The points' mean and the eigen-decomposition of their scatter matrix (non-empty `points`).
fn principal_axes(
    points: &[Vector3<f64>],
) -> (Vector3<f64>, nalgebra::SymmetricEigen<f64, nalgebra::U3>) {
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let mut cov = Matrix3::<f64>::zeros();
    for p in points {
        let q = p - mean;
        cov += q * q.transpose();
    }
    (mean, cov.symmetric_eigen())
}

/// The orthogonal least-squares plane (the smallest principal axis of the points).
pub fn fit_plane(points: &[Vector3<f64>]) -> Option<PlaneFit> {
    if points.len() < MIN_POINTS {
        return None;
    }
    let (mean, eig) = principal_axes(points);
    let k = eig.eigenvalues.imin();
    let normal = eig.eigenvectors.column(k).into_owned();
    if !normal.iter().all(|v| v.is_finite()) {
        return None;
    }
    let dev: Vec<f64> = points.iter().map(|p| (p - mean).dot(&normal)).collect();
    let rms = (dev.iter().map(|d| d * d).sum::<f64>() / dev.len() as f64).sqrt();
    Some(PlaneFit {
        point: mean,
        normal,
        rms_mm: rms,
        flatness_mm: robust_range(&dev),
        points: points.len(),
    })
}

/// Splits a ball bar's cloud at the middle of its longest principal axis: the points of each
/// sphere.
pub fn split_ball_bar(points: &[Vector3<f64>]) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    if points.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let (mean, eig) = principal_axes(points);
    let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
            let s = (p - mean).dot(&axis);
            (l.min(s), h.max(s))
        });
    let mid = 0.5 * (lo + hi);
    points.iter().partition(|p| (*p - mean).dot(&axis) < mid)
}

/// The standard's four characteristics of one system, mm (NaN where not measured).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Acceptance {
    /// PF: probing error form.
    pub form_mm: f64,
    /// PS: probing error size (signed).
    pub size_mm: f64,
    /// SD: sphere-spacing error (signed).
    pub spacing_mm: f64,
    /// F: flatness measurement error.
    pub flatness_mm: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a sphere with a known radial ripple: the fit finds the centre and radius, the
    /// form is the ripple's range, and one gross outlier among 1000 points is discarded.
    #[test]
    fn sphere_and_plane_fits_recover_analytic_shapes() {
        let (c, r) = (Vector3::new(1.0, -2.0, 3.0), 5.0);
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..25 {
                let (th, ph) = (i as f64 * 0.157, 0.2 + j as f64 * 0.05);
                let dir = Vector3::new(ph.sin() * th.cos(), ph.sin() * th.sin(), ph.cos());
                let ripple = 0.002 * (3.0 * th).sin();
                pts.push(c + dir * (r + ripple));
            }
        }
        pts[17] += Vector3::new(0.0, 0.0, 0.05);
        let f = fit_sphere(&pts).unwrap();
        assert!(
            (f.centre - c).norm() < 1e-3 && (f.radius - r).abs() < 1e-3,
            "{f:?}"
        );
        assert!((f.form_mm - 0.004).abs() < 2e-4, "{f:?}");
        // A tilted plane with a ±1 µm ripple.
        let n = Vector3::new(0.0, 0.3, 1.0).normalize();
        let (u, v) = (Vector3::x(), n.cross(&Vector3::x()));
        let pts: Vec<Vector3<f64>> = (0..400)
            .map(|k| {
                let (a, b) = ((k % 20) as f64, (k / 20) as f64);
                u * a + v * b + n * (0.001 * (a * 0.7).cos())
            })
            .collect();
        let p = fit_plane(&pts).unwrap();
        assert!(p.normal.dot(&n).abs() > 1.0 - 1e-8, "{p:?}");
        assert!((p.flatness_mm - 0.002).abs() < 2e-4, "{p:?}");
        assert!(fit_sphere(&pts[..5]).is_none());
        let bar: Vec<Vector3<f64>> = (0..100)
            .map(|k| Vector3::new(0.1 * (k % 7) as f64, if k < 60 { -12.0 } else { 12.0 }, 0.0))
            .collect();
        let (a, b) = split_ball_bar(&bar);
        assert_eq!((a.len().min(b.len()), a.len().max(b.len())), (40, 60));
    }
}
