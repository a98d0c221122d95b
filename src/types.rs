//! Plain data shared between the hardware edge, the algorithms and the outputs.

use crate::algo::camera::Pinhole;
use crate::algo::phase::PatternSchedule;

/// Pixel storage of one frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Pixels {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

impl Pixels {
    pub fn len(&self) -> usize {
        match self {
            Pixels::U8(v) => v.len(),
            Pixels::U16(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn bit_depth(&self) -> u8 {
        match self {
            Pixels::U8(_) => 8,
            Pixels::U16(_) => 16,
        }
    }
}

/// One grayscale camera frame with its capture metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub pixels: Pixels,
    /// The camera's frame sequence number.
    pub sequence: u64,
    /// Exposure start, device clock, µs.
    pub timestamp_us: u64,
}

/// A calibrated device of the rig.
#[derive(Clone, Debug, PartialEq)]
pub struct Device {
    pub id: String,
    pub model: Pinhole,
}

/// The calibrated rig: one projector, one or more cameras.
#[derive(Clone, Debug, PartialEq)]
pub struct RigCalibration {
    pub projector: Device,
    pub cameras: Vec<Device>,
}

impl RigCalibration {
    /// Validates every device, naming the device and field at fault.
    pub fn validate(&self) -> Result<(), String> {
        let devices = std::iter::once(("projector", &self.projector))
            .chain(self.cameras.iter().map(|c| ("camera", c)));
        for (kind, d) in devices {
            d.model
                .validate()
                .map_err(|e| format!("{kind} {:?}: {e}", d.id))?;
        }
        if self.cameras.is_empty() {
            return Err("cameras: at least one camera is needed".into());
        }
        Ok(())
    }
}

/// Everything one capture produced: the schedule, the rig it was captured with, and
/// `frames[camera][pattern]` in schedule order.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSet {
    pub calibration: RigCalibration,
    pub schedule: PatternSchedule,
    pub frames: Vec<Vec<Frame>>,
}

/// A point cloud in the world frame, with optional per-point attributes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// mm.
    pub points: Vec<[f32; 3]>,
    /// Unit outward normals.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Gray texture as RGB.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Where each point came from: (camera index, pixel index), when it came from a scan.
    pub origin: Option<Vec<(u16, u32)>>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}
