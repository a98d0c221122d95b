//! V4L2 cameras (the `v4l` crate): open by path (including /dev/v4l/by-id links), negotiate
//! format, size and frame rate and report what the driver took, set exposure and gain, stream
//! with mmap buffers, and turn each buffer into a [`Frame`] with the driver's timestamp and
//! sequence number, counting dropped frames from gaps in the sequence.
//!
//! Built and compiled on every machine; where no device exists (as on CI) opening fails with an
//! error naming the device. The pixel conversions are pure functions, tested on their own.

use crate::types::{Frame, Pixels};
use std::path::{Path, PathBuf};
use std::time::Duration;
use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

/// V4L2 control ids (linux/v4l2-controls.h).
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902; // in 100 µs units
const CID_GAIN: u32 = 0x0098_0913;

/// Pixel formats rollscan decodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PixelFormat {
    /// 8-bit grayscale.
    #[serde(rename = "GREY")]
    Grey,
    /// 16-bit little-endian grayscale.
    #[serde(rename = "Y16")]
    Y16,
    /// YUV 4:2:2; only the luma is kept.
    #[serde(rename = "YUYV")]
    Yuyv,
}

impl PixelFormat {
    pub fn fourcc(self) -> FourCC {
        FourCC::new(match self {
            PixelFormat::Grey => b"GREY",
            PixelFormat::Y16 => b"Y16 ",
            PixelFormat::Yuyv => b"YUYV",
        })
    }

    fn from_fourcc(f: FourCC) -> Option<PixelFormat> {
        [PixelFormat::Grey, PixelFormat::Y16, PixelFormat::Yuyv]
            .into_iter()
            .find(|p| p.fourcc() == f)
    }
}

/// What to ask a camera for.
#[derive(Clone, Debug, PartialEq)]
pub struct V4l2Request {
    pub path: PathBuf,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub fps: u32,
    pub exposure_us: Option<u32>,
    pub gain: Option<i64>,
}

/// What the driver actually took (libcamera's "Adjusted").
#[derive(Clone, Debug, PartialEq)]
pub struct Negotiated {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub stride: u32,
    pub fps: f64,
    /// True when anything differs from the request.
    pub adjusted: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera {device}: cannot open: {source}")]
    Open {
        device: PathBuf,
        source: std::io::Error,
    },
    #[error("camera {device}: {what}: {source}")]
    Ioctl {
        device: PathBuf,
        what: &'static str,
        source: std::io::Error,
    },
    #[error(
        "camera {device}: the driver offers {got}, which rollscan cannot decode (asked for {want:?})"
    )]
    Format {
        device: PathBuf,
        got: String,
        want: PixelFormat,
    },
    #[error("camera {device}: no frame within {timeout_ms} ms")]
    Timeout { device: PathBuf, timeout_ms: u64 },
    #[error("camera {device}: frame of {got} bytes, expected {want}")]
    ShortFrame {
        device: PathBuf,
        got: usize,
        want: usize,
    },
}

impl CameraError {
    /// A timeout may clear on retry; everything else means the device is unusable.
    pub fn transient(&self) -> bool {
        matches!(self, CameraError::Timeout { .. })
    }
}

/// An open, configured V4L2 camera.
pub struct V4l2Camera {
    path: PathBuf,
    device: Device,
    pub negotiated: Negotiated,
    stream: Option<Stream<'static>>,
    last_sequence: Option<u32>,
    /// Frames the driver skipped (gaps in its sequence numbers).
    pub dropped: u64,
}

impl V4l2Camera {
    /// Opens and configures a camera; the result says what the driver took.
    pub fn open(req: &V4l2Request) -> Result<V4l2Camera, CameraError> {
        let path = req.path.clone();
        let device = Device::with_path(&path).map_err(|source| CameraError::Open {
            device: path.clone(),
            source,
        })?;
        let ioctl = |what, source| CameraError::Ioctl {
            device: path.clone(),
            what,
            source,
        };
        let mut fmt = device.format().map_err(|e| ioctl("VIDIOC_G_FMT", e))?;
        fmt.width = req.width;
        fmt.height = req.height;
        fmt.fourcc = req.format.fourcc();
        let got = device
            .set_format(&fmt)
            .map_err(|e| ioctl("VIDIOC_S_FMT", e))?;
        let format = PixelFormat::from_fourcc(got.fourcc).ok_or_else(|| CameraError::Format {
            device: path.clone(),
            got: got.fourcc.to_string(),
            want: req.format,
        })?;
        let params = device
            .set_params(&v4l::video::capture::Parameters::with_fps(req.fps))
            .map_err(|e| ioctl("VIDIOC_S_PARM", e))?;
        let fps = params.interval.denominator as f64 / params.interval.numerator.max(1) as f64;
        if let Some(us) = req.exposure_us {
            device
                .set_control(v4l::control::Control {
                    id: CID_EXPOSURE_ABSOLUTE,
                    value: v4l::control::Value::Integer((us as i64 / 100).max(1)),
                })
                .map_err(|e| ioctl("exposure control", e))?;
        }
        if let Some(g) = req.gain {
            device
                .set_control(v4l::control::Control {
                    id: CID_GAIN,
                    value: v4l::control::Value::Integer(g),
                })
                .map_err(|e| ioctl("gain control", e))?;
        }
        let negotiated = Negotiated {
            width: got.width,
            height: got.height,
            format,
            stride: got.stride,
            fps,
            adjusted: got.width != req.width
                || got.height != req.height
                || format != req.format
                || (fps - req.fps as f64).abs() > 0.01,
        };
        Ok(V4l2Camera {
            path,
            device,
            negotiated,
            stream: None,
            last_sequence: None,
            dropped: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Switches external triggering on or off. V4L2 has no standard trigger control; industrial
    /// cameras expose a private one named like "Trigger Mode" (0 free-run, 1 triggered), which
    /// this finds by name. Without one, the camera must be wired and set up for its trigger
    /// outside rollscan, or the rig run with `acquire.sync = "software"`.
    pub fn set_triggered(&mut self, on: bool) -> Result<(), CameraError> {
        let controls = self
            .device
            .query_controls()
            .map_err(|source| CameraError::Ioctl {
                device: self.path.clone(),
                what: "VIDIOC_QUERYCTRL",
                source,
            })?;
        let Some(c) = controls
            .iter()
            .find(|c| c.name.to_ascii_lowercase().contains("trigger"))
        else {
            if !on {
                return Ok(()); // free-running is what a camera without the control does
            }
            return Err(CameraError::Ioctl {
                device: self.path.clone(),
                what: "trigger mode",
                source: std::io::Error::other(
                    "no trigger control; use acquire.sync = \"software\" or set the camera's \
                     trigger up outside rollscan",
                ),
            });
        };
        self.device
            .set_control(v4l::control::Control {
                id: c.id,
                value: v4l::control::Value::Integer(on as i64),
            })
            .map_err(|source| CameraError::Ioctl {
                device: self.path.clone(),
                what: "trigger mode",
                source,
            })
    }

    /// Starts mmap streaming with `buffers` buffers.
    pub fn start(&mut self, buffers: u32) -> Result<(), CameraError> {
        let s =
            Stream::with_buffers(&self.device, Type::VideoCapture, buffers).map_err(|source| {
                CameraError::Ioctl {
                    device: self.path.clone(),
                    what: "VIDIOC_REQBUFS/STREAMON",
                    source,
                }
            })?;
        self.stream = Some(s);
        self.last_sequence = None;
        Ok(())
    }

    /// Stops streaming (buffers are released).
    pub fn stop(&mut self) {
        self.stream = None;
    }

    /// Waits up to `timeout` for the next frame.
    pub fn grab(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let n = &self.negotiated;
        let path = self.path.clone();
        let stream = self.stream.as_mut().ok_or_else(|| CameraError::Ioctl {
            device: path.clone(),
            what: "grab",
            source: std::io::Error::other("the camera is not streaming (call start first)"),
        })?;
        stream.set_timeout(timeout);
        let (buf, meta) = stream.next().map_err(|e| {
            if e.kind() == std::io::ErrorKind::TimedOut {
                CameraError::Timeout {
                    device: path.clone(),
                    timeout_ms: timeout.as_millis() as u64,
                }
            } else {
                CameraError::Ioctl {
                    device: path.clone(),
                    what: "VIDIOC_DQBUF",
                    source: e,
                }
            }
        })?;
        let used = (meta.bytesused as usize).min(buf.len());
        let pixels = to_pixels(&buf[..used], n.width, n.height, n.stride, n.format).map_err(
            |(got, want)| CameraError::ShortFrame {
                device: path.clone(),
                got,
                want,
            },
        )?;
        if let Some(prev) = self.last_sequence {
            self.dropped += meta.sequence.wrapping_sub(prev).saturating_sub(1) as u64;
        }
        self.last_sequence = Some(meta.sequence);
        Ok(Frame {
            width: n.width,
            height: n.height,
            pixels,
            sequence: meta.sequence as u64,
            timestamp_us: meta.timestamp.sec as u64 * 1_000_000 + meta.timestamp.usec as u64,
        })
    }
}

/// Converts a driver buffer (rows of `stride` bytes) to grayscale pixels; Err((got, needed)).
pub fn to_pixels(
    buf: &[u8],
    width: u32,
    height: u32,
    stride: u32,
    format: PixelFormat,
) -> Result<Pixels, (usize, usize)> {
    let (w, h) = (width as usize, height as usize);
    let bpp = match format {
        PixelFormat::Grey => 1,
        PixelFormat::Y16 | PixelFormat::Yuyv => 2,
    };
    let stride = (stride as usize).max(w * bpp);
    let need = stride * (h.saturating_sub(1)) + w * bpp;
    if buf.len() < need {
        return Err((buf.len(), need));
    }
    let row = |y: usize| &buf[y * stride..y * stride + w * bpp];
    Ok(match format {
        PixelFormat::Grey => Pixels::U8((0..h).flat_map(|y| row(y).iter().copied()).collect()),
        PixelFormat::Y16 => Pixels::U16(
            (0..h)
                .flat_map(|y| {
                    row(y)
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                })
                .collect(),
        ),
        // Y0 U Y1 V: luma is every other byte.
        PixelFormat::Yuyv => Pixels::U8(
            (0..h)
                .flat_map(|y| row(y).iter().step_by(2).copied())
                .collect(),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(path: &str) -> V4l2Request {
        V4l2Request {
            path: path.into(),
            width: 1280,
            height: 1024,
            format: PixelFormat::Grey,
            fps: 60,
            exposure_us: Some(8000),
            gain: None,
        }
    }

    #[test]
    fn a_missing_camera_is_an_error_naming_it() {
        let e = V4l2Camera::open(&req("/dev/v4l/by-id/usb-rollscan-cam-left-video-index0"))
            .err()
            .unwrap();
        let text = e.to_string();
        assert!(
            text.contains("/dev/v4l/by-id/usb-rollscan-cam-left-video-index0")
                && text.contains("cannot open"),
            "{text}"
        );
        assert!(!e.transient());
    }

    #[test]
    fn a_file_that_is_not_a_camera_is_refused_naming_it() {
        let p = std::env::temp_dir().join(format!("rollscan-not-a-camera-{}", std::process::id()));
        std::fs::write(&p, b"not a video device").unwrap();
        let e = V4l2Camera::open(&req(p.to_str().unwrap())).err().unwrap();
        std::fs::remove_file(&p).unwrap();
        assert!(e.to_string().contains(p.to_str().unwrap()), "{e}");
    }

    #[test]
    fn buffers_convert_with_stride_and_formats() {
        // 3 × 2 image, stride 8 (padding bytes are 0xEE).
        let grey = [1, 2, 3, 0xEE, 0xEE, 0xEE, 0xEE, 0xEE, 4, 5, 6];
        assert_eq!(
            to_pixels(&grey, 3, 2, 8, PixelFormat::Grey).unwrap(),
            Pixels::U8(vec![1, 2, 3, 4, 5, 6])
        );
        let y16 = [0x34, 0x12, 0xFF, 0xFF, 0x01, 0x00, 0x00, 0x80];
        assert_eq!(
            to_pixels(&y16, 2, 2, 4, PixelFormat::Y16).unwrap(),
            Pixels::U16(vec![0x1234, 0xFFFF, 1, 0x8000])
        );
        let yuyv = [10, 128, 20, 129, 30, 130, 40, 131];
        assert_eq!(
            to_pixels(&yuyv, 4, 1, 8, PixelFormat::Yuyv).unwrap(),
            Pixels::U8(vec![10, 20, 30, 40])
        );
        assert_eq!(
            to_pixels(&grey[..7], 3, 2, 8, PixelFormat::Grey),
            Err((7, 11))
        );
    }
}
