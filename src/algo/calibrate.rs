//! Camera and projector calibration from views of a planar target (docs/calibration.md):
//! Zhang's method (2000) for a first guess, then every parameter refined together by
//! Levenberg–Marquardt on the reprojection error, with robust rejection of bad views; the
//! projector as an inverse camera through the decoded phase ([`projector_corners`]); a whole
//! rig refined as one ([`refine_rig`], [`calibrate_rig`]).
//!
//! Per view, the homography from the board plane to the image (normalised DLT); from three or
//! more, the intrinsics in closed form (the image of the absolute conic, B = K⁻ᵀK⁻¹, from
//! h₁ᵀBh₂ = 0 and h₁ᵀBh₁ = h₂ᵀBh₂; zero skew assumed afterwards); each view's pose from
//! K⁻¹H, made a rotation by SVD. The refinement minimises Σ ‖π(K, d, Rᵥ, tᵥ; X) − x‖² over
//! fx, fy, cx, cy, Brown–Conrady k1, k2, p1, p2, k3 and every view's rotation vector and
//! translation, with forward-difference derivatives (the problem has 9 + 6·views parameters
//! and a few thousand residuals: a dense normal matrix is small). A view whose RMS exceeds
//! `max(3 × the median view's, 0.3 px)` is dropped and the rest refined again, at most until
//! `min_views` remain. Parameter uncertainties are σ·√diag((JᵀJ)⁻¹), σ² the residual variance.
//! k3 is held at 0 unless asked for ([`CalibrateParams::estimate_k3`]).
//!
//! Written here rather than taken from the `levenberg-marquardt` crate: its 0.15 is built on
//! nalgebra 0.34, this crate on 0.35, and the dense problem needs ~80 lines.

use super::camera::{Distortion, Pinhole};
use super::target::{Board, Gray, detect, edge_width_px};
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, SVD, Vector3};

/// One view: board points (mm, z = 0) and where the camera saw them (pixels).
#[derive(Clone, Debug)]
pub struct View {
    pub name: String,
    pub board_mm: Vec<[f64; 2]>,
    pub pixels: Vec<[f64; 2]>,
}

/// Why calibration failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrateError {
    #[error(
        "{usable} usable views of the target, at least {needed} needed (move the target to more \
         poses, tilted differently){}", if rejected.is_empty() { String::new() } else { format!("; rejected: {}", rejected.join(", ")) }
    )]
    TooFewViews {
        usable: usize,
        needed: usize,
        rejected: Vec<String>,
    },
    #[error("the views do not determine the intrinsics: {0}")]
    Degenerate(String),
    #[error("calibrate.{0}")]
    Params(String),
}

/// A calibrated camera and how well it fits.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CameraCalibration {
    #[serde(skip)]
    pub intrinsics: Intrinsics,
    /// Per used view: its name, pose (board → camera) and reprojection RMS, px.
    pub views: Vec<ViewFit>,
    /// Views dropped, with why.
    pub rejected: Vec<Rejected>,
    /// RMS over every used corner, px.
    pub rms_px: f64,
    /// One standard deviation of fx, fy, cx, cy (px) and k1, k2, p1, p2, k3.
    pub sigma: [f64; 9],
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct ViewFit {
    pub name: String,
    #[serde(skip)]
    pub rotation: Matrix3<f64>,
    #[serde(skip)]
    pub translation_mm: Vector3<f64>,
    pub rms_px: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Rejected {
    pub name: String,
    pub why: String,
}

/// The homography (board plane → pixels) of a view by the normalised DLT.
pub fn homography(board: &[[f64; 2]], px: &[[f64; 2]]) -> Option<Matrix3<f64>> {
    let norm = |p: &[[f64; 2]]| {
        let n = p.len() as f64;
        let (mx, my) = p
            .iter()
            .fold((0.0, 0.0), |(a, b), q| (a + q[0] / n, b + q[1] / n));
        let d = p.iter().map(|q| (q[0] - mx).hypot(q[1] - my)).sum::<f64>() / n;
        let s = std::f64::consts::SQRT_2 / d.max(1e-12);
        Matrix3::new(s, 0.0, -s * mx, 0.0, s, -s * my, 0.0, 0.0, 1.0)
    };
    let (ta, tb) = (norm(board), norm(px));
    let mut a = DMatrix::zeros(2 * board.len(), 9);
    for (k, (b, p)) in board.iter().zip(px).enumerate() {
        let x = ta * Vector3::new(b[0], b[1], 1.0);
        let u = tb * Vector3::new(p[0], p[1], 1.0);
        let (x, y, u, v) = (x.x, x.y, u.x, u.y);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for c in 0..9 {
            a[(2 * k, c)] = r0[c];
            a[(2 * k + 1, c)] = r1[c];
        }
    }
    let svd = SVD::new(a.transpose() * &a, true, true);
    let vt = svd.v_t?;
    let (i, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = vt.row(i);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let hm = tb.try_inverse()? * hn * ta;
    Some(hm / hm[(2, 2)])
}

/// Zhang's closed-form intrinsics (zero skew) from three or more homographies.
pub fn zhang_intrinsics(hs: &[Matrix3<f64>]) -> Result<Matrix3<f64>, CalibrateError> {
    let v = |h: &Matrix3<f64>, i: usize, j: usize| {
        let (a, b) = (h.column(i), h.column(j));
        [
            a[0] * b[0],
            a[0] * b[1] + a[1] * b[0],
            a[1] * b[1],
            a[2] * b[0] + a[0] * b[2],
            a[2] * b[1] + a[1] * b[2],
            a[2] * b[2],
        ]
    };
    let mut m = DMatrix::zeros(2 * hs.len() + 1, 6);
    for (k, h) in hs.iter().enumerate() {
        let (v12, v11, v22) = (v(h, 0, 1), v(h, 0, 0), v(h, 1, 1));
        for c in 0..6 {
            m[(2 * k, c)] = v12[c];
            m[(2 * k + 1, c)] = v11[c] - v22[c];
        }
    }
    // Zero skew: B12 = 0.
    m[(2 * hs.len(), 1)] = 1.0;
    let svd = SVD::new(m.transpose() * &m, true, true);
    let vt = svd
        .v_t
        .ok_or(CalibrateError::Degenerate("SVD failed".into()))?;
    let (i, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let b: Vec<f64> = vt.row(i).iter().copied().collect();
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / den).sqrt();
    let u0 = -b13 * alpha * alpha / lambda;
    if !(alpha.is_finite() && beta.is_finite() && u0.is_finite() && v0.is_finite()) {
        return Err(CalibrateError::Degenerate(
            "the target's poses are too alike (tilt it more between views)".into(),
        ));
    }
    Ok(Matrix3::new(alpha, 0.0, u0, 0.0, beta, v0, 0.0, 0.0, 1.0))
}

/// A view's pose from its homography and K.
fn pose_from_homography(
    k: &Matrix3<f64>,
    h: &Matrix3<f64>,
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let ki = k.try_inverse()?;
    let (h1, h2, h3) = (ki * h.column(0), ki * h.column(1), ki * h.column(2));
    let mut s = 1.0 / h1.norm();
    // The board is in front of the camera.
    if (h3 * s).z < 0.0 {
        s = -s;
    }
    let (r1, r2) = (h1 * s, h2 * s);
    let r = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    let svd = r.svd(true, true);
    let mut q = svd.u? * svd.v_t?;
    if q.determinant() < 0.0 {
        q = -q;
    }
    Some((q, h3 * s))
}

fn project(p: &[f64], pose: &[f64], b: [f64; 2]) -> [f64; 2] {
    let r = Rotation3::new(Vector3::new(pose[0], pose[1], pose[2]));
    let c = r * Vector3::new(b[0], b[1], 0.0) + Vector3::new(pose[3], pose[4], pose[5]);
    let d = Distortion {
        k1: p[4],
        k2: p[5],
        p1: p[6],
        p2: p[7],
        k3: p[8],
        ..Distortion::default()
    };
    let (x, y) = d.apply(c.x / c.z, c.y / c.z);
    [p[0] * x + p[2], p[1] * y + p[3]]
}

/// Forward-mode automatic differentiation for the reprojection: a value with its derivatives
/// with respect to the (at most [`SLOTS`]) parameters one observation depends on — its device's
/// nine intrinsics, the device's pose relative to the first device (rig fits), the view's pose.
mod dual {
    use std::ops::{Add, Div, Mul, Neg, Sub};

    pub const SLOTS: usize = 21;

    #[derive(Clone, Copy, Debug)]
    pub struct D {
        pub v: f64,
        pub g: [f64; SLOTS],
    }

    impl D {
        pub fn c(v: f64) -> D {
            D { v, g: [0.0; SLOTS] }
        }
        /// Parameter `slot` at value `v`.
        pub fn var(v: f64, slot: usize) -> D {
            let mut g = [0.0; SLOTS];
            g[slot] = 1.0;
            D { v, g }
        }
        fn map(self, v: f64, dv: f64) -> D {
            let mut g = self.g;
            for x in g.iter_mut() {
                *x *= dv;
            }
            D { v, g }
        }
        pub fn sqrt(self) -> D {
            let r = self.v.sqrt();
            self.map(r, 0.5 / r)
        }
        pub fn sin(self) -> D {
            self.map(self.v.sin(), self.v.cos())
        }
        pub fn cos(self) -> D {
            self.map(self.v.cos(), -self.v.sin())
        }
    }

    impl Add for D {
        type Output = D;
        fn add(self, o: D) -> D {
            let mut g = self.g;
            for (a, b) in g.iter_mut().zip(o.g) {
                *a += b;
            }
            D { v: self.v + o.v, g }
        }
    }
    impl Sub for D {
        type Output = D;
        fn sub(self, o: D) -> D {
            self + (-o)
        }
    }
    impl Neg for D {
        type Output = D;
        fn neg(self) -> D {
            self.map(-self.v, -1.0)
        }
    }
    impl Mul for D {
        type Output = D;
        fn mul(self, o: D) -> D {
            let mut g = [0.0; SLOTS];
            for (k, x) in g.iter_mut().enumerate() {
                *x = self.g[k] * o.v + o.g[k] * self.v;
            }
            D { v: self.v * o.v, g }
        }
    }
    impl Mul<f64> for D {
        type Output = D;
        fn mul(self, o: f64) -> D {
            self.map(self.v * o, o)
        }
    }
    impl Div for D {
        type Output = D;
        fn div(self, o: D) -> D {
            let inv = 1.0 / o.v;
            let mut g = [0.0; SLOTS];
            for (k, x) in g.iter_mut().enumerate() {
                *x = (self.g[k] - self.v * inv * o.g[k]) * inv;
            }
            D { v: self.v * inv, g }
        }
    }
    impl Add<f64> for D {
        type Output = D;
        fn add(self, o: f64) -> D {
            D {
                v: self.v + o,
                g: self.g,
            }
        }
    }

    fn cross(a: [D; 3], b: [D; 3]) -> [D; 3] {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    }

    /// `p` rotated by the rotation vector `w` (Rodrigues: p + A·w×p + B·w×(w×p), A = sin θ/θ,
    /// B = (1 − cos θ)/θ², by their series below θ = 1e-4).
    pub fn rotate(w: [D; 3], p: [D; 3]) -> [D; 3] {
        let t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        let (a, b) = if t2.v < 1e-8 {
            (D::c(1.0) - t2 * (1.0 / 6.0), D::c(0.5) - t2 * (1.0 / 24.0))
        } else {
            let t = t2.sqrt();
            (t.sin() / t, (D::c(1.0) - t.cos()) / t2)
        };
        let wp = cross(w, p);
        let wwp = cross(w, wp);
        [
            p[0] + a * wp[0] + b * wwp[0],
            p[1] + a * wp[1] + b * wwp[1],
            p[2] + a * wp[2] + b * wwp[2],
        ]
    }
}

/// [`project`] with its derivatives: slots 0–8 the intrinsics `p`, 9–14 the device pose `dev`
/// (applied after the view pose; `None` for the first device), 15–20 the view pose.
fn project_dual(p: &[f64], dev: Option<&[f64]>, view: &[f64], b: [f64; 2]) -> [dual::D; 2] {
    use dual::D;
    let v = |x: &[f64], at: usize, k: usize| D::var(x[k], at + k);
    let x = [D::c(b[0]), D::c(b[1]), D::c(0.0)];
    let rv = dual::rotate([v(view, 15, 0), v(view, 15, 1), v(view, 15, 2)], x);
    let mut c = [
        rv[0] + v(view, 15, 3),
        rv[1] + v(view, 15, 4),
        rv[2] + v(view, 15, 5),
    ];
    if let Some(dp) = dev {
        let rd = dual::rotate([v(dp, 9, 0), v(dp, 9, 1), v(dp, 9, 2)], c);
        c = [
            rd[0] + v(dp, 9, 3),
            rd[1] + v(dp, 9, 4),
            rd[2] + v(dp, 9, 5),
        ];
    }
    let (x, y) = (c[0] / c[2], c[1] / c[2]);
    let (fx, fy, cx, cy) = (v(p, 0, 0), v(p, 0, 1), v(p, 0, 2), v(p, 0, 3));
    let (k1, k2, p1, p2, k3) = (v(p, 0, 4), v(p, 0, 5), v(p, 0, 6), v(p, 0, 7), v(p, 0, 8));
    let r2 = x * x + y * y;
    let radial = D::c(1.0) + r2 * (k1 + r2 * (k2 + r2 * k3));
    let xd = x * radial + p1 * x * y * 2.0 + p2 * (r2 + x * x * 2.0);
    let yd = y * radial + p1 * (r2 + y * y * 2.0) + p2 * x * y * 2.0;
    [fx * xd + cx, fy * yd + cy]
}

/// The Jacobian over the free parameters of residuals built from observations: `rows(k)` gives
/// observation k's two rows' dual residual and, per slot, the parameter index it stands for
/// (`None`: unused); `scale(k)` its weight.
fn sparse_jacobian(
    n_obs: usize,
    n_params: usize,
    free: &[usize],
    obs: impl Fn(usize) -> ([dual::D; 2], [Option<usize>; dual::SLOTS], f64),
) -> DMatrix<f64> {
    let mut col_of = vec![None; n_params];
    for (c, &f) in free.iter().enumerate() {
        col_of[f] = Some(c);
    }
    let mut j = DMatrix::zeros(2 * n_obs, free.len());
    for k in 0..n_obs {
        let (q, slots, w) = obs(k);
        for (slot, idx) in slots.iter().enumerate() {
            if let Some(col) = idx.and_then(|i| col_of[i]) {
                j[(2 * k, col)] += q[0].g[slot] * w;
                j[(2 * k + 1, col)] += q[1].g[slot] * w;
            }
        }
    }
    j
}

/// The single-camera fit's Jacobian (intrinsics at 0–8, view v's pose at 9 + 6v).
fn camera_jacobian(params: &DVector<f64>, views: &[&View], free: &[usize]) -> DMatrix<f64> {
    let s = params.as_slice();
    let index: Vec<(usize, usize)> = views
        .iter()
        .enumerate()
        .flat_map(|(vi, v)| (0..v.pixels.len()).map(move |k| (vi, k)))
        .collect();
    sparse_jacobian(index.len(), s.len(), free, |k| {
        let (vi, q) = index[k];
        let pose = &s[9 + 6 * vi..15 + 6 * vi];
        let mut slots = [None; dual::SLOTS];
        for (i, sl) in slots.iter_mut().enumerate().take(9) {
            *sl = Some(i);
        }
        for i in 0..6 {
            slots[15 + i] = Some(9 + 6 * vi + i);
        }
        (
            project_dual(&s[..9], None, pose, views[vi].board_mm[q]),
            slots,
            1.0,
        )
    })
}

fn residuals(params: &DVector<f64>, views: &[&View]) -> DVector<f64> {
    let n: usize = views.iter().map(|v| v.pixels.len()).sum();
    let mut r = DVector::zeros(2 * n);
    let mut k = 0;
    for (vi, v) in views.iter().enumerate() {
        let pose = &params.as_slice()[9 + 6 * vi..15 + 6 * vi];
        for (b, px) in v.board_mm.iter().zip(&v.pixels) {
            let q = project(&params.as_slice()[..9], pose, *b);
            r[k] = q[0] - px[0];
            r[k + 1] = q[1] - px[1];
            k += 2;
        }
    }
    r
}

/// Levenberg–Marquardt on `residuals` over the parameters `free` indexes (the rest held), with
/// the Jacobian (free columns) from `jacobian` (automatic differentiation, [`dual`]); returns
/// the parameters and the final Jacobian.
fn levenberg_marquardt(
    mut p: DVector<f64>,
    free: &[usize],
    residuals: impl Fn(&DVector<f64>) -> DVector<f64>,
    jac: impl Fn(&DVector<f64>) -> DMatrix<f64>,
) -> (DVector<f64>, DMatrix<f64>) {
    let mut r = residuals(&p);
    let mut cost = r.norm_squared();
    let mut mu = 1e-3;
    let jacobian = |p: &DVector<f64>, _r: &DVector<f64>| jac(p);
    let mut j = jacobian(&p, &r);
    for _ in 0..100 {
        let jtj = j.transpose() * &j;
        let g = j.transpose() * &r;
        let mut improved = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for d in 0..a.nrows() {
                a[(d, d)] += mu * jtj[(d, d)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&g))) else {
                mu *= 10.0;
                continue;
            };
            let mut q = p.clone();
            for (col, &c) in free.iter().enumerate() {
                q[c] += step[col];
            }
            let rq = residuals(&q);
            let cq = rq.norm_squared();
            if cq < cost {
                let rel = (cost - cq) / cost.max(1e-300);
                p = q;
                r = rq;
                cost = cq;
                mu = (mu * 0.3).max(1e-12);
                improved = true;
                if rel < 1e-12 {
                    let j = jacobian(&p, &r);
                    return (p, j);
                }
                break;
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
        j = jacobian(&p, &r);
    }
    (p, j)
}

/// What [`calibrate_camera`] may do.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrateParams {
    /// Fewest views that must survive rejection: [3, 1000].
    pub min_views: usize,
    /// Estimate the sixth-order radial term k3 (off: held at 0, as for the mild distortion of
    /// machine-vision lenses, where a target that does not reach the image's corners cannot
    /// tell k3 from k2).
    pub estimate_k3: bool,
    /// A view whose board edges rise over more than this (10–90%, pixels) is refused as
    /// blurred: (0, 50]. A sharp view on the default rig measures ~1.8 px.
    pub max_edge_width_px: f64,
    /// The printed checkerboard that captures show (`rollscan simulate --target`, `ctl
    /// calibrate-capture`); `calibrate` reads the one a capture folder names.
    pub target: Board,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        CalibrateParams {
            min_views: 6,
            estimate_k3: false,
            max_edge_width_px: 4.0,
            target: Board {
                cols: 21,
                rows: 14,
                pitch_mm: 1.2,
            },
        }
    }
}

impl CalibrateParams {
    /// Checks every bound, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(3..=1000).contains(&self.min_views) {
            return Err(format!(
                "min_views = {}: must be in [3, 1000]",
                self.min_views
            ));
        }
        if !(self.max_edge_width_px > 0.0 && self.max_edge_width_px <= 50.0) {
            return Err(format!(
                "max_edge_width_px = {}: must be in (0, 50]",
                self.max_edge_width_px
            ));
        }
        self.target
            .validate()
            .map_err(|e| format!("target: {}", e.to_string().trim_start_matches("board: ")))?;
        Ok(())
    }
}

/// A camera's image of the target, named for the report.
pub struct NamedImage<'a> {
    pub name: String,
    pub gray: Gray<'a>,
}

/// Finds the board in every image: the views it is found in whole and sharp, and the others
/// with why.
pub fn views_from_images(
    images: &[NamedImage],
    board: &Board,
    params: &CalibrateParams,
) -> (Vec<View>, Vec<Rejected>) {
    use rayon::prelude::*;
    let found: Vec<Result<View, Rejected>> = images
        .par_iter()
        .map(|im| {
            let reject = |why: String| Rejected {
                name: im.name.clone(),
                why,
            };
            let corners = detect(&im.gray, board).map_err(|e| reject(e.to_string()))?;
            let width = edge_width_px(&im.gray, board, &corners);
            if width > params.max_edge_width_px {
                return Err(reject(format!(
                    "blurred: its edges rise over {width:.1} px (10–90%), more than \
                     calibrate.max_edge_width_px = {}",
                    params.max_edge_width_px
                )));
            }
            Ok(View {
                name: im.name.clone(),
                board_mm: (0..board.len()).map(|k| board.corner_mm(k)).collect(),
                pixels: corners,
            })
        })
        .collect();
    let (mut views, mut rejected) = (Vec::new(), Vec::new());
    for f in found {
        match f {
            Ok(v) => views.push(v),
            Err(r) => rejected.push(r),
        }
    }
    (views, rejected)
}

/// Detects the board in every image and calibrates the camera from the views that pass.
pub fn calibrate_images(
    images: &[NamedImage],
    board: &Board,
    params: &CalibrateParams,
) -> Result<CameraCalibration, CalibrateError> {
    let (views, rejected) = views_from_images(images, board, params);
    calibrate_views(&views, params, rejected)
}

/// Calibrates one camera from its views of the target; at least `min_views` (≥ 3) must survive.
pub fn calibrate_camera(
    views: &[View],
    params: &CalibrateParams,
) -> Result<CameraCalibration, CalibrateError> {
    calibrate_views(views, params, Vec::new())
}

fn calibrate_views(
    views: &[View],
    params: &CalibrateParams,
    mut rejected: Vec<Rejected>,
) -> Result<CameraCalibration, CalibrateError> {
    params.validate().map_err(CalibrateError::Params)?;
    let min_views = params.min_views;
    let mut used: Vec<&View> = Vec::new();
    let mut hs = Vec::new();
    for v in views {
        match homography(&v.board_mm, &v.pixels) {
            Some(h) if v.pixels.len() >= 8 => {
                used.push(v);
                hs.push(h);
            }
            _ => rejected.push(Rejected {
                name: v.name.clone(),
                why: "no homography from its corners".into(),
            }),
        }
    }
    let too_few = |usable: usize, rejected: &[Rejected]| CalibrateError::TooFewViews {
        usable,
        needed: min_views,
        rejected: rejected
            .iter()
            .map(|r| format!("{} ({})", r.name, r.why))
            .collect(),
    };
    if used.len() < min_views {
        return Err(too_few(used.len(), &rejected));
    }
    let k = zhang_intrinsics(&hs)?;
    let mut poses = Vec::new();
    for h in &hs {
        let (r, t) = pose_from_homography(&k, h)
            .ok_or(CalibrateError::Degenerate("a view's pose".into()))?;
        let rv = Rotation3::from_matrix_unchecked(r).scaled_axis();
        poses.push([rv.x, rv.y, rv.z, t.x, t.y, t.z]);
    }
    let mut init: Vec<f64> = vec![
        k[(0, 0)],
        k[(1, 1)],
        k[(0, 2)],
        k[(1, 2)],
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for p in &poses {
        init.extend_from_slice(p);
    }
    let mut p = DVector::from_vec(init);
    loop {
        let free: Vec<usize> = (0..p.len())
            .filter(|&c| c != 8 || params.estimate_k3)
            .collect();
        let (q, j) = levenberg_marquardt(
            p.clone(),
            &free,
            |p| residuals(p, &used),
            |p| camera_jacobian(p, &used, &free),
        );
        let r = residuals(&q, &used);
        let mut per_view = Vec::new();
        let mut k0 = 0;
        for v in &used {
            let n = v.pixels.len();
            let ss: f64 = (0..2 * n).map(|i| r[k0 + i] * r[k0 + i]).sum();
            per_view.push((ss / n as f64).sqrt());
            k0 += 2 * n;
        }
        let mut sorted = per_view.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let limit = (3.0 * median).max(0.3);
        let worst = (0..used.len())
            .max_by(|&a, &b| per_view[a].total_cmp(&per_view[b]))
            .unwrap();
        if per_view[worst] > limit {
            if used.len() <= min_views {
                rejected.push(Rejected {
                    name: used[worst].name.clone(),
                    why: format!("reprojection RMS {:.2} px > {limit:.2} px", per_view[worst]),
                });
                return Err(too_few(used.len() - 1, &rejected));
            }
            rejected.push(Rejected {
                name: used[worst].name.clone(),
                why: format!(
                    "reprojection RMS {:.2} px, more than 3 × the median view's {median:.3} px",
                    per_view[worst]
                ),
            });
            used.remove(worst);
            let mut keep: Vec<f64> = q.as_slice()[..9].to_vec();
            for vi in 0..=used.len() {
                if vi == worst {
                    continue;
                }
                keep.extend_from_slice(&q.as_slice()[9 + 6 * vi..15 + 6 * vi]);
            }
            p = DVector::from_vec(keep);
            continue;
        }
        let n_res = r.len();
        let dof = (n_res as f64 - q.len() as f64).max(1.0);
        let var = r.norm_squared() / dof;
        let cov = (j.transpose() * &j).try_inverse();
        let mut sigma = [0.0; 9];
        if let Some(c) = cov {
            for (col, &i) in free.iter().enumerate().take_while(|(_, i)| **i < 9) {
                sigma[i] = (var * c[(col, col)]).sqrt();
            }
        } else {
            sigma = [f64::NAN; 9];
        }
        let intrinsics = Intrinsics {
            fx: q[0],
            fy: q[1],
            cx: q[2],
            cy: q[3],
            distortion: Distortion {
                k1: q[4],
                k2: q[5],
                p1: q[6],
                p2: q[7],
                k3: q[8],
                ..Distortion::default()
            },
        };
        let views = used
            .iter()
            .enumerate()
            .map(|(vi, v)| {
                let s = &q.as_slice()[9 + 6 * vi..15 + 6 * vi];
                ViewFit {
                    name: v.name.clone(),
                    rotation: Rotation3::new(Vector3::new(s[0], s[1], s[2])).into_inner(),
                    translation_mm: Vector3::new(s[3], s[4], s[5]),
                    rms_px: per_view[vi],
                }
            })
            .collect();
        let total = (r.norm_squared() / (n_res / 2) as f64).sqrt();
        return Ok(CameraCalibration {
            intrinsics,
            views,
            rejected,
            rms_px: total,
            sigma,
        });
    }
}

impl Intrinsics {
    /// A pinhole with these intrinsics at pose (R, t) (world → camera).
    pub fn pinhole(
        &self,
        width: u32,
        height: u32,
        rotation: Matrix3<f64>,
        translation_mm: Vector3<f64>,
    ) -> Pinhole {
        Pinhole {
            width,
            height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            distortion: self.distortion,
            rotation,
            translation_mm,
        }
    }
}

/// Projector coordinates of target corners by local homographies (Moreno & Taubin 2012): around
/// each corner (camera pixels), every pixel within `radius_px` whose projector (u, v) both
/// decoded (`u`, `v` row-major over a `width`-wide image, NaN where not) feeds a homography from
/// the camera to the projector, fitted by the normalised DLT and evaluated at the corner. The
/// black squares decode less (low modulation), so the white ones carry the fit; a corner with
/// fewer than 24 decoded pixels around it gets `None`.
pub fn projector_corners(
    corners: &[[f64; 2]],
    u: &[f32],
    v: &[f32],
    width: usize,
    radius_px: f64,
) -> Vec<Option<[f64; 2]>> {
    use rayon::prelude::*;
    let height = u.len() / width.max(1);
    corners
        .par_iter()
        .map(|c| {
            let r = radius_px.ceil() as isize;
            let (cx, cy) = (c[0].round() as isize, c[1].round() as isize);
            let (mut cam, mut proj) = (Vec::new(), Vec::new());
            for y in (cy - r).max(0)..=(cy + r).min(height as isize - 1) {
                for x in (cx - r).max(0)..=(cx + r).min(width as isize - 1) {
                    if ((x as f64 - c[0]).powi(2) + (y as f64 - c[1]).powi(2)).sqrt() > radius_px {
                        continue;
                    }
                    let i = y as usize * width + x as usize;
                    if u[i].is_finite() && v[i].is_finite() {
                        cam.push([x as f64, y as f64]);
                        proj.push([u[i] as f64, v[i] as f64]);
                    }
                }
            }
            if cam.len() < 24 {
                return None;
            }
            let h = homography(&cam, &proj)?;
            let p = h * Vector3::new(c[0], c[1], 1.0);
            (p.z.abs() > 1e-12).then(|| [p.x / p.z, p.y / p.z])
        })
        .collect()
}

/// The pose of device b relative to device a (x_b = R·x_a + t) from both devices' poses of
/// the same boards (board → device), averaged over the views: rotations by the chordal mean
/// (SVD of their sum), translations by the mean of tᵥ_b − R·tᵥ_a.
pub fn relative_pose(a: &[ViewFit], b: &[ViewFit]) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let pairs: Vec<(&ViewFit, &ViewFit)> = a
        .iter()
        .filter_map(|va| b.iter().find(|vb| vb.name == va.name).map(|vb| (va, vb)))
        .collect();
    if pairs.is_empty() {
        return None;
    }
    let sum: Matrix3<f64> = pairs
        .iter()
        .map(|(va, vb)| vb.rotation * va.rotation.transpose())
        .sum();
    let svd = sum.svd(true, true);
    let mut r = svd.u? * svd.v_t?;
    if r.determinant() < 0.0 {
        r = -r;
    }
    let t = pairs
        .iter()
        .map(|(va, vb)| vb.translation_mm - r * va.translation_mm)
        .sum::<Vector3<f64>>()
        / pairs.len() as f64;
    Some((r, t))
}

/// One observation for [`refine_rig`]: device `device` saw board point `board_mm` of view
/// `view` at `pixel`.
#[derive(Clone, Copy, Debug)]
pub struct Observation {
    pub device: usize,
    pub view: usize,
    pub board_mm: [f64; 2],
    pub pixel: [f64; 2],
}

/// A rig refined as one: every device's intrinsics, every device's pose relative to device 0
/// (x_d = R·x₀ + t; device 0's is the identity) and every view's board pose in device 0.
#[derive(Clone, Debug)]
pub struct RigFit {
    pub intrinsics: Vec<Intrinsics>,
    pub device_poses: Vec<(Matrix3<f64>, Vector3<f64>)>,
    pub view_poses: Vec<(Matrix3<f64>, Vector3<f64>)>,
    /// Reprojection RMS per device, px.
    pub rms_px: Vec<f64>,
    /// One σ of each device's rotation (rad, rotation vector components) and translation (mm)
    /// relative to device 0.
    pub pose_sigma: Vec<[f64; 6]>,
}

fn rvec(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix_unchecked(*r).scaled_axis()
}

/// Bundle adjustment of a rig (Levenberg–Marquardt over all parameters at once, k3 held at its
/// start unless `estimate_k3`), from starting values such as per-device [`calibrate_camera`]
/// results and [`relative_pose`]. Each device's residuals are weighted by 1/`sigma_px[d]`, its
/// expected reprojection noise (a projector measured through cameras is noisier than they are),
/// so the fit is the maximum-likelihood one and the reported σ are in those units.
pub fn refine_rig(
    intrinsics: &[Intrinsics],
    device_poses: &[(Matrix3<f64>, Vector3<f64>)],
    view_poses: &[(Matrix3<f64>, Vector3<f64>)],
    obs: &[Observation],
    sigma_px: &[f64],
    estimate_k3: bool,
) -> RigFit {
    let nd = intrinsics.len();
    let nv = view_poses.len();
    let dev_at = |d: usize| 9 * nd + 6 * (d - 1);
    let view_at = |v: usize| 9 * nd + 6 * (nd - 1) + 6 * v;
    let mut init = Vec::new();
    for i in intrinsics {
        let d = &i.distortion;
        init.extend_from_slice(&[i.fx, i.fy, i.cx, i.cy, d.k1, d.k2, d.p1, d.p2, d.k3]);
    }
    for (r, t) in &device_poses[1..] {
        let v = rvec(r);
        init.extend_from_slice(&[v.x, v.y, v.z, t.x, t.y, t.z]);
    }
    for (r, t) in view_poses {
        let v = rvec(r);
        init.extend_from_slice(&[v.x, v.y, v.z, t.x, t.y, t.z]);
    }
    let p0 = DVector::from_vec(init);
    let free: Vec<usize> = (0..p0.len())
        .filter(|&c| estimate_k3 || c >= 9 * nd || c % 9 != 8)
        .collect();
    let residuals = |p: &DVector<f64>| {
        let s = p.as_slice();
        let mut r = DVector::zeros(2 * obs.len());
        for (k, o) in obs.iter().enumerate() {
            let vp = &s[view_at(o.view)..view_at(o.view) + 6];
            let pose = if o.device == 0 {
                vp.to_vec()
            } else {
                // Board → device 0 → device d.
                let dp = &s[dev_at(o.device)..dev_at(o.device) + 6];
                let (rd, td) = (
                    Rotation3::new(Vector3::new(dp[0], dp[1], dp[2])),
                    Vector3::new(dp[3], dp[4], dp[5]),
                );
                let (rv, tv) = (
                    Rotation3::new(Vector3::new(vp[0], vp[1], vp[2])),
                    Vector3::new(vp[3], vp[4], vp[5]),
                );
                let rr = (rd * rv).scaled_axis();
                let tt = rd * tv + td;
                vec![rr.x, rr.y, rr.z, tt.x, tt.y, tt.z]
            };
            let q = project(&s[9 * o.device..9 * o.device + 9], &pose, o.board_mm);
            let wgt = 1.0 / sigma_px.get(o.device).copied().unwrap_or(1.0).max(1e-6);
            r[2 * k] = (q[0] - o.pixel[0]) * wgt;
            r[2 * k + 1] = (q[1] - o.pixel[1]) * wgt;
        }
        r
    };
    let n_params = p0.len();
    let jac = |p: &DVector<f64>| {
        let s = p.as_slice();
        sparse_jacobian(obs.len(), n_params, &free, |k| {
            let o = &obs[k];
            let mut slots = [None; dual::SLOTS];
            for (i, sl) in slots.iter_mut().enumerate().take(9) {
                *sl = Some(9 * o.device + i);
            }
            let dev = (o.device > 0).then(|| {
                for i in 0..6 {
                    slots[9 + i] = Some(dev_at(o.device) + i);
                }
                &s[dev_at(o.device)..dev_at(o.device) + 6]
            });
            for i in 0..6 {
                slots[15 + i] = Some(view_at(o.view) + i);
            }
            let q = project_dual(
                &s[9 * o.device..9 * o.device + 9],
                dev,
                &s[view_at(o.view)..view_at(o.view) + 6],
                o.board_mm,
            );
            let wgt = 1.0 / sigma_px.get(o.device).copied().unwrap_or(1.0).max(1e-6);
            (q, slots, wgt)
        })
    };
    let (q, j) = levenberg_marquardt(p0, &free, residuals, jac);
    let r = residuals(&q);
    let unweight =
        |k: usize, o: &Observation| r[k] * sigma_px.get(o.device).copied().unwrap_or(1.0).max(1e-6);
    let s = q.as_slice();
    let intrinsics = (0..nd)
        .map(|d| {
            let x = &s[9 * d..9 * d + 9];
            Intrinsics {
                fx: x[0],
                fy: x[1],
                cx: x[2],
                cy: x[3],
                distortion: Distortion {
                    k1: x[4],
                    k2: x[5],
                    p1: x[6],
                    p2: x[7],
                    k3: x[8],
                    ..Distortion::default()
                },
            }
        })
        .collect();
    let pose_of = |x: &[f64]| {
        (
            Rotation3::new(Vector3::new(x[0], x[1], x[2])).into_inner(),
            Vector3::new(x[3], x[4], x[5]),
        )
    };
    let mut device_poses = vec![(Matrix3::identity(), Vector3::zeros())];
    device_poses.extend((1..nd).map(|d| pose_of(&s[dev_at(d)..dev_at(d) + 6])));
    let view_poses = (0..nv)
        .map(|v| pose_of(&s[view_at(v)..view_at(v) + 6]))
        .collect();
    let mut rms_px = vec![0.0; nd];
    let mut count = vec![0usize; nd];
    for (k, o) in obs.iter().enumerate() {
        rms_px[o.device] += unweight(2 * k, o).powi(2) + unweight(2 * k + 1, o).powi(2);
        count[o.device] += 1;
    }
    for d in 0..nd {
        rms_px[d] = (rms_px[d] / count[d].max(1) as f64).sqrt();
    }
    let dof = (r.len() as f64 - free.len() as f64).max(1.0);
    let var = r.norm_squared() / dof;
    let cov = (j.transpose() * &j).try_inverse();
    let mut pose_sigma = vec![[0.0; 6]; nd];
    for (d, sig) in pose_sigma.iter_mut().enumerate().skip(1) {
        for (c, s) in sig.iter_mut().enumerate() {
            let col = free.iter().position(|&f| f == dev_at(d) + c);
            *s = match (&cov, col) {
                (Some(cv), Some(col)) => (var * cv[(col, col)]).sqrt(),
                _ => f64::NAN,
            };
        }
    }
    RigFit {
        intrinsics,
        device_poses,
        view_poses,
        rms_px,
        pose_sigma,
    }
}

/// A refined rig as rollscan's calibration, in device 0's frame (device 0 at the origin looking
/// along +z): `devices` names each fitted device and gives its image size, `projector` says
/// which one is the projector.
pub fn rig_of_fit(
    fit: &RigFit,
    devices: &[(String, u32, u32)],
    projector: usize,
) -> crate::types::RigCalibration {
    let device = |d: usize| {
        let (r, t) = fit.device_poses[d];
        crate::types::Device {
            id: devices[d].0.clone(),
            model: fit.intrinsics[d].pinhole(devices[d].1, devices[d].2, r, t),
        }
    };
    crate::types::RigCalibration {
        projector: device(projector),
        cameras: (0..devices.len())
            .filter(|&d| d != projector)
            .map(device)
            .collect(),
    }
}

/// A whole rig calibrated: each device alone, then all together with the projector as the
/// reference (device 0 of the fit; cameras 1…n in their order).
#[derive(Clone, Debug)]
pub struct RigCalibrationResult {
    pub projector: CameraCalibration,
    pub cameras: Vec<CameraCalibration>,
    pub fit: RigFit,
}

/// Calibrates a projector and its cameras from views of the target: `camera_views[c]` are
/// camera c's corner views, `projector_views[c]` the projector coordinates of the corners that
/// camera c decoded (both named by pose). Each device is calibrated alone; the projector from,
/// per pose, the camera view that decoded the most corners; the cameras placed relative to the
/// projector by [`relative_pose`]; then everything refined together by [`refine_rig`] over every
/// observation (a pose's projector corners from each camera that decoded them count once per
/// camera).
pub fn calibrate_rig(
    camera_views: &[Vec<View>],
    projector_views: &[Vec<View>],
    params: &CalibrateParams,
) -> Result<RigCalibrationResult, CalibrateError> {
    let cameras: Vec<CameraCalibration> = camera_views
        .iter()
        .map(|v| calibrate_camera(v, params))
        .collect::<Result<_, _>>()?;
    let mut best: Vec<&View> = Vec::new();
    for views in projector_views {
        for v in views {
            match best.iter_mut().find(|b| b.name == v.name) {
                Some(b) if b.pixels.len() < v.pixels.len() => *b = v,
                Some(_) => {}
                None => best.push(v),
            }
        }
    }
    let best: Vec<View> = best.into_iter().cloned().collect();
    let projector = calibrate_camera(&best, params)?;
    let mut intrinsics = vec![projector.intrinsics];
    let mut device_poses = vec![(Matrix3::identity(), Vector3::zeros())];
    for c in &cameras {
        intrinsics.push(c.intrinsics);
        device_poses.push(relative_pose(&projector.views, &c.views).ok_or_else(|| {
            CalibrateError::Degenerate("a camera shares no pose with the projector".into())
        })?);
    }
    // Views: the projector's, then any pose only cameras saw (placed through that camera).
    let mut names: Vec<String> = projector.views.iter().map(|v| v.name.clone()).collect();
    let mut view_poses: Vec<(Matrix3<f64>, Vector3<f64>)> = projector
        .views
        .iter()
        .map(|v| (v.rotation, v.translation_mm))
        .collect();
    for (ci, c) in cameras.iter().enumerate() {
        let (r, t) = device_poses[ci + 1];
        for v in &c.views {
            if !names.contains(&v.name) {
                names.push(v.name.clone());
                // board → camera → projector: x_p = Rᵀ(x_c − t).
                view_poses.push((
                    r.transpose() * v.rotation,
                    r.transpose() * (v.translation_mm - t),
                ));
            }
        }
    }
    let mut obs = Vec::new();
    let mut add = |device: usize, v: &View, used: &[ViewFit]| {
        if !used.iter().any(|f| f.name == v.name) {
            return;
        }
        if let Some(view) = names.iter().position(|n| *n == v.name) {
            for (b, px) in v.board_mm.iter().zip(&v.pixels) {
                obs.push(Observation {
                    device,
                    view,
                    board_mm: *b,
                    pixel: *px,
                });
            }
        }
    };
    for (ci, views) in camera_views.iter().enumerate() {
        for v in views {
            add(ci + 1, v, &cameras[ci].views);
        }
    }
    for views in projector_views {
        for v in views {
            add(0, v, &projector.views);
        }
    }
    // Each device weighted by its own fit's reprojection RMS.
    let sigma: Vec<f64> = std::iter::once(projector.rms_px)
        .chain(cameras.iter().map(|c| c.rms_px))
        .collect();
    let fit = refine_rig(
        &intrinsics,
        &device_poses,
        &view_poses,
        &obs,
        &sigma,
        params.estimate_k3,
    );
    Ok(RigCalibrationResult {
        projector,
        cameras,
        fit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The automatic derivatives of the reprojection agree with central differences of
    /// [`project`] (through a composed device pose, with distortion and a large rotation).
    #[test]
    fn automatic_derivatives_match_finite_differences() {
        let intr = [
            3900.0, 3890.0, 640.0, 512.0, -0.05, 0.02, 2e-4, -1e-4, 0.003,
        ];
        let dev = [0.1, -0.7, 0.05, 40.0, -2.0, 15.0];
        let view = [2.9, 0.3, -0.2, -5.0, 3.0, 110.0];
        let b = [7.2, 4.8];
        let compose = |dev: &[f64], view: &[f64]| {
            let rd = Rotation3::new(Vector3::new(dev[0], dev[1], dev[2]));
            let rv = Rotation3::new(Vector3::new(view[0], view[1], view[2]));
            let r = (rd * rv).scaled_axis();
            let t =
                rd * Vector3::new(view[3], view[4], view[5]) + Vector3::new(dev[3], dev[4], dev[5]);
            [r.x, r.y, r.z, t.x, t.y, t.z]
        };
        let q = project_dual(&intr, Some(&dev), &view, b);
        let plain = project(&intr, &compose(&dev, &view), b);
        assert!((q[0].v - plain[0]).abs() < 1e-9 && (q[1].v - plain[1]).abs() < 1e-9);
        let mut all: Vec<f64> = intr.to_vec();
        all.extend_from_slice(&dev);
        all.extend_from_slice(&view);
        for slot in 0..dual::SLOTS {
            let h = 1e-6 * all[slot].abs().max(0.1);
            let at = |d: f64| {
                let mut a = all.clone();
                a[slot] += d;
                project(&a[..9], &compose(&a[9..15], &a[15..21]), b)
            };
            let (hi, lo) = (at(h), at(-h));
            for c in 0..2 {
                let fd = (hi[c] - lo[c]) / (2.0 * h);
                let ad = q[c].g[slot];
                assert!(
                    (fd - ad).abs() <= 1e-5 * fd.abs().max(1.0),
                    "slot {slot}, coordinate {c}: automatic {ad}, finite differences {fd}"
                );
            }
        }
        // The small-angle series agrees with the closed form at its switch.
        let tiny = [1e-5, -2e-5, 0.5e-5, 0.0, 0.0, 100.0];
        let q = project_dual(&intr, None, &tiny, b);
        let p = project(&intr, &tiny, b);
        assert!((q[0].v - p[0]).abs() < 1e-9 && (q[1].v - p[1]).abs() < 1e-9);
    }
}
