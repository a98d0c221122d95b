//! The hardware edge: the simulated rig and recorded frame sets (replay). Real devices (serial
//! projector, V4L2 cameras) live here too, behind the same data types.

pub mod camera;
pub mod projector;
pub mod protocol;
pub mod replay;
pub mod sim;
pub mod v4l2;
