//! The hardware edge: the serial projector, V4L2 cameras, the simulated rig and recorded frame
//! sets (replay), behind the [`camera::Camera`] trait and the [`projector::ProjectorLink`].

pub mod camera;
pub mod clock;
pub mod projector;
pub mod protocol;
pub mod replay;
pub mod rig;
pub mod sim;
pub mod v4l2;
