//! The camera interface acquisition sees: V4L2 devices and simulated cameras alike.

use super::v4l2::{CameraError, V4l2Camera};
use crate::types::Frame;
use std::time::Duration;

/// A streaming grayscale camera.
pub trait Camera {
    /// The device name used in messages and files.
    fn id(&self) -> String;
    fn start(&mut self) -> Result<(), CameraError>;
    /// The next frame exposed after the call, within `timeout`.
    fn grab(&mut self, timeout: Duration) -> Result<Frame, CameraError>;
    fn stop(&mut self);
}

impl Camera for V4l2Camera {
    fn id(&self) -> String {
        self.path().display().to_string()
    }
    fn start(&mut self) -> Result<(), CameraError> {
        V4l2Camera::start(self, 4)
    }
    fn grab(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        V4l2Camera::grab(self, timeout)
    }
    fn stop(&mut self) {
        V4l2Camera::stop(self)
    }
}
