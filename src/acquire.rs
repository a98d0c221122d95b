//! One capture sequence: every pattern of the schedule on the projector, every camera's frame of
//! it, into a [`FrameSet`]. Sees only the projector link and the [`Camera`] trait, so the same
//! code drives real devices and the simulated rig.
//!
//! Two sync modes (`acquire.sync`):
//! - **hardware**: the projector runs the sequence on its own timer and its trigger-out fires the
//!   cameras; every frame is matched to the projector's "pattern exposed" event of the same
//!   pattern by order and timestamp (camera clock vs device clock, offset removed), and a lost,
//!   extra or misplaced frame is detected;
//! - **software**: show pattern k, wait for the acknowledgement and for the "pattern exposed"
//!   event confirming it reached the DMD, wait the settle time, then take each camera's first
//!   frame exposed after that (older, queued frames are stale and dropped).
//!
//! A missing or stale frame, a lost event or a timeout retries the whole sequence up to
//! `acquire.retries` times; then the capture fails with the last error. The projector is blanked
//! and its LED switched off after every attempt, whatever happened.

use crate::algo::phase::PatternSchedule;
use crate::hw::camera::Camera;
use crate::hw::clock::monotonic_us;
use crate::hw::projector::{Event, ProjectorError, ProjectorLink};
use crate::hw::protocol::{Op, validation};
use crate::hw::v4l2::CameraError;
use crate::types::{Frame, FrameSet, RigCalibration};
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// How frames are synchronised with patterns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SyncMode {
    /// The projector's trigger-out fires the cameras.
    #[default]
    Hardware,
    /// The host steps the projector pattern by pattern.
    Software,
}

/// `[acquire]`: timing of the capture sequence.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcquireParams {
    pub sync: SyncMode,
    /// Projector exposure per pattern, µs.
    pub exposure_us: u32,
    /// Pattern period (exposure + gap), µs.
    pub period_us: u32,
    /// LED current while capturing, mA.
    pub led_current_ma: u16,
    /// Software stepping: wait after the pattern is confirmed on the DMD, µs.
    pub settle_us: u64,
    /// Software stepping: longest wait from ShowPattern to its "pattern exposed" event, ms.
    pub switch_timeout_ms: u64,
    /// Longest wait for a camera's frame, ms.
    pub frame_timeout_ms: u64,
    /// Capture attempts after the first when a frame is missing or stale or a device timed out.
    pub retries: u32,
    /// Captures after the first when the decoder measures more motion than
    /// `decode.max_motion_px` allows (the daemon captures the scan again, "hold still").
    pub motion_retries: u32,
}

impl Default for AcquireParams {
    fn default() -> Self {
        AcquireParams {
            sync: SyncMode::Hardware,
            exposure_us: 8000,
            period_us: 16_667,
            led_current_ma: 500,
            settle_us: 1000,
            switch_timeout_ms: 100,
            frame_timeout_ms: 250,
            retries: 2,
            motion_retries: 1,
        }
    }
}

impl AcquireParams {
    fn frame_timeout(&self) -> Duration {
        Duration::from_millis(self.frame_timeout_ms)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AcquireError {
    #[error(transparent)]
    Projector(#[from] ProjectorError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error("projector {device}: the sequence failed validation: {why}")]
    Validation { device: String, why: String },
    #[error(
        "projector {device}: pattern {pattern} was not confirmed exposed within {waited_ms} ms \
         (a late pattern switch or a lost event)"
    )]
    MissingEvent {
        device: String,
        pattern: usize,
        waited_ms: u64,
    },
    #[error("projector {device}: exposed pattern {got} where pattern {want} was due")]
    PatternOrder {
        device: String,
        want: usize,
        got: usize,
    },
    #[error("camera {camera}: dropped frame: {got} of {want} frames of the sequence ({detail})")]
    Dropped {
        camera: String,
        got: usize,
        want: usize,
        detail: String,
    },
    #[error("camera {camera}: stale frame for pattern {pattern}: {why}")]
    Stale {
        camera: String,
        pattern: usize,
        why: String,
    },
    #[error(
        "camera {camera}: frame {got_w}×{got_h} for pattern {pattern}, calibrated at {want_w}×{want_h}"
    )]
    FrameSize {
        camera: String,
        pattern: usize,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
}

impl AcquireError {
    /// Whether another attempt may succeed: lost or stale frames and events and timeouts, not a
    /// device that is gone or refuses the request.
    pub fn retryable(&self) -> bool {
        match self {
            AcquireError::Projector(e) => e.transient(),
            AcquireError::Camera(e) => e.transient(),
            AcquireError::MissingEvent { .. }
            | AcquireError::PatternOrder { .. }
            | AcquireError::Dropped { .. }
            | AcquireError::Stale { .. } => true,
            AcquireError::Validation { .. } | AcquireError::FrameSize { .. } => false,
        }
    }

    /// Whether the devices should be reopened before the next capture (a device vanished or the
    /// link broke).
    pub fn needs_reopen(&self) -> bool {
        match self {
            AcquireError::Projector(ProjectorError::Io { .. }) => true,
            AcquireError::Camera(e) => !e.transient(),
            _ => false,
        }
    }
}

/// A finished capture.
pub struct Capture {
    pub frames: FrameSet,
    /// Attempts it took (1 when nothing was retried).
    pub attempts: u32,
    /// Wall time from the first attempt's start to the last frame, ms.
    pub wall_ms: f64,
}

/// One entry of the projector's pattern table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TablePattern {
    /// Periods across the projector's extent along the encoded axis; 0 is a uniform (white)
    /// pattern.
    pub periods: f64,
    pub shift_rad: f64,
    pub orientation: crate::algo::phase::FringeOrientation,
}

/// The table of a scan: the schedule's patterns in capture order.
pub fn schedule_table(schedule: &PatternSchedule) -> Vec<TablePattern> {
    schedule
        .patterns()
        .iter()
        .map(|p| TablePattern {
            periods: p.periods,
            shift_rad: p.shift_rad,
            orientation: schedule.orientation,
        })
        .collect()
}

/// The table of a target capture (`rollscan ctl calibrate-capture`): white, then the schedule
/// with vertical fringes (projector u), then with horizontal ones (v).
pub fn calibration_table(schedule: &PatternSchedule) -> Vec<TablePattern> {
    use crate::algo::phase::FringeOrientation::{Horizontal, Vertical};
    let mut t = vec![TablePattern {
        periods: 0.0,
        shift_rad: 0.0,
        orientation: Vertical,
    }];
    for o in [Vertical, Horizontal] {
        let mut s = schedule.clone();
        s.orientation = o;
        t.extend(schedule_table(&s));
    }
    t
}

/// Most patterns one table may hold: the count is a byte and the request's payload is bounded.
pub const MAX_TABLE: usize = (crate::hw::protocol::MAX_PAYLOAD - 1) / 10;

/// Loads the pattern table and timing into the projector and validates them (DLPC350-style
/// status bits). Run once after opening the link and after every reopen.
pub fn configure<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    schedule: &PatternSchedule,
    params: &AcquireParams,
) -> Result<(), AcquireError> {
    configure_table(link, &schedule_table(schedule), params)
}

/// [`configure`] with any table (at most [`MAX_TABLE`] patterns).
pub fn configure_table<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    patterns: &[TablePattern],
    params: &AcquireParams,
) -> Result<(), AcquireError> {
    if patterns.is_empty() || patterns.len() > MAX_TABLE {
        return Err(AcquireError::Validation {
            device: link.device().to_string(),
            why: format!(
                "{} patterns: the projector's table holds 1 to {MAX_TABLE}",
                patterns.len()
            ),
        });
    }
    let mut table = vec![patterns.len() as u8];
    for p in patterns {
        table.extend_from_slice(&(p.periods as f32).to_le_bytes());
        table.extend_from_slice(&(p.shift_rad as f32).to_le_bytes());
        let o = match p.orientation {
            crate::algo::phase::FringeOrientation::Vertical => 0u8,
            crate::algo::phase::FringeOrientation::Horizontal => 1,
        };
        table.extend_from_slice(&[o, 8]);
    }
    link.request(Op::DefinePatterns, &table)?;
    let mut timing = params.exposure_us.to_le_bytes().to_vec();
    timing.extend_from_slice(&params.period_us.to_le_bytes());
    link.request(Op::SetTiming, &timing)?;
    link.request(Op::TriggerMode, &[0])?; // the projector's own timer paces the sequence
    let mut out = 0u32.to_le_bytes().to_vec(); // no delay
    out.extend_from_slice(&100u32.to_le_bytes()); // 100 µs pulse
    out.push(0); // active high
    link.request(Op::TriggerOut, &out)?;
    let bits = link.request(Op::Validate, &[])?;
    let bits = bits.first().copied().unwrap_or(0);
    if bits != 0 {
        let names = [
            (validation::BAD_EXPOSURE, "bad exposure"),
            (validation::BAD_PATTERN, "bad pattern"),
            (
                validation::TRIGGER_OVERLAP,
                "trigger overlap (exposure longer than the period)",
            ),
            (validation::GAP_TOO_SHORT, "gap between exposures too short"),
        ];
        let why: Vec<&str> = names
            .iter()
            .filter(|(b, _)| bits & b != 0)
            .map(|(_, n)| *n)
            .collect();
        return Err(AcquireError::Validation {
            device: link.device().to_string(),
            why: format!(
                "{} (acquire.exposure_us = {}, acquire.period_us = {})",
                why.join(", "),
                params.exposure_us,
                params.period_us
            ),
        });
    }
    Ok(())
}

/// Captures every pattern of `schedule` with every camera, retrying a failed attempt up to
/// `params.retries` times when the failure is [`AcquireError::retryable`].
pub fn acquire<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    schedule: &PatternSchedule,
    calibration: &RigCalibration,
    params: &AcquireParams,
) -> Result<Capture, AcquireError> {
    acquire_counted(link, cameras, schedule, calibration, params).map_err(|(e, _)| e)
}

/// [`acquire`], with the number of attempts made when it fails.
pub fn acquire_counted<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    schedule: &PatternSchedule,
    calibration: &RigCalibration,
    params: &AcquireParams,
) -> Result<Capture, (AcquireError, u32)> {
    let (frames, attempts, wall_ms) =
        acquire_frames(link, cameras, schedule.frame_count(), calibration, params)?;
    Ok(Capture {
        frames: FrameSet {
            calibration: calibration.clone(),
            schedule: schedule.clone(),
            frames,
        },
        attempts,
        wall_ms,
    })
}

/// Per camera its frames, the attempts made, and the wall time in ms.
pub type RawCapture = (Vec<Vec<Frame>>, u32, f64);

/// Runs the loaded table's first `n` patterns with every camera (with the retries of
/// `params`): per camera its `n` frames, the attempts made, and the wall time in ms.
pub fn acquire_frames<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    n: usize,
    calibration: &RigCalibration,
    params: &AcquireParams,
) -> Result<RawCapture, (AcquireError, u32)> {
    let t0 = Instant::now();
    let mut attempt = 0;
    loop {
        attempt += 1;
        let result = match params.sync {
            SyncMode::Hardware => triggered(link, cameras, n, params),
            SyncMode::Software => stepped(link, cameras, n, params),
        }
        .and_then(|frames| check_sizes(frames, cameras, calibration));
        // Blank and darken whatever happened; a failure here is reported only if the capture
        // itself worked.
        let t_safe = Instant::now();
        let safe = link.make_safe();
        tracing::debug!(
            "attempt {attempt}: {:.0} ms, blanking {:.1} ms",
            t0.elapsed().as_secs_f64() * 1e3,
            t_safe.elapsed().as_secs_f64() * 1e3
        );
        for c in cameras.iter_mut() {
            c.stop();
        }
        match result {
            Ok(frames) => {
                safe.map_err(|e| (e.into(), attempt))?;
                return Ok((frames, attempt, t0.elapsed().as_secs_f64() * 1e3));
            }
            Err(e) if e.retryable() && attempt <= params.retries => {
                tracing::warn!(
                    "capture attempt {attempt} of {} failed: {e}; retrying",
                    params.retries + 1
                );
            }
            Err(e) => return Err((e, attempt)),
        }
    }
}

fn check_sizes(
    frames: Vec<Vec<Frame>>,
    cameras: &[Box<dyn Camera>],
    calibration: &RigCalibration,
) -> Result<Vec<Vec<Frame>>, AcquireError> {
    for (ci, (fr, cam)) in frames.iter().zip(cameras).enumerate() {
        let model = &calibration.cameras[ci].model;
        if let Some((k, f)) = fr
            .iter()
            .enumerate()
            .find(|(_, f)| (f.width, f.height) != (model.width, model.height))
        {
            return Err(AcquireError::FrameSize {
                camera: cam.id(),
                pattern: k,
                got_w: f.width,
                got_h: f.height,
                want_w: model.width,
                want_h: model.height,
            });
        }
    }
    Ok(frames)
}

/// Runs `f` on every camera at once, one thread each (each camera's buffer queue is drained as
/// it fills, and simulated cameras render in parallel); results in camera order.
fn on_each_camera<T: Send>(
    cameras: &mut [Box<dyn Camera>],
    f: impl Fn(&mut dyn Camera) -> T + Sync,
) -> Vec<T> {
    std::thread::scope(|s| {
        let handles: Vec<_> = cameras
            .iter_mut()
            .map(|c| {
                let f = &f;
                s.spawn(move || f(c.as_mut()))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a camera thread panicked"))
            .collect()
    })
}

/// Events that are not pattern confirmations (finger present) are kept for the caller.
fn drop_stale_exposures<P: Read + Write>(link: &mut ProjectorLink<P>) {
    link.events
        .retain(|e| !matches!(e, Event::PatternExposed { .. }));
}

/// Waits for the next "pattern exposed" event, keeping other events queued; returns (index,
/// device timestamp).
fn next_exposed<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    deadline: Instant,
) -> Result<Option<(usize, u64)>, AcquireError> {
    let mut kept = Vec::new();
    let found = loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match link.next_event(left)? {
            Some(Event::PatternExposed {
                index,
                timestamp_us,
            }) => break Some((index as usize, timestamp_us)),
            Some(other) => kept.push(other),
            None if left.is_zero() => break None,
            None => {}
        }
    };
    for e in kept.into_iter().rev() {
        link.events.push_front(e);
    }
    Ok(found)
}

fn led_on<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    params: &AcquireParams,
) -> Result<(), ProjectorError> {
    let [lo, hi] = params.led_current_ma.to_le_bytes();
    link.request(Op::Led, &[lo, hi, 1]).map(|_| ())
}

/// Hardware-triggered sequence: start it, collect the events, drain the cameras, match.
fn triggered<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    n: usize,
    params: &AcquireParams,
) -> Result<Vec<Vec<Frame>>, AcquireError> {
    for c in cameras.iter_mut() {
        c.set_triggered(true)?;
        c.start()?;
    }
    drop_stale_exposures(link);
    led_on(link, params)?;
    let started_us = monotonic_us();
    link.request(Op::Start, &[])?;
    let sequence = Duration::from_micros(params.period_us as u64 * n as u64);
    let frame_timeout = params.frame_timeout();
    let first_timeout = sequence + frame_timeout;
    let period = Duration::from_micros(params.period_us as u64);
    // Collect the events here while the cameras are drained on their threads.
    let (events, grabbed) = std::thread::scope(|s| {
        let cams = s.spawn(|| {
            on_each_camera(cameras, |cam| {
                let mut frames = Vec::with_capacity(n);
                while frames.len() < n {
                    let t = if frames.is_empty() {
                        first_timeout
                    } else {
                        period + frame_timeout
                    };
                    match cam.grab(t) {
                        Ok(f) if f.timestamp_us < started_us => {} // exposed before the sequence
                        Ok(f) => frames.push(f),
                        Err(e) => return (frames, Some(e)),
                    }
                }
                (frames, None)
            })
        });
        let deadline = Instant::now() + sequence + frame_timeout;
        let mut events = Vec::with_capacity(n);
        let mut failure = None;
        while events.len() < n {
            match next_exposed(link, deadline) {
                Ok(Some((index, ts))) if index == events.len() => events.push(ts),
                Ok(Some((index, _))) => {
                    failure = Some(AcquireError::PatternOrder {
                        device: link.device().to_string(),
                        want: events.len(),
                        got: index,
                    });
                    break;
                }
                Ok(None) => {
                    failure = Some(AcquireError::MissingEvent {
                        device: link.device().to_string(),
                        pattern: events.len(),
                        waited_ms: (sequence + frame_timeout).as_millis() as u64,
                    });
                    break;
                }
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            }
        }
        (
            failure.map_or(Ok(events), Err),
            cams.join().expect("the camera threads panicked"),
        )
    });
    tracing::debug!(
        "sequence of {n}: events and frames in {:.0} ms after Start",
        (monotonic_us() - started_us) as f64 / 1e3
    );
    let events = events?;
    let mut out = Vec::with_capacity(cameras.len());
    for ((frames, err), cam) in grabbed.into_iter().zip(cameras.iter()) {
        out.push(match_frames(&cam.id(), frames, err, &events, params)?);
    }
    Ok(out)
}

/// Checks one camera's frames against the sequence's events: one frame per event, consecutive
/// sequence numbers, and each frame's timestamp where its event says (within half a period,
/// after removing the offset between the camera's and the projector's clocks).
fn match_frames(
    camera: &str,
    frames: Vec<Frame>,
    err: Option<CameraError>,
    events: &[u64],
    params: &AcquireParams,
) -> Result<Vec<Frame>, AcquireError> {
    let n = events.len();
    let gap = frames
        .windows(2)
        .position(|w| w[1].sequence != w[0].sequence + 1);
    if frames.len() < n || gap.is_some() {
        let detail = match gap {
            Some(j) => format!(
                "sequence {} follows {}, at pattern {}",
                frames[j + 1].sequence,
                frames[j].sequence,
                j + 1
            ),
            None => match &err {
                Some(CameraError::Timeout { timeout_ms, .. }) => {
                    format!(
                        "no frame within {timeout_ms} ms after frame {}",
                        frames.len()
                    )
                }
                Some(e) => e.to_string(),
                None => "the sequence ended early".into(),
            },
        };
        if frames.is_empty()
            && let Some(e) = err
        {
            return Err(e.into()); // nothing at all: the camera's own error says it best
        }
        return Err(AcquireError::Dropped {
            camera: camera.to_string(),
            got: frames.len(),
            want: n,
            detail,
        });
    }
    let mut offsets: Vec<i64> = frames
        .iter()
        .zip(events)
        .map(|(f, &e)| f.timestamp_us as i64 - e as i64)
        .collect();
    let mut sorted = offsets.clone();
    sorted.sort_unstable();
    let offset = sorted[n / 2];
    let tolerance = params.period_us as i64 / 2;
    for (k, o) in offsets.iter_mut().enumerate() {
        let off = *o - offset;
        if off.abs() > tolerance {
            return Err(AcquireError::Stale {
                camera: camera.to_string(),
                pattern: k,
                why: format!(
                    "exposed {:.1} ms from its trigger (tolerance {:.1} ms)",
                    off as f64 / 1e3,
                    tolerance as f64 / 1e3
                ),
            });
        }
    }
    Ok(frames)
}

/// Software stepping, pattern by pattern.
fn stepped<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    n: usize,
    params: &AcquireParams,
) -> Result<Vec<Vec<Frame>>, AcquireError> {
    for c in cameras.iter_mut() {
        c.set_triggered(false)?;
        c.start()?;
    }
    led_on(link, params)?;
    let mut frames: Vec<Vec<Frame>> = vec![Vec::with_capacity(n); cameras.len()];
    let switch_timeout = Duration::from_millis(params.switch_timeout_ms);
    for k in 0..n {
        drop_stale_exposures(link);
        link.request(Op::ShowPattern, &[k as u8])?;
        let deadline = Instant::now() + switch_timeout;
        loop {
            match next_exposed(link, deadline)? {
                Some((index, _)) if index == k => break,
                Some(_) => continue, // a confirmation of an earlier pattern, arriving late
                None => {
                    return Err(AcquireError::MissingEvent {
                        device: link.device().to_string(),
                        pattern: k,
                        waited_ms: params.switch_timeout_ms,
                    });
                }
            }
        }
        std::thread::sleep(Duration::from_micros(params.settle_us));
        // The pattern was on the DMD when its event arrived; a frame must start after that plus
        // the settle time.
        let not_before = monotonic_us();
        let timeout = params.frame_timeout();
        let got = on_each_camera(cameras, |cam| {
            let deadline = Instant::now() + timeout;
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                let f = cam.grab(left)?;
                if f.timestamp_us >= not_before {
                    return Ok(f);
                }
                tracing::debug!(
                    "camera {}: dropping a frame exposed before pattern {k} settled",
                    cam.id()
                );
                if left.is_zero() {
                    return Err(AcquireError::Stale {
                        camera: cam.id(),
                        pattern: k,
                        why: format!(
                            "no frame exposed after the pattern settled within {} ms",
                            params.frame_timeout_ms
                        ),
                    });
                }
            }
        });
        for (ci, r) in got.into_iter().enumerate() {
            frames[ci].push(r?);
        }
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::sim::SimRig;
    use crate::hw::sim::camera::SimCamera;
    use crate::hw::sim::projector::{CameraFaults, Faults, SimProjectorDevice};
    use serialport::{SerialPort, TTYPort};
    use std::sync::Arc;

    fn params(sync: SyncMode) -> AcquireParams {
        AcquireParams {
            sync,
            settle_us: 200,
            frame_timeout_ms: 300,
            retries: 0,
            ..AcquireParams::default()
        }
    }

    struct Bench {
        rig: Arc<SimRig>,
        device: SimProjectorDevice,
        link: ProjectorLink<TTYPort>,
        cams: Vec<Box<dyn Camera>>,
    }

    /// The small simulated rig, its projector device on a pseudo-terminal, the real driver on
    /// the other end, configured.
    fn bench(faults: Faults, p: &AcquireParams) -> Bench {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/small-rig.toml");
        let cfg = crate::config::Config::load(Some(&path)).unwrap();
        let rig = Arc::new(SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap());
        let (mut host, dev_port) = TTYPort::pair().unwrap();
        host.set_timeout(Duration::from_millis(5)).unwrap();
        let device = SimProjectorDevice::spawn(dev_port, faults);
        let (mut link, _) =
            ProjectorLink::open(host, "projector-A", Duration::from_millis(1500), 2).unwrap();
        configure(&mut link, &rig.schedule, p).unwrap();
        let cams = (0..rig.casts.len())
            .map(|i| {
                Box::new(SimCamera::open(rig.clone(), i, device.shared()).unwrap())
                    as Box<dyn Camera>
            })
            .collect();
        Bench {
            rig,
            device,
            link,
            cams,
        }
    }

    fn run(b: &mut Bench, p: &AcquireParams) -> Result<Capture, AcquireError> {
        acquire(
            &mut b.link,
            &mut b.cams,
            &b.rig.schedule.clone(),
            &b.rig.calibration.clone(),
            p,
        )
    }

    fn same_pixels(a: &FrameSet, b: &FrameSet) -> bool {
        a.frames.len() == b.frames.len()
            && a.frames.iter().zip(&b.frames).all(|(x, y)| {
                x.len() == y.len() && x.iter().zip(y).all(|(f, g)| f.pixels == g.pixels)
            })
    }

    /// Hardware in the loop, both sync modes: the real driver over a real pseudo-terminal runs
    /// the simulated projector, the simulated cameras expose what it shows, and the capture has
    /// the pixels of the simulator's direct capture; the projector ends blanked and dark.
    #[test]
    fn both_sync_modes_capture_the_direct_frames_over_a_pty() {
        for sync in [SyncMode::Hardware, SyncMode::Software] {
            let p = params(sync);
            let mut b = bench(Faults::default(), &p);
            let c0 = run(&mut b, &p).unwrap();
            assert!(
                same_pixels(&c0.frames, &b.rig.capture(0)),
                "{sync:?}: the capture differs from the direct one"
            );
            assert_eq!(c0.attempts, 1);
            let s = b.device.state();
            assert!(s.blanked && s.shown.is_none() && !s.led_on, "{s:?}");
            // A second sequence is the simulator's capture 1, with consecutive sequence numbers.
            let c1 = run(&mut b, &p).unwrap();
            assert!(same_pixels(&c1.frames, &b.rig.capture(1)), "{sync:?}");
            let seq: Vec<u64> = c1.frames.frames[0].iter().map(|f| f.sequence).collect();
            assert!(seq.windows(2).all(|w| w[1] == w[0] + 1), "{seq:?}");
        }
    }

    #[test]
    fn a_dropped_frame_is_detected_and_retried() {
        let p = params(SyncMode::Hardware);
        let mut faults = Faults::default();
        faults.cameras.insert(
            1,
            CameraFaults {
                drop_frames: 1,
                ..Default::default()
            },
        );
        let mut b = bench(faults.clone(), &p);
        let e = run(&mut b, &p).err().expect("a dropped frame must fail");
        let cam = b.rig.calibration.cameras[1].id.clone();
        assert!(
            matches!(&e, AcquireError::Dropped { camera, .. } if *camera == cam),
            "{e}"
        );
        // With a retry the next attempt is whole.
        let p = AcquireParams { retries: 1, ..p };
        let mut b = bench(faults, &p);
        let c = run(&mut b, &p).unwrap();
        assert_eq!(c.attempts, 2);
        assert!(same_pixels(&c.frames, &b.rig.capture(1)));
    }

    #[test]
    fn a_late_pattern_switch_is_waited_for_or_fails_naming_the_projector() {
        let p = params(SyncMode::Software);
        // Later than the settle time but within the switch timeout: the capture waits for the
        // confirmation and still sees the right patterns.
        let mut b = bench(
            Faults {
                late_switch_us: 20_000,
                ..Faults::default()
            },
            &p,
        );
        let c = run(&mut b, &p).unwrap();
        assert!(same_pixels(&c.frames, &b.rig.capture(0)));
        // Later than the switch timeout: a clear failure.
        b.device.shared().faults().late_switch_us = 400_000;
        let e = run(&mut b, &p).err().unwrap();
        assert!(
            matches!(e, AcquireError::MissingEvent { pattern: 0, .. })
                && e.to_string().contains("projector-A"),
            "{e}"
        );
        assert!(e.retryable());
        assert!(b.device.state().blanked);
    }

    #[test]
    fn a_projector_error_fails_the_capture_and_still_blanks() {
        let p = params(SyncMode::Software);
        let mut b = bench(
            Faults {
                error_on: Some(Op::ShowPattern),
                ..Faults::default()
            },
            &p,
        );
        let e = run(&mut b, &p).err().unwrap();
        assert!(
            e.to_string().contains("projector-A") && e.to_string().contains("ShowPattern"),
            "{e}"
        );
        assert!(!e.retryable());
        let s = b.device.state();
        assert!(s.blanked && !s.led_on);
    }

    #[test]
    fn impossible_timing_fails_validation_naming_the_keys() {
        let p = AcquireParams {
            exposure_us: 20_000,
            ..params(SyncMode::Hardware)
        };
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/small-rig.toml");
        let cfg = crate::config::Config::load(Some(&path)).unwrap();
        let (mut host, dev_port) = TTYPort::pair().unwrap();
        host.set_timeout(Duration::from_millis(5)).unwrap();
        let _device = SimProjectorDevice::spawn(dev_port, Faults::default());
        let (mut link, _) =
            ProjectorLink::open(host, "pty", Duration::from_millis(1500), 2).unwrap();
        let e = configure(&mut link, &cfg.file.patterns, &p).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("trigger overlap") && s.contains("acquire.exposure_us = 20000"),
            "{s}"
        );
    }

    /// A camera whose queue holds a frame exposed before the pattern settled: software stepping
    /// drops it and takes the next.
    #[test]
    fn software_stepping_drops_frames_exposed_before_the_switch() {
        struct Queued {
            inner: Box<dyn Camera>,
            stale: Option<Frame>,
        }
        impl Camera for Queued {
            fn id(&self) -> String {
                self.inner.id()
            }
            fn set_triggered(&mut self, on: bool) -> Result<(), CameraError> {
                self.inner.set_triggered(on)
            }
            fn start(&mut self) -> Result<(), CameraError> {
                self.inner.start()
            }
            fn grab(&mut self, t: Duration) -> Result<Frame, CameraError> {
                match self.stale.take() {
                    Some(f) => Ok(f),
                    None => self.inner.grab(t),
                }
            }
            fn stop(&mut self) {
                self.inner.stop()
            }
        }
        let p = params(SyncMode::Software);
        let mut b = bench(Faults::default(), &p);
        let mut old = b.rig.render(0, None, 0, 0);
        old.timestamp_us = monotonic_us();
        let inner = b.cams.remove(0);
        b.cams.insert(
            0,
            Box::new(Queued {
                inner,
                stale: Some(old),
            }),
        );
        let c = run(&mut b, &p).unwrap();
        assert!(same_pixels(&c.frames, &b.rig.capture(0)));
    }
}
