//! The TOML config file, parsed and validated into ready-built parameter structs.
//!
//! Every key is optional and has the default documented in docs/config.md; an unknown key or an
//! impossible value is an error naming the file and the key. With no file, the built-in
//! `config/sim.toml` (compiled in) is used, so `rollscan scan` runs out of the box.

use crate::algo::merge::MergeParams;
use crate::algo::phase::{DecodeParams, PatternSchedule};
use crate::algo::unwrap::UnwrapParams;
use crate::hw::sim::SimParams;
use crate::pipeline::ProcessParams;
use crate::ply::PlyEncoding;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The built-in configuration: the simulated rig.
pub const BUILTIN_SIM: &str = include_str!("../config/sim.toml");

/// Which rig `scan` and `daemon` drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    /// The simulated projector and cameras of `[sim]`.
    #[default]
    Sim,
    /// The serial projector of `[projector]` and the V4L2 cameras of `[[cameras]]`, calibrated
    /// by the file `calibration`.
    Hardware,
}

/// `[projector]`: the serial link.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProjectorParams {
    /// Serial device (hardware rig; the simulated rig makes its own pseudo-terminal).
    pub device: PathBuf,
    pub baud: u32,
    /// Longest wait for each reply, ms.
    pub reply_timeout_ms: u64,
    /// Extra attempts of an idempotent command whose reply was lost.
    pub retries: u32,
}

impl Default for ProjectorParams {
    fn default() -> Self {
        ProjectorParams {
            device: PathBuf::from("/dev/ttyUSB0"),
            baud: 115_200,
            reply_timeout_ms: 200,
            retries: 2,
        }
    }
}

/// One `[[cameras]]` entry: a V4L2 camera of the hardware rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraParams {
    /// The camera's id in the calibration file.
    pub id: String,
    /// Device path, best a stable /dev/v4l/by-id/… link.
    pub device: PathBuf,
    #[serde(default = "default_format")]
    pub format: crate::hw::v4l2::PixelFormat,
    #[serde(default = "default_fps")]
    pub fps: u32,
    #[serde(default)]
    pub exposure_us: Option<u32>,
    #[serde(default)]
    pub gain: Option<i64>,
}

fn default_format() -> crate::hw::v4l2::PixelFormat {
    crate::hw::v4l2::PixelFormat::Grey
}

fn default_fps() -> u32 {
    60
}

/// `[daemon]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonParams {
    /// The control socket (`rollscan ctl`), created mode 0660.
    pub socket: PathBuf,
    /// Scans that may wait for the scanner; a trigger beyond this is refused, not dropped.
    pub queue: usize,
    /// Scan when the projector's presence sensor reports a finger.
    pub finger_trigger: bool,
    /// Ignore further finger-present events this long after one triggered a scan, ms.
    pub finger_holdoff_ms: u64,
    /// Also write each scan's frame set (frames/ in the scan folder) for replay.
    pub record_frames: bool,
    /// Ask the projector for its status this often while idle, ms (0: never).
    pub health_interval_ms: u64,
}

impl Default for DaemonParams {
    fn default() -> Self {
        DaemonParams {
            socket: PathBuf::from("/run/rollscan/control.sock"),
            queue: 2,
            finger_trigger: true,
            finger_holdoff_ms: 2000,
            record_frames: false,
            health_interval_ms: 5000,
        }
    }
}

/// `[output]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputParams {
    /// Where scan folders are written.
    pub spool_dir: PathBuf,
    /// Encoding of cloud.ply.
    pub ply: PlyEncoding,
    /// Also write ridges.ply: the cloud coloured by ridge (blue) and valley (red).
    pub ridges_ply: bool,
    /// Unwrap the cloud into print.png and stretch.png; false writes the cloud only.
    pub print: bool,
}

impl Default for OutputParams {
    fn default() -> Self {
        OutputParams {
            spool_dir: PathBuf::from("scans"),
            ply: PlyEncoding::Binary,
            ridges_ply: false,
            print: true,
        }
    }
}

/// The whole file, as written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FileConfig {
    pub rig: RigKind,
    /// Hardware rig: the calibration file (TOML: `[projector]` and `[[cameras]]` device
    /// entries, as a frame set's frameset.toml holds them).
    pub calibration: PathBuf,
    pub output: OutputParams,
    pub acquire: crate::acquire::AcquireParams,
    pub projector: ProjectorParams,
    pub cameras: Vec<CameraParams>,
    pub daemon: DaemonParams,
    pub patterns: PatternSchedule,
    pub decode: DecodeParams,
    pub merge: MergeParams,
    pub unwrap: UnwrapParams,
    pub finger: crate::algo::finger_check::FingerParams,
    pub checks: crate::algo::plausibility::CheckParams,
    pub sim: SimParams,
}

/// A validated configuration and where it came from.
#[derive(Clone, Debug)]
pub struct Config {
    pub source: String,
    pub file: FileConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    #[error("{source_name}: {key}: {why}")]
    Invalid {
        source_name: String,
        key: String,
        why: String,
    },
}

impl Config {
    /// Loads `path`, or the built-in simulated-rig config when `None`.
    pub fn load(path: Option<&Path>) -> Result<Config, ConfigError> {
        match path {
            None => Config::parse(BUILTIN_SIM, "built-in config/sim.toml"),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|source| ConfigError::Read {
                    path: p.to_path_buf(),
                    source,
                })?;
                Config::parse(&text, &p.display().to_string())
            }
        }
    }

    /// Parses and validates config text; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<Config, ConfigError> {
        let file: FileConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source.to_string(),
            message: e.to_string().trim_end().replace('\n', "\n  "),
        })?;
        let cfg = Config {
            source: source.to_string(),
            file,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn invalid(&self, key: &str, why: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            source_name: self.source.clone(),
            key: key.to_string(),
            why: why.into(),
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let f = &self.file;
        f.patterns
            .validate()
            .map_err(|e| self.invalid("patterns", e))?;
        f.decode.validate().map_err(|e| {
            let (key, why) = e.split_once(": ").unwrap_or(("", &e));
            self.invalid(&format!("decode.{key}"), why)
        })?;
        f.finger.validate().map_err(|e| {
            let (key, why) = e.split_once(": ").unwrap_or(("", &e));
            self.invalid(&format!("finger.{key}"), why)
        })?;
        f.checks.validate().map_err(|e| {
            let (key, why) = e.split_once(": ").unwrap_or(("", &e));
            self.invalid(&format!("checks.{key}"), why)
        })?;
        let m = &f.merge;
        if !(m.overlap_tolerance_mm > 0.0 && m.overlap_tolerance_mm.is_finite()) {
            return Err(self.invalid("merge.overlap_tolerance_mm", "must be > 0"));
        }
        if m.stride == 0 || m.normal_span_px == 0 {
            return Err(self.invalid("merge.stride", "stride and normal_span_px must be ≥ 1"));
        }
        let u = &f.unwrap;
        for (key, v) in [
            ("unwrap.ppi", u.ppi),
            ("unwrap.base.cell_mm", u.base.cell_mm),
            ("unwrap.base.smooth_mm", u.base.smooth_mm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(self.invalid(key, format!("must be > 0, not {v}")));
            }
        }
        if !(u.print_length_radii.is_finite() && (0.0..=20.0).contains(&u.print_length_radii)) {
            return Err(self.invalid(
                "unwrap.print_length_radii",
                format!("must be in [0, 20], not {}", u.print_length_radii),
            ));
        }
        if u.flatten.landmarks < 3 {
            return Err(self.invalid("unwrap.flatten.landmarks", "at least 3"));
        }
        if !(0.0..=3.0).contains(&u.flatten.rim_radii) {
            return Err(self.invalid(
                "unwrap.flatten.rim_radii",
                format!("must be in [0, 3], not {}", u.flatten.rim_radii),
            ));
        }
        let a = &f.acquire;
        if a.exposure_us == 0 || a.period_us == 0 {
            return Err(self.invalid(
                "acquire.exposure_us",
                "exposure_us and period_us must be > 0",
            ));
        }
        if a.exposure_us > a.period_us {
            return Err(self.invalid(
                "acquire.exposure_us",
                format!(
                    "{} µs is longer than acquire.period_us ({} µs)",
                    a.exposure_us, a.period_us
                ),
            ));
        }
        if a.frame_timeout_ms == 0 || a.switch_timeout_ms == 0 {
            return Err(self.invalid(
                "acquire.frame_timeout_ms",
                "frame_timeout_ms and switch_timeout_ms must be > 0",
            ));
        }
        if a.retries > 10 {
            return Err(self.invalid("acquire.retries", "at most 10"));
        }
        let p = &f.projector;
        if p.baud == 0 || p.reply_timeout_ms == 0 {
            return Err(self.invalid("projector.baud", "baud and reply_timeout_ms must be > 0"));
        }
        if p.retries > 10 {
            return Err(self.invalid("projector.retries", "at most 10"));
        }
        let d = &f.daemon;
        if d.queue == 0 {
            return Err(self.invalid("daemon.queue", "at least 1"));
        }
        if d.socket.as_os_str().is_empty() {
            return Err(self.invalid("daemon.socket", "must not be empty"));
        }
        if f.rig == RigKind::Hardware {
            if f.calibration.as_os_str().is_empty() {
                return Err(
                    self.invalid("calibration", "the hardware rig needs a calibration file")
                );
            }
            if f.cameras.is_empty() {
                return Err(self.invalid("cameras", "the hardware rig needs at least one camera"));
            }
            let mut ids: Vec<&str> = f.cameras.iter().map(|c| c.id.as_str()).collect();
            ids.sort();
            if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
                return Err(self.invalid("cameras", format!("duplicate camera id {:?}", w[0])));
            }
        }
        for (i, c) in f.cameras.iter().enumerate() {
            if c.fps == 0 {
                return Err(self.invalid(&format!("cameras[{i}].fps"), "must be > 0"));
            }
        }
        if f.output.spool_dir.as_os_str().is_empty() {
            return Err(self.invalid("output.spool_dir", "must not be empty"));
        }
        Ok(())
    }

    pub fn process_params(&self) -> ProcessParams {
        ProcessParams {
            decode: self.file.decode,
            merge: self.file.merge,
            checks: self.file.checks,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_config_is_the_documented_default() {
        let c = Config::load(None).unwrap();
        assert_eq!(c.file, FileConfig::default());
    }

    #[test]
    fn unknown_key_names_the_key_and_file() {
        let e = Config::parse("[decode]\nmin_modulatoin = 0.1\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("x.toml:") && e.contains("min_modulatoin"),
            "{e}"
        );
    }

    #[test]
    fn impossible_value_names_the_key() {
        let e = Config::parse("[decode]\nmin_modulation = 2.0\n", "y.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("y.toml: decode.min_modulation"), "{e}");
        let e = Config::parse("[[patterns.levels]]\nperiods = 8.0\nsteps = 4\n", "z.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("levels[0].periods"), "{e}");
    }

    /// Every key of the file format appears in docs/config.md (as `key`), so the page stays
    /// complete as keys are added.
    #[test]
    fn every_key_is_documented() {
        let doc = include_str!("../docs/config.md");
        fn walk(v: &toml::Value, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        out.push(k.clone());
                        walk(v, out);
                    }
                }
                toml::Value::Array(a) => a.iter().for_each(|v| walk(v, out)),
                _ => {}
            }
        }
        let mut keys = Vec::new();
        walk(
            &toml::Value::try_from(FileConfig::default()).unwrap(),
            &mut keys,
        );
        let documented = |k: &str| {
            [
                format!("`{k}"),
                format!(" {k} ="),
                format!(".{k}`"),
                format!(".{k}]"),
                format!("[{k}]"),
            ]
            .iter()
            .any(|pat| doc.contains(pat.as_str()))
        };
        let missing: Vec<_> = keys.iter().filter(|k| !documented(k)).collect();
        assert!(missing.is_empty(), "undocumented keys: {missing:?}");
    }
}
