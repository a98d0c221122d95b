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

/// Which rig `scan` drives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RigKind {
    /// The simulated projector and cameras of `[sim]`.
    #[default]
    Sim,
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
}

impl Default for OutputParams {
    fn default() -> Self {
        OutputParams {
            spool_dir: PathBuf::from("scans"),
            ply: PlyEncoding::Binary,
            ridges_ply: false,
        }
    }
}

/// The whole file, as written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FileConfig {
    pub rig: RigKind,
    pub output: OutputParams,
    pub patterns: PatternSchedule,
    pub decode: DecodeParams,
    pub merge: MergeParams,
    pub unwrap: UnwrapParams,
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
        let d = &f.decode;
        if !(d.min_modulation > 0.0 && d.min_modulation < 1.0) {
            return Err(self.invalid(
                "decode.min_modulation",
                format!("must be in (0, 1), not {}", d.min_modulation),
            ));
        }
        if !(d.max_order_residual_rad > 0.0 && d.max_order_residual_rad < std::f32::consts::PI) {
            return Err(self.invalid(
                "decode.max_order_residual_rad",
                format!("must be in (0, π), not {}", d.max_order_residual_rad),
            ));
        }
        if !(d.noise_dn >= 0.0 && d.noise_dn.is_finite()) {
            return Err(self.invalid("decode.noise_dn", "must be ≥ 0"));
        }
        if !(d.edge_margin_px >= 0.0 && d.edge_margin_px.is_finite()) {
            return Err(self.invalid("decode.edge_margin_px", "must be ≥ 0"));
        }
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
        if u.flatten.landmarks < 3 {
            return Err(self.invalid("unwrap.flatten.landmarks", "at least 3"));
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
