//! The pure algorithms: no I/O, threads (beyond rayon's data parallelism), clocks or config.
//! Each takes plain data and its own `Params` struct and returns plain data.

pub mod base;
pub mod camera;
pub mod curvature;
pub mod error;
pub mod flatten;
pub mod geodesic;
pub mod hull;
pub mod knn;
pub mod merge;
pub mod mesh;
pub mod metrics;
pub mod normals;
pub mod phase;
pub mod triangulate;
pub mod unwrap;
