//! Running the stages on one capture: decode → triangulate per camera, then merge.
//!
//! Each stage is a pure function from `algo`; this module only sequences them and times them.
//! The per-camera ray and triangulation tables depend only on the calibration, so [`Prepared`]
//! builds them once and every capture with that calibration reuses them.

use crate::algo::camera::RayTable;
use crate::algo::finger_check::{FingerParams, check_finger};
use crate::algo::merge::{MergeCounts, MergeParams, MergeView, merge_views};
use crate::algo::phase::{
    DecodeParams, FringeOrientation, PatternSchedule, PhaseMap, decode_phase,
};
use crate::algo::plausibility::{CheckParams, WorkingVolume};
use crate::algo::triangulate::{CameraPoints, Triangulator};
use crate::types::{FrameSet, Pixels, PointCloud, RigCalibration};
use crossbeam_channel::{Receiver, Sender};
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Parameters of the decode stages.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProcessParams {
    pub decode: DecodeParams,
    pub merge: MergeParams,
    pub checks: CheckParams,
}

/// Wall time of one stage.
///
/// The entries of one camera (`decode:<camera>`, `triangulate:<camera>`, `scatter:<camera>`) run
/// alongside the other cameras' inside the `decode` entry ([`StageTime::within_decode`]): summing
/// a report's stages counts `decode` and not those.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StageTime {
    pub stage: String,
    pub wall_ms: f64,
}

impl StageTime {
    /// Whether a stage named `stage` is one camera's, overlapping the others inside `decode`.
    pub fn within_decode(stage: &str) -> bool {
        ["decode:", "triangulate:", "scatter:"]
            .iter()
            .any(|p| stage.starts_with(p))
    }
}

/// One camera's decoded data.
pub struct CameraResult {
    pub id: String,
    pub phase: PhaseMap,
    pub points: CameraPoints,
    /// Triangulated points dropped as outside the working volume.
    pub outside_working_volume: usize,
    /// Once [`CameraResult::release_grids`] has freed the grids: the decoded pixels and valid
    /// points they held.
    released: Option<(usize, usize)>,
}

impl CameraResult {
    /// Pixels with a decoded projector coordinate.
    pub fn decoded(&self) -> usize {
        self.released.map_or_else(|| self.phase.decoded(), |r| r.0)
    }

    /// Pixels with a triangulated point (in the working volume).
    pub fn valid_points(&self) -> usize {
        self.released.map_or_else(|| self.points.valid(), |r| r.1)
    }

    /// Frees the per-pixel grids (the phase map's coordinates, modulation and texture and the
    /// point grid: ~31 MB a 1280×1024 camera) once the scan has its cloud and the stages after
    /// the unwrap read only the counts the report needs, which are kept.
    pub fn release_grids(&mut self) {
        if self.released.is_none() {
            self.released = Some((self.phase.decoded(), self.points.valid()));
            self.phase.coord = Vec::new();
            self.phase.modulation = Vec::new();
            self.phase.texture = Vec::new();
            self.points.points = Vec::new();
        }
    }

    /// Whether [`CameraResult::release_grids`] freed the grids.
    pub fn released(&self) -> bool {
        self.released.is_some()
    }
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
    /// The decode error's text is part of this one's, so it is not also its `source` (an
    /// `{:#}` chain would print it twice).
    #[error("camera {camera:?}: {error}")]
    Decode {
        camera: String,
        error: crate::algo::phase::DecodeError,
    },
    #[error("frame set does not match its calibration: {0}")]
    Mismatch(String),
    /// The points are not where the rig can measure: a wrong schedule or calibration.
    #[error("{0}")]
    Implausible(String),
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
    let err = |error| PipelineError::Decode {
        camera: dev.id.clone(),
        error,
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
    let mut phase = phase;
    let mut points = timed(stages, format!("triangulate:{}", dev.id), || {
        prepared.triangulators[camera].triangulate(&phase)
    });
    if params.decode.scatter_variance_mm2 > 0.0 {
        points = timed(stages, format!("scatter:{}", dev.id), || {
            phase.stats.scatter = crate::algo::subsurface::correct_scatter_bias(
                &mut phase,
                &points,
                params.decode.scatter_variance_mm2,
            );
            prepared.triangulators[camera].triangulate(&phase)
        });
    }
    Ok(CameraResult {
        id: dev.id.clone(),
        phase,
        points,
        outside_working_volume: 0,
        released: None,
    })
}

/// The cameras' points had they been triangulated with `schedule` (mirrored coordinates for a
/// flipped shift sign, the other axis for the other orientation) although they were decoded with
/// `decoded`.
fn triangulate_as(
    cameras: &[CameraResult],
    prepared: &Prepared,
    fs: &FrameSet,
    decoded: &PatternSchedule,
    schedule: &PatternSchedule,
) -> Vec<CameraPoints> {
    let proj = &fs.calibration.projector.model;
    let (e_dec, e_alt) = (
        decoded.extent(proj.width, proj.height),
        schedule.extent(proj.width, proj.height),
    );
    let flip = decoded.shift_sign != schedule.shift_sign;
    cameras
        .iter()
        .zip(&prepared.triangulators)
        .map(|(c, t)| {
            let mut phase = c.phase.clone();
            for v in phase.coord.iter_mut().filter(|v| v.is_finite()) {
                let u = if flip { e_dec as f32 - *v } else { *v };
                *v = u * (e_alt / e_dec) as f32;
            }
            if schedule.orientation == prepared.orientation {
                t.triangulate(&phase)
            } else {
                Triangulator::new(t.rays().clone(), proj, schedule.orientation).triangulate(&phase)
            }
        })
        .collect()
}

fn inside_fraction(points: &[CameraPoints], volume: &WorkingVolume) -> f64 {
    let (mut inside, mut total) = (0, 0);
    for p in points {
        let (i, n) = volume.count(&p.points);
        inside += i;
        total += n;
    }
    inside as f64 / total.max(1) as f64
}

/// The schedules a capture might really have been shown with, besides `s`, each with the key
/// to name if it fits the data better.
fn alternative_schedules(s: &PatternSchedule) -> Vec<(PatternSchedule, String)> {
    let other = match s.orientation {
        FringeOrientation::Vertical => FringeOrientation::Horizontal,
        FringeOrientation::Horizontal => FringeOrientation::Vertical,
    };
    let name = |o: FringeOrientation| match o {
        FringeOrientation::Vertical => "vertical",
        FringeOrientation::Horizontal => "horizontal",
    };
    vec![
        (
            PatternSchedule {
                shift_sign: -s.shift_sign,
                ..s.clone()
            },
            format!(
                "patterns.shift_sign is likely wrong: with shift_sign = {}",
                -s.shift_sign
            ),
        ),
        (
            PatternSchedule {
                orientation: other,
                ..s.clone()
            },
            format!(
                "patterns.orientation is likely wrong: with orientation = \"{}\"",
                name(other)
            ),
        ),
        (
            PatternSchedule {
                orientation: other,
                shift_sign: -s.shift_sign,
                ..s.clone()
            },
            format!(
                "patterns.orientation and patterns.shift_sign are likely wrong: with \
                 orientation = \"{}\" and shift_sign = {}",
                name(other),
                -s.shift_sign
            ),
        ),
    ]
}

/// After a capture decoded but its cloud was refused (not a finger), asks whether another
/// schedule explains the data: one under which the cameras' points (every 8th) lie in the working
/// volume *and* pass the same finger check. Returns the message naming the key.
pub fn diagnose_schedule(
    fs: &FrameSet,
    prepared: &Prepared,
    result: &ScanResult,
    checks: &CheckParams,
    finger: &FingerParams,
) -> Option<String> {
    // Released grids (a scan that was not refused) have nothing to re-triangulate.
    if result.cameras.iter().any(CameraResult::released) {
        return None;
    }
    let volume = checks.volume(&fs.calibration)?;
    alternative_schedules(&fs.schedule)
        .into_iter()
        .filter_map(|(alt, msg)| {
            let pts = triangulate_as(&result.cameras, prepared, fs, &fs.schedule, &alt);
            let f = inside_fraction(&pts, &volume);
            let union: Vec<[f32; 3]> = pts
                .iter()
                .flat_map(|p| p.points.iter().step_by(8))
                .filter(|q| q[0].is_finite() && volume.contains(q))
                .copied()
                .collect();
            let limits = FingerParams {
                min_points: finger.min_points.min(union.len().max(1)),
                ..*finger
            };
            let c = check_finger(&union, &limits);
            (f >= checks.min_inside_fraction && c.is_finger).then(|| {
                (
                    f,
                    format!(
                        "{msg}, {:.0}% of the points lie in the working volume and they pass the \
                         finger check (cross-section radius {:.1} mm)",
                        100.0 * f,
                        c.radius_mm
                    ),
                )
            })
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, m)| m)
}

/// Checks the cameras' points against the working volume. Passes (dropping and counting the
/// points outside) when enough are inside; else tries the other shift sign and orientation and
/// names the key that explains the data, or the calibration.
fn check_working_volume(
    cameras: &mut [CameraResult],
    prepared: &Prepared,
    fs: &FrameSet,
    params: &CheckParams,
) -> Result<(), PipelineError> {
    let Some(volume) = params.volume(&fs.calibration) else {
        return Ok(());
    };
    let (mut inside, mut total) = (0, 0);
    for c in cameras.iter() {
        let (i, n) = volume.count(&c.points.points);
        inside += i;
        total += n;
    }
    let fraction = inside as f64 / total.max(1) as f64;
    if inside == total {
        // Nothing to mark (the usual scan): the marking pass would only read every point again.
        for c in cameras.iter_mut() {
            c.outside_working_volume = 0;
        }
        return Ok(());
    }
    if fraction >= params.min_inside_fraction {
        for c in cameras.iter_mut() {
            use rayon::prelude::*;
            c.outside_working_volume = c
                .points
                .points
                .par_iter_mut()
                .filter(|p| p[0].is_finite() && !volume.contains(p))
                .map(|p| *p = [f32::NAN; 3])
                .count();
        }
        return Ok(());
    }
    let s = &fs.schedule;
    let best = alternative_schedules(s)
        .into_iter()
        .map(|(alt, msg)| {
            let pts = triangulate_as(cameras, prepared, fs, s, &alt);
            (inside_fraction(&pts, &volume), msg)
        })
        .max_by(|a, b| a.0.total_cmp(&b.0));
    let c = volume.centre_mm;
    let here = format!(
        "only {:.1}% of the {total} triangulated points lie inside the working volume \
         (centre [{:.1}, {:.1}, {:.1}] mm, radius {:.1} mm)",
        100.0 * fraction,
        c[0],
        c[1],
        c[2],
        volume.radius_mm
    );
    Err(PipelineError::Implausible(match best {
        Some((f, msg)) if f >= params.min_inside_fraction => {
            format!("{here}; {msg}, {:.1}% would", 100.0 * f)
        }
        _ => format!(
            "{here}: check the calibration (device poses, millimetres) or checks.volume_radius_mm \
             and checks.volume_centre_mm"
        ),
    }))
}

/// Runs decode, triangulation and merge on a whole frame set.
pub fn process(
    fs: &FrameSet,
    prepared: &Prepared,
    params: &ProcessParams,
) -> Result<ScanResult, PipelineError> {
    let (cameras, stages) = decode_all(fs, prepared, params)?;
    Ok(merge_cameras(fs, cameras, stages, &params.merge))
}

/// The decode half of [`process`]: every camera decoded and triangulated, and the points
/// checked against the working volume; the stage times so far.
pub fn decode_all(
    fs: &FrameSet,
    prepared: &Prepared,
    params: &ProcessParams,
) -> Result<(Vec<CameraResult>, Vec<StageTime>), PipelineError> {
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
    // The cameras at once, each over both cores: one camera's serial stretches (the noise
    // estimate, the order growth, the region fills) leave a core the others' rows fill. The
    // group's wall is the `decode` stage; each camera's own entries overlap inside it.
    use rayon::prelude::*;
    let t0 = Instant::now();
    let per: Vec<(Result<CameraResult, PipelineError>, Vec<StageTime>)> = (0..fs.frames.len())
        .into_par_iter()
        .map(|ci| {
            let mut own = Vec::new();
            (decode_camera(fs, prepared, ci, params, &mut own), own)
        })
        .collect();
    let mut stages = vec![StageTime {
        stage: "decode".into(),
        wall_ms: t0.elapsed().as_secs_f64() * 1e3,
    }];
    let mut cameras = Vec::with_capacity(per.len());
    // The first failing camera in camera order, as when they ran one after another.
    for (result, own) in per {
        stages.extend(own);
        cameras.push(result?);
    }
    timed(&mut stages, "working volume".into(), || {
        check_working_volume(&mut cameras, prepared, fs, &params.checks)
    })?;
    Ok((cameras, stages))
}

/// The decoded cameras as the merge takes them.
pub fn merge_inputs<'a>(fs: &'a FrameSet, cameras: &'a [CameraResult]) -> Vec<MergeView<'a>> {
    cameras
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
        .collect()
}

/// The merge half of [`process`]: the decoded cameras' points into one cloud.
pub fn merge_cameras(
    fs: &FrameSet,
    cameras: Vec<CameraResult>,
    mut stages: Vec<StageTime>,
    params: &MergeParams,
) -> ScanResult {
    let (cloud, merge) = timed(&mut stages, "merge".into(), || {
        merge_views(&merge_inputs(fs, &cameras), params)
    });
    ScanResult {
        cameras,
        cloud,
        merge,
        stages,
    }
}

/// One job on its way through a [`Chain`]: its sequence number and the job, or the error of the
/// stage that failed it (later stages pass an error on without running).
pub struct Ticket<J> {
    pub seq: u64,
    pub job: anyhow::Result<J>,
}

/// A stage's work on one job.
pub type StageFn<J> = Arc<dyn Fn(J) -> anyhow::Result<J> + Send + Sync>;

struct StageCtl<J> {
    name: &'static str,
    f: StageFn<J>,
    rx: Receiver<Ticket<J>>,
    tx: Sender<Ticket<J>>,
    /// The job each of the stage's workers holds, with the flag that retires that worker.
    busy: Mutex<Vec<(u64, Arc<AtomicBool>)>>,
}

/// Stages on their own threads, joined by bounded channels: job n+1 runs stage k while job n runs
/// stage k+1. Each stage is one worker, so jobs leave in the order they came in; a full channel
/// blocks the stage before it (back-pressure up to whoever submits). A stage's error or panic
/// travels on as data: that job fails, the next proceeds. A job stuck in a stage can be
/// [abandoned](ChainControl::abandon): its worker is retired (it finishes that job, drops the
/// result and exits) and a fresh worker takes the stage's next jobs.
pub struct Chain<J> {
    pub input: Sender<Ticket<J>>,
    pub output: Receiver<Ticket<J>>,
    pub control: ChainControl<J>,
}

/// The handle that abandons stuck jobs.
pub struct ChainControl<J> {
    stages: Vec<Arc<StageCtl<J>>>,
}

impl<J> Clone for ChainControl<J> {
    fn clone(&self) -> Self {
        ChainControl {
            stages: self.stages.clone(),
        }
    }
}

impl<J: Send + 'static> Chain<J> {
    /// Starts one worker per stage; every channel holds `capacity` jobs.
    pub fn new(
        capacity: usize,
        stages: Vec<(&'static str, StageFn<J>)>,
    ) -> std::io::Result<Chain<J>> {
        let (input, mut rx) = crossbeam_channel::bounded(capacity);
        let mut ctls = Vec::with_capacity(stages.len());
        for (name, f) in stages {
            let (tx, next) = crossbeam_channel::bounded(capacity);
            ctls.push(Arc::new(StageCtl {
                name,
                f,
                rx,
                tx,
                busy: Mutex::new(Vec::new()),
            }));
            rx = next;
        }
        for c in &ctls {
            spawn_worker(c.clone())?;
        }
        Ok(Chain {
            input,
            output: rx,
            control: ChainControl { stages: ctls },
        })
    }
}

impl<J: Send + 'static> ChainControl<J> {
    /// Retires the worker that holds job `seq` and starts a replacement on its stage; returns the
    /// stage's name, or None when no worker holds the job (it is between stages, or done).
    pub fn abandon(&self, seq: u64) -> Option<&'static str> {
        for c in &self.stages {
            let busy = c.busy.lock().unwrap_or_else(|e| e.into_inner());
            if let Some((_, retired)) = busy.iter().find(|(s, _)| *s == seq) {
                retired.store(true, Ordering::SeqCst);
                drop(busy);
                if let Err(e) = spawn_worker(c.clone()) {
                    tracing::error!("stage {}: cannot start a replacement worker: {e}", c.name);
                }
                return Some(c.name);
            }
        }
        None
    }
}

fn spawn_worker<J: Send + 'static>(ctl: Arc<StageCtl<J>>) -> std::io::Result<()> {
    std::thread::Builder::new()
        .name(format!("stage-{}", ctl.name))
        .spawn(move || stage_worker(&ctl))
        .map(|_| ())
}

fn stage_worker<J>(ctl: &StageCtl<J>) {
    let retired = Arc::new(AtomicBool::new(false));
    while let Ok(t) = ctl.rx.recv() {
        let lock = || ctl.busy.lock().unwrap_or_else(|e| e.into_inner());
        lock().push((t.seq, retired.clone()));
        let job = match t.job {
            Ok(j) => match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (ctl.f)(j))) {
                Ok(r) => r,
                Err(p) => Err(anyhow::anyhow!(
                    "stage {} panicked: {}",
                    ctl.name,
                    p.downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| p.downcast_ref::<String>().cloned())
                        .unwrap_or_default()
                )),
            },
            Err(e) => Err(e),
        };
        lock().retain(|(s, _)| *s != t.seq);
        if retired.load(Ordering::SeqCst) {
            return; // abandoned: a replacement took the stage over
        }
        if ctl.tx.send(Ticket { seq: t.seq, job }).is_err() {
            return; // nobody reads the results any more
        }
    }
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
    use std::sync::atomic::AtomicUsize;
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

    fn stage(f: impl Fn(u64) -> anyhow::Result<u64> + Send + Sync + 'static) -> StageFn<u64> {
        Arc::new(f)
    }

    /// 200 jobs through three stages of uneven, jittered duration: every job comes out, in
    /// order; the one a stage fails and the one whose stage panics come out as errors naming
    /// their stage, and the jobs after them are untouched.
    #[test]
    fn a_chain_keeps_order_loses_nothing_and_a_failure_fails_only_its_job() {
        let jitter = |j: u64| Duration::from_micros((j * 7919) % 300);
        let chain = Chain::new(
            1,
            vec![
                (
                    "a",
                    stage(move |j| {
                        std::thread::sleep(jitter(j));
                        Ok(j * 10)
                    }),
                ),
                (
                    "b",
                    stage(move |j| {
                        if j == 370 {
                            anyhow::bail!("stage b: job 37 refused");
                        }
                        if j == 1230 {
                            panic!("job 123 broke stage b");
                        }
                        std::thread::sleep(jitter(j + 1));
                        Ok(j + 1)
                    }),
                ),
                (
                    "c",
                    stage(move |j| {
                        std::thread::sleep(jitter(j + 2));
                        Ok(j)
                    }),
                ),
            ],
        )
        .unwrap();
        let input = chain.input.clone();
        let feeder = std::thread::spawn(move || {
            for seq in 0..200u64 {
                input.send(Ticket { seq, job: Ok(seq) }).unwrap();
            }
        });
        let mut seen = Vec::new();
        for _ in 0..200 {
            let t = chain
                .output
                .recv_timeout(Duration::from_secs(30))
                .expect("a result");
            seen.push(t.seq);
            match t.seq {
                37 => assert!(format!("{:#}", t.job.unwrap_err()).contains("job 37 refused")),
                123 => {
                    let e = format!("{:#}", t.job.unwrap_err());
                    assert!(e.contains("stage b panicked: job 123 broke stage b"), "{e}");
                }
                n => assert_eq!(t.job.unwrap(), n * 10 + 1),
            }
        }
        feeder.join().unwrap();
        assert_eq!(seen, (0..200).collect::<Vec<_>>());
    }

    /// A job stuck in a stage is abandoned: its worker is retired and a fresh one serves the
    /// jobs behind it, which come out in order; the stuck job's result, when its stage returns,
    /// is dropped.
    #[test]
    fn an_abandoned_job_does_not_hold_up_the_jobs_behind_it() {
        let (release_tx, release_rx) = bounded::<()>(1);
        let release_rx = Arc::new(Mutex::new(release_rx));
        let chain = Chain::new(
            1,
            vec![(
                "stuck",
                stage(move |j| {
                    if j == 1 {
                        let _ = release_rx.lock().unwrap().recv();
                    }
                    Ok(j)
                }),
            )],
        )
        .unwrap();
        for seq in 0..4u64 {
            chain.input.send(Ticket { seq, job: Ok(seq) }).unwrap();
            if seq == 1 {
                // Wait until job 1 is in the stuck stage, then abandon it.
                let t0 = std::time::Instant::now();
                while chain.control.abandon(1) != Some("stuck") {
                    assert!(
                        t0.elapsed() < Duration::from_secs(10),
                        "job 1 never reached a stage"
                    );
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
        let got: Vec<u64> = (0..3)
            .map(|_| {
                chain
                    .output
                    .recv_timeout(Duration::from_secs(10))
                    .unwrap()
                    .seq
            })
            .collect();
        assert_eq!(got, vec![0, 2, 3]);
        release_tx.send(()).unwrap();
        assert!(
            chain
                .output
                .recv_timeout(Duration::from_millis(300))
                .is_err(),
            "the abandoned job's result came out"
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
