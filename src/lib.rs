//! rollscan: scanner-side software for touchless structured-light fingerprint scanners.
//!
//! Data flow (docs/architecture.md): [`acquire`] runs one capture sequence on the projector link
//! and cameras of [`hw::rig`] (real devices or the simulated rig, [`hw::sim`]) into a
//! [`types::FrameSet`]; recorded frame sets come from [`hw::replay`]. Each capture is decoded per
//! camera ([`algo::phase`]), triangulated ([`algo::triangulate`]) and merged ([`algo::merge`])
//! into a [`types::PointCloud`], then unwrapped into a print ([`algo::unwrap`]); [`pipeline`]
//! runs those stages, [`app`] writes the scan folder and [`daemon`] is the scanner service.

pub mod acquire;
pub mod algo;
pub mod app;
pub mod batch;
pub mod bench;
pub mod calibration;
pub mod config;
pub mod ctl;
pub mod daemon;
pub mod formats;
pub mod heap;
pub mod hw;
pub mod import;
pub mod limits;
pub mod notify;
pub mod output;
pub mod pipeline;
pub mod ply;
pub mod progress;
pub mod simd;
pub mod types;
