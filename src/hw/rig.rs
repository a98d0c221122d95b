//! The scanner's devices, opened from the config: the projector link and the cameras, real
//! (serial port, V4L2) or simulated (a simulated projector device on a pseudo-terminal and
//! simulated cameras exposing what it shows), behind the same driver and trait.

use crate::acquire::{self, AcquireError, Capture};
use crate::config::{Config, RigKind};
use crate::hw::camera::Camera;
use crate::hw::projector::{DeviceInfo, ProjectorLink};
use crate::hw::replay::DeviceEntry;
use crate::hw::sim::SimRig;
use crate::hw::sim::camera::SimCamera;
use crate::hw::sim::projector::{DeviceTiming, Faults, SimProjectorDevice, SimShared};
use crate::hw::v4l2::{V4l2Camera, V4l2Request};
use crate::types::RigCalibration;
use anyhow::{Context, Result, bail};
use serde::Deserialize;
use serialport::{SerialPort, TTYPort};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

/// The port's own read timeout: short, so the driver's reply deadline governs.
const PORT_READ_TIMEOUT: Duration = Duration::from_millis(5);

/// The calibration file of a hardware rig: the device entries of a frame set manifest (so a
/// recorded frameset.toml serves as one; its other keys are ignored).
#[derive(Deserialize)]
struct CalibrationFile {
    projector: DeviceEntry,
    cameras: Vec<DeviceEntry>,
}

/// Reads and validates a calibration file, naming the file and device at fault.
pub fn read_calibration(path: &Path) -> Result<RigCalibration> {
    let bytes = crate::limits::read_bounded(path, crate::limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| anyhow::anyhow!("calibration {}: {e}", path.display()))?;
    let text = String::from_utf8(bytes)
        .map_err(|_| anyhow::anyhow!("calibration {}: not UTF-8 text", path.display()))?;
    let f: CalibrationFile = toml::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "calibration {}: {}",
            path.display(),
            e.to_string().trim_end()
        )
    })?;
    let cal = RigCalibration {
        projector: f.projector.to_device(),
        cameras: f.cameras.iter().map(|c| c.to_device()).collect(),
    };
    cal.validate()
        .map_err(|e| anyhow::anyhow!("calibration {}: {e}", path.display()))?;
    Ok(cal)
}

/// The simulated devices behind a simulated rig.
pub struct SimDevices {
    pub rig: Arc<SimRig>,
    pub device: SimProjectorDevice,
}

impl SimDevices {
    pub fn shared(&self) -> Arc<SimShared> {
        self.device.shared()
    }
}

/// Open devices. Field order is drop order: the link first (its drop blanks the projector and
/// switches the LED off while the port, and a simulated device, still listen), then the cameras.
pub struct Rig {
    pub link: ProjectorLink<TTYPort>,
    pub cameras: Vec<Box<dyn Camera>>,
    pub info: DeviceInfo,
    pub calibration: RigCalibration,
    pub sim: Option<SimDevices>,
    /// Set when a camera vanished: reopen the cameras before the next capture.
    pub broken: bool,
    /// Set when the serial link failed: reopen the whole rig.
    pub link_broken: bool,
}

impl Rig {
    /// Opens every device of the configured rig and loads the sequence into the projector. For
    /// the simulated rig, `sim` is the rig to expose (built once by the caller with its truth).
    pub fn open(cfg: &Config, sim: Option<Arc<SimRig>>) -> Result<Rig> {
        let f = &cfg.file;
        let timeout = Duration::from_millis(f.projector.reply_timeout_ms);
        match f.rig {
            RigKind::Sim => {
                let rig = sim.context("the simulated rig was not built")?;
                let (mut host, dev_port) =
                    TTYPort::pair().context("cannot create a pseudo-terminal for the projector")?;
                host.set_timeout(PORT_READ_TIMEOUT)?;
                let pty = dev_port.name().unwrap_or_else(|| "pty".into());
                let timing = DeviceTiming {
                    switch_us: rig.params.devices.pattern_switch_us,
                };
                let device = SimProjectorDevice::spawn_with(dev_port, Faults::default(), timing);
                let name = format!("{} ({pty})", rig.calibration.projector.id);
                let (mut link, info) =
                    ProjectorLink::open(host, &name, timeout, f.projector.retries)?;
                acquire::configure(&mut link, &rig.schedule, &f.acquire)?;
                let mut r = Rig {
                    link,
                    cameras: Vec::new(),
                    info,
                    calibration: rig.decode_calibration.clone(),
                    sim: Some(SimDevices { rig, device }),
                    broken: false,
                    link_broken: false,
                };
                r.open_cameras(cfg)?;
                Ok(r)
            }
            RigKind::Hardware => {
                let calibration = read_calibration(&f.calibration)?;
                let p = &f.projector;
                let name = p.device.display().to_string();
                let port = serialport::new(name.clone(), p.baud)
                    .timeout(PORT_READ_TIMEOUT)
                    .open_native()
                    .with_context(|| format!("projector {name}: cannot open"))?;
                let (mut link, info) = ProjectorLink::open(port, &name, timeout, p.retries)?;
                acquire::configure(&mut link, &f.patterns, &f.acquire)?;
                let mut r = Rig {
                    link,
                    cameras: Vec::new(),
                    info,
                    calibration,
                    sim: None,
                    broken: false,
                    link_broken: false,
                };
                r.open_cameras(cfg)?;
                Ok(r)
            }
        }
    }

    /// (Re)opens every camera, in calibration order.
    pub fn open_cameras(&mut self, cfg: &Config) -> Result<()> {
        self.cameras.clear();
        if let Some(sim) = &self.sim {
            for i in 0..sim.rig.casts.len() {
                let c = SimCamera::open(sim.rig.clone(), i, sim.shared())?;
                self.cameras.push(Box::new(c));
            }
            return Ok(());
        }
        for dev in &self.calibration.cameras {
            let Some(c) = cfg.file.cameras.iter().find(|c| c.id == dev.id) else {
                bail!(
                    "cameras: no [[cameras]] entry for calibrated camera {:?}",
                    dev.id
                );
            };
            let cam = V4l2Camera::open(&V4l2Request {
                path: c.device.clone(),
                width: dev.model.width,
                height: dev.model.height,
                format: c.format,
                fps: c.fps,
                exposure_us: c.exposure_us,
                gain: c.gain,
            })?;
            if cam.negotiated.adjusted {
                let n = &cam.negotiated;
                tracing::warn!(
                    "camera {}: the driver took {}×{} {:?} at {:.2} fps",
                    c.device.display(),
                    n.width,
                    n.height,
                    n.format,
                    n.fps
                );
            }
            self.cameras.push(Box::new(cam));
        }
        Ok(())
    }

    /// One capture sequence (with its retries); a failure comes with the attempts made. Marks
    /// the rig broken when a device vanished.
    pub fn capture(&mut self, cfg: &Config) -> Result<Capture, (AcquireError, u32)> {
        let schedule = match &self.sim {
            Some(s) => s.rig.schedule.clone(),
            None => cfg.file.patterns.clone(),
        };
        let r = acquire::acquire_counted(
            &mut self.link,
            &mut self.cameras,
            &schedule,
            &self.calibration,
            &cfg.file.acquire,
        );
        match &r {
            Err((AcquireError::Projector(crate::hw::projector::ProjectorError::Io { .. }), _)) => {
                self.link_broken = true
            }
            Err((e, _)) if e.needs_reopen() => self.broken = true,
            _ => {}
        }
        r
    }

    /// Reopens the cameras after a device vanished; the link is reopened by reopening the rig.
    pub fn recover(&mut self, cfg: &Config) -> Result<()> {
        self.open_cameras(cfg)?;
        self.broken = false;
        Ok(())
    }
}
