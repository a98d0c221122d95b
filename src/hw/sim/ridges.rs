//! The synthetic ridge pattern: a phase field φ(s, t) on the rolled domain.
//!
//! Following Larkin & Fletcher ("A coherent framework for fingerprint analysis: are fingerprints
//! holograms?", Optics Express 15(14), 2007), φ is a smooth continuous phase plus spiral phases:
//! `φ = 2π·ρ(s, t)/P + Σ σ_k·atan2(t − t_k, s − s_k) + φ₀`. Each spiral term (σ_k = ±1) is one
//! minutia at exactly (s_k, t_k). The continuous part uses a distance function ρ, whose gradient
//! has unit length everywhere, so the ridge period is exactly `P` away from the minutiae:
//! the distance to a point (whorl), to a long segment (loop: nested U-shaped ridges recurving
//! around the core) or to a far point below the core (arch: gently bowed ridges).

use super::rng::{Rng, stream};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// The global pattern class.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PatternClass {
    Loop,
    Whorl,
    Arch,
}

/// One ground-truth minutia.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Minutia {
    /// Rolled-domain position, mm.
    pub s_mm: f64,
    pub t_mm: f64,
    /// Sign of the spiral phase term.
    pub polarity: i8,
    /// "ending" when the line that stops here is a ridge, "bifurcation" when it is a valley.
    pub kind: MinutiaKind,
    /// Direction (radians, in the (s, t) frame) along which the extra line leaves the minutia.
    pub direction_rad: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MinutiaKind {
    Ending,
    Bifurcation,
}

/// Parameters of the ridge field; the rectangle in which minutiae are placed is the print area.
#[derive(Clone, Debug, PartialEq)]
pub struct RidgeParams {
    pub class: PatternClass,
    pub period_mm: f64,
    pub minutiae: usize,
    /// Area where the core and the minutiae are placed: s in ±s_half, t in [t_min, t_max].
    pub s_half_mm: f64,
    pub t_min_mm: f64,
    pub t_max_mm: f64,
}

/// φ(s, t) with its gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct RidgeField {
    pub class: PatternClass,
    pub period_mm: f64,
    pub core_mm: [f64; 2],
    /// Loop: unit direction of the segment from the core; arch: centre of the bowing circle.
    pub aux: [f64; 2],
    pub phase0: f64,
    pub minutiae: Vec<Minutia>,
}

const LOOP_SEGMENT_MM: f64 = 80.0;
const ARCH_RADIUS_MM: f64 = 35.0;

impl RidgeField {
    pub fn new(p: &RidgeParams, seed: u64) -> RidgeField {
        let mut rng = Rng::new(seed, stream::RIDGES);
        let t_mid = 0.5 * (p.t_min_mm + p.t_max_mm);
        let core_mm = [rng.uniform(-1.5, 1.5), t_mid + rng.uniform(-3.0, 1.0)];
        let aux = match p.class {
            PatternClass::Loop => {
                let a = rng.uniform(0.25, 0.6) * rng.sign();
                [a.sin(), a.cos()]
            }
            PatternClass::Arch => [core_mm[0], core_mm[1] + ARCH_RADIUS_MM],
            PatternClass::Whorl => [0.0, 0.0],
        };
        let mut field = RidgeField {
            class: p.class,
            period_mm: p.period_mm,
            core_mm,
            aux,
            phase0: rng.uniform(0.0, TAU),
            minutiae: Vec::new(),
        };
        field.minutiae = place_minutiae(&field, p, seed);
        field
    }

    /// The continuous distance function ρ and its gradient.
    fn rho(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let [cs, ct] = self.core_mm;
        let (ds, dt) = match self.class {
            PatternClass::Whorl => (s - cs, t - ct),
            PatternClass::Arch => (s - self.aux[0], t - self.aux[1]),
            PatternClass::Loop => {
                let [us, ut] = self.aux;
                let along = ((s - cs) * us + (t - ct) * ut).clamp(0.0, LOOP_SEGMENT_MM);
                (s - cs - along * us, t - ct - along * ut)
            }
        };
        let r = (ds * ds + dt * dt).sqrt();
        if r < 1e-12 {
            (0.0, 0.0, 0.0)
        } else {
            (r, ds / r, dt / r)
        }
    }

    /// Continuous phase (no spiral terms), with gradient.
    fn continuous(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let (r, gs, gt) = self.rho(s, t);
        let k = TAU / self.period_mm;
        (k * r + self.phase0, k * gs, k * gt)
    }

    /// φ(s, t) and (∂φ/∂s, ∂φ/∂t), radians and radians per mm.
    ///
    /// The spiral terms are summed as the argument of one complex product,
    /// `arg Π (Δs + i·σ_k·Δt)`, so φ is exact modulo 2π (to ~1e-14 rad with 200 minutiae) rather
    /// than the continuous sum of the terms' principal angles: one `atan2` per point instead of
    /// one per minutia, which was a fifth of the simulated rig's rendering time. Every use of φ
    /// is through its sine and cosine or a wrapped difference.
    pub fn phase(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let (phi, mut ps, mut pt) = self.continuous(s, t);
        let (mut re, mut im) = (1.0f64, 0.0f64);
        for m in &self.minutiae {
            let (ds, dt) = (s - m.s_mm, t - m.t_mm);
            let r2 = ds * ds + dt * dt;
            let sigma = m.polarity as f64;
            if r2 > 1e-18 {
                let k = sigma / r2;
                ps -= k * dt;
                pt += k * ds;
            }
            if r2 == 0.0 {
                // At the minutia itself its term is atan2(0, 0) = 0.
                continue;
            }
            // Multiply by Δs + iσΔt (its conjugate for σ = −1: the angle's sign).
            let sdt = sigma * dt;
            (re, im) = (re * ds - im * sdt, re * sdt + im * ds);
            // Keep the product's magnitude in range (distances of 1e-9 … 1e3 mm, 200 terms).
            let big = re.abs().max(im.abs());
            if !(1e-100..=1e100).contains(&big) {
                (re, im) = (re / big, im / big);
            }
        }
        (phi + im.atan2(re), ps, pt)
    }
}

/// Seeded minutiae, at least 1 mm apart and from the core, inside the print area.
fn place_minutiae(field: &RidgeField, p: &RidgeParams, seed: u64) -> Vec<Minutia> {
    let mut rng = Rng::new(seed, stream::MINUTIAE);
    let mut placed: Vec<Minutia> = Vec::with_capacity(p.minutiae);
    let margin = 0.8;
    let mut attempts = 0;
    while placed.len() < p.minutiae && attempts < 100_000 {
        attempts += 1;
        let s = rng.uniform(-p.s_half_mm + margin, p.s_half_mm - margin);
        let t = rng.uniform(p.t_min_mm + margin, p.t_max_mm - margin);
        let polarity = rng.sign();
        let far = |a: [f64; 2], d: f64| (a[0] - s).hypot(a[1] - t) >= d;
        if !far(field.core_mm, 1.2) || !placed.iter().all(|m| far([m.s_mm, m.t_mm], 1.2)) {
            continue;
        }
        placed.push(Minutia {
            s_mm: s,
            t_mm: t,
            polarity: polarity as i8,
            kind: MinutiaKind::Ending,
            direction_rad: 0.0,
        });
    }
    // Type and direction need the whole field: the line that ends at a minutia leaves it along
    // e = −σ·R₉₀(∇φ̂), and its phase is the field's phase there without this minutia's term,
    // plus σ·angle(e).
    let all = RidgeField {
        minutiae: placed.clone(),
        ..field.clone()
    };
    for (k, m) in placed.iter_mut().enumerate() {
        let others = RidgeField {
            minutiae: all
                .minutiae
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != k)
                .map(|(_, m)| *m)
                .collect(),
            ..field.clone()
        };
        let (phi, gs, gt) = others.phase(m.s_mm, m.t_mm);
        let sigma = m.polarity as f64;
        let n = gs.hypot(gt).max(1e-12);
        let (es, et) = (sigma * gt / n, -sigma * gs / n);
        let dir = et.atan2(es);
        m.direction_rad = dir;
        m.kind = if (phi + sigma * dir).cos() > 0.0 {
            MinutiaKind::Ending
        } else {
            MinutiaKind::Bifurcation
        };
    }
    placed
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(class: PatternClass) -> RidgeParams {
        RidgeParams {
            class,
            period_mm: 0.47,
            minutiae: 30,
            s_half_mm: 8.0,
            t_min_mm: 6.0,
            t_max_mm: 24.0,
        }
    }

    #[test]
    fn ridge_period_is_exact_away_from_minutiae() {
        for class in [PatternClass::Loop, PatternClass::Whorl, PatternClass::Arch] {
            let mut f = RidgeField::new(&params(class), 7);
            f.minutiae.clear();
            for &(s, t) in &[(5.0, 20.0), (-6.0, 8.0), (2.0, 23.0)] {
                let (_, gs, gt) = f.phase(s, t);
                let period = TAU / gs.hypot(gt);
                assert!((period - 0.47).abs() < 1e-9, "{class:?}: {period}");
            }
        }
    }

    #[test]
    fn spiral_term_winds_once_around_each_minutia() {
        let f = RidgeField::new(&params(PatternClass::Loop), 3);
        assert_eq!(f.minutiae.len(), 30);
        let m = f.minutiae[4];
        // Unwrapped phase change around a small circle: 2π·σ (plus ~0 from the smooth part).
        let n = 400;
        let mut total = 0.0;
        let at = |k: usize| {
            let a = TAU * k as f64 / n as f64;
            f.phase(m.s_mm + 0.05 * a.cos(), m.t_mm + 0.05 * a.sin()).0
        };
        for k in 0..n {
            let d = at(k + 1) - at(k);
            total += d - TAU * (d / TAU).round();
        }
        assert!((total - TAU * m.polarity as f64).abs() < 1e-6, "{total}");
    }

    /// The product form against the definition, Σσ_k·atan2(Δt, Δs), modulo 2π: 200 minutiae,
    /// points near and far (down to 1e-9 mm from a minutia, and on one).
    #[test]
    fn spiral_product_is_the_sum_of_the_angles() {
        let mut p = params(PatternClass::Whorl);
        p.minutiae = 200;
        p.s_half_mm = 30.0;
        p.t_min_mm = 0.0;
        p.t_max_mm = 60.0;
        let f = RidgeField::new(&p, 5);
        assert!(f.minutiae.len() > 150, "{}", f.minutiae.len());
        let m = f.minutiae[17];
        let mut points = vec![(m.s_mm, m.t_mm), (m.s_mm + 1e-9, m.t_mm - 1e-9)];
        let mut rng = Rng::new(9, 0);
        for _ in 0..5000 {
            points.push((rng.uniform(-40.0, 40.0), rng.uniform(-10.0, 70.0)));
        }
        for (s, t) in points {
            let mut want = f.continuous(s, t).0;
            for m in &f.minutiae {
                want += m.polarity as f64 * (t - m.t_mm).atan2(s - m.s_mm);
            }
            let d = f.phase(s, t).0 - want;
            let d = d - TAU * (d / TAU).round();
            assert!(d.abs() < 1e-11, "({s}, {t}): off by {d}");
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let f = RidgeField::new(&params(PatternClass::Whorl), 11);
        let (s, t, h) = (1.3, 14.2, 1e-6);
        let (p, gs, gt) = f.phase(s, t);
        // φ is exact modulo 2π: difference it wrapped.
        let wrap = |d: f64| d - TAU * (d / TAU).round();
        let ds = wrap(f.phase(s + h, t).0 - p) / h;
        let dt = wrap(f.phase(s, t + h).0 - p) / h;
        assert!((ds - gs).abs() < 1e-3 && (dt - gt).abs() < 1e-3);
    }
}
