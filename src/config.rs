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
    /// Scans in the processing stages at once (1 = one scan at a time; up to the 5 stages):
    /// deeper overlaps more scans on a host with more cores, each holding its frames and
    /// intermediate results (~200 MB on the default rig).
    pub pipeline_depth: usize,
    /// Scan when the projector's presence sensor reports a finger.
    pub finger_trigger: bool,
    /// Ignore further finger-present events this long after one triggered a scan, ms.
    pub finger_holdoff_ms: u64,
    /// Also write each scan's frame set (frames/ in the scan folder) for replay.
    pub record_frames: bool,
    /// Ask the projector for its status this often while idle, ms (0: never).
    pub health_interval_ms: u64,
    /// A scan's processing (decode to folder written) must end within this, ms: past it the
    /// scan fails naming the stage it was in, the daemon goes on, and the systemd watchdog is
    /// not pinged while that processing still runs.
    pub processing_budget_ms: u64,
}

impl Default for DaemonParams {
    fn default() -> Self {
        DaemonParams {
            socket: PathBuf::from("/run/rollscan/control.sock"),
            queue: 2,
            pipeline_depth: 2,
            finger_trigger: true,
            finger_holdoff_ms: 2000,
            record_frames: false,
            health_interval_ms: 5000,
            processing_budget_ms: 30_000,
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
    /// The files the print is written as (docs/outputs.md): `png` (print.png, always), `wsq`
    /// (print.wsq), `an2k` (print.an2, ANSI/NIST-ITL), `iso19794-4` (print.fir), `obj` (the base
    /// mesh textured with the print: mesh.obj, mesh.mtl).
    pub formats: Vec<OutputFormat>,
    /// The finger a scan holds when the scan command does not say (`scan --finger`,
    /// `ctl scan --finger`).
    pub finger: crate::formats::finger::FingerPosition,
    /// Each cloud point's print position (`print_u`, `print_v`, print pixels) in cloud.ply
    /// when there is a print.
    pub print_coords: bool,
    pub records: RecordParams,
}

impl Default for OutputParams {
    fn default() -> Self {
        OutputParams {
            spool_dir: PathBuf::from("scans"),
            ply: PlyEncoding::Binary,
            ridges_ply: false,
            print: true,
            formats: vec![OutputFormat::Png],
            finger: Default::default(),
            print_coords: true,
            records: RecordParams::default(),
        }
    }
}

/// A file format of the print (`output.formats`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OutputFormat {
    #[serde(rename = "png")]
    Png,
    #[serde(rename = "wsq")]
    Wsq,
    #[serde(rename = "an2k")]
    An2k,
    #[serde(rename = "iso19794-4")]
    Iso19794_4,
    #[serde(rename = "obj")]
    Obj,
}

/// Image compression inside the ANSI/NIST and ISO records (`output.records.compression`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RecordCompression {
    Wsq,
    Png,
}

/// `[output.records]`: what the WSQ, ANSI/NIST-ITL and ISO/IEC 19794-4 files say besides the
/// image (docs/outputs.md, field by field).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordParams {
    /// WSQ bit rate, bits per pixel (0.75: the FBI's rate for 500 ppi, about 15:1).
    pub wsq_bitrate: f64,
    /// How the records hold the image.
    pub compression: RecordCompression,
    /// Impression type code (ANSI/NIST-ITL 1-2011 Table 7; 25 = live-scan optical contactless
    /// rolled).
    pub impression: u8,
    /// 1.004 TOT, 1.007 DAI, 1.008 ORI, 14.004 SRC: as the receiving agency assigns them.
    pub transaction_type: String,
    pub destination_agency: String,
    pub originating_agency: String,
    pub source_agency: String,
    /// 14.904 MMS: the capture device's make, model and serial number.
    pub device_make: String,
    pub device_model: String,
    pub device_serial: String,
    /// ISO/IEC 19794-4 capture device technology, vendor and type identifiers (0: unreported).
    pub device_technology: u8,
    pub vendor_id: u16,
    pub device_type_id: u16,
}

impl Default for RecordParams {
    fn default() -> Self {
        RecordParams {
            wsq_bitrate: crate::formats::wsq::DEFAULT_BITRATE as f64,
            compression: RecordCompression::Wsq,
            impression: crate::formats::finger::CONTACTLESS_ROLLED,
            transaction_type: "RSCAN".into(),
            destination_agency: "NONE".into(),
            originating_agency: "NONE".into(),
            source_agency: "NONE".into(),
            device_make: "rollscan".into(),
            device_model: "structured-light".into(),
            device_serial: "0".into(),
            device_technology: 0,
            vendor_id: 0,
            device_type_id: 0,
        }
    }
}

impl RecordParams {
    /// The text fields as the records take them: printable ASCII without the separators, and
    /// within the standards' lengths; the impression a code rollscan knows.
    pub fn validate(&self) -> Result<(), String> {
        let fields: [(&str, &str, usize); 7] = [
            ("transaction_type", &self.transaction_type, 16),
            ("destination_agency", &self.destination_agency, 35),
            ("originating_agency", &self.originating_agency, 35),
            ("source_agency", &self.source_agency, 35),
            ("device_make", &self.device_make, 50),
            ("device_model", &self.device_model, 50),
            ("device_serial", &self.device_serial, 50),
        ];
        for (key, v, max) in fields {
            if v.is_empty() || v.len() > max || !v.bytes().all(|c| (0x20..0x7f).contains(&c)) {
                return Err(format!(
                    "{key}: must be 1–{max} printable ASCII characters, not {v:?}"
                ));
            }
        }
        if !self
            .transaction_type
            .bytes()
            .all(|c| c.is_ascii_alphanumeric())
        {
            return Err("transaction_type: letters and digits only".into());
        }
        if crate::formats::finger::impression_name(self.impression).is_none() {
            let codes: Vec<String> = crate::formats::finger::IMPRESSION_CODES
                .iter()
                .map(|(c, _)| c.to_string())
                .collect();
            return Err(format!(
                "impression: {} is not one of {}",
                self.impression,
                codes.join(", ")
            ));
        }
        Ok(())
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
    pub calibrate: crate::algo::calibrate::CalibrateParams,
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
                let bytes = crate::limits::read_bounded(p, crate::limits::MAX_TEXT_FILE_BYTES)
                    .map_err(|why| ConfigError::Parse {
                        source_name: p.display().to_string(),
                        message: why,
                    })?;
                let text = String::from_utf8(bytes).map_err(|_| ConfigError::Parse {
                    source_name: p.display().to_string(),
                    message: "not UTF-8 text".into(),
                })?;
                Config::parse(&text, &p.display().to_string())
            }
        }
    }

    /// Parses and validates config text; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<Config, ConfigError> {
        let parse_error = |e: toml::de::Error| ConfigError::Parse {
            source_name: source.to_string(),
            message: e.to_string().trim_end().replace('\n', "\n  "),
        };
        let mut file: FileConfig = toml::from_str(text).map_err(parse_error)?;
        // A simulator preset fills in the `[sim]` keys the file does not set.
        if let Some(name) = file.sim.preset.clone() {
            let preset =
                crate::hw::sim::params::preset(&name).ok_or_else(|| ConfigError::Invalid {
                    source_name: source.to_string(),
                    key: "sim.preset".into(),
                    why: format!(
                        "unknown preset {name:?} (presets: {})",
                        crate::hw::sim::params::PRESETS.map(|p| p.0).join(", ")
                    ),
                })?;
            let mut table: toml::Table = text.parse().map_err(parse_error)?;
            let preset: toml::Table = preset.parse().map_err(parse_error)?;
            let sim = table
                .entry("sim")
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let toml::Value::Table(sim) = sim {
                merge_under(sim, preset);
            }
            file = toml::Value::Table(table).try_into().map_err(parse_error)?;
        }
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

    /// Every numeric value against its documented range ([`RANGES`]), naming the key (with
    /// its array index) at fault.
    fn check_ranges(&self) -> Result<(), ConfigError> {
        let v = toml::Value::try_from(&self.file)
            .map_err(|e| self.invalid("", format!("cannot check the values: {e}")))?;
        let mut leaves = Vec::new();
        numeric_leaves(&v, String::new(), String::new(), &mut leaves);
        for (path, pattern, x) in leaves {
            let Some(&(_, lo, hi)) = RANGES.iter().find(|r| r.0 == pattern) else {
                return Err(self.invalid(&path, "has no documented range (a rollscan bug)"));
            };
            if !(x >= lo && x <= hi) {
                return Err(self.invalid(&path, format!("must be in [{lo}, {hi}], not {x}")));
            }
        }
        Ok(())
    }

    fn validate(&self) -> Result<(), ConfigError> {
        self.check_ranges()?;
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
        f.calibrate.validate().map_err(|e| {
            let key = e.split([' ', ':']).next().unwrap_or("");
            self.invalid(
                &format!("calibrate.{key}"),
                e.trim_start_matches(key).trim_start_matches([':', ' ']),
            )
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
        if a.motion_retries > 10 {
            return Err(self.invalid("acquire.motion_retries", "at most 10"));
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
        let formats = &f.output.formats;
        if !formats.contains(&OutputFormat::Png) {
            return Err(self.invalid(
                "output.formats",
                "must include \"png\": print.png is the scan folder's print (the report, \
                 batch summaries and the mesh's texture refer to it); the others are written \
                 beside it",
            ));
        }
        f.output.records.validate().map_err(|e| {
            let (key, why) = e.split_once(": ").unwrap_or(("", &e));
            self.invalid(&format!("output.records.{key}"), why)
        })?;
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

/// The numeric leaves of a config value: (key path with indices, path with `[]`, value).
fn numeric_leaves(
    v: &toml::Value,
    path: String,
    pattern: String,
    out: &mut Vec<(String, String, f64)>,
) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let join = |p: &str| {
                    if p.is_empty() {
                        k.clone()
                    } else {
                        format!("{p}.{k}")
                    }
                };
                numeric_leaves(v, join(&path), join(&pattern), out);
            }
        }
        toml::Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                numeric_leaves(v, format!("{path}[{i}]"), format!("{pattern}[]"), out);
            }
        }
        toml::Value::Integer(i) => out.push((path, pattern, *i as f64)),
        toml::Value::Float(x) => out.push((path, pattern, *x)),
        _ => {}
    }
}

/// Adds `under`'s keys to `over` where `over` has none (tables merged key by key).
fn merge_under(over: &mut toml::Table, under: toml::Table) {
    for (k, v) in under {
        match (over.get_mut(&k), v) {
            (Some(toml::Value::Table(o)), toml::Value::Table(u)) => merge_under(o, u),
            (Some(_), _) => {}
            (None, v) => {
                over.insert(k, v);
            }
        }
    }
}

/// The range (closed) of every numeric config key, by its path with array indices written `[]`:
/// checked at load and at `ctl reload` before anything else, so no value can ask a stage for
/// unbounded work (print pixels ∝ ppi², base cells ∝ 1/cell_mm², landmarks × vertices, sweeps).
/// docs/config.md lists them ("Ranges"; test-enforced).
pub const RANGES: &[(&str, f64, f64)] = &[
    ("output.records.wsq_bitrate", 0.1, 8.0),
    ("output.records.impression", 0.0, 29.0),
    ("output.records.device_technology", 0.0, 255.0),
    ("output.records.vendor_id", 0.0, 65535.0),
    ("output.records.device_type_id", 0.0, 65535.0),
    ("acquire.exposure_us", 1.0, 1e6),
    ("acquire.period_us", 1.0, 1e6),
    ("acquire.led_current_ma", 0.0, 5000.0),
    ("acquire.settle_us", 0.0, 1e6),
    ("acquire.switch_timeout_ms", 1.0, 60_000.0),
    ("acquire.frame_timeout_ms", 1.0, 60_000.0),
    ("acquire.retries", 0.0, 10.0),
    ("acquire.motion_retries", 0.0, 10.0),
    ("projector.baud", 1200.0, 4e6),
    ("projector.reply_timeout_ms", 1.0, 60_000.0),
    ("projector.retries", 0.0, 10.0),
    ("daemon.queue", 1.0, 64.0),
    ("daemon.pipeline_depth", 1.0, 5.0),
    ("daemon.finger_holdoff_ms", 0.0, 600_000.0),
    ("daemon.health_interval_ms", 0.0, 3_600_000.0),
    ("daemon.processing_budget_ms", 100.0, 3_600_000.0),
    ("cameras[].fps", 1.0, 1000.0),
    ("cameras[].exposure_us", 1.0, 1e6),
    ("cameras[].gain", 0.0, 1e6),
    ("patterns.shift_sign", -1.0, 1.0),
    ("patterns.levels[].periods", 1e-3, 1e4),
    ("patterns.levels[].steps", 3.0, 64.0),
    ("decode.min_modulation", 0.0, 1.0),
    ("decode.min_snr", 0.0, 1000.0),
    ("decode.noise_dn", 0.0, 255.0),
    ("decode.order_sigma", 1.0, 20.0),
    ("decode.order_slack_rad", 0.0, std::f64::consts::PI),
    ("decode.min_fringe_contrast", 0.0, 1.0),
    ("decode.grow_step_rad", 0.0, std::f64::consts::PI),
    ("decode.edge_margin_px", 0.0, 10_000.0),
    ("decode.max_motion_px", 0.0, 10_000.0),
    ("decode.min_region_px", 1.0, 1_000_000.0),
    ("decode.scatter_variance_mm2", 0.0, 0.1),
    ("merge.overlap_tolerance_mm", 1e-3, 10.0),
    ("merge.normal_span_px", 1.0, 100.0),
    ("merge.stride", 1.0, 64.0),
    ("calibrate.min_views", 3.0, 1000.0),
    ("calibrate.max_edge_width_px", 0.0, 50.0),
    ("calibrate.target.cols", 3.0, 64.0),
    ("calibrate.target.rows", 3.0, 64.0),
    ("calibrate.target.pitch_mm", 0.0, 100.0),
    ("checks.volume_radius_mm", 0.0, 10_000.0),
    ("checks.volume_centre_mm[]", -10_000.0, 10_000.0),
    ("checks.min_inside_fraction", 0.0, 1.0),
    ("finger.min_points", 0.0, 20_000_000.0),
    ("finger.max_extent_mm", 1.0, 1000.0),
    ("finger.min_radius_mm", 0.0, 100.0),
    ("finger.max_radius_mm", 0.1, 100.0),
    ("finger.max_residual_ratio", 0.0, 1.0),
    ("finger.min_coverage_deg", 0.0, 360.0),
    ("unwrap.ppi", 100.0, 2000.0),
    ("unwrap.print_length_radii", 0.0, 20.0),
    ("unwrap.knn.k", 3.0, 64.0),
    ("unwrap.base.cell_mm", 0.05, 2.0),
    ("unwrap.base.smooth_mm", 0.05, 5.0),
    ("unwrap.flatten.landmarks", 3.0, 200.0),
    ("unwrap.flatten.smacof_sweeps", 0.0, 1000.0),
    ("unwrap.flatten.smacof_momentum", 0.0, 0.95),
    ("unwrap.flatten.rim_radii", 0.0, 3.0),
    ("unwrap.flatten.coarsen", 1.0, 4.0),
    ("unwrap.springs.max_iterations", 1.0, 100_000.0),
    ("unwrap.springs.tolerance", 1e-9, 1.0),
    ("unwrap.springs.step", 1e-3, 1.0),
    ("unwrap.springs.damping", 0.0, 1.0),
    ("sim.seed", 0.0, 9.007_199_254_740_992e15),
    ("sim.prerendered_captures", 0.0, 8.0),
    ("sim.finger.half_width_mm", 3.0, 15.0),
    ("sim.finger.half_thickness_mm", 3.0, 15.0),
    ("sim.finger.tip_length_mm", 3.0, 20.0),
    ("sim.finger.body_length_mm", 5.0, 80.0),
    ("sim.finger.taper", 0.0, 0.5),
    ("sim.finger.section_exponent", 2.0, 6.0),
    ("sim.finger.pad_exponent", 2.0, 6.0),
    ("sim.finger.tip_exponent", 2.0, 6.0),
    ("sim.finger.tip_offset_mm[]", -7.5, 7.5),
    ("sim.finger.bend_deg", -30.0, 30.0),
    ("sim.finger.shape_jitter", 0.0, 1.0),
    ("sim.finger.ridge_period_mm", 0.2, 1.0),
    ("sim.finger.ridge_amplitude_mm", 0.0, 0.2),
    ("sim.finger.crease_t_mm", 0.0, 100.0),
    ("sim.finger.crease_depth_mm", 0.0, 0.5),
    ("sim.finger.crease_width_mm", 0.3, 5.0),
    ("sim.finger.minutiae", 0.0, 200.0),
    ("sim.finger.roll_deg", -90.0, 90.0),
    ("sim.finger.pitch_deg", -90.0, 90.0),
    ("sim.finger.yaw_deg", -90.0, 90.0),
    ("sim.finger.offset_mm[]", -500.0, 500.0),
    ("sim.finger.pose_jitter_deg", 0.0, 30.0),
    ("sim.finger.pose_jitter_mm", 0.0, 50.0),
    ("sim.finger.albedo_min", 0.0, 1.0),
    ("sim.finger.albedo_max", 0.0, 1.0),
    ("sim.print.ppi", 100.0, 2000.0),
    ("sim.print.s_half_mm", 0.5, 50.0),
    ("sim.print.t_min_mm", 0.0, 150.0),
    ("sim.print.t_max_mm", 0.0, 150.0),
    ("sim.print.grid_points", 2.0, 200.0),
    ("sim.render.peak_dn", 1.0, 65_535.0),
    ("sim.render.ambient_dn", 0.0, 65_535.0),
    ("sim.render.noise_dn", 0.0, 1000.0),
    ("sim.render.blur_px", 0.0, 20.0),
    ("sim.render.aperture_mm", 0.0, 50.0),
    ("sim.render.focus_mm", 1.0, 10_000.0),
    ("sim.render.bit_depth", 8.0, 16.0),
    ("sim.render.exposure_us", 1.0, 1e6),
    ("sim.render.frame_period_us", 1.0, 1e6),
    ("sim.skin.scatter_scale", 0.0, 4.0),
    ("sim.skin.specular_f0", 0.0, 1.0),
    ("sim.skin.specular_exponent", 1.0, 10_000.0),
    ("sim.motion.drift_mm_s[]", -100.0, 100.0),
    ("sim.motion.tremor_um", 0.0, 1000.0),
    ("sim.motion.tremor_hz", 0.1, 100.0),
    ("sim.projector.width", 16.0, 16_384.0),
    ("sim.projector.height", 16.0, 16_384.0),
    ("sim.projector.fx", 1.0, 1e6),
    ("sim.projector.fy", 1.0, 1e6),
    ("sim.projector.cx", -1e5, 1e5),
    ("sim.projector.cy", -1e5, 1e5),
    ("sim.projector.distortion.k1", -10.0, 10.0),
    ("sim.projector.distortion.k2", -10.0, 10.0),
    ("sim.projector.distortion.p1", -10.0, 10.0),
    ("sim.projector.distortion.p2", -10.0, 10.0),
    ("sim.projector.distortion.k3", -10.0, 10.0),
    ("sim.projector.position_mm[]", -10_000.0, 10_000.0),
    ("sim.projector.look_at_mm[]", -10_000.0, 10_000.0),
    ("sim.projector.up[]", -1e3, 1e3),
    ("sim.projector.gamma", 0.1, 10.0),
    ("sim.projector.gamma_correction", 0.1, 10.0),
    ("sim.projector.pattern_bits", 1.0, 16.0),
    ("sim.projector.defocus_px", 0.0, 50.0),
    ("sim.cameras[].width", 16.0, 16_384.0),
    ("sim.cameras[].height", 16.0, 16_384.0),
    ("sim.cameras[].fx", 1.0, 1e6),
    ("sim.cameras[].fy", 1.0, 1e6),
    ("sim.cameras[].cx", -1e5, 1e5),
    ("sim.cameras[].cy", -1e5, 1e5),
    ("sim.cameras[].distortion.k1", -10.0, 10.0),
    ("sim.cameras[].distortion.k2", -10.0, 10.0),
    ("sim.cameras[].distortion.p1", -10.0, 10.0),
    ("sim.cameras[].distortion.p2", -10.0, 10.0),
    ("sim.cameras[].distortion.k3", -10.0, 10.0),
    ("sim.cameras[].position_mm[]", -10_000.0, 10_000.0),
    ("sim.cameras[].look_at_mm[]", -10_000.0, 10_000.0),
    ("sim.cameras[].up[]", -1e3, 1e3),
    ("sim.devices.trigger_latency_us", 0.0, 1e6),
    ("sim.devices.pattern_switch_us", 0.0, 1e6),
];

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

    #[test]
    fn output_formats_and_records_are_checked_naming_the_key() {
        let bad = |text: &str, want: &str| {
            let e = Config::parse(text, "o.toml").unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        };
        bad(
            "[output]\nformats = [\"obj\"]\n",
            "o.toml: output.formats: must include \"png\"",
        );
        bad("[output]\nformats = []\n", "output.formats: must include");
        bad("[output]\nformats = [\"jpeg\"]\n", "jpeg");
        bad("[output]\nfinger = \"right-toe\"\n", "right-toe");
        bad(
            "[output.records]\nimpression = 5\n",
            "output.records.impression: 5 is not",
        );
        bad("[output.records]\nimpression = 300\n", "impression");
        bad(
            "[output.records]\ntransaction_type = \"A B\"\n",
            "transaction_type",
        );
        bad(
            "[output.records]\nsource_agency = \"\"\n",
            "output.records.source_agency",
        );
        bad(
            "[output.records]\ndevice_serial = \"x\u{1d}y\"\n",
            "device_serial",
        );
        bad(
            "[output.records]\nwsq_bitrate = 20.0\n",
            "output.records.wsq_bitrate",
        );
        let ok = Config::parse(
            "[output]\nformats = [\"png\", \"wsq\", \"an2k\"]\nfinger = \"left-index\"\n",
            "ok.toml",
        )
        .unwrap();
        assert_eq!(ok.file.output.finger.code(), 7);
    }

    /// Every numeric key of the built-in config and of config/scanner.toml has a range, and a
    /// value just outside each range is refused naming the key.
    #[test]
    fn every_numeric_key_has_a_range_that_is_enforced() {
        for (text, name) in [
            (BUILTIN_SIM, "sim.toml"),
            (include_str!("../config/scanner.toml"), "scanner.toml"),
        ] {
            let cfg = Config::parse(text, name).unwrap();
            let v = toml::Value::try_from(&cfg.file).unwrap();
            let mut leaves = Vec::new();
            numeric_leaves(&v, String::new(), String::new(), &mut leaves);
            let missing: Vec<_> = leaves
                .iter()
                .filter(|l| !RANGES.iter().any(|r| r.0 == l.1))
                .map(|l| l.1.clone())
                .collect();
            assert!(missing.is_empty(), "{name}: no range for {missing:?}");
        }
        let e = Config::parse("[unwrap]\nppi = 1e9\n", "a.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.toml: unwrap.ppi: must be in [100, 2000]"),
            "{e}"
        );
        let e = Config::parse("[unwrap.knn]\nk = 0\n", "b.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unwrap.knn.k"), "{e}");
        let e = Config::parse("[[sim.cameras]]\nwidth = 1000000000\n", "c.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("sim.cameras[0].width"), "{e}");
    }

    /// docs/config.md's "Ranges" table is [`RANGES`], line for line.
    #[test]
    fn the_ranges_are_documented() {
        let doc = include_str!("../docs/config.md");
        let missing: Vec<String> = RANGES
            .iter()
            .map(|(k, lo, hi)| format!("| `{k}` | {lo} | {hi} |"))
            .filter(|l| !doc.contains(l.as_str()))
            .collect();
        assert!(
            missing.is_empty(),
            "docs/config.md lacks:\n{}",
            missing.join("\n")
        );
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
