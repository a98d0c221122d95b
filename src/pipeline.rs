//! Running the stages on one capture: decode → triangulate per camera, then merge.
//!
//! Each stage is a pure function from `algo`; this module only sequences them and times them.
//! The per-camera ray and triangulation tables depend only on the calibration, so [`Prepared`]
//! builds them once and every capture with that calibration reuses them.

use crate::algo::camera::RayTable;
use crate::algo::merge::{MergeCounts, MergeParams, MergeView, merge_views};
use crate::algo::phase::{DecodeParams, FringeOrientation, PhaseMap, decode_phase};
use crate::algo::triangulate::{CameraPoints, Triangulator};
use crate::types::{FrameSet, Pixels, PointCloud, RigCalibration};
use serde::Serialize;
use std::time::Instant;

/// Parameters of the decode stages.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcessParams {
    pub decode: DecodeParams,
    pub merge: MergeParams,
}

/// Wall time of one stage.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StageTime {
    pub stage: String,
    pub wall_ms: f64,
}

/// One camera's decoded data.
pub struct CameraResult {
    pub id: String,
    pub phase: PhaseMap,
    pub points: CameraPoints,
}

pub struct ScanResult {
    pub cameras: Vec<CameraResult>,
    pub cloud: PointCloud,
    /// Per camera, where its triangulated points went in the merge.
    pub merge: Vec<MergeCounts>,
    pub stages: Vec<StageTime>,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("camera {camera:?}: {source}")]
    Decode {
        camera: String,
        source: crate::algo::phase::DecodeError,
    },
    #[error("frame set does not match its calibration: {0}")]
    Mismatch(String),
}

/// Calibration-derived state reused across captures: per camera, its ray table and the
/// per-pixel terms of triangulation against the projector.
pub struct Prepared {
    pub calibration: RigCalibration,
    pub orientation: FringeOrientation,
    pub triangulators: Vec<Triangulator>,
}

impl Prepared {
    pub fn new(calibration: &RigCalibration, orientation: FringeOrientation) -> Prepared {
        let projector = &calibration.projector.model;
        Prepared {
            calibration: calibration.clone(),
            orientation,
            triangulators: calibration
                .cameras
                .iter()
                .map(|c| Triangulator::new(RayTable::new(&c.model), projector, orientation))
                .collect(),
        }
    }
}

fn timed<T>(stages: &mut Vec<StageTime>, stage: String, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let out = f();
    stages.push(StageTime {
        stage,
        wall_ms: t0.elapsed().as_secs_f64() * 1e3,
    });
    out
}

/// Decodes and triangulates one camera of a frame set.
pub fn decode_camera(
    fs: &FrameSet,
    prepared: &Prepared,
    camera: usize,
    params: &ProcessParams,
    stages: &mut Vec<StageTime>,
) -> Result<CameraResult, PipelineError> {
    let dev = &fs.calibration.cameras[camera];
    let frames = &fs.frames[camera];
    let proj = &fs.calibration.projector.model;
    let extent = fs.schedule.extent(proj.width, proj.height);
    let (w, h) = (dev.model.width, dev.model.height);
    let err = |source| PipelineError::Decode {
        camera: dev.id.clone(),
        source,
    };
    let phase = timed(stages, format!("decode:{}", dev.id), || {
        match frames.first().map(|f| &f.pixels) {
            Some(Pixels::U16(_)) => {
                let planes: Vec<&[u16]> = frames
                    .iter()
                    .filter_map(|f| match &f.pixels {
                        Pixels::U16(v) => Some(v.as_slice()),
                        Pixels::U8(_) => None,
                    })
                    .collect();
                decode_phase(&planes, w, h, 65535.0, &fs.schedule, extent, &params.decode)
            }
            _ => {
                let planes: Vec<&[u8]> = frames
                    .iter()
                    .filter_map(|f| match &f.pixels {
                        Pixels::U8(v) => Some(v.as_slice()),
                        Pixels::U16(_) => None,
                    })
                    .collect();
                decode_phase(&planes, w, h, 255.0, &fs.schedule, extent, &params.decode)
            }
        }
    })
    .map_err(err)?;
    let points = timed(stages, format!("triangulate:{}", dev.id), || {
        prepared.triangulators[camera].triangulate(&phase)
    });
    Ok(CameraResult {
        id: dev.id.clone(),
        phase,
        points,
    })
}

/// Runs decode, triangulation and merge on a whole frame set.
pub fn process(
    fs: &FrameSet,
    prepared: &Prepared,
    params: &ProcessParams,
) -> Result<ScanResult, PipelineError> {
    if fs.calibration != prepared.calibration || fs.schedule.orientation != prepared.orientation {
        return Err(PipelineError::Mismatch(
            "calibration or fringe orientation differs from the prepared rig".into(),
        ));
    }
    if fs.frames.len() != fs.calibration.cameras.len() {
        return Err(PipelineError::Mismatch(format!(
            "{} cameras of frames for {} calibrated cameras",
            fs.frames.len(),
            fs.calibration.cameras.len()
        )));
    }
    let mut stages = Vec::new();
    let mut cameras = Vec::new();
    for ci in 0..fs.frames.len() {
        cameras.push(decode_camera(fs, prepared, ci, params, &mut stages)?);
    }
    let (cloud, merge) = timed(&mut stages, "merge".into(), || {
        let views: Vec<MergeView> = cameras
            .iter()
            .zip(&fs.calibration.cameras)
            .zip(&fs.frames)
            .map(|((c, dev), frames)| MergeView {
                camera: &dev.model,
                points: &c.points,
                texture: &c.phase.texture,
                full_scale: match frames.first().map(|f| f.pixels.bit_depth()) {
                    Some(16) => 65535.0,
                    _ => 255.0,
                },
            })
            .collect();
        merge_views(&views, &params.merge)
    });
    Ok(ScanResult {
        cameras,
        cloud,
        merge,
        stages,
    })
}

/// Runs jobs through two stages on their own threads, joined by bounded channels (capacity
/// `capacity`), so job n+1's first stage overlaps job n's second; results come back in job order.
/// A stage's error travels down the channel as data: a failed job is reported and the next one
/// proceeds. Backpressure: the first stage blocks when `capacity` results wait for the second.
/// The consumer takes an iterator, which ends when every job is done (the channels close).
pub fn staged<J, A, B, FA, FB, I>(
    jobs: I,
    first: FA,
    second: FB,
    capacity: usize,
) -> impl Iterator<Item = Result<B, String>>
where
    I: IntoIterator<Item = J> + Send + 'static,
    J: Send + 'static,
    A: Send + 'static,
    B: Send + 'static,
    FA: Fn(J) -> Result<A, String> + Send + 'static,
    FB: Fn(A) -> Result<B, String> + Send + 'static,
{
    let (tx_a, rx_a) = crossbeam_channel::bounded::<Result<A, String>>(capacity);
    let (tx_b, rx_b) = crossbeam_channel::bounded::<Result<B, String>>(capacity);
    std::thread::spawn(move || {
        for j in jobs {
            if tx_a.send(first(j)).is_err() {
                return; // the consumer went away
            }
        }
    });
    std::thread::spawn(move || {
        for a in rx_a {
            if tx_b.send(a.and_then(&second)).is_err() {
                return;
            }
        }
    });
    rx_b.into_iter()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crossbeam_channel::bounded;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::Duration;

    #[test]
    fn a_failed_job_is_reported_and_the_next_proceeds_in_order() {
        let out: Vec<Result<u32, String>> = staged(
            0..6u32,
            |j| {
                if j == 3 {
                    Err(format!("scan {j}: camera timeout"))
                } else {
                    Ok(j * 10)
                }
            },
            |a| Ok(a + 1),
            1,
        )
        .collect();
        assert_eq!(
            out,
            vec![
                Ok(1),
                Ok(11),
                Ok(21),
                Err("scan 3: camera timeout".into()),
                Ok(41),
                Ok(51)
            ]
        );
    }

    /// Job 1's first stage runs while job 0 is still in the second stage (the second stage of job
    /// 0 waits to hear that job 1 has started; without overlap it would wait forever), and the
    /// first stage never runs more than capacity + 2 jobs ahead.
    #[test]
    fn stages_overlap_with_bounded_lead() {
        let (started_tx, started_rx) = bounded::<u32>(16);
        let started = Arc::new(AtomicUsize::new(0));
        let finished = Arc::new(AtomicUsize::new(0));
        let max_lead = Arc::new(AtomicUsize::new(0));
        let (s1, f1, m1) = (started.clone(), finished.clone(), max_lead.clone());
        let out: Vec<Result<u32, String>> = staged(
            0..8u32,
            move |j| {
                let s = s1.fetch_add(1, Ordering::SeqCst) + 1;
                m1.fetch_max(s - f1.load(Ordering::SeqCst), Ordering::SeqCst);
                let _ = started_tx.send(j);
                Ok(j)
            },
            move |a| {
                if a == 0 {
                    // Wait for job 1 to start its first stage.
                    loop {
                        match started_rx.recv_timeout(Duration::from_secs(10)) {
                            Ok(1) => break,
                            Ok(_) => continue,
                            Err(_) => return Err("no overlap: job 1 never started".into()),
                        }
                    }
                }
                finished.fetch_add(1, Ordering::SeqCst);
                Ok(a)
            },
            1,
        )
        .collect();
        assert!(out.iter().all(|r| r.is_ok()), "{out:?}");
        assert!(
            max_lead.load(Ordering::SeqCst) <= 1 + 2 + 1,
            "lead {}",
            max_lead.load(Ordering::SeqCst)
        );
    }
}
