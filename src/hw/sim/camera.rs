//! A simulated camera behind the [`Camera`] trait: it renders what the simulated projector device
//! shows at the moment of each grab, with the rig's sensor noise, timestamps and sequence numbers.

use super::SimRig;
use super::projector::DeviceState;
use crate::hw::camera::Camera;
use crate::hw::v4l2::CameraError;
use crate::types::Frame;
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub struct SimCamera {
    rig: Arc<SimRig>,
    index: usize,
    projector: Arc<Mutex<DeviceState>>,
    streaming: bool,
    sequence: u64,
    /// Capture count keying the noise: advances each time pattern 0 is grabbed after another,
    /// so the n-th capture sequence has exactly the noise of `SimRig::capture(n)`.
    scan: Option<u64>,
    last: Option<u8>,
}

impl SimCamera {
    pub fn new(rig: Arc<SimRig>, index: usize, projector: Arc<Mutex<DeviceState>>) -> SimCamera {
        SimCamera {
            rig,
            index,
            projector,
            streaming: false,
            sequence: 0,
            scan: None,
            last: None,
        }
    }
}

impl Camera for SimCamera {
    fn id(&self) -> String {
        self.rig.calibration.cameras[self.index].id.clone()
    }

    fn start(&mut self) -> Result<(), CameraError> {
        self.streaming = true;
        Ok(())
    }

    fn grab(&mut self, _timeout: Duration) -> Result<Frame, CameraError> {
        if !self.streaming {
            return Err(CameraError::Ioctl {
                device: self.id().into(),
                what: "grab",
                source: std::io::Error::other("the camera is not streaming (call start first)"),
            });
        }
        let shown = self.projector.lock().map(|s| s.shown).unwrap_or(None);
        if shown == Some(0) && self.last != Some(0) {
            self.scan = Some(self.scan.map_or(0, |s| s + 1));
        }
        self.last = shown;
        let scan = self.scan.unwrap_or(0);
        let n = self.rig.pattern_count() as u64;
        // Sequence numbers as the direct capture numbers them, for bit-identical frames.
        let sequence = match shown {
            Some(k) => scan * n + k as u64,
            None => self.sequence,
        };
        self.sequence = sequence + 1;
        Ok(self
            .rig
            .render(self.index, shown.map(|k| k as usize), scan, sequence))
    }

    fn stop(&mut self) {
        self.streaming = false;
    }
}
