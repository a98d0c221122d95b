//! The synthetic finger: an analytic base surface with ridges as a height offset along its normal.
//!
//! Local frame: axis along +Y toward the tip, pad facing +Z. The base is an elliptic cylinder
//! `(x/a)² + (z/b)² = 1` for `−L ≤ y ≤ 0` capped by the half-ellipsoid
//! `(x/a)² + (z/b)² + (y/c)² = 1`, `y ≥ 0` (tangent-continuous at y = 0, and convex). It is
//! parametrised by (θ, q): `B(θ, q) = (a·r·sin θ, y, b·r·cos θ)` with `r = 1, y = q` on the body
//! (q ≤ 0) and `r = cos(q/c), y = c·sin(q/c)` on the cap (0 < q ≤ cπ/2).
//!
//! The rolled domain: `t` is arc length along the pad's centre meridian (θ = 0) from the tip;
//! `s` is arc length around the cross-section (constant y) from that meridian, positive toward
//! +X. The ridged surface is `B + w(t)·A·cos φ(s, t)·N`, where `w` fades the ridges out within
//! `TIP_FADE_MM` of the apex (the rolled domain collapses there, so φ has no limit at the apex).

use super::ridges::RidgeField;
use nalgebra::{Matrix3, Rotation3, Vector3};
use std::f64::consts::FRAC_PI_2;

/// Ridges fade to zero over this arc length from the tip apex, mm.
pub const TIP_FADE_MM: f64 = 1.5;
const TABLE_N: usize = 8192;

/// Size of the base surface, mm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shape {
    /// Semi-axis along X (half the width).
    pub a: f64,
    /// Semi-axis along Z (half the thickness).
    pub b: f64,
    /// Cap semi-axis along Y (tip length).
    pub c: f64,
    /// Body length behind the cap.
    pub body_mm: f64,
}

/// Cumulative arc length on a uniform grid, inverted by Newton on the exact speed.
#[derive(Clone, Debug)]
struct ArcTable {
    x1: f64,
    cum: Vec<f64>,
}

impl ArcTable {
    /// ∫₀ˣ speed, tabulated on [0, x1] with Simpson's rule per cell.
    fn new(x1: f64, speed: impl Fn(f64) -> f64) -> ArcTable {
        let h = x1 / TABLE_N as f64;
        let mut cum = Vec::with_capacity(TABLE_N + 1);
        cum.push(0.0);
        let mut acc = 0.0;
        for i in 0..TABLE_N {
            let x0 = i as f64 * h;
            acc += h / 6.0 * (speed(x0) + 4.0 * speed(x0 + 0.5 * h) + speed(x0 + h));
            cum.push(acc);
        }
        ArcTable { x1, cum }
    }

    fn total(&self) -> f64 {
        *self.cum.last().unwrap()
    }

    /// Arc length at x ∈ [0, x1]: the table plus a Simpson correction for the partial cell,
    /// exact to ~1e-12 mm.
    fn eval(&self, x: f64, speed: impl Fn(f64) -> f64) -> f64 {
        let h = self.x1 / TABLE_N as f64;
        let x = x.clamp(0.0, self.x1);
        let i = ((x / h) as usize).min(TABLE_N - 1);
        let x0 = i as f64 * h;
        let dx = x - x0;
        self.cum[i] + dx / 6.0 * (speed(x0) + 4.0 * speed(x0 + 0.5 * dx) + speed(x))
    }

    /// x with eval(x) = value.
    fn invert(&self, value: f64, speed: impl Fn(f64) -> f64 + Copy) -> f64 {
        let v = value.clamp(0.0, self.total());
        let i = self.cum.partition_point(|&c| c <= v).clamp(1, TABLE_N) - 1;
        let h = self.x1 / TABLE_N as f64;
        let mut x = i as f64 * h + (v - self.cum[i]) / speed(i as f64 * h).max(1e-12);
        for _ in 0..4 {
            x -= (self.eval(x, speed) - v) / speed(x).max(1e-12);
            x = x.clamp(0.0, self.x1);
        }
        x
    }
}

/// The finger's base surface with its rolled-domain coordinates.
#[derive(Clone, Debug)]
pub struct Base {
    pub shape: Shape,
    /// Around a unit cross-section: E(θ) = ∫₀^θ √(a²cos² + b²sin²), θ ∈ [0, π].
    around: ArcTable,
    /// Down the cap's meridian from the base of the cap: ∫₀^α √(c²cos² + b²sin²), α ∈ [0, π/2].
    meridian: ArcTable,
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

impl Base {
    pub fn new(shape: Shape) -> Base {
        let (a, b, c) = (shape.a, shape.b, shape.c);
        Base {
            shape,
            around: ArcTable::new(std::f64::consts::PI, move |th: f64| {
                (a * a * th.cos().powi(2) + b * b * th.sin().powi(2)).sqrt()
            }),
            meridian: ArcTable::new(FRAC_PI_2, move |al: f64| {
                (c * c * al.cos().powi(2) + b * b * al.sin().powi(2)).sqrt()
            }),
        }
    }

    fn around_speed(&self) -> impl Fn(f64) -> f64 + Copy {
        let (a, b) = (self.shape.a, self.shape.b);
        move |th: f64| (a * a * th.cos().powi(2) + b * b * th.sin().powi(2)).sqrt()
    }

    fn meridian_speed(&self) -> impl Fn(f64) -> f64 + Copy {
        let (b, c) = (self.shape.b, self.shape.c);
        move |al: f64| (c * c * al.cos().powi(2) + b * b * al.sin().powi(2)).sqrt()
    }

    /// Arc length of the cap's meridian, tip to body, mm.
    pub fn cap_arc_mm(&self) -> f64 {
        self.meridian.total()
    }

    /// Largest q (the apex).
    pub fn q_max(&self) -> f64 {
        self.shape.c * FRAC_PI_2
    }

    /// E(θ) for θ ∈ [−π, π] (odd).
    fn around_arc(&self, theta: f64) -> f64 {
        theta.signum() * self.around.eval(theta.abs(), self.around_speed())
    }

    /// Half the perimeter of the cross-section at q.
    pub fn half_perimeter(&self, q: f64) -> f64 {
        self.radius_factor(q).0 * self.around.total()
    }

    /// (r, dr/dq, y, dy/dq) at q.
    fn radius_factor(&self, q: f64) -> (f64, f64, f64, f64) {
        let c = self.shape.c;
        if q <= 0.0 {
            (1.0, 0.0, q, 1.0)
        } else {
            let al = q / c;
            (al.cos(), -al.sin() / c, c * al.sin(), al.cos())
        }
    }

    /// t(q) and dt/dq.
    fn t_of_q(&self, q: f64) -> (f64, f64) {
        let cap = self.cap_arc_mm();
        if q <= 0.0 {
            (cap - q, -1.0)
        } else {
            let al = (q / self.shape.c).min(FRAC_PI_2);
            let from_base = self.meridian.eval(al, self.meridian_speed());
            (cap - from_base, -self.meridian_speed()(al) / self.shape.c)
        }
    }

    /// The base point and its frame at (θ, q).
    pub fn sample(&self, theta: f64, q: f64) -> BaseSample {
        let Shape { a, b, c, .. } = self.shape;
        let (r, dr, y, dy) = self.radius_factor(q);
        let (st, ct) = theta.sin_cos();
        let point = Vector3::new(a * r * st, y, b * r * ct);
        let d_theta = Vector3::new(a * r * ct, 0.0, -b * r * st);
        let d_q = Vector3::new(a * dr * st, dy, b * dr * ct);
        let ny = if q > 0.0 { (q / c).sin() / c } else { 0.0 };
        let normal = Vector3::new(r * st / a, ny, r * ct / b).normalize();
        let e = self.around_arc(theta);
        let (t, dt_dq) = self.t_of_q(q);
        BaseSample {
            point,
            normal,
            d_theta,
            d_q,
            s: r * e,
            t,
            ds_dtheta: r * self.around_speed()(theta),
            ds_dq: dr * e,
            dt_dq,
        }
    }

    /// (θ, q) of a local point on (or very near) the base.
    pub fn param_of(&self, p: &Vector3<f64>) -> (f64, f64) {
        let Shape { a, b, c, .. } = self.shape;
        let (xa, zb) = (p.x / a, p.z / b);
        let theta = xa.atan2(zb);
        let q = if p.y <= 0.0 {
            p.y
        } else {
            c * (p.y / c).atan2(xa.hypot(zb))
        };
        (theta, q)
    }

    /// (θ, q) for rolled coordinates; `None` where (s, t) is not on the finger.
    pub fn param_of_st(&self, s: f64, t: f64) -> Option<(f64, f64)> {
        let cap = self.cap_arc_mm();
        if t < 0.0 || t > cap + self.shape.body_mm {
            return None;
        }
        let q = if t >= cap {
            cap - t
        } else {
            self.shape.c * self.meridian.invert(cap - t, self.meridian_speed())
        };
        let r = self.radius_factor(q).0;
        if r <= 1e-9 || s.abs() > r * self.around.total() {
            return None;
        }
        let theta = s.signum() * self.around.invert(s.abs() / r, self.around_speed());
        Some((theta, q))
    }

    /// First intersection of a local ray with the base, λ > `lambda_min`.
    pub fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>, lambda_min: f64) -> Option<f64> {
        let Shape { a, b, c, body_mm } = self.shape;
        let (ia2, ib2, ic2) = (1.0 / (a * a), 1.0 / (b * b), 1.0 / (c * c));
        let mut best: Option<f64> = None;
        let mut consider = |lambda: f64, ok: &dyn Fn(f64) -> bool| {
            if lambda > lambda_min && ok(o.y + lambda * d.y) && best.is_none_or(|b| lambda < b) {
                best = Some(lambda);
            }
        };
        // Elliptic cylinder, −L ≤ y ≤ 0.
        let qa = d.x * d.x * ia2 + d.z * d.z * ib2;
        let qb = 2.0 * (o.x * d.x * ia2 + o.z * d.z * ib2);
        let qc = o.x * o.x * ia2 + o.z * o.z * ib2 - 1.0;
        for l in quadratic_roots(qa, qb, qc) {
            consider(l, &|y| (-body_mm..=0.0).contains(&y));
        }
        // Ellipsoid cap, y ≥ 0.
        let ea = qa + d.y * d.y * ic2;
        let eb = qb + 2.0 * o.y * d.y * ic2;
        let ec = qc + o.y * o.y * ic2;
        for l in quadratic_roots(ea, eb, ec) {
            consider(l, &|y| y >= 0.0);
        }
        best
    }
}

fn quadratic_roots(a: f64, b: f64, c: f64) -> Vec<f64> {
    if a.abs() < 1e-300 {
        return if b.abs() > 1e-300 {
            vec![-c / b]
        } else {
            vec![]
        };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return vec![];
    }
    // Numerically stable form.
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    let (r1, r2) = (q / a, if q != 0.0 { c / q } else { -b / (2.0 * a) });
    vec![r1.min(r2), r1.max(r2)]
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
}

/// The finger: base, ridges and pose in the world.
#[derive(Clone, Debug)]
pub struct Finger {
    pub base: Base,
    pub ridges: RidgeField,
    pub amplitude_mm: f64,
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

    fn to_local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * (p - self.translation_mm)
    }

    /// Ridge fade factor w(t) (smoothstep over the apex zone).
    fn fade(t: f64) -> f64 {
        let x = (t / TIP_FADE_MM).clamp(0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    }

    /// Ridge height h(s, t) and its partial derivatives.
    pub fn height(&self, s: f64, t: f64) -> (f64, f64, f64) {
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
        let lambda0 = self.base.intersect(&o, &d, 1e-6)?;
        let (mut theta, mut q) = self.base.param_of(&(o + d * lambda0));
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
            let step = j.lu().solve(&f)?;
            theta -= step.x;
            q = (q - step.y).clamp(-self.base.shape.body_mm, self.base.q_max());
            lambda -= step.z;
            if f.norm() < 1e-10 {
                converged = true;
                break;
            }
        }
        if !converged || (lambda - lambda0).abs() > 10.0 * self.amplitude_mm + 0.05 {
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
        })
    }

    /// Whether the segment from a surface point toward `light` leaves the finger unobstructed.
    pub fn unshadowed(&self, from_world: &Vector3<f64>, light_world: &Vector3<f64>) -> bool {
        let o = self.to_local(from_world);
        let to = self.to_local(light_world);
        let dist = (to - o).norm();
        let d = (to - o) / dist;
        // Start past the ridge relief so the point does not shadow itself.
        match self.base.intersect(&o, &d, 4.0 * self.amplitude_mm + 0.01) {
            Some(l) => l > dist,
            None => true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::sim::ridges::{PatternClass, RidgeParams};

    fn base() -> Base {
        Base::new(Shape {
            a: 8.0,
            b: 6.5,
            c: 8.0,
            body_mm: 30.0,
        })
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
            let (th2, q2) = b.param_of_st(s.s, s.t).unwrap();
            assert!(
                (th2 - theta).abs() < 1e-9 && (q2 - q).abs() < 1e-9,
                "{theta},{q}"
            );
            let (th3, q3) = b.param_of(&s.point);
            assert!((th3 - theta).abs() < 1e-9 && (q3 - q).abs() < 1e-9);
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
        assert!((s1.t - (b.cap_arc_mm() + 4.0)).abs() < 1e-12);
        // A spherical cap (c = b) has meridian arc b·π/2.
        let sph = Base::new(Shape {
            a: 6.5,
            b: 6.5,
            c: 6.5,
            body_mm: 10.0,
        });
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
