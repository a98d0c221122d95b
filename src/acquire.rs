//! One capture sequence: every pattern of the schedule on the projector, every camera's frame of
//! it, into a [`FrameSet`]. Sees only the projector link and the [`Camera`] trait, so the same
//! code drives real devices and the simulated rig.
//!
//! Software stepping (this module's mode so far): show pattern k, wait for the acknowledgement and
//! the settle time, take each camera's next frame, check every frame is there and the right size;
//! blank the projector at the end and on every error. Hardware-triggered sequencing (frames
//! matched to "pattern exposed" events) is issue 4's next step.

use crate::algo::phase::PatternSchedule;
use crate::hw::camera::Camera;
use crate::hw::projector::{ProjectorError, ProjectorLink};
use crate::hw::protocol::Op;
use crate::hw::v4l2::CameraError;
use crate::types::{FrameSet, RigCalibration};
use std::io::{Read, Write};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum AcquireError {
    #[error(transparent)]
    Projector(#[from] ProjectorError),
    #[error(transparent)]
    Camera(#[from] CameraError),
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

/// Timing of software stepping.
#[derive(Clone, Copy, Debug)]
pub struct StepTiming {
    /// Wait after the projector acknowledges a pattern before grabbing.
    pub settle: Duration,
    /// Longest wait for each frame.
    pub frame_timeout: Duration,
}

/// Captures every pattern of `schedule` with every camera by software stepping.
pub fn acquire_stepped<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    schedule: &PatternSchedule,
    calibration: &RigCalibration,
    timing: &StepTiming,
) -> Result<FrameSet, AcquireError> {
    let result = step(link, cameras, schedule, calibration, timing);
    // Blank whatever happened; a failure here is reported only if the capture itself worked.
    let safe = link.request(Op::Blank, &[]);
    for c in cameras.iter_mut() {
        c.stop();
    }
    let fs = result?;
    safe?;
    Ok(fs)
}

fn step<P: Read + Write>(
    link: &mut ProjectorLink<P>,
    cameras: &mut [Box<dyn Camera>],
    schedule: &PatternSchedule,
    calibration: &RigCalibration,
    timing: &StepTiming,
) -> Result<FrameSet, AcquireError> {
    for c in cameras.iter_mut() {
        c.start()?;
    }
    let n = schedule.frame_count();
    let mut frames: Vec<Vec<crate::types::Frame>> = vec![Vec::with_capacity(n); cameras.len()];
    for k in 0..n {
        link.request(Op::ShowPattern, &[k as u8])?;
        std::thread::sleep(timing.settle);
        for (ci, cam) in cameras.iter_mut().enumerate() {
            let f = cam.grab(timing.frame_timeout)?;
            let model = &calibration.cameras[ci].model;
            if (f.width, f.height) != (model.width, model.height) {
                return Err(AcquireError::FrameSize {
                    camera: cam.id(),
                    pattern: k,
                    got_w: f.width,
                    got_h: f.height,
                    want_w: model.width,
                    want_h: model.height,
                });
            }
            frames[ci].push(f);
        }
    }
    Ok(FrameSet {
        calibration: calibration.clone(),
        schedule: schedule.clone(),
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::sim::SimRig;
    use crate::hw::sim::camera::SimCamera;
    use crate::hw::sim::projector::{Faults, SimProjectorDevice};
    use serialport::{SerialPort, TTYPort};
    use std::sync::Arc;

    const TIMING: StepTiming = StepTiming {
        settle: Duration::from_millis(1),
        frame_timeout: Duration::from_millis(100),
    };

    /// The small simulated rig and a pseudo-terminal pair (host end with a short read timeout).
    fn small_rig_and_pty() -> (Arc<SimRig>, TTYPort, TTYPort) {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/small-rig.toml");
        let cfg = crate::config::Config::load(Some(&path)).unwrap();
        let rig = Arc::new(SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap());
        let (mut host, dev_port) = TTYPort::pair().unwrap();
        host.set_timeout(Duration::from_millis(5)).unwrap();
        (rig, host, dev_port)
    }

    /// Hardware in the loop: the real driver over a real pseudo-terminal steps the simulated
    /// projector, the simulated cameras render what it shows, and the capture equals the
    /// simulator's direct one bit for bit; the projector ends blanked.
    #[test]
    fn stepped_capture_over_a_pty_equals_the_direct_capture() {
        let (rig, host, dev_port) = small_rig_and_pty();
        let device = SimProjectorDevice::spawn(dev_port, Faults::default());
        let (mut link, _) =
            ProjectorLink::open(host, "pty", Duration::from_millis(1500), 2).unwrap();
        let mut payload = vec![rig.pattern_count() as u8];
        for p in rig.schedule.patterns() {
            payload.extend_from_slice(&(p.periods as f32).to_le_bytes());
            payload.extend_from_slice(&(p.shift_rad as f32).to_le_bytes());
            payload.extend_from_slice(&[0, 8]);
        }
        link.request(Op::DefinePatterns, &payload).unwrap();
        let mut cams: Vec<Box<dyn Camera>> = (0..rig.casts.len())
            .map(|i| Box::new(SimCamera::new(rig.clone(), i, device.shared())) as Box<dyn Camera>)
            .collect();
        let fs = acquire_stepped(
            &mut link,
            &mut cams,
            &rig.schedule,
            &rig.calibration,
            &TIMING,
        )
        .unwrap();
        assert!(
            fs == rig.capture(0),
            "the stepped capture differs from the direct one"
        );
        let s = device.state();
        assert!(s.blanked && s.shown.is_none(), "{s:?}");
        // A second sequence is the simulator's capture 1.
        let fs1 = acquire_stepped(
            &mut link,
            &mut cams,
            &rig.schedule,
            &rig.calibration,
            &TIMING,
        )
        .unwrap();
        assert!(fs1 == rig.capture(1));
    }

    #[test]
    fn a_projector_error_fails_the_capture_and_still_blanks() {
        let (rig, host, dev_port) = small_rig_and_pty();
        let device = SimProjectorDevice::spawn(
            dev_port,
            Faults {
                error_on: Some(Op::ShowPattern),
                ..Faults::default()
            },
        );
        let (mut link, _) =
            ProjectorLink::open(host, "projector-A", Duration::from_millis(1500), 2).unwrap();
        let mut cams: Vec<Box<dyn Camera>> =
            vec![Box::new(SimCamera::new(rig.clone(), 0, device.shared()))];
        let e = acquire_stepped(
            &mut link,
            &mut cams,
            &rig.schedule,
            &rig.calibration,
            &TIMING,
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("projector-A") && e.to_string().contains("ShowPattern"),
            "{e}"
        );
        assert!(device.state().blanked);
    }
}
