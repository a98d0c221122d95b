//! The finger's cylindrical frame and the `surface` base shape: the scan's own surface smoothed
//! below the ridge scale, as a regular grid mesh.
//!
//! A finger is a height field over a *capsule* about its axis: a cylinder along the body, and
//! over the tip a hemisphere about a centre on the axis one finger radius below the tip. The
//! cloud is binned on a regular (θ, v) grid — θ around the axis, zero at the middle of the scanned
//! side, increasing toward `axis × pad` (world +X for a finger along +Y facing +Z); v the axial
//! position y along the body and, past the cap's centre, `cap_y + R·ψ` with ψ the elevation seen
//! from the cap's centre (arc length on a sphere of the finger's radius R) — and the height
//! (distance from the axis on the body, from the cap's centre on the tip) is smoothed by
//! normalised Gaussian convolution of σ = `smooth_mm`, which removes ridges (period ≈ 0.47 mm:
//! attenuation exp(−2π²σ²/P²) ≈ 3e-4 at σ = 0.3 mm) but keeps the finger's shape (curvature radii
//! ≥ 6 mm). Each point's ridge signal is its height above that base.
//!
//! A pure cylinder frame degenerates at the tip: the surface there turns perpendicular to the
//! axis, one 0.25 mm row of the grid spans millimetres of skin and the radial direction runs along
//! the surface, so the base smears and the print streaked (measured on blunt tips: correlation
//! with the truth 2–5 mm below the apex 0.77–0.86 against 0.97 on the pad). On the capsule the
//! height direction stays within a few tens of degrees of the normal up to the apex; toward its
//! pole a row's θ cells shrink as cos ψ, so the smoothing widens in θ by 1 / cos ψ there
//! ([`CylFrame::theta_stretch`]) to keep its physical width.

use super::error::AlgoError;
use super::mesh::TriMesh;
use super::normals::pca;
use nalgebra::Vector3;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BaseParams {
    /// Grid spacing of the base mesh, mm (arc length at the mean radius, and along the axis).
    pub cell_mm: f64,
    /// Gaussian σ of the smoothing, mm.
    pub smooth_mm: f64,
}

impl Default for BaseParams {
    fn default() -> Self {
        BaseParams {
            cell_mm: 0.25,
            smooth_mm: 0.3,
        }
    }
}

/// Cylindrical coordinates about the fitted finger axis.
#[derive(Clone, Copy, Debug)]
pub struct CylFrame {
    pub origin: Vector3<f64>,
    /// Along the axis, toward the tip.
    pub axis: Vector3<f64>,
    /// θ = 0 direction (the middle of the scanned side).
    pub ez: Vector3<f64>,
    /// θ = +π/2 direction, `axis × ez`.
    pub ex: Vector3<f64>,
    /// Mean radius of the cloud, mm.
    pub radius_mm: f64,
    /// Axial position of the tip cap's centre (the capsule's hemisphere), mm: one `radius_mm`
    /// below the cloud's tip-most point when the scan reaches over the tip (a point of its
    /// tip-end tenth lies within `radius_mm` / 2 of the axis); otherwise `+∞`, a pure cylinder.
    pub cap_y: f64,
}

impl CylFrame {
    /// Fits the frame: axis from PCA, its centre line by a least-squares circle in the
    /// cross-section (Kåsa), the tip end where the cloud is narrower.
    pub fn fit(points: &[[f32; 3]]) -> Result<CylFrame, AlgoError> {
        let p = pca(points
            .iter()
            .map(|q| [q[0] as f64, q[1] as f64, q[2] as f64]));
        let mut axis = p.axes[2];
        let c = p.centroid;
        let seed = if axis.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = (seed - axis * seed.dot(&axis)).normalize();
        let e2 = axis.cross(&e1);
        // Kåsa circle fit: x² + y² + D x + E y + F = 0 in the (e1, e2) plane.
        let mut ata = nalgebra::Matrix3::<f64>::zeros();
        let mut atb = Vector3::<f64>::zeros();
        for q in points {
            let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - c;
            let (x, y) = (d.dot(&e1), d.dot(&e2));
            let row = Vector3::new(x, y, 1.0);
            ata += row * row.transpose();
            atb += row * -(x * x + y * y);
        }
        let sol = ata
            .lu()
            .solve(&atb)
            .ok_or_else(|| AlgoError::Degenerate("cannot fit the finger's cross-section".into()))?;
        let origin = c + e1 * (-sol[0] / 2.0) + e2 * (-sol[1] / 2.0);
        // Tip end: of the two ends of the cloud along the axis (the outer tenth of its length at
        // each end), the one whose points lie closer to the axis — the tip cap narrows to nothing,
        // while the other end is the body cut off by the cameras' field of view.
        let taus: Vec<(f64, f64)> = points
            .par_iter()
            .map(|q| {
                let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - origin;
                let t = d.dot(&axis);
                (t, (d - axis * t).norm())
            })
            .collect();
        let (tlo, thi) = taus
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(t, _)| {
                (a.min(t), b.max(t))
            });
        let band = 0.1 * (thi - tlo);
        // Both end bands' mean and least distance from the axis in one pass: each sum and
        // minimum takes the same values in the same (point) order as a pass of its own would.
        let (hi_end, lo_end) = (thi - band, tlo + band);
        let (mut s_hi, mut n_hi, mut m_hi) = (0.0, 0usize, f64::INFINITY);
        let (mut s_lo, mut n_lo, mut m_lo) = (0.0, 0usize, f64::INFINITY);
        for &(t, r) in &taus {
            if t > hi_end {
                s_hi += r;
                n_hi += 1;
                m_hi = m_hi.min(r);
            }
            if t < lo_end {
                s_lo += r;
                n_lo += 1;
                m_lo = m_lo.min(r);
            }
        }
        let mean = |s: f64, n: usize| s / n.max(1) as f64;
        let (mut tip, mut tip_min_r) = (thi, m_hi);
        if mean(s_hi, n_hi) > mean(s_lo, n_lo) {
            axis = -axis;
            (tip, tip_min_r) = (-tlo, m_lo);
        }
        // The scanned side and the mean distance from the axis in one pass (the radius's sum
        // starts at −0, as `Iterator::sum` does).
        let mut ez = Vector3::zeros();
        let mut r_sum = -0.0f64;
        for (q, &(_, r)) in points.iter().zip(&taus) {
            let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - origin;
            ez += d - axis * d.dot(&axis);
            r_sum += r;
        }
        let ez = (ez - axis * ez.dot(&axis))
            .try_normalize(1e-12)
            .ok_or_else(|| {
                AlgoError::Degenerate("the cloud surrounds its axis evenly; no scanned side".into())
            })?;
        let ex = axis.cross(&ez);
        // Each point's distance from the axis is the one `taus` holds: turning the axis round
        // negates both it and t, which leaves d − axis·t the same bits.
        let radius_mm = r_sum / points.len() as f64;
        Ok(CylFrame {
            origin,
            axis,
            ez,
            ex,
            radius_mm,
            // A cap only where the scan reaches over the tip toward the axis (an apex): on a
            // cylinder or cone patch the frame stays a pure cylinder.
            cap_y: if tip_min_r < 0.5 * radius_mm {
                tip - radius_mm
            } else {
                f64::INFINITY
            },
        })
    }

    /// The base grid's (θ, v, height) of a world point: on the body (y ≤ `cap_y`) the cylinder's
    /// (θ, y, distance from the axis); on the tip (θ, `cap_y` + R·ψ, distance from the cap's
    /// centre), ψ ∈ [0, π/2] the elevation above the cap's equator.
    pub fn to_base(&self, p: &Vector3<f64>) -> [f64; 3] {
        let d = p - self.origin;
        let y = d.dot(&self.axis);
        let (x, z) = (d.dot(&self.ex), d.dot(&self.ez));
        let (theta, r) = (x.atan2(z), x.hypot(z));
        if y <= self.cap_y {
            return [theta, y, r];
        }
        let h = y - self.cap_y;
        [theta, self.cap_y + self.radius_mm * h.atan2(r), r.hypot(h)]
    }

    /// The world point of base coordinates (θ, v, height): the inverse of [`CylFrame::to_base`].
    pub fn base_to_world(&self, theta: f64, v: f64, height: f64) -> Vector3<f64> {
        if v <= self.cap_y {
            return self.to_world(theta, v, height);
        }
        let psi = ((v - self.cap_y) / self.radius_mm).min(std::f64::consts::FRAC_PI_2);
        let (sp, cp) = psi.sin_cos();
        self.origin
            + self.axis * (self.cap_y + height * sp)
            + (self.ez * theta.cos() + self.ex * theta.sin()) * (height * cp)
    }

    /// The centre of base coordinate v's height rays (on the axis at y = v along the body, the
    /// cap's centre on the tip) and the ray's direction at θ.
    pub fn base_ray(&self, theta: f64, v: f64) -> (Vector3<f64>, Vector3<f64>) {
        let o = self.origin + self.axis * v.min(self.cap_y);
        (o, (self.base_to_world(theta, v, 1.0) - o).normalize())
    }

    /// How much wider than elsewhere a smoothing in θ must be at base coordinate v to have the
    /// same width on the skin: 1 / cos ψ on the tip (a row's θ cells shrink toward the pole),
    /// at most 20; 1 on the body.
    pub fn theta_stretch(&self, v: f64) -> f64 {
        let psi = ((v - self.cap_y) / self.radius_mm).clamp(0.0, std::f64::consts::FRAC_PI_2);
        1.0 / psi.cos().max(0.05)
    }

    /// (θ, y, r) of a world point.
    pub fn to_cyl(&self, p: &Vector3<f64>) -> [f64; 3] {
        let d = p - self.origin;
        let y = d.dot(&self.axis);
        let (x, z) = (d.dot(&self.ex), d.dot(&self.ez));
        [x.atan2(z), y, x.hypot(z)]
    }

    pub fn to_world(&self, theta: f64, y: f64, r: f64) -> Vector3<f64> {
        self.origin + self.axis * y + (self.ez * theta.cos() + self.ex * theta.sin()) * r
    }
}

/// A regular (θ, v) grid over the scanned surface (v: `CylFrame::to_base`).
#[derive(Clone, Debug)]
pub struct CylGrid {
    pub theta0: f64,
    pub dtheta: f64,
    pub y0: f64,
    pub dy: f64,
    pub nu: usize,
    pub nv: usize,
}

impl CylGrid {
    /// Every cell as its four corner vertex indices: (i, j), (i+1, j), (i, j+1), (i+1, j+1).
    pub fn cells(&self) -> impl Iterator<Item = [usize; 4]> + '_ {
        (0..self.nv.saturating_sub(1)).flat_map(move |j| {
            (0..self.nu.saturating_sub(1)).map(move |i| {
                let k = j * self.nu + i;
                [k, k + 1, k + self.nu, k + self.nu + 1]
            })
        })
    }

    /// Continuous grid coordinates of (θ, y).
    pub fn cell(&self, theta: f64, y: f64) -> (f64, f64) {
        ((theta - self.theta0) / self.dtheta, (y - self.y0) / self.dy)
    }
}

/// The `surface` base: the smoothed radius on a grid, meshed.
#[derive(Clone, Debug)]
pub struct BaseSurface {
    pub frame: CylFrame,
    pub grid: CylGrid,
    /// Smoothed radius per grid vertex (NaN off the scan).
    pub radius: Vec<f64>,
    pub mesh: TriMesh,
}

impl BaseSurface {
    /// Bilinear base radius at (θ, y); NaN off the scan.
    pub fn radius_at(&self, theta: f64, y: f64) -> f64 {
        bilinear(
            &self.radius,
            self.grid.nu,
            self.grid.nv,
            self.grid.cell(theta, y),
        )
    }
}

/// Bilinear interpolation of a row-major grid at continuous cell coordinates (NaN outside or
/// next to a hole).
pub fn bilinear(v: &[f64], nu: usize, nv: usize, cell: (f64, f64)) -> f64 {
    bilinear_by(nu, nv, cell, |k| v[k])
}

/// Bilinear interpolation of an `nu × nv` row-major grid whose value at index k is `at(k)`.
pub fn bilinear_by(nu: usize, nv: usize, (u, w): (f64, f64), at: impl Fn(usize) -> f64) -> f64 {
    if nu < 2 || nv < 2 || !(u >= 0.0 && w >= 0.0 && u <= (nu - 1) as f64 && w <= (nv - 1) as f64) {
        return f64::NAN;
    }
    let (i, j) = ((u as usize).min(nu - 2), (w as usize).min(nv - 2));
    let (fu, fw) = (u - i as f64, w - j as f64);
    let v = |a: usize, b: usize| at(b * nu + a);
    (v(i, j) * (1.0 - fu) + v(i + 1, j) * fu) * (1.0 - fw)
        + (v(i, j + 1) * (1.0 - fu) + v(i + 1, j + 1) * fu) * fw
}

/// Separable normalised Gaussian smoothing of a grid with weights (0 where empty): returns
/// Σ G·v / Σ G·w, NaN where the local weight is below `min_weight`.
pub fn normalised_smooth(
    sum: &[f64],
    weight: &[f64],
    nu: usize,
    nv: usize,
    sigma_cells: f64,
    min_weight: f64,
) -> Vec<f64> {
    Smoother::new(weight, nu, nv, sigma_cells, min_weight, |_| 1.0).smooth(sum)
}

/// [`normalised_smooth`] with the horizontal σ of row j widened by `stretch(j)` ≥ 1 (rows whose
/// cells are narrower on the surface than the grid's nominal spacing). The weight threshold
/// stays the unstretched kernel's: a stretched row's cells hold proportionally fewer points.
pub fn normalised_smooth_rows(
    sum: &[f64],
    weight: &[f64],
    nu: usize,
    nv: usize,
    sigma_cells: f64,
    min_weight: f64,
    stretch: impl Fn(usize) -> f64 + Sync,
) -> Vec<f64> {
    Smoother::new(weight, nu, nv, sigma_cells, min_weight, stretch).smooth(sum)
}

/// [`normalised_smooth_rows`] for several value grids with one weight grid: the weight is
/// smoothed once, when the smoother is made, and each [`Smoother::smooth`] then smooths only
/// its values (the same bits as a call of [`normalised_smooth_rows`] each).
pub struct Smoother<F> {
    nu: usize,
    nv: usize,
    sigma_cells: f64,
    r: isize,
    k: Vec<f64>,
    stretch: F,
    /// Σ G·w per cell, and the least of it a cell needs (`min_weight` × the kernel's peak).
    weight: Vec<f64>,
    threshold: f64,
    /// The instruction-set level of the passes ([`crate::simd`]; the same bits at each).
    level: crate::simd::Level,
}

fn gaussian_kernel(sigma: f64) -> (isize, Vec<f64>) {
    let r = (3.0 * sigma).ceil().max(1.0) as isize;
    let k = (-r..=r)
        .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    (r, k)
}

impl<F: Fn(usize) -> f64 + Sync> Smoother<F> {
    pub fn new(
        weight: &[f64],
        nu: usize,
        nv: usize,
        sigma_cells: f64,
        min_weight: f64,
        stretch: F,
    ) -> Smoother<F> {
        Self::new_at(
            crate::simd::detected(),
            weight,
            nu,
            nv,
            sigma_cells,
            min_weight,
            stretch,
        )
    }

    /// [`Smoother::new`] with its passes compiled for `level` (the tests compare the levels).
    fn new_at(
        level: crate::simd::Level,
        weight: &[f64],
        nu: usize,
        nv: usize,
        sigma_cells: f64,
        min_weight: f64,
        stretch: F,
    ) -> Smoother<F> {
        let mut s = Smoother::unweighted(nu, nv, sigma_cells, min_weight, stretch);
        s.level = level;
        s.weight = s.pass(&s.pass(weight, true), false);
        s
    }

    /// Without its smoothed weight yet.
    fn unweighted(
        nu: usize,
        nv: usize,
        sigma_cells: f64,
        min_weight: f64,
        stretch: F,
    ) -> Smoother<F> {
        let (r, k) = gaussian_kernel(sigma_cells);
        let peak: f64 = k.iter().sum::<f64>().powi(2);
        Smoother {
            nu,
            nv,
            sigma_cells,
            r,
            k,
            stretch,
            weight: Vec::new(),
            threshold: min_weight * peak,
            level: crate::simd::detected(),
        }
    }

    /// Σ G·v / Σ G·w per cell (NaN below the weight threshold).
    pub fn smooth(&self, sum: &[f64]) -> Vec<f64> {
        let s = self.pass(&self.pass(sum, true), false);
        s.iter()
            .zip(&self.weight)
            .map(|(s, w)| {
                if *w >= self.threshold {
                    s / w
                } else {
                    f64::NAN
                }
            })
            .collect()
    }

    /// One separable pass over the grid `src`.
    ///
    /// Each output sums its in-range taps in increasing tap order (out-of-range taps skipped, as
    /// zero padding would not be: 0·x can be −0 or NaN); looping tap-outer, pixel-inner keeps
    /// exactly that order per output while the inner loop runs over contiguous memory without a
    /// bounds test per tap, so the compiler vectorises it — at run time for the widest level the
    /// CPU has ([`crate::simd::dispatch`]). `reference_pass` in the tests is the
    /// tap-by-tap definition they compare with, bit for bit.
    fn pass(&self, src: &[f64], horizontal: bool) -> Vec<f64> {
        let (nu, nv, r, k) = (self.nu, self.nv, self.r, &self.k);
        let level = self.level;
        let mut out = vec![0.0; src.len()];
        out.par_chunks_mut(nu).enumerate().for_each(|(j, row)| {
            if horizontal {
                let widened;
                let (r, k) = match (self.stretch)(j) {
                    s if s > 1.0 => {
                        widened = gaussian_kernel(self.sigma_cells * s);
                        (widened.0, &widened.1)
                    }
                    _ => (r, k),
                };
                horizontal_taps(level, row, &src[j * nu..(j + 1) * nu], r, k);
            } else {
                vertical_taps(level, row, src, j, nv, r, k);
            }
        });
        out
    }
}

crate::simd::dispatch! {
    /// One row of a horizontal pass ([`horizontal_taps_body`]) compiled for `level`.
    fn horizontal_taps(row: &mut [f64], line: &[f64], r: isize, k: &[f64]) => horizontal_taps_body
}

crate::simd::dispatch! {
    /// One row of a vertical pass ([`vertical_taps_body`]) compiled for `level`.
    fn vertical_taps(row: &mut [f64], src: &[f64], j: usize, nv: usize, r: isize, k: &[f64]) => vertical_taps_body
}

/// Adds each tap of kernel `k` (radius `r`) times `line` shifted by the tap's offset into `row`,
/// tap after tap (see [`Smoother::pass`]): a multiply and an add per lane, never fused, so the
/// same bits at every vector width.
#[inline(always)]
fn horizontal_taps_body(row: &mut [f64], line: &[f64], r: isize, k: &[f64]) {
    let nu = row.len();
    for (t, &kv) in k.iter().enumerate() {
        let off = t as isize - r;
        // Outputs i with 0 ≤ i + off < nu.
        let lo = (-off).max(0) as usize;
        let hi = (nu as isize - off).clamp(0, nu as isize) as usize;
        if lo >= hi {
            continue;
        }
        let from = (lo as isize + off) as usize;
        for (o, s) in row[lo..hi].iter_mut().zip(&line[from..from + hi - lo]) {
            *o += kv * s;
        }
    }
}

/// Row `j` of a vertical pass over `src` (rows of `row.len()` cells, `nv` of them): each
/// in-range tap's row times the tap, tap after tap.
#[inline(always)]
fn vertical_taps_body(row: &mut [f64], src: &[f64], j: usize, nv: usize, r: isize, k: &[f64]) {
    let nu = row.len();
    for (t, &kv) in k.iter().enumerate() {
        let jj = j as isize + t as isize - r;
        if jj < 0 || jj as usize >= nv {
            continue;
        }
        let line = &src[jj as usize * nu..(jj as usize + 1) * nu];
        for (o, s) in row.iter_mut().zip(line) {
            *o += kv * s;
        }
    }
}

impl Smoother<fn(usize) -> f64> {
    /// A smoother whose weight is 1 in every cell, unstretched: the same bits as
    /// [`Smoother::new`] with a grid of ones, without smoothing that grid. Every row of its
    /// horizontal pass is the same row, and the vertical pass then differs only where a row's
    /// taps leave the grid, so one row is computed per distinct set of in-range taps (the
    /// interior once, and the 2r rows near the edges).
    pub fn unit(nu: usize, nv: usize, sigma_cells: f64, min_weight: f64) -> Self {
        let plain: fn(usize) -> f64 = |_| 1.0;
        let mut s = Smoother::unweighted(nu, nv, sigma_cells, min_weight, plain);
        if nu == 0 || nv == 0 {
            return s;
        }
        let one_row = Smoother::unweighted(nu, 1, sigma_cells, min_weight, plain);
        let row = one_row.pass(&vec![1.0; nu], true);
        let (r, k) = (s.r, &s.k);
        let mut weight = vec![0.0; nu * nv];
        let mut last: Option<(usize, usize, usize)> = None;
        for j in 0..nv {
            // Taps t with 0 ≤ j + t − r < nv.
            let t_lo = (r - j as isize).max(0) as usize;
            let t_hi = ((nv as isize - 1 - j as isize + r).min(2 * r) + 1).max(0) as usize;
            let out_range = j * nu..(j + 1) * nu;
            match last {
                Some((lo, hi, from)) if (lo, hi) == (t_lo, t_hi) => {
                    weight.copy_within(from * nu..(from + 1) * nu, j * nu);
                }
                _ => {
                    let o = &mut weight[out_range];
                    for &kv in k.iter().take(t_hi.max(t_lo)).skip(t_lo) {
                        for (o, s) in o.iter_mut().zip(&row) {
                            *o += kv * s;
                        }
                    }
                    last = Some((t_lo, t_hi, j));
                }
            }
        }
        s.weight = weight;
        s
    }
}

/// The base grid's coordinates: the capsule (the `surface` method's) or the pure cylinder the
/// baseline methods were defined and measured with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameShape {
    Capsule,
    Cylinder,
}

/// Builds the smoothed base surface of a cloud.
pub fn surface_base(
    points: &[[f32; 3]],
    p: &BaseParams,
    shape: FrameShape,
) -> Result<BaseSurface, AlgoError> {
    surface_base_with_coords(points, p, shape).map(|(base, _)| base)
}

/// [`surface_base`] and every point's base coordinates (θ, v, distance from the axis or the
/// cap's centre: [`CylFrame::to_base`] in the returned frame), which it computes on the way.
pub fn surface_base_with_coords(
    points: &[[f32; 3]],
    p: &BaseParams,
    shape: FrameShape,
) -> Result<(BaseSurface, Vec<[f64; 3]>), AlgoError> {
    let mut frame = CylFrame::fit(points)?;
    if shape == FrameShape::Cylinder {
        frame.cap_y = f64::INFINITY;
    }
    let cyl: Vec<[f64; 3]> = points
        .par_iter()
        .map(|q| frame.to_base(&Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)))
        .collect();
    let (mut tmin, mut tmax, mut ymin, mut ymax) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for c in &cyl {
        tmin = tmin.min(c[0]);
        tmax = tmax.max(c[0]);
        ymin = ymin.min(c[1]);
        ymax = ymax.max(c[1]);
    }
    let dtheta = p.cell_mm / frame.radius_mm;
    // Bounded before anything is sized by it (the finger check bounds the extent, the config
    // the cell; together they could still ask for 10⁸ cells).
    let cells = ((tmax - tmin) / dtheta + 1.0) * ((ymax - ymin) / p.cell_mm + 1.0);
    if cells.is_nan() || cells > crate::limits::MAX_BASE_CELLS as f64 {
        return Err(AlgoError::TooMuchWork(format!(
            "the base grid would have {cells:.3e} cells over {:.0} × {:.0} mm, more than the \
             limit of {} (raise unwrap.base.cell_mm, now {} mm, or lower finger.max_extent_mm)",
            (tmax - tmin) * frame.radius_mm,
            ymax - ymin,
            crate::limits::MAX_BASE_CELLS,
            p.cell_mm
        )));
    }
    let grid = CylGrid {
        theta0: tmin,
        dtheta,
        y0: ymin,
        dy: p.cell_mm,
        nu: ((tmax - tmin) / dtheta).ceil() as usize + 1,
        nv: ((ymax - ymin) / p.cell_mm).ceil() as usize + 1,
    };
    if grid.nu < 3 || grid.nv < 3 {
        return Err(AlgoError::Degenerate(
            "the cloud is too small for its base grid".into(),
        ));
    }
    let n = grid.nu * grid.nv;
    // Each point's nearest vertex in parallel, then the sums in point order (the same sums).
    // (`round_f64` is `f64::round` without its libm call.)
    let nearest: Vec<u32> = cyl
        .par_iter()
        .map(|c| {
            let (u, w) = grid.cell(c[0], c[1]);
            ((super::round_f64(w) as usize).min(grid.nv - 1) * grid.nu
                + (super::round_f64(u) as usize).min(grid.nu - 1)) as u32
        })
        .collect();
    let (mut sum, mut cnt) = (vec![0.0; n], vec![0.0; n]);
    for (c, &k) in cyl.iter().zip(&nearest) {
        sum[k as usize] += c[2];
        cnt[k as usize] += 1.0;
    }
    drop(nearest);
    // A grid vertex is on the scan if enough data lies within ~σ of it.
    let radius = normalised_smooth_rows(
        &sum,
        &cnt,
        grid.nu,
        grid.nv,
        p.smooth_mm / p.cell_mm,
        0.25,
        |j| frame.theta_stretch(grid.y0 + j as f64 * grid.dy),
    );
    let verts: Vec<[f64; 3]> = (0..n)
        .map(|k| {
            let r = radius[k];
            if !r.is_finite() {
                return [f64::NAN; 3];
            }
            let (i, j) = (k % grid.nu, k / grid.nu);
            frame
                .base_to_world(
                    grid.theta0 + i as f64 * grid.dtheta,
                    grid.y0 + j as f64 * grid.dy,
                    r,
                )
                .into()
        })
        .collect();
    let mesh = TriMesh::grid(grid.nu, grid.nv, verts);
    Ok((
        BaseSurface {
            frame,
            grid,
            radius,
            mesh,
        },
        cyl,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tap-by-tap definition of one separable pass (the loop before the fast one).
    fn reference_pass(
        src: &[f64],
        nu: usize,
        nv: usize,
        horizontal: bool,
        kernel: impl Fn(usize) -> (isize, Vec<f64>),
    ) -> Vec<f64> {
        let mut out = vec![0.0; src.len()];
        for j in 0..nv {
            let (r, k) = kernel(j);
            for i in 0..nu {
                let mut acc = 0.0;
                for (t, kv) in k.iter().enumerate() {
                    let off = t as isize - r;
                    let (ii, jj) = if horizontal {
                        (i as isize + off, j as isize)
                    } else {
                        (i as isize, j as isize + off)
                    };
                    if ii >= 0 && jj >= 0 && (ii as usize) < nu && (jj as usize) < nv {
                        acc += kv * src[jj as usize * nu + ii as usize];
                    }
                }
                out[j * nu + i] = acc;
            }
        }
        out
    }

    /// The unit-weight smoother equals smoothing a grid of ones bit for bit, kernels wider than
    /// the grid included.
    #[test]
    fn unit_weight_equals_a_grid_of_ones_bit_for_bit() {
        let mut rnd = crate::algo::test_shapes::uniform(0x2545_f491_4f6c_dd1d);
        for (nu, nv, sigma) in [
            (97, 61, 10.0),
            (7, 5, 4.0),
            (40, 33, 1.3),
            (1, 9, 2.0),
            (5, 1, 3.0),
        ] {
            let sum: Vec<f64> = (0..nu * nv).map(|_| rnd() * 5.0 - 1.0).collect();
            let ones = vec![1.0; nu * nv];
            for min_weight in [0.0, 0.5] {
                let fast = Smoother::unit(nu, nv, sigma, min_weight).smooth(&sum);
                let full = normalised_smooth(&sum, &ones, nu, nv, sigma, min_weight);
                for (i, (f, r)) in fast.iter().zip(&full).enumerate() {
                    assert!(
                        f.to_bits() == r.to_bits() || (f.is_nan() && r.is_nan()),
                        "{nu}×{nv} σ {sigma}: cell {i}: {f} vs {r}"
                    );
                }
                assert!(min_weight > 0.0 || full.iter().all(|v| v.is_finite()));
            }
        }
    }

    /// The vectorised smoothing equals the tap-by-tap definition bit for bit at every SIMD
    /// level the CPU has, kernels wider than the grid and stretched rows included.
    #[test]
    fn smoothing_equals_the_tap_by_tap_definition_bit_for_bit() {
        let gauss = |sigma: f64| -> (isize, Vec<f64>) {
            let r = (3.0 * sigma).ceil().max(1.0) as isize;
            let k = (-r..=r)
                .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp())
                .collect();
            (r, k)
        };
        let mut rnd = crate::algo::test_shapes::uniform(0x9e37_79b9_7f4a_7c15u64);
        for (nu, nv, sigma) in [(97, 61, 10.0), (7, 5, 4.0), (40, 33, 1.3), (1, 9, 2.0)] {
            let sum: Vec<f64> = (0..nu * nv)
                .map(|_| if rnd() < 0.3 { 0.0 } else { rnd() * 5.0 - 1.0 })
                .collect();
            let weight: Vec<f64> = sum
                .iter()
                .map(|s| if *s == 0.0 { 0.0 } else { rnd() * 3.0 })
                .collect();
            let stretch = |j: usize| {
                if j % 3 == 0 {
                    1.0 + j as f64 / nv as f64
                } else {
                    1.0
                }
            };
            let h = |j: usize| {
                let s = stretch(j);
                gauss(if s > 1.0 { sigma * s } else { sigma })
            };
            let v = |_| gauss(sigma);
            let s2 = reference_pass(&reference_pass(&sum, nu, nv, true, h), nu, nv, false, v);
            let w2 = reference_pass(&reference_pass(&weight, nu, nv, true, h), nu, nv, false, v);
            let peak: f64 = gauss(sigma).1.iter().sum::<f64>().powi(2);
            for level in crate::simd::available() {
                let fast =
                    Smoother::new_at(level, &weight, nu, nv, sigma, 0.05, stretch).smooth(&sum);
                for (i, f) in fast.iter().enumerate() {
                    let r = if w2[i] >= 0.05 * peak {
                        s2[i] / w2[i]
                    } else {
                        f64::NAN
                    };
                    assert!(
                        f.to_bits() == r.to_bits() || (f.is_nan() && r.is_nan()),
                        "{} {nu}×{nv} σ {sigma}: cell {i}: {f} vs {r}",
                        level.name()
                    );
                }
            }
        }
    }
}
