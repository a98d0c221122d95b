//! rollscan: scanner-side software for touchless structured-light fingerprint scanners.
//!
//! Data flow (docs/architecture.md): a capture ([`types::FrameSet`]) from the simulated rig
//! ([`hw::sim`]) or a recorded frame set ([`hw::replay`]) is decoded per camera
//! ([`algo::phase`]), triangulated ([`algo::triangulate`]) and merged ([`algo::merge`]) into a
//! [`types::PointCloud`]; [`pipeline`] runs those stages and [`app`] writes the scan folder.

pub mod acquire;
pub mod algo;
pub mod app;
pub mod bench;
pub mod config;
pub mod hw;
pub mod output;
pub mod pipeline;
pub mod ply;
pub mod types;
