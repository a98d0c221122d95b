//! Seeded, counter-based randomness for the simulator.
//!
//! Every random value is a pure function of (seed, stream, index), so a render is bit-identical
//! however rayon splits the work, and a scan can be reproduced from its seed alone.

/// SplitMix64's finaliser (Steele, Lea & Flood 2014): a strong 64-bit mix.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in (0, 1) from a 64-bit hash (never exactly 0, so `ln` is safe).
#[inline]
pub fn unit(h: u64) -> f64 {
    ((h >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal value for `(key, index)`, by Box–Muller on two hashed uniforms.
#[inline]
pub fn gaussian(key: u64, index: u64) -> f64 {
    let h = mix64(key ^ mix64(index));
    let u1 = unit(h);
    let u2 = unit(mix64(h));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A sequential generator for the few draws that build a finger (minutiae, pose, albedo).
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64, stream: u64) -> Rng {
        Rng {
            state: mix64(seed ^ mix64(stream.wrapping_add(0x5EED))),
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * unit(self.next_u64())
    }

    pub fn sign(&mut self) -> f64 {
        if self.next_u64() & 1 == 0 { 1.0 } else { -1.0 }
    }
}

/// Stable stream keys, so adding a new random quantity never shifts the existing ones.
pub mod stream {
    pub const RIDGES: u64 = 1;
    pub const MINUTIAE: u64 = 2;
    pub const POSE: u64 = 3;
    pub const ALBEDO: u64 = 4;
    pub const NOISE: u64 = 5;
    pub const SHAPE: u64 = 6;
    pub const MOTION: u64 = 7;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_has_unit_variance_and_zero_mean() {
        let n = 200_000;
        let (mut m, mut v) = (0.0, 0.0);
        for i in 0..n {
            let g = gaussian(42, i);
            m += g;
            v += g * g;
        }
        m /= n as f64;
        v = v / n as f64 - m * m;
        assert!(m.abs() < 0.01 && (v - 1.0).abs() < 0.01, "mean {m} var {v}");
    }
}
