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

/// Analytic test shapes shared by the algorithms' unit tests.
#[cfg(test)]
pub(crate) mod test_shapes {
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
