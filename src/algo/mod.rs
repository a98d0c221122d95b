//! The pure algorithms: no I/O, threads (beyond rayon's data parallelism), clocks or config.
//! Each takes plain data and its own `Params` struct and returns plain data.

pub mod base;
pub mod calibrate;
pub mod camera;
pub mod classic;
pub mod curvature;
pub mod decode;
pub mod error;
pub mod finger_check;
pub mod flatten;
pub mod foreground;
pub mod geodesic;
pub mod hull;
pub mod knn;
pub mod merge;
pub mod mesh;
pub mod metrics;
pub mod noise;
pub mod normals;
pub mod order_growth;
pub mod phase;
pub mod plausibility;
pub mod subsurface;
pub mod target;
pub mod texture;
pub mod triangulate;
pub mod unwrap;
pub mod vdi;

/// `x.round()` (half away from zero) without the libm call it compiles to on baseline x86-64,
/// which has no rounding instruction (SSE4.1's `roundsd` is not in the baseline): truncation by
/// conversion to an integer, then the half step. Exact: for |x| < 2⁵² the integer part and the
/// remainder are representable, and from 2⁵² on every double is an integer already. Bit for bit
/// `f64::round` for every input but NaN payloads (unit test) — unlike
/// [`phase::round_small`](crate::algo::phase), which rounds halves to even.
#[inline(always)]
pub fn round_f64(x: f64) -> f64 {
    if x.is_nan() || x.abs() >= 4_503_599_627_370_496.0 {
        return x;
    }
    let t = (x as i64 as f64).copysign(x);
    // The half step without a branch: the test is a coin toss for pixel coordinates, and a
    // mispredicted branch cost more than the rest of the rounding (t + ±0 is t, signed zeros
    // included).
    t + f64::from(u8::from((x - t).abs() >= 0.5)).copysign(x)
}

/// [`round_f64`] for `f32` (integers from 2²³ on).
#[inline(always)]
pub fn round_f32(x: f32) -> f32 {
    if x.is_nan() || x.abs() >= 8_388_608.0 {
        return x;
    }
    let t = (x as i32 as f32).copysign(x);
    t + f32::from(u8::from((x - t).abs() >= 0.5)).copysign(x)
}

#[cfg(test)]
mod round_tests {
    use super::*;

    /// Against the standard library's rounding: halves, their neighbours, signed zeros, tiny and
    /// huge values, infinities, NaN, and a sweep of pseudo-random values of every magnitude.
    #[test]
    fn rounding_without_libm_is_the_standard_rounding() {
        let mut xs: Vec<f64> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            0.49999999999999994,
            -0.49999999999999994,
            4503599627370495.5,
            -4503599627370495.5,
            4503599627370496.0,
            9007199254740993.0,
            1e300,
            -1e300,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for k in -60..60 {
            let h = 2f64.powi(k);
            xs.extend([h, -h, h + 0.5, -h - 0.5, h - 0.5, 0.5 - h]);
            xs.extend([
                h.next_up(),
                h.next_down(),
                (h + 0.5).next_up(),
                (h + 0.5).next_down(),
            ]);
        }
        let mut seed = 0x2545f4914f6cdd1du64;
        for _ in 0..200_000 {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            xs.push(f64::from_bits(seed));
        }
        for &x in &xs {
            if x.is_nan() {
                assert!(round_f64(x).is_nan());
                assert!(round_f32(x as f32).is_nan());
                continue;
            }
            assert_eq!(round_f64(x).to_bits(), x.round().to_bits(), "{x:e}");
            let y = x as f32;
            assert_eq!(round_f32(y).to_bits(), y.round().to_bits(), "{y:e}");
            let z = f32::from_bits(x.to_bits() as u32);
            if !z.is_nan() {
                assert_eq!(round_f32(z).to_bits(), z.round().to_bits(), "{z:e}");
            }
        }
    }
}

/// Analytic test shapes shared by the algorithms' unit tests.
#[cfg(test)]
pub(crate) mod test_shapes {
    /// A seeded xorshift64 stream of uniform values in [0, 1) (53-bit), for tests' random data.
    pub fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// `n` points on a sphere of radius `r` (Fibonacci lattice: near-uniform, deterministic).
    pub fn fibonacci_sphere(n: usize, r: f64) -> Vec<[f32; 3]> {
        let ga = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let rho = (1.0 - z * z).sqrt();
                let a = ga * i as f64;
                [
                    (r * rho * a.cos()) as f32,
                    (r * rho * a.sin()) as f32,
                    (r * z) as f32,
                ]
            })
            .collect()
    }
}
