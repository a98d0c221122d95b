//! The camera interface acquisition sees: V4L2 devices and simulated cameras alike.

use super::v4l2::{CameraError, V4l2Camera};
use crate::types::Frame;
use std::time::Duration;

/// A streaming grayscale camera. `Send` so each camera can be drained on its own thread.
pub trait Camera: Send {
    /// The device name used in messages and files.
    fn id(&self) -> String;
    /// Free-running (false) or exposing one frame per hardware trigger pulse (true).
    fn set_triggered(&mut self, on: bool) -> Result<(), CameraError>;
    fn start(&mut self) -> Result<(), CameraError>;
    /// The next frame, within `timeout`: free-running, the next one exposed; triggered, the one
    /// exposed on the next pulse.
    fn grab(&mut self, timeout: Duration) -> Result<Frame, CameraError>;
    fn stop(&mut self);
}

impl Camera for V4l2Camera {
    fn id(&self) -> String {
        self.path().display().to_string()
    }
    fn set_triggered(&mut self, on: bool) -> Result<(), CameraError> {
        V4l2Camera::set_triggered(self, on)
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
