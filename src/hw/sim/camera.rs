//! A simulated camera behind the [`Camera`] trait. Free-running, each grab exposes what the
//! simulated projector shows at that moment; triggered, each grab waits for the projector's next
//! trigger-out pulse and exposes the pattern of that pulse. Frames
//! carry the host's monotonic timestamp and the camera's own sequence number, as V4L2 frames do,
//! (triggered exposures start `sim.devices.trigger_latency_us` after the pulse),
//! and the camera's injected faults (lost frames, silence, disappearance) act as a driver's would.

use super::SimRig;
use super::projector::{CameraFaults, SimShared};
use crate::hw::camera::Camera;
use crate::hw::clock::monotonic_us;
use crate::hw::v4l2::CameraError;
use crate::types::Frame;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub struct SimCamera {
    rig: Arc<SimRig>,
    index: usize,
    shared: Arc<SimShared>,
    streaming: bool,
    triggered: bool,
    sequence: u64,
    /// Absolute number of the next trigger pulse to expose.
    next_trigger: u64,
    /// Capture count keying the noise: advances each time pattern 0 is exposed after another,
    /// so the n-th capture sequence has exactly the noise of `SimRig::capture(n)`.
    scan: Option<u64>,
    last: Option<u8>,
}

impl SimCamera {
    /// Opens camera `index` of the rig; fails as a vanished device would while it is "gone".
    pub fn open(
        rig: Arc<SimRig>,
        index: usize,
        shared: Arc<SimShared>,
    ) -> Result<SimCamera, CameraError> {
        let cam = SimCamera {
            rig,
            index,
            shared,
            streaming: false,
            triggered: false,
            sequence: 0,
            next_trigger: 0,
            scan: None,
            last: None,
        };
        if cam.faults().gone {
            return Err(CameraError::Open {
                device: cam.id().into(),
                source: std::io::Error::from_raw_os_error(libc::ENODEV),
            });
        }
        Ok(cam)
    }

    fn faults(&self) -> CameraFaults {
        self.shared
            .faults()
            .cameras
            .get(&self.index)
            .cloned()
            .unwrap_or_default()
    }

    /// Advances the capture count as pattern `shown` is exposed (whether or not the frame is
    /// then lost), so every camera keys the same capture's noise.
    fn advance(&mut self, shown: Option<u8>) {
        if shown == Some(0) && self.last != Some(0) {
            self.scan = Some(self.scan.map_or(0, |s| s + 1));
        }
        self.last = shown;
    }

    /// Renders pattern `shown` as the camera's next frame.
    fn expose(&mut self, shown: Option<u8>, timestamp_us: u64) -> Frame {
        self.advance(shown);
        let scan = self.scan.unwrap_or(0);
        let mut f = self
            .rig
            .render(self.index, shown.map(|k| k as usize), scan, self.sequence);
        f.timestamp_us = timestamp_us;
        self.sequence += 1;
        f
    }

    fn timeout(&self, timeout: Duration) -> CameraError {
        CameraError::Timeout {
            device: self.id().into(),
            timeout_ms: timeout.as_millis() as u64,
        }
    }

    /// Whether the frame now due is lost, as the faults ask.
    fn lose_frame(&self) -> bool {
        let mut f = self.shared.faults();
        match f.cameras.get_mut(&self.index) {
            Some(c) if c.drop_frames > 0 => {
                c.drop_frames -= 1;
                true
            }
            Some(c) if c.drop_every > 0 => (self.sequence + 1) % c.drop_every as u64 == 0,
            _ => false,
        }
    }
}

impl Camera for SimCamera {
    fn id(&self) -> String {
        self.rig.calibration.cameras[self.index].id.clone()
    }

    fn set_triggered(&mut self, on: bool) -> Result<(), CameraError> {
        self.triggered = on;
        Ok(())
    }

    fn start(&mut self) -> Result<(), CameraError> {
        self.streaming = true;
        // Pulses fired before streaming started expose nothing.
        self.next_trigger = self.shared.state().triggers_total;
        Ok(())
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        if !self.streaming {
            return Err(CameraError::Ioctl {
                device: self.id().into(),
                what: "VIDIOC_DQBUF",
                source: std::io::Error::other("the camera is not streaming (call start first)"),
            });
        }
        let deadline = Instant::now() + timeout;
        loop {
            let faults = self.faults();
            if faults.gone {
                return Err(CameraError::Ioctl {
                    device: self.id().into(),
                    what: "VIDIOC_DQBUF",
                    source: std::io::Error::from_raw_os_error(libc::ENODEV),
                });
            }
            if faults.timeout {
                std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
                return Err(self.timeout(timeout));
            }
            if !self.triggered {
                let shown = self.shared.state().shown;
                let ts = monotonic_us();
                if self.lose_frame() {
                    self.advance(shown);
                    self.sequence += 1;
                    continue;
                }
                return Ok(self.expose(shown, ts));
            }
            // Triggered: wait for the next pulse.
            let pulse = {
                let mut s = self.shared.state();
                loop {
                    if s.triggers_total > self.next_trigger {
                        break;
                    }
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        drop(s);
                        return Err(self.timeout(timeout));
                    }
                    s = self
                        .shared
                        .trigger
                        .wait_timeout(s, left)
                        .unwrap_or_else(|e| e.into_inner())
                        .0;
                }
                let first = s.triggers_total - s.triggers.len() as u64;
                // Pulses that fell out of the log were missed, as an overrun driver misses them.
                self.next_trigger = self.next_trigger.max(first);
                let p = s.trigger(self.next_trigger);
                self.next_trigger += 1;
                p
            };
            let Some(pulse) = pulse else { continue };
            if self.lose_frame() {
                self.advance(Some(pulse.index));
                self.sequence += 1;
                continue;
            }
            let latency = self.rig.params.devices.trigger_latency_us;
            return Ok(self.expose(Some(pulse.index), pulse.host_us + latency));
        }
    }

    fn stop(&mut self) {
        self.streaming = false;
    }
}
