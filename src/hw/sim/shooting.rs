//! Ground-truth geodesic distances on the simulated finger's base, by shooting geodesics on the
//! analytic surface — an algorithm that shares nothing with the unwrap's mesh solver
//! (`algo::geodesic`, fast marching on the scan's base mesh) and has no mesh of its own.
//!
//! From a source point, `RAYS` geodesics leave at evenly spaced angles; each is integrated by
//! classical Runge–Kutta (RK4, step `STEP_MM` of arc length) in the surface's (θ, q)
//! parametrisation, `u''ᵏ = −Γᵏᵢⱼ u'ⁱ u'ʲ`, with the Christoffel symbols
//! `Γᵏᵢⱼ = gᵏˡ⟨X_l, X_ij⟩` taken from the shape's formula ([`Shape::point`]) by central
//! differences on a fine table and interpolated bilinearly. Consecutive rays and steps span a
//! lattice of triangles whose corners have known distance (arc length along their ray); a target
//! inside a triangle gets the interpolated distance, and the smallest over every triangle that
//! holds it (beyond a conjugate point the lattice folds and several do: the shortest geodesic
//! wins). Interpolation across the wavefront errs by ~ρ·Δα²/8 (3e-5 mm at 30 mm), RK4 by far
//! less; rays stop near the apex, where (θ, q) is singular, and at the window's edge.
//!
//! Checked against closed forms (unrolled straight lines on a cylinder, great circles on a
//! sphere) in the tests below and in `tests/family.rs`.

use super::finger::Shape;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Geodesics shot from each source.
const RAYS: usize = 1440;
/// RK4 step, mm of arc length.
pub const STEP_MM: f64 = 0.1;
/// Christoffel table spacing: θ (rad) and q (mm).
const TABLE_DTHETA: f64 = 0.008;
const TABLE_DQ: f64 = 0.1;
/// Rays stop this close to the apex (in q, mm), where the parametrisation is singular.
const APEX_GAP_Q: f64 = 0.3;

/// The metric and Christoffel symbols over a window of (θ, q).
pub struct Geodesics {
    th0: f64,
    q0: f64,
    nu: usize,
    nv: usize,
    /// Per node: [g_θθ, g_θq, g_qq, Γθ_θθ, Γθ_θq, Γθ_qq, Γq_θθ, Γq_θq, Γq_qq].
    node: Vec<[f64; 9]>,
}

impl Geodesics {
    /// The table covering θ ∈ [θ_lo, θ_hi], q ∈ [q_lo, q_hi] (clamped to the surface, and short
    /// of the apex).
    pub fn new(shape: &Shape, theta: (f64, f64), q: (f64, f64)) -> Geodesics {
        let th0 = theta.0.max(-PI);
        let th1 = theta.1.min(PI);
        let q0 = q.0.max(-shape.body_mm);
        let q1 = q.1.min(shape.q_max() - APEX_GAP_Q);
        let nu = ((th1 - th0) / TABLE_DTHETA).ceil() as usize + 1;
        let nv = ((q1 - q0) / TABLE_DQ).ceil() as usize + 1;
        let node = (0..nu * nv)
            .into_par_iter()
            .map(|k| {
                let (th, qq) = (
                    th0 + (k % nu) as f64 * TABLE_DTHETA,
                    q0 + (k / nu) as f64 * TABLE_DQ,
                );
                christoffel(shape, th, qq)
            })
            .collect();
        Geodesics {
            th0,
            q0,
            nu,
            nv,
            node,
        }
    }

    /// Bilinear interpolation of the table; `None` outside it.
    fn at(&self, th: f64, q: f64) -> Option<[f64; 9]> {
        let (u, v) = ((th - self.th0) / TABLE_DTHETA, (q - self.q0) / TABLE_DQ);
        if !(u >= 0.0 && v >= 0.0 && u < (self.nu - 1) as f64 && v < (self.nv - 1) as f64) {
            return None;
        }
        let (i, j) = (u as usize, v as usize);
        let (fu, fv) = (u - i as f64, v - j as f64);
        let k = j * self.nu + i;
        let (a, b, c, d) = (
            &self.node[k],
            &self.node[k + 1],
            &self.node[k + self.nu],
            &self.node[k + self.nu + 1],
        );
        let mut out = [0.0; 9];
        for m in 0..9 {
            out[m] =
                (a[m] * (1.0 - fu) + b[m] * fu) * (1.0 - fv) + (c[m] * (1.0 - fu) + d[m] * fu) * fv;
        }
        Some(out)
    }

    /// The geodesic equation's right-hand side for state (θ, q, θ', q').
    fn rhs(&self, y: [f64; 4]) -> Option<[f64; 4]> {
        let g = self.at(y[0], y[1])?;
        let (a, b) = (y[2], y[3]);
        Some([
            a,
            b,
            -(g[3] * a * a + 2.0 * g[4] * a * b + g[5] * b * b),
            -(g[6] * a * a + 2.0 * g[7] * a * b + g[8] * b * b),
        ])
    }

    fn rk4(&self, y: [f64; 4], h: f64) -> Option<[f64; 4]> {
        let add = |y: [f64; 4], k: [f64; 4], s: f64| std::array::from_fn(|i| y[i] + s * k[i]);
        let k1 = self.rhs(y)?;
        let k2 = self.rhs(add(y, k1, 0.5 * h))?;
        let k3 = self.rhs(add(y, k2, 0.5 * h))?;
        let k4 = self.rhs(add(y, k3, h))?;
        Some(std::array::from_fn(|i| {
            y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        }))
    }

    /// Geodesic distances from `src` (θ, q) to each target (NaN for `None`, and for targets no
    /// geodesic of length ≤ `max_mm` inside the window reaches).
    pub fn distances(
        &self,
        src: (f64, f64),
        targets: &[Option<(f64, f64)>],
        max_mm: f64,
    ) -> Vec<f64> {
        let mut best = vec![f64::INFINITY; targets.len()];
        let Some(g) = self.at(src.0, src.1) else {
            return vec![f64::NAN; targets.len()];
        };
        // Targets bucketed in (θ, q).
        let (bt, bq) = (0.03, 0.25);
        let (mut tlo, mut thi, mut qlo, mut qhi) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for t in targets.iter().flatten() {
            tlo = tlo.min(t.0);
            thi = thi.max(t.0);
            qlo = qlo.min(t.1);
            qhi = qhi.max(t.1);
        }
        if !tlo.is_finite() {
            return vec![f64::NAN; targets.len()];
        }
        let (bu, bv) = (
            ((thi - tlo) / bt) as usize + 1,
            ((qhi - qlo) / bq) as usize + 1,
        );
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); bu * bv];
        for (k, t) in targets.iter().enumerate() {
            if let Some(t) = t {
                let (i, j) = (((t.0 - tlo) / bt) as usize, ((t.1 - qlo) / bq) as usize);
                buckets[j.min(bv - 1) * bu + i.min(bu - 1)].push(k as u32);
            }
        }
        // Unit initial directions: an orthonormal frame of the metric at the source.
        let (g11, g12, g22) = (g[0], g[1], g[2]);
        let e1 = [1.0 / g11.sqrt(), 0.0];
        // e2 ⟂ e1 in g: (−g12/g11, 1) normalised.
        let v2 = [-g12 / g11, 1.0];
        let n2 = (g11 * v2[0] * v2[0] + 2.0 * g12 * v2[0] * v2[1] + g22 * v2[1] * v2[1]).sqrt();
        let e2 = [v2[0] / n2, v2[1] / n2];
        let start: Vec<[f64; 4]> = (0..RAYS)
            .map(|r| {
                let a = 2.0 * PI * r as f64 / RAYS as f64;
                let (s, c) = a.sin_cos();
                [src.0, src.1, c * e1[0] + s * e2[0], c * e1[1] + s * e2[1]]
            })
            .collect();
        let steps = (max_mm / STEP_MM).ceil() as usize;
        let mut cur: Vec<Option<[f64; 4]>> = start.into_iter().map(Some).collect();
        let consider = |p: [(f64, f64); 3], d: [f64; 3], best: &mut [f64]| {
            let (lo_t, hi_t) = (
                p[0].0.min(p[1].0).min(p[2].0),
                p[0].0.max(p[1].0).max(p[2].0),
            );
            let (lo_q, hi_q) = (
                p[0].1.min(p[1].1).min(p[2].1),
                p[0].1.max(p[1].1).max(p[2].1),
            );
            if hi_t < tlo || lo_t > thi || hi_q < qlo || lo_q > qhi {
                return;
            }
            let det = (p[1].0 - p[0].0) * (p[2].1 - p[0].1) - (p[2].0 - p[0].0) * (p[1].1 - p[0].1);
            if det.abs() < 1e-18 {
                return;
            }
            let (i0, i1) = (
                ((lo_t - tlo) / bt).max(0.0) as usize,
                (((hi_t - tlo) / bt) as usize).min(bu - 1),
            );
            let (j0, j1) = (
                ((lo_q - qlo) / bq).max(0.0) as usize,
                (((hi_q - qlo) / bq) as usize).min(bv - 1),
            );
            for j in j0..=j1 {
                for i in i0..=i1 {
                    for &k in &buckets[j * bu + i] {
                        let t = targets[k as usize].unwrap();
                        let l1 = ((t.0 - p[0].0) * (p[2].1 - p[0].1)
                            - (p[2].0 - p[0].0) * (t.1 - p[0].1))
                            / det;
                        let l2 = ((p[1].0 - p[0].0) * (t.1 - p[0].1)
                            - (t.0 - p[0].0) * (p[1].1 - p[0].1))
                            / det;
                        let l0 = 1.0 - l1 - l2;
                        let eps = -1e-9;
                        if l0 >= eps && l1 >= eps && l2 >= eps {
                            let v = l0 * d[0] + l1 * d[1] + l2 * d[2];
                            let b = &mut best[k as usize];
                            *b = b.min(v);
                        }
                    }
                }
            }
        };
        for k in 0..steps {
            let next: Vec<Option<[f64; 4]>> = cur
                .iter()
                .map(|y| y.and_then(|y| self.rk4(y, STEP_MM)))
                .collect();
            let (d0, d1) = (k as f64 * STEP_MM, (k + 1) as f64 * STEP_MM);
            for r in 0..RAYS {
                let r2 = (r + 1) % RAYS;
                let (Some(a), Some(b), Some(c), Some(d)) = (cur[r], cur[r2], next[r], next[r2])
                else {
                    continue;
                };
                let pa = (a[0], a[1]);
                let pb = (b[0], b[1]);
                let pc = (c[0], c[1]);
                let pd = (d[0], d[1]);
                consider([pa, pb, pc], [d0, d0, d1], &mut best);
                consider([pb, pd, pc], [d0, d1, d1], &mut best);
            }
            cur = next;
            if cur.iter().all(|y| y.is_none()) {
                break;
            }
        }
        best.iter()
            .zip(targets)
            .map(|(b, t)| {
                if t.is_some() && b.is_finite() {
                    *b
                } else {
                    f64::NAN
                }
            })
            .collect()
    }
}

/// Metric and Christoffel symbols at (θ, q) from the formula, by central differences.
fn christoffel(shape: &Shape, th: f64, q: f64) -> [f64; 9] {
    let (ht, hq) = (1e-4, 1e-4);
    // Keep the stencil on the surface's parameter range.
    let q = q.clamp(-shape.body_mm + hq, shape.q_max() - hq);
    let x = |a: f64, b: f64| shape.point(a, b);
    let p = x(th, q);
    let (tp, tm) = (x(th + ht, q), x(th - ht, q));
    let (qp, qm) = (x(th, q + hq), x(th, q - hq));
    let xt = (tp - tm) / (2.0 * ht);
    let xq = (qp - qm) / (2.0 * hq);
    let xtt = (tp - 2.0 * p + tm) / (ht * ht);
    let xqq = (qp - 2.0 * p + qm) / (hq * hq);
    let xtq = (x(th + ht, q + hq) - x(th + ht, q - hq) - x(th - ht, q + hq) + x(th - ht, q - hq))
        / (4.0 * ht * hq);
    let (g11, g12, g22) = (xt.dot(&xt), xt.dot(&xq), xq.dot(&xq));
    let det = g11 * g22 - g12 * g12;
    let (i11, i12, i22) = (g22 / det, -g12 / det, g11 / det);
    let gam = |xij: &nalgebra::Vector3<f64>| {
        let (a, b) = (xt.dot(xij), xq.dot(xij));
        (i11 * a + i12 * b, i12 * a + i22 * b)
    };
    let (t11, q11) = gam(&xtt);
    let (t12, q12) = gam(&xtq);
    let (t22, q22) = gam(&xqq);
    [g11, g12, g22, t11, t12, t22, q11, q12, q22]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A circular cylinder with a hemispherical cap: on the body geodesics unroll to straight
    /// lines, on the cap they are great circles.
    #[test]
    fn shooting_matches_closed_forms() {
        let r = 7.0;
        let shape = Shape::elliptic(r, r, r, 30.0);
        let g = Geodesics::new(&shape, (-2.0, 2.0), (-25.0, shape.q_max()));
        // Body: source at (0, −15); targets across and along.
        let targets: Vec<Option<(f64, f64)>> = (0..40)
            .map(|k| {
                Some((
                    -1.5 + 3.0 * (k % 8) as f64 / 7.0,
                    -22.0 + 14.0 * (k / 8) as f64 / 4.0,
                ))
            })
            .collect();
        let d = g.distances((0.1, -15.0), &targets, 30.0);
        let mut worst = 0f64;
        for (t, d) in targets.iter().zip(&d) {
            let t = t.unwrap();
            let exact = (r * (t.0 - 0.1)).hypot(t.1 + 15.0);
            if exact > 0.5 {
                worst = worst.max((d - exact).abs() / exact);
            }
        }
        // Measured 2.4e-6.
        assert!(worst < 1e-5, "body worst {worst}");
        // Cap: polar angle from the apex is (q_max − q)/r; θ is the azimuth.
        let on_cap = |th: f64, q: f64| {
            let pol = (shape.q_max() - q) / r;
            nalgebra::Vector3::new(pol.sin() * th.sin(), pol.cos(), pol.sin() * th.cos())
        };
        let src = (0.2, 4.0);
        let targets: Vec<Option<(f64, f64)>> = (0..30)
            .map(|k| {
                Some((
                    -1.4 + 2.8 * (k % 6) as f64 / 5.0,
                    0.5 + 8.0 * (k / 6) as f64 / 4.0,
                ))
            })
            .collect();
        let d = g.distances(src, &targets, 30.0);
        let mut worst = 0f64;
        for (t, d) in targets.iter().zip(&d) {
            let t = t.unwrap();
            let exact = r * on_cap(src.0, src.1)
                .dot(&on_cap(t.0, t.1))
                .clamp(-1.0, 1.0)
                .acos();
            if exact > 0.5 {
                worst = worst.max((d - exact).abs() / exact);
            }
        }
        // Measured 5.6e-5 (the Christoffel table's bilinear interpolation).
        assert!(worst < 1e-4, "cap worst {worst}");
    }
}
