//! The jobs behind the command line: build the rig from config, run the stages, write outputs.
//!
//! `scan` captures on the configured rig (the simulated one) and writes a scan folder;
//! `simulate` records a frame set with ground truth; `replay` decodes recorded frame sets into scan
//! folders. A scan folder appears whole or not at all ([`crate::output::StagingDir`]).

use crate::algo::metrics::{DecodeMetrics, PixelTruth, decode_metrics, pool};
use crate::config::Config;
use crate::hw::replay::{self, CameraTruthRef, TruthFiles};
use crate::hw::sim::SimRig;
use crate::output::{self, StagingDir};
use crate::pipeline::{self, Prepared, ScanResult, StageTime};
use crate::types::FrameSet;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// `report.json`: what a scan folder holds besides its data files. Names are documented in
/// docs/outputs.md.
#[derive(Serialize)]
pub struct Report {
    pub rollscan_version: &'static str,
    pub scan_id: String,
    pub source: Source,
    pub stages: Vec<StageTime>,
    pub cameras: Vec<CameraReport>,
    pub cloud: CloudReport,
    /// Present when the capture has ground truth (simulated rig or simulated frame set).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decode: Option<DecodeReport>,
}

#[derive(Serialize)]
pub struct Source {
    /// "simulated" (a live capture on the simulated rig) or "replay".
    pub kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frameset: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

#[derive(Serialize)]
pub struct CameraReport {
    pub id: String,
    pub decoded_pixels: usize,
    pub points_in_cloud: usize,
}

#[derive(Serialize)]
pub struct CloudReport {
    pub file: &'static str,
    pub points: usize,
}

#[derive(Serialize)]
pub struct DecodeReport {
    /// All cameras pooled (RMS pooled over decoded pixels).
    pub all: DecodeMetrics,
    pub cameras: Vec<CameraMetrics>,
}

#[derive(Serialize)]
pub struct CameraMetrics {
    pub id: String,
    #[serde(flatten)]
    pub metrics: DecodeMetrics,
}

/// Builds the simulated rig of a config, with an optional seed override.
pub fn build_sim(cfg: &Config, seed: Option<u64>) -> Result<SimRig> {
    let mut params = cfg.file.sim.clone();
    if let Some(s) = seed {
        params.seed = s;
    }
    SimRig::new(&params, &cfg.file.patterns)
        .with_context(|| format!("{}: cannot build the simulated rig", cfg.source))
}

/// The truth of a simulated rig's cameras, borrowed.
pub fn sim_truth(rig: &SimRig) -> Vec<CameraTruthRef<'_>> {
    rig.casts
        .iter()
        .map(|c| CameraTruthRef {
            flags: &c.flags,
            hit: &c.point,
            proj: &c.proj,
            st: &c.st,
            base_normal: &c.base_normal,
            ridge: &c.ridge_mm,
        })
        .collect()
}

/// Decode metrics of every camera against truth.
pub fn decode_report(fs: &FrameSet, result: &ScanResult, truth: &[CameraTruthRef]) -> DecodeReport {
    use crate::hw::sim::render::{HIT, LIT};
    let proj = &fs.calibration.projector.model;
    let extent = fs.schedule.extent(proj.width, proj.height);
    let axis = match fs.schedule.orientation {
        crate::algo::phase::FringeOrientation::Vertical => 0,
        crate::algo::phase::FringeOrientation::Horizontal => 1,
    };
    let cameras: Vec<CameraMetrics> = result
        .cameras
        .iter()
        .zip(truth)
        .zip(&fs.calibration.cameras)
        .map(|((c, t), dev)| {
            let seen = |i: usize| t.flags[i] & (HIT | LIT) == HIT | LIT;
            let coord = |i: usize| t.proj[i][axis];
            let pt = PixelTruth {
                seen: &seen,
                coord: &coord,
                point: t.hit,
                base_normal: t.base_normal,
                height: t.ridge,
            };
            CameraMetrics {
                id: c.id.clone(),
                metrics: decode_metrics(
                    &dev.model,
                    &c.phase,
                    &c.points,
                    &pt,
                    fs.schedule.finest_period_px(extent),
                ),
            }
        })
        .collect();
    let all = pool(
        &cameras
            .iter()
            .map(|c| c.metrics.clone())
            .collect::<Vec<_>>(),
    );
    DecodeReport { all, cameras }
}

static SCAN_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A new scan id: UTC time to the second, process id and a counter, so ids sort by time and
/// never collide within or across processes.
pub fn new_scan_id() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs();
    let (days, secs) = ((now / 86_400) as i64, now % 86_400);
    let (y, m, d) = civil_from_days(days);
    let n = SCAN_COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(
        "scan-{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z-{}-{n}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60,
        std::process::id()
    )
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + (m <= 2) as i64, m, d)
}

/// Writes a scan folder (cloud.ply, report.json) into `spool`; returns its path.
pub fn write_scan(
    spool: &Path,
    cfg: &Config,
    result: &ScanResult,
    report: &Report,
) -> Result<PathBuf> {
    let target = spool.join(&report.scan_id);
    let stage = StagingDir::new(&target)
        .with_context(|| format!("cannot create a scan folder in {}", spool.display()))?;
    let ply = crate::ply::ply_bytes(&result.cloud, cfg.file.output.ply);
    stage
        .write("cloud.ply", &ply)
        .context("writing cloud.ply")?;
    let json = serde_json::to_vec_pretty(report).context("encoding report.json")?;
    stage
        .write("report.json", &json)
        .context("writing report.json")?;
    stage
        .commit()
        .with_context(|| format!("committing {}", target.display()))
}

fn camera_reports(result: &ScanResult) -> Vec<CameraReport> {
    let origin = result.cloud.origin.as_deref().unwrap_or(&[]);
    result
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| CameraReport {
            id: c.id.clone(),
            decoded_pixels: c.phase.decoded(),
            points_in_cloud: origin.iter().filter(|o| o.0 as usize == i).count(),
        })
        .collect()
}

/// Everything a scan job needs once: the config's rig, built and prepared.
pub struct SimScanner {
    pub rig: SimRig,
    pub prepared: Prepared,
    pub setup_ms: f64,
}

impl SimScanner {
    pub fn new(cfg: &Config, seed: Option<u64>) -> Result<SimScanner> {
        let t0 = Instant::now();
        let rig = build_sim(cfg, seed)?;
        let prepared = Prepared::new(&rig.calibration, rig.schedule.orientation);
        Ok(SimScanner {
            rig,
            prepared,
            setup_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Captures and processes scan number `n`.
    pub fn scan(&self, cfg: &Config, n: u64) -> Result<(FrameSet, ScanResult, Report)> {
        let t0 = Instant::now();
        let fs = self.rig.capture(n);
        let capture_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut result = pipeline::process(&fs, &self.prepared, &cfg.process_params())?;
        result.stages.insert(
            0,
            StageTime {
                stage: "capture".into(),
                wall_ms: capture_ms,
            },
        );
        let decode = Some(decode_report(&fs, &result, &sim_truth(&self.rig)));
        let report = Report {
            rollscan_version: env!("CARGO_PKG_VERSION"),
            scan_id: new_scan_id(),
            source: Source {
                kind: "simulated",
                frameset: None,
                seed: Some(self.rig.params.seed),
            },
            stages: result.stages.clone(),
            cameras: camera_reports(&result),
            cloud: CloudReport {
                file: "cloud.ply",
                points: result.cloud.len(),
            },
            decode,
        };
        Ok((fs, result, report))
    }
}

/// `rollscan scan`: one scan on the configured rig into the spool; returns the scan folder.
pub fn scan(cfg: &Config, seed: Option<u64>, spool: Option<&Path>) -> Result<PathBuf> {
    let scanner = SimScanner::new(cfg, seed)?;
    let (_, result, report) = scanner.scan(cfg, 0)?;
    log_decode(&report);
    let spool = spool.unwrap_or(&cfg.file.output.spool_dir);
    write_scan(spool, cfg, &result, &report)
}

/// `rollscan simulate`: records capture 0 of the simulated rig, with truth, as a frame set.
pub fn simulate(cfg: &Config, seed: Option<u64>, out: &Path) -> Result<PathBuf> {
    let rig = build_sim(cfg, seed)?;
    let fs = rig.capture(0);
    let print = rig.truth_print();
    let truth = TruthFiles {
        seed: rig.params.seed,
        print_png: output::png_gray8(print.width, print.height, &print.gray, Some(print.ppi)),
        minutiae_json: serde_json::to_vec_pretty(&rig.minutiae())?,
        grid_json: serde_json::to_vec_pretty(&rig.grid())?,
        cameras: sim_truth(&rig),
    };
    Ok(replay::write_frameset(out, &fs, Some(&truth))?)
}

/// `rollscan replay`: decodes one recorded frame set into a scan folder in `spool`.
pub fn replay_one(cfg: &Config, dir: &Path, spool: &Path) -> Result<PathBuf> {
    let t0 = Instant::now();
    let set = replay::read_frameset(dir)?;
    let truth = replay::read_camera_truth(&set)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let fs = &set.frames;
    let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
    let mut result = pipeline::process(fs, &prepared, &cfg.process_params())
        .with_context(|| format!("{}: decoding failed", dir.display()))?;
    result.stages.insert(
        0,
        StageTime {
            stage: "load".into(),
            wall_ms: load_ms,
        },
    );
    let decode = truth.as_ref().map(|t| {
        let refs: Vec<CameraTruthRef> = t
            .iter()
            .map(|c| CameraTruthRef {
                flags: &c.flags,
                hit: &c.hit,
                proj: &c.proj,
                st: &c.st,
                base_normal: &c.base_normal,
                ridge: &c.ridge,
            })
            .collect();
        decode_report(fs, &result, &refs)
    });
    let report = Report {
        rollscan_version: env!("CARGO_PKG_VERSION"),
        scan_id: new_scan_id(),
        source: Source {
            kind: "replay",
            frameset: Some(dir.to_path_buf()),
            seed: set.manifest.truth.as_ref().map(|t| t.seed),
        },
        stages: result.stages.clone(),
        cameras: camera_reports(&result),
        cloud: CloudReport {
            file: "cloud.ply",
            points: result.cloud.len(),
        },
        decode,
    };
    log_decode(&report);
    write_scan(spool, cfg, &result, &report)
}

fn log_decode(report: &Report) {
    if let Some(d) = &report.decode {
        let a = &d.all;
        tracing::info!(
            "decode vs truth: coordinate RMS {:.4} px, depth RMS {:.2} µm, decoded {:.2}%, fringe-order errors {}, ridge amplitude ×{:.3}",
            a.proj_coord_rms_px,
            a.depth_rms_um,
            100.0 * a.decoded_fraction,
            a.fringe_order_errors,
            a.ridge_amplitude_ratio
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_800), (2026, 12, 13));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }
}
