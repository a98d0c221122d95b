//! Running the stages on one capture: decode → triangulate per camera, then merge.
//!
//! Each stage is a pure function from `algo`; this module only sequences them and times them.
//! The per-camera ray and triangulation tables depend only on the calibration, so [`Prepared`]
//! builds them once and every capture with that calibration reuses them.

use crate::algo::camera::RayTable;
use crate::algo::merge::{MergeParams, MergeView, merge_views};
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
    let cloud = timed(&mut stages, "merge".into(), || {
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
        stages,
    })
}
