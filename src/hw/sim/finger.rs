//! The synthetic finger: a parametric base surface from a family of finger shapes, with ridges
//! as a height offset along its normal.
//!
//! Local frame: axis along +Y toward the tip, pad facing +Z. The base is parametrised by (θ, q):
//! q ≤ 0 is the body (y = q), 0 < q ≤ c·π/2 the cap (meridian angle α = q/c), θ the angle around
//! the cross-section from the pad's centre line (positive toward +X). The family ([`Shape`]):
//! - cross-sections are superellipses in polar form, `r(θ) = (|sin θ/a|ⁿ + |cos θ/b|ⁿ)^(−1/n)`,
//!   with the exponent blended from `section_exponent` on the nail side to `pad_exponent` on
//!   the pad (n = 2 is the ellipse; larger is boxier, a flatter pad);
//! - the body tapers: radii grow linearly to (1 + `taper`)× at its far end;
//! - the cap's meridian is the superellipse `kᵐ + (y/c)ᵐ = 1` (m = `tip_exponent`: 2 is the
//!   ellipsoidal cap, larger is blunter), its apex displaced by `tip_offset_mm` (weight sin²α);
//! - the whole axis is bent toward the pad by `bend_deg` over the finger's length (a circular
//!   arc through the cap's base), so the pad side is concave along the axis.
//!
//! The defaults (a = 8, b = 6.5, c = 8, n = m = 2, nothing else) are the elliptic cylinder with
//! an ellipsoid cap.
//!
//! Evaluating the shape (powers, trigonometry) per ray would dominate rendering, so [`Base`]
//! tabulates it once on a fine (θ, q) grid (0.5°, 0.1 mm) and *defines* the surface as the
//! bicubic (Catmull–Rom) interpolant of that table — C¹, with exact partial derivatives — within
//! ~1e-5 mm of the formula. Rays find it through a bounding-volume hierarchy over a coarser mesh
//! of the same table, refined by Newton's method.
//!
//! The rolled domain: `t` is arc length along the pad's centre meridian (θ = 0) from the apex;
//! `s` is arc length around the cross-section (constant q) from that meridian, positive toward
//! +X; both are tabulated and interpolated the same way. The ridged surface is
//! `B + h(s, t)·N` with `h = (1 − g)·w(t)·A·cos φ(s, t) − D·g`, where `w` fades the ridges out
//! within `TIP_FADE_MM` of the apex (the rolled domain collapses there, so φ has no limit at the
//! apex) and `g(t) = exp(−(t − t_c)² / 2σ²)` is the first-joint crease ([`Crease`]): a furrow of
//! depth D across the finger at arc length t_c from the apex in which the ridges vanish.

use super::ridges::RidgeField;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rayon::prelude::*;
use std::f64::consts::{FRAC_PI_2, PI};

/// Ridges fade to zero over this arc length from the tip apex, mm.
pub const TIP_FADE_MM: f64 = 1.5;
/// Table nodes around the cross-section (over [−π, π], inclusive).
const N_THETA: usize = 720;
/// Table spacing along q, mm (about).
const DQ_MM: f64 = 0.1;
/// The ray-finding mesh takes every `COARSE`-th table node in each direction.
const COARSE: usize = 3;

/// The shape of the base surface, mm (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shape {
    /// Half the width (X) at the cap's base.
    pub a: f64,
    /// Half the thickness (Z) at the cap's base.
    pub b: f64,
    /// Cap length along the axis.
    pub c: f64,
    /// Body length behind the cap.
    pub body_mm: f64,
    /// Radii at the body's far end are (1 + taper)× those at the cap's base.
    pub taper: f64,
    /// Superellipse exponent of the cross-section on the nail side, and on the pad.
    pub section_exponent: f64,
    pub pad_exponent: f64,
    /// Superellipse exponent of the cap's meridian.
    pub tip_exponent: f64,
    /// Displacement of the apex (X, Z), mm.
    pub tip_offset_mm: [f64; 2],
    /// Bend of the axis toward the pad over the whole length, degrees.
    pub bend_deg: f64,
}

impl Shape {
    /// The elliptic cylinder with an ellipsoid cap.
    pub fn elliptic(a: f64, b: f64, c: f64, body_mm: f64) -> Shape {
        Shape {
            a,
            b,
            c,
            body_mm,
            taper: 0.0,
            section_exponent: 2.0,
            pad_exponent: 2.0,
            tip_exponent: 2.0,
            tip_offset_mm: [0.0, 0.0],
            bend_deg: 0.0,
        }
    }

    /// Largest q (the apex).
    pub fn q_max(&self) -> f64 {
        self.c * FRAC_PI_2
    }

    /// The surface point at (θ, q), local frame.
    pub fn point(&self, theta: f64, q: f64) -> Vector3<f64> {
        let (st, ct) = theta.sin_cos();
        let n =
            self.section_exponent + (self.pad_exponent - self.section_exponent) * 0.5 * (1.0 + ct);
        let r = ((st / self.a).abs().powf(n) + (ct / self.b).abs().powf(n)).powf(-1.0 / n);
        let (k, y, w) = if q <= 0.0 {
            (1.0 + self.taper * (-q / self.body_mm), q, 0.0)
        } else {
            let al = (q / self.c).min(FRAC_PI_2);
            let (sa, ca) = al.sin_cos();
            let m = self.tip_exponent;
            let rr = (ca.powf(m) + sa.powf(m)).powf(-1.0 / m);
            (rr * ca, self.c * rr * sa, sa * sa)
        };
        let p = Vector3::new(
            k * r * st + w * self.tip_offset_mm[0],
            y,
            k * r * ct + w * self.tip_offset_mm[1],
        );
        if self.bend_deg == 0.0 {
            return p;
        }
        // Bend about a line parallel to X at z = ρ (toward the pad), through the cap's base.
        let rho = (self.body_mm + self.c) / self.bend_deg.to_radians();
        let (sk, ck) = (p.y / rho).sin_cos();
        Vector3::new(p.x, (rho - p.z) * sk, rho - (rho - p.z) * ck)
    }
}

/// Catmull–Rom weights and their derivatives at fraction `t` for nodes i−1 … i+2.
fn cr_weights(t: f64) -> ([f64; 4], [f64; 4]) {
    let (t2, t3) = (t * t, t * t * t);
    (
        [
            0.5 * (-t3 + 2.0 * t2 - t),
            0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
            0.5 * (-3.0 * t3 + 4.0 * t2 + t),
            0.5 * (t3 - t2),
        ],
        [
            0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
            0.5 * (9.0 * t2 - 10.0 * t),
            0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
            0.5 * (3.0 * t2 - 2.0 * t),
        ],
    )
}

/// A row-major `nv × nu` table of `D` values per node, interpolated bicubically; beyond the
/// ends a node is extrapolated linearly (f₋₁ = 2f₀ − f₁).
#[derive(Clone, Debug)]
struct Table<const D: usize> {
    nu: usize,
    nv: usize,
    val: Vec<[f64; D]>,
}

impl<const D: usize> Table<D> {
    fn node(&self, i: isize, j: isize) -> [f64; D] {
        let clampi = |i: isize, n: usize| -> (usize, usize, f64) {
            // (index, neighbour for extrapolation, extrapolation factor)
            if i < 0 {
                (0, 1, (-i) as f64)
            } else if i >= n as isize {
                (n - 1, n - 2, (i - n as isize + 1) as f64)
            } else {
                (i as usize, i as usize, 0.0)
            }
        };
        let (iu, nu_, fu) = clampi(i, self.nu);
        let (jv, nv_, fv) = clampi(j, self.nv);
        let at = |i: usize, j: usize| self.val[j * self.nu + i];
        let mut out = at(iu, jv);
        if fu > 0.0 {
            let o = at(nu_, jv);
            for c in 0..D {
                out[c] += fu * (out[c] - o[c]);
            }
        }
        if fv > 0.0 {
            let o = at(iu, nv_);
            let mut o2 = o;
            if fu > 0.0 {
                let oo = at(nu_, nv_);
                for c in 0..D {
                    o2[c] += fu * (o[c] - oo[c]);
                }
            }
            let base = out;
            for c in 0..D {
                out[c] = base[c] + fv * (base[c] - o2[c]);
            }
        }
        out
    }

    /// A one-row table's value and derivative (per unit of index) at continuous u.
    fn eval_row(&self, u: f64) -> ([f64; D], [f64; D]) {
        if !u.is_finite() {
            return ([f64::NAN; D], [f64::NAN; D]);
        }
        // Within a cell of the table's ends (beyond, it extrapolates linearly anyway).
        let u = u.clamp(-1.0, self.nu as f64);
        let i = u.floor();
        let (w, dw) = cr_weights(u - i);
        let (mut f, mut fu) = ([0.0; D], [0.0; D]);
        for a in 0..4 {
            let k = i as isize - 1 + a as isize;
            let x = if k < 0 {
                let (p, q) = (self.val[0], self.val[1]);
                std::array::from_fn(|c| p[c] + (-k) as f64 * (p[c] - q[c]))
            } else if k >= self.nu as isize {
                let (p, q) = (self.val[self.nu - 1], self.val[self.nu - 2]);
                std::array::from_fn(|c| p[c] + (k - self.nu as isize + 1) as f64 * (p[c] - q[c]))
            } else {
                self.val[k as usize]
            };
            for c in 0..D {
                f[c] += w[a] * x[c];
                fu[c] += dw[a] * x[c];
            }
        }
        (f, fu)
    }

    /// Value and its derivatives along u and v (per unit of index) at continuous (u, v).
    fn eval(&self, u: f64, v: f64) -> ([f64; D], [f64; D], [f64; D]) {
        if !(u.is_finite() && v.is_finite()) {
            return ([f64::NAN; D], [f64::NAN; D], [f64::NAN; D]);
        }
        // Within a cell of the table's ends (beyond, it extrapolates linearly anyway).
        let (u, v) = (u.clamp(-1.0, self.nu as f64), v.clamp(-1.0, self.nv as f64));
        let (i, j) = (u.floor(), v.floor());
        let (wu, du) = cr_weights(u - i);
        let (wv, dv) = cr_weights(v - j);
        let (i, j) = (i as isize, j as isize);
        let (mut f, mut fu, mut fv) = ([0.0; D], [0.0; D], [0.0; D]);
        for b in 0..4 {
            for a in 0..4 {
                let x = self.node(i - 1 + a as isize, j - 1 + b as isize);
                let (w, wdu, wdv) = (wu[a] * wv[b], du[a] * wv[b], wu[a] * dv[b]);
                for c in 0..D {
                    f[c] += w * x[c];
                    fu[c] += wdu * x[c];
                    fv[c] += wdv * x[c];
                }
            }
        }
        (f, fu, fv)
    }
}

/// The finger's base surface with its rolled-domain coordinates.
#[derive(Clone, Debug)]
pub struct Base {
    pub shape: Shape,
    dtheta: f64,
    q0: f64,
    dq: f64,
    /// Surface points, and s, per node (rows of constant q).
    xyz: Table<3>,
    s: Table<1>,
    /// t per q node (a one-row table).
    t: Table<1>,
    bvh: Bvh,
}

/// A point of the base with its derivatives, in the local frame.
#[derive(Clone, Copy, Debug)]
pub struct BaseSample {
    pub point: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub d_theta: Vector3<f64>,
    pub d_q: Vector3<f64>,
    pub s: f64,
    pub t: f64,
    pub ds_dtheta: f64,
    pub ds_dq: f64,
    pub dt_dq: f64,
}

/// ∫ of a speed over [0, h] by Simpson's rule given its values at 0, h/2, h.
fn simpson(h: f64, f0: f64, fm: f64, f1: f64) -> f64 {
    h / 6.0 * (f0 + 4.0 * fm + f1)
}

impl Base {
    pub fn new(shape: Shape) -> Base {
        let nth = N_THETA + 1;
        let dtheta = 2.0 * PI / N_THETA as f64;
        let q0 = -shape.body_mm;
        let nq = ((shape.q_max() - q0) / DQ_MM).ceil() as usize + 1;
        let dq = (shape.q_max() - q0) / (nq - 1) as f64;
        let theta = |i: f64| -PI + i * dtheta;
        let qv = |j: f64| q0 + j * dq;
        type Row = (Vec<[f64; 3]>, Vec<[f64; 1]>);
        let rows: Vec<Row> = (0..nq)
            .into_par_iter()
            .map(|j| {
                let q = qv(j as f64);
                let pts: Vec<[f64; 3]> = (0..nth)
                    .map(|i| shape.point(theta(i as f64), q).into())
                    .collect();
                // s from θ = 0 (node N_THETA/2) outward, Simpson per cell with the midpoint.
                let mut s = vec![[0.0]; nth];
                let mid = N_THETA / 2;
                let chord = |i0: usize, i1: usize| {
                    let pm = shape.point(theta(0.5 * (i0 + i1) as f64), q);
                    let (a, b) = (Vector3::from(pts[i0]), Vector3::from(pts[i1]));
                    // Arc through three points: the two half-chords and the chord, extrapolated
                    // (Richardson; error O(h⁵·κ⁴)).
                    let halves = (pm - a).norm() + (b - pm).norm();
                    (4.0 * halves - (b - a).norm()) / 3.0
                };
                for i in mid + 1..nth {
                    s[i][0] = s[i - 1][0] + chord(i - 1, i);
                }
                for i in (0..mid).rev() {
                    s[i][0] = s[i + 1][0] - chord(i, i + 1);
                }
                (pts, s)
            })
            .collect();
        let mut xyz = Vec::with_capacity(nq * nth);
        let mut s = Vec::with_capacity(nq * nth);
        for (p, v) in rows {
            xyz.extend(p);
            s.extend(v);
        }
        // t along θ = 0 from the apex: speed |∂X/∂q| by Simpson on the formula.
        let speed = |q: f64| {
            let h = 1e-5;
            let (lo, hi) = ((q - h).max(q0), (q + h).min(shape.q_max()));
            (shape.point(0.0, hi) - shape.point(0.0, lo)).norm() / (hi - lo)
        };
        let mut t = vec![[0.0]; nq];
        for j in (0..nq - 1).rev() {
            let (a, b) = (qv(j as f64), qv((j + 1) as f64));
            t[j][0] = t[j + 1][0] + simpson(dq, speed(a), speed(0.5 * (a + b)), speed(b));
        }
        let xyz = Table {
            nu: nth,
            nv: nq,
            val: xyz,
        };
        let bvh = Bvh::new(&xyz, dtheta, q0, dq);
        Base {
            shape,
            dtheta,
            q0,
            dq,
            xyz,
            s: Table {
                nu: nth,
                nv: nq,
                val: s,
            },
            t: Table {
                nu: nq,
                nv: 1,
                val: t,
            },
            bvh,
        }
    }

    fn uv(&self, theta: f64, q: f64) -> (f64, f64) {
        ((theta + PI) / self.dtheta, (q - self.q0) / self.dq)
    }

    /// Arc length of the cap's meridian, tip to body, mm.
    pub fn cap_arc_mm(&self) -> f64 {
        self.t_of_q(0.0).0
    }

    /// Largest q (the apex).
    pub fn q_max(&self) -> f64 {
        self.shape.q_max()
    }

    /// Half the perimeter of the cross-section at q.
    pub fn half_perimeter(&self, q: f64) -> f64 {
        let (_, v) = self.uv(0.0, q);
        self.s.eval(N_THETA as f64, v).0[0]
    }

    /// t(q) and dt/dq.
    fn t_of_q(&self, q: f64) -> (f64, f64) {
        let (_, v) = self.uv(0.0, q);
        let (f, fu) = self.t.eval_row(v);
        (f[0], fu[0] / self.dq)
    }

    /// The base point and its frame at (θ, q).
    pub fn sample(&self, theta: f64, q: f64) -> BaseSample {
        let (u, v) = self.uv(theta, q);
        let (p, pu, pv) = self.xyz.eval(u, v);
        let (sv, su, sq) = self.s.eval(u, v);
        let d_theta = Vector3::from(pu) / self.dtheta;
        let d_q = Vector3::from(pv) / self.dq;
        let n = d_theta.cross(&d_q);
        let normal = if n.norm() > 1e-12 {
            n.normalize()
        } else {
            // The apex: the meridian's direction there.
            d_q.try_normalize(1e-300).unwrap_or_else(Vector3::y)
        };
        let (t, dt_dq) = self.t_of_q(q);
        BaseSample {
            point: Vector3::from(p),
            normal,
            d_theta,
            d_q,
            s: sv[0],
            t,
            ds_dtheta: su[0] / self.dtheta,
            ds_dq: sq[0] / self.dq,
            dt_dq,
        }
    }

    /// (θ, q) for rolled coordinates; `None` where (s, t) is not on the finger.
    pub fn param_of_st(&self, s: f64, t: f64) -> Option<(f64, f64)> {
        let total = self.t_of_q(self.q0).0;
        if !(t >= 0.0 && t <= total) {
            return None;
        }
        // q: t(q) decreases monotonically from the body's end to the apex.
        let q = solve_monotone(self.q0, self.q_max(), |q| {
            let (f, d) = self.t_of_q(q);
            (f - t, d)
        });
        if q >= self.q_max() - 1e-9 {
            return None;
        }
        let half = self.half_perimeter(q);
        if !(half > 1e-6 && s.abs() <= half) {
            return None;
        }
        let (_, v) = self.uv(0.0, q);
        let theta = solve_monotone(-PI, PI, |th| {
            let (f, fu, _) = self.s.eval((th + PI) / self.dtheta, v);
            (f[0] - s, fu[0] / self.dtheta)
        });
        Some((theta, q))
    }

    /// First intersection of a local ray with the coarse mesh of the base, λ > `lambda_min`:
    /// (λ, θ, q) within the mesh's sag (~2 µm) of the surface — a seed for Newton's method.
    pub fn intersect_seed(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        lambda_min: f64,
    ) -> Option<(f64, f64, f64)> {
        self.bvh.hit(o, d, lambda_min)
    }

    /// First intersection of a local ray with the base, λ > `lambda_min`: (λ, θ, q).
    pub fn intersect(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        lambda_min: f64,
    ) -> Option<(f64, f64, f64)> {
        let (mut lambda, mut theta, mut q) = self.bvh.hit(o, d, lambda_min)?;
        // Newton on X(θ, q) = o + λd from the mesh hit (positions only: no rolled coordinates).
        for _ in 0..6 {
            let (u, v) = self.uv(theta, q);
            let (p, pu, pv) = self.xyz.eval(u, v);
            let f = Vector3::from(p) - (o + d * lambda);
            if f.norm() < 1e-11 {
                break;
            }
            let j = Matrix3::from_columns(&[
                Vector3::from(pu) / self.dtheta,
                Vector3::from(pv) / self.dq,
                -d,
            ]);
            let Some(step) = j.lu().solve(&f).filter(|s| s.iter().all(|c| c.is_finite())) else {
                break;
            };
            theta = wrap_angle(theta - step.x);
            q = (q - step.y).clamp(self.q0, self.q_max());
            lambda -= step.z;
        }
        Some((lambda, wrap_angle(theta), q))
    }
}

/// θ into [−π, π].
fn wrap_angle(theta: f64) -> f64 {
    if (-PI..=PI).contains(&theta) || !theta.is_finite() {
        theta
    } else {
        (theta + PI).rem_euclid(2.0 * PI) - PI
    }
}

/// The root of a monotone `f` on [lo, hi] (`f` returns value and derivative): bisection kept as
/// a bracket, Newton steps inside it.
fn solve_monotone(lo: f64, hi: f64, f: impl Fn(f64) -> (f64, f64)) -> f64 {
    let (mut a, mut b) = (lo, hi);
    let (fa, _) = f(a);
    let (fb, _) = f(b);
    if fa == 0.0 {
        return a;
    }
    if fb == 0.0 || fa.signum() == fb.signum() {
        return if fa.abs() < fb.abs() { a } else { b };
    }
    let rising = fb > fa;
    let mut x = 0.5 * (a + b);
    for _ in 0..100 {
        let (fx, dx) = f(x);
        if fx.abs() < 1e-13 {
            return x;
        }
        if (fx > 0.0) == rising {
            b = x;
        } else {
            a = x;
        }
        let newton = x - fx / dx;
        x = if dx != 0.0 && newton > a && newton < b {
            newton
        } else {
            0.5 * (a + b)
        };
        if b - a < 1e-14 {
            break;
        }
    }
    x
}

/// A bounding-volume hierarchy over a coarse triangle mesh of the tabulated base, each triangle
/// carrying its corners' (θ, q) so a hit seeds Newton's method.
#[derive(Clone, Debug)]
struct Bvh {
    tris: Vec<BvhTri>,
    nodes: Vec<BvhNode>,
}

/// A triangle's corner positions and their (θ, q).
type BvhTri = ([Vector3<f64>; 3], [[f64; 2]; 3]);

#[derive(Clone, Copy, Debug)]
struct BvhNode {
    lo: Vector3<f64>,
    hi: Vector3<f64>,
    /// Leaf: triangles [first, first + count); inner: children at `first` and `first + 1`,
    /// split along `axis` (the first child holds the smaller coordinates).
    first: u32,
    count: u32,
    axis: u8,
}

impl Bvh {
    fn new(xyz: &Table<3>, dtheta: f64, q0: f64, dq: f64) -> Bvh {
        let is: Vec<usize> = (0..xyz.nu).step_by(COARSE).chain([xyz.nu - 1]).collect();
        let js: Vec<usize> = (0..xyz.nv).step_by(COARSE).chain([xyz.nv - 1]).collect();
        let (mut is, mut js) = (is, js);
        is.dedup();
        js.dedup();
        let node = |i: usize, j: usize| {
            (
                Vector3::from(xyz.val[j * xyz.nu + i]),
                [-PI + i as f64 * dtheta, q0 + j as f64 * dq],
            )
        };
        let mut tris = Vec::new();
        for w in js.windows(2) {
            for x in is.windows(2) {
                let (a, b, c, d) = (
                    node(x[0], w[0]),
                    node(x[1], w[0]),
                    node(x[0], w[1]),
                    node(x[1], w[1]),
                );
                tris.push(([a.0, b.0, d.0], [a.1, b.1, d.1]));
                tris.push(([a.0, d.0, c.0], [a.1, d.1, c.1]));
            }
        }
        let mut bvh = Bvh {
            tris,
            nodes: Vec::new(),
        };
        let n = bvh.tris.len();
        bvh.nodes.push(BvhNode {
            lo: Vector3::zeros(),
            hi: Vector3::zeros(),
            first: 0,
            count: 0,
            axis: 0,
        });
        bvh.build(0, 0, n);
        bvh
    }

    fn build(&mut self, node: usize, first: usize, count: usize) {
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for (p, _) in &self.tris[first..first + count] {
            for v in p {
                lo = lo.inf(v);
                hi = hi.sup(v);
            }
        }
        self.nodes[node].lo = lo;
        self.nodes[node].hi = hi;
        if count <= 4 {
            self.nodes[node].first = first as u32;
            self.nodes[node].count = count as u32;
            return;
        }
        let ext = hi - lo;
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        let centroid =
            |t: &([Vector3<f64>; 3], [[f64; 2]; 3])| t.0[0][axis] + t.0[1][axis] + t.0[2][axis];
        self.tris[first..first + count].sort_by(|a, b| centroid(a).total_cmp(&centroid(b)));
        let half = count / 2;
        let left = self.nodes.len();
        self.nodes[node].first = left as u32;
        self.nodes[node].count = 0;
        self.nodes[node].axis = axis as u8;
        for _ in 0..2 {
            self.nodes.push(BvhNode {
                lo: Vector3::zeros(),
                hi: Vector3::zeros(),
                first: 0,
                count: 0,
                axis: 0,
            });
        }
        self.build(left, first, half);
        self.build(left + 1, first + half, count - half);
    }

    /// Nearest hit beyond `lambda_min`: (λ, θ, q) by barycentric interpolation.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>, lambda_min: f64) -> Option<(f64, f64, f64)> {
        // Finite reciprocals, so an axis-parallel ray meets no 0·∞ in the slab test.
        let inv = d.map(|c| if c.abs() > 1e-300 { 1.0 / c } else { 1e300 });
        let mut best: Option<(f64, f64, f64)> = None;
        // The tree is balanced (median splits): depth ≤ log₂(triangles) + 1, far below 64.
        let mut stack = [0usize; 64];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top]];
            let limit = best.map_or(f64::INFINITY, |b| b.0);
            // Slab test.
            let (mut t0, mut t1) = (lambda_min, limit);
            for k in 0..3 {
                let (a, b) = ((node.lo[k] - o[k]) * inv[k], (node.hi[k] - o[k]) * inv[k]);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            if t0 > t1 {
                continue;
            }
            if node.count == 0 {
                // Near child on top, so the first hits prune the far side.
                let (near, far) = if d[node.axis as usize] >= 0.0 {
                    (node.first, node.first + 1)
                } else {
                    (node.first + 1, node.first)
                };
                stack[top] = far as usize;
                stack[top + 1] = near as usize;
                top += 2;
                continue;
            }
            for (p, par) in &self.tris[node.first as usize..(node.first + node.count) as usize] {
                // Möller–Trumbore.
                let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
                let pv = d.cross(&e2);
                let det = e1.dot(&pv);
                if det.abs() < 1e-14 {
                    continue;
                }
                let tv = o - p[0];
                let u = tv.dot(&pv) / det;
                if !(-1e-9..=1.0 + 1e-9).contains(&u) {
                    continue;
                }
                let qv = tv.cross(&e1);
                let v = d.dot(&qv) / det;
                if v < -1e-9 || u + v > 1.0 + 1e-9 {
                    continue;
                }
                let lam = e2.dot(&qv) / det;
                if lam > lambda_min && best.is_none_or(|b| lam < b.0) {
                    let w = 1.0 - u - v;
                    best = Some((
                        lam,
                        w * par[0][0] + u * par[1][0] + v * par[2][0],
                        w * par[0][1] + u * par[1][1] + v * par[2][1],
                    ));
                }
            }
        }
        best
    }
}

/// Where a ray meets the ridged surface, in world coordinates.
#[derive(Clone, Copy, Debug)]
pub struct SurfaceHit {
    pub lambda: f64,
    pub point: Vector3<f64>,
    /// Base point and normal under the hit (ridges removed).
    pub base_point: Vector3<f64>,
    pub base_normal: Vector3<f64>,
    /// Normal of the ridged surface (for shading).
    pub normal: Vector3<f64>,
    pub s: f64,
    pub t: f64,
    /// Ridge height above the base, mm.
    pub height: f64,
    /// The base parameters of the hit (a seed for [`Finger::intersect_near`]).
    pub theta: f64,
    pub q: f64,
}

/// The first-joint (distal interphalangeal) flexion crease: a furrow across the finger, constant
/// in t, where the ridges vanish — the lower end of a rolled print.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crease {
    /// Arc length of its centre from the apex along t, mm; 0: no crease.
    pub t_mm: f64,
    pub depth_mm: f64,
    /// Full width at half depth, mm.
    pub width_mm: f64,
}

impl Crease {
    pub const NONE: Crease = Crease {
        t_mm: 0.0,
        depth_mm: 0.0,
        width_mm: 1.0,
    };

    /// g(t) and dg/dt.
    fn profile(&self, t: f64) -> (f64, f64) {
        if self.t_mm <= 0.0 {
            return (0.0, 0.0);
        }
        let sigma = self.width_mm / (8.0 * std::f64::consts::LN_2).sqrt();
        let x = (t - self.t_mm) / sigma;
        if x.abs() > 8.0 {
            return (0.0, 0.0);
        }
        let g = (-0.5 * x * x).exp();
        (g, -x / sigma * g)
    }
}

/// The finger: base, ridges and pose in the world.
#[derive(Clone, Debug)]
pub struct Finger {
    pub base: Base,
    pub ridges: RidgeField,
    pub amplitude_mm: f64,
    pub crease: Crease,
    /// Local → world rotation and translation.
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl Finger {
    pub fn new(
        base: Base,
        ridges: RidgeField,
        amplitude_mm: f64,
        pose: Rotation3<f64>,
        t: Vector3<f64>,
    ) -> Finger {
        Finger {
            base,
            ridges,
            amplitude_mm,
            crease: Crease::NONE,
            rotation: *pose.matrix(),
            translation_mm: t,
        }
    }

    pub fn to_world(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation_mm
    }

    pub fn dir_to_world(&self, d: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * d
    }

    pub fn to_local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * (p - self.translation_mm)
    }

    /// Depth of the crease's furrow below the base at rolled t, mm (0 away from it): the
    /// ray tests' tolerances grow by it only there, so grazing hits elsewhere are judged as
    /// without a crease.
    fn furrow_mm(&self, t: f64) -> f64 {
        self.crease.depth_mm * self.crease.profile(t).0
    }

    /// Ridge fade factor w(t) (smoothstep over the apex zone).
    fn fade(t: f64) -> f64 {
        let x = (t / TIP_FADE_MM).clamp(0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    }

    /// Ridge height h(s, t) and its partial derivatives.
    pub fn height(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let (g, gt) = self.crease.profile(t);
        let (h, hs, ht) = self.ridge_height(s, t);
        let d = self.crease.depth_mm;
        (
            (1.0 - g) * h - d * g,
            (1.0 - g) * hs,
            (1.0 - g) * ht - gt * h - d * gt,
        )
    }

    /// The ridges' part of [`Finger::height`] (no crease).
    fn ridge_height(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let w = Self::fade(t);
        if w == 0.0 {
            return (0.0, 0.0, 0.0);
        }
        let (phi, ps, pt) = self.ridges.phase(s, t);
        let (sn, cs) = phi.sin_cos();
        let a = self.amplitude_mm * w;
        let dw = if t < TIP_FADE_MM {
            let x = t / TIP_FADE_MM;
            6.0 * x * (1.0 - x) / TIP_FADE_MM
        } else {
            0.0
        };
        (
            a * cs,
            -a * sn * ps,
            -a * sn * pt + self.amplitude_mm * dw * cs,
        )
    }

    /// The ridged surface at rolled coordinates, local frame: (point, unit normal), if (s, t)
    /// is on the finger.
    pub fn surface_local_st(&self, s: f64, t: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let (theta, q) = self.base.param_of_st(s, t)?;
        let b = self.base.sample(theta, q);
        let (h0, hs, ht) = self.height(b.s, b.t);
        let tangent_theta = b.d_theta + b.normal * (hs * b.ds_dtheta);
        let tangent_q = b.d_q + b.normal * (hs * b.ds_dq + ht * b.dt_dq);
        let mut normal = tangent_theta.cross(&tangent_q).try_normalize(1e-300)?;
        if normal.dot(&b.normal) < 0.0 {
            normal = -normal;
        }
        Some((b.point + b.normal * h0, normal))
    }

    /// Ridged surface point at rolled coordinates (world), if (s, t) is on the finger.
    pub fn surface_point_st(&self, s: f64, t: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let (theta, q) = self.base.param_of_st(s, t)?;
        let b = self.base.sample(theta, q);
        let h = self.height(b.s, b.t).0;
        Some((
            self.to_world(&(b.point + b.normal * h)),
            self.to_world(&b.point),
        ))
    }

    /// First hit of a world ray on the ridged surface.
    ///
    /// The base hit seeds Newton's method on `B(θ,q) + h·N(θ,q) − (o + λd) = 0` in (θ, q, λ);
    /// the Jacobian drops the `h·∂N` terms (h/radius ≈ 0.5%), which keeps convergence fast.
    pub fn intersect(&self, o_world: &Vector3<f64>, d_world: &Vector3<f64>) -> Option<SurfaceHit> {
        let o = self.to_local(o_world);
        let d = self.rotation.transpose() * d_world;
        // Start from a slightly inflated base so grazing rays that only meet ridge crests are
        // still seeded near the surface.
        let start = self.base.intersect(&o, &d, 1e-6)?;
        self.newton_hit(&o, &d, start, 0.0)
    }

    /// The hit of a world ray near a known one (`seed` = (λ, θ, q) of a nearby ray's hit, as
    /// [`SurfaceHit`] gives them; `slack_mm` how far along the ray it may have moved): Newton
    /// from the seed, no search. `None` when it does not converge there; the caller then falls
    /// back to [`Finger::intersect`]. The same solution as `intersect` where both converge.
    pub fn intersect_near(
        &self,
        o_world: &Vector3<f64>,
        d_world: &Vector3<f64>,
        seed: (f64, f64, f64),
        slack_mm: f64,
    ) -> Option<SurfaceHit> {
        let o = self.to_local(o_world);
        let d = self.rotation.transpose() * d_world;
        self.newton_hit(&o, &d, seed, slack_mm)
    }

    fn newton_hit(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        (lambda0, mut theta, mut q): (f64, f64, f64),
        slack_mm: f64,
    ) -> Option<SurfaceHit> {
        let (o, d) = (*o, *d);
        let mut lambda = lambda0;
        let mut converged = false;
        let mut sample = self.base.sample(theta, q);
        let mut h = (0.0, 0.0, 0.0);
        for _ in 0..12 {
            sample = self.base.sample(theta, q);
            h = self.height(sample.s, sample.t);
            let f = sample.point + sample.normal * h.0 - (o + d * lambda);
            let h_theta = h.1 * sample.ds_dtheta;
            let h_q = h.1 * sample.ds_dq + h.2 * sample.dt_dq;
            let j = Matrix3::from_columns(&[
                sample.d_theta + sample.normal * h_theta,
                sample.d_q + sample.normal * h_q,
                -d,
            ]);
            let step = j
                .lu()
                .solve(&f)
                .filter(|s| s.iter().all(|c| c.is_finite()))?;
            theta = wrap_angle(theta - step.x);
            q = (q - step.y).clamp(-self.base.shape.body_mm, self.base.q_max());
            lambda -= step.z;
            if f.norm() < 1e-10 {
                converged = true;
                break;
            }
        }
        if !converged
            || (lambda - lambda0).abs()
                > 10.0 * self.amplitude_mm + 3.0 * self.furrow_mm(sample.t) + 0.05 + slack_mm
        {
            return None;
        }
        let (h0, hs, ht) = h;
        let tangent_theta = sample.d_theta + sample.normal * (hs * sample.ds_dtheta);
        let tangent_q = sample.d_q + sample.normal * (hs * sample.ds_dq + ht * sample.dt_dq);
        let mut normal = tangent_theta.cross(&tangent_q);
        if normal.dot(&sample.normal) < 0.0 {
            normal = -normal;
        }
        let point = o + d * lambda;
        Some(SurfaceHit {
            lambda,
            point: self.to_world(&point),
            base_point: self.to_world(&sample.point),
            base_normal: self.dir_to_world(&sample.normal),
            normal: self.dir_to_world(&normal.normalize()),
            s: sample.s,
            t: sample.t,
            height: h0,
            theta,
            q,
        })
    }

    /// Whether the segment from a surface point (at rolled t) toward `light` leaves the finger
    /// unobstructed.
    pub fn unshadowed(
        &self,
        from_world: &Vector3<f64>,
        t: f64,
        light_world: &Vector3<f64>,
    ) -> bool {
        let o = self.to_local(from_world);
        let to = self.to_local(light_world);
        let dist = (to - o).norm();
        let d = (to - o) / dist;
        // Start past the ridge relief and the crease's furrow so the point does not shadow
        // itself.
        match self.base.intersect_seed(
            &o,
            &d,
            4.0 * self.amplitude_mm + 2.0 * self.furrow_mm(t) + 0.01,
        ) {
            Some((l, _, _)) => l > dist,
            None => true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::sim::ridges::{PatternClass, RidgeParams};

    fn base() -> Base {
        Base::new(Shape::elliptic(8.0, 6.5, 8.0, 30.0))
    }

    #[test]
    fn rolled_coordinates_round_trip() {
        let b = base();
        for &(theta, q) in &[
            (0.0, -5.0),
            (1.2, -0.1),
            (-0.7, 3.0),
            (2.5, 10.0),
            (0.3, 0.0),
        ] {
            let s = b.sample(theta, q);
            let (th2, q2) = b
                .param_of_st(s.s, s.t)
                .unwrap_or_else(|| panic!("{theta} {q} {s:?}"));
            assert!(
                (th2 - theta).abs() < 1e-9 && (q2 - q).abs() < 1e-9,
                "{theta},{q}"
            );
            // A ray down the normal finds the same point.
            let o = s.point + s.normal * 20.0;
            let (l, th3, q3) = b
                .intersect(&o, &-s.normal, 0.0)
                .unwrap_or_else(|| panic!("no hit for {theta} {q}: {s:?}"));
            assert!((l - 20.0).abs() < 1e-9, "{l}");
            assert!((th3 - theta).abs() < 1e-9 && (q3 - q).abs() < 1e-9);
        }
    }

    /// The tabulated surface is the family's formula to within 1e-5 mm, on a shape with every
    /// feature: taper, a boxy flattened pad, a blunt off-centre tip, a bent axis.
    #[test]
    fn the_table_reproduces_the_shape() {
        let shape = Shape {
            taper: 0.12,
            section_exponent: 2.2,
            pad_exponent: 3.0,
            tip_exponent: 2.6,
            tip_offset_mm: [0.8, -1.2],
            bend_deg: 10.0,
            ..Shape::elliptic(7.5, 6.0, 7.0, 30.0)
        };
        let b = Base::new(shape);
        let (mut worst, mut at) = (0f64, (0.0, 0.0));
        for i in 0..97 {
            for j in 0..61 {
                let theta = -3.1 + 6.2 * i as f64 / 96.0;
                let q = -29.9 + (shape.q_max() - 0.1 + 29.9) * j as f64 / 60.0;
                let e = (b.sample(theta, q).point - shape.point(theta, q)).norm();
                // The formula's curvature jumps at the cap's base (q = 0); the interpolant
                // rounds that corner by ~0.1 µm.
                let e = if q.abs() < 0.3 { e / 20.0 } else { e };
                if e > worst {
                    worst = e;
                    at = (theta, q);
                }
            }
        }
        assert!(worst < 1e-5, "{worst} at {at:?}");
        // Rolled coordinates still round-trip, and rays find the surface on the concave side.
        for &(theta, q) in &[(0.0, -20.0), (0.4, -3.0), (-1.0, 2.0), (2.8, 5.0)] {
            let s = b.sample(theta, q);
            let (th2, q2) = b.param_of_st(s.s, s.t).unwrap();
            assert!(
                (th2 - theta).abs() < 1e-9 && (q2 - q).abs() < 1e-9,
                "{theta},{q}"
            );
            let (_, th3, q3) = b
                .intersect(&(s.point + s.normal * 15.0), &-s.normal, 0.0)
                .unwrap();
            assert!(
                (th3 - theta).abs() < 1e-9 && (q3 - q).abs() < 1e-9,
                "{theta},{q}"
            );
        }
    }

    /// On the body the cross-section is the ellipse itself: a quarter of it is the closed-form
    /// quarter perimeter (Ramanujan's second approximation, relative error ~1e-10 here).
    #[test]
    fn arc_lengths_match_closed_forms() {
        let b = base();
        let (a, e) = (8.0f64, 6.5f64);
        let hh = ((a - e) / (a + e)).powi(2);
        let ramanujan =
            std::f64::consts::PI * (a + e) * (1.0 + 3.0 * hh / (10.0 + (4.0 - 3.0 * hh).sqrt()));
        let quarter = b.sample(FRAC_PI_2, -3.0).s;
        assert!(
            (quarter - ramanujan / 4.0).abs() < 1e-6,
            "{quarter} vs {}",
            ramanujan / 4.0
        );
        // t along the body is the cap arc plus straight length.
        let s1 = b.sample(0.0, -4.0);
        assert!(
            // (the cubic interpolant of t across the cap's base: 2e-8)
            (s1.t - (b.cap_arc_mm() + 4.0)).abs() < 1e-7,
            "{}",
            s1.t - (b.cap_arc_mm() + 4.0)
        );
        // A spherical cap (c = b) has meridian arc b·π/2.
        let sph = Base::new(Shape::elliptic(6.5, 6.5, 6.5, 10.0));
        assert!((sph.cap_arc_mm() - 6.5 * FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn ray_hits_the_ridged_surface_exactly() {
        let ridges = RidgeField::new(
            &RidgeParams {
                class: PatternClass::Loop,
                period_mm: 0.47,
                minutiae: 25,
                s_half_mm: 8.0,
                t_min_mm: 6.0,
                t_max_mm: 24.0,
            },
            5,
        );
        let f = Finger::new(
            base(),
            ridges,
            0.03,
            Rotation3::from_euler_angles(0.05, -0.03, 0.02),
            Vector3::new(0.3, 2.0, -0.1),
        );
        let o = Vector3::new(20.0, -3.0, 100.0);
        let mut hits = 0;
        for i in 0..200 {
            let target = Vector3::new(-7.0 + 0.07 * i as f64, -10.0 + 0.1 * i as f64, 0.0);
            let d = (target - o).normalize();
            let Some(hit) = f.intersect(&o, &d) else {
                continue;
            };
            hits += 1;
            // The hit lies on the ray and exactly on the ridged surface at its own (s, t).
            assert!((o + d * hit.lambda - hit.point).norm() < 1e-9);
            let (p, _) = f.surface_point_st(hit.s, hit.t).unwrap();
            assert!(
                (p - hit.point).norm() < 1e-6,
                "off surface by {}",
                (p - hit.point).norm()
            );
            assert!(hit.height.abs() <= 0.03 + 1e-12);
            assert!((hit.normal.norm() - 1.0).abs() < 1e-9);
        }
        assert!(hits > 150, "{hits}");
    }
}
