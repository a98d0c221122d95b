//! `rollscan import`: a folder of another system's frames plus its calibration → a validated
//! rollscan frame set (docs/import.md).
//!
//! Everything is checked before anything is written: the calibration (every key known, every
//! number bounded, [`calibration`]), the schedule, that each camera has exactly the schedule's
//! number of frames, that every frame has its camera's calibrated size and all one bit depth.
//! The frame set is then written atomically, as `rollscan simulate` writes one, and replays like
//! any other.

pub mod calibration;
pub mod filestorage;
pub mod frames;

use crate::algo::phase::{FringeOrientation, PatternLevel, PatternSchedule};
use crate::hw::replay::{WriteOptions, write_frameset_with};
use crate::types::{Frame, FrameSet, RigCalibration};
use frames::{GrayRule, SortRule};
use std::path::{Path, PathBuf};

/// Largest calibration file read, bytes.
pub const MAX_CALIBRATION_BYTES: u64 = 1 << 20;

/// What to import.
pub struct ImportOptions {
    /// The folder of frames.
    pub src: PathBuf,
    /// OpenCV FileStorage calibration (YAML or XML).
    pub calibration: PathBuf,
    pub schedule: PatternSchedule,
    /// Per camera id, a file-name glob relative to `src` (e.g. `cam0/*.bmp`); cameras not named
    /// take `*` (one camera) or `<id>/*` (several).
    pub frames: Vec<(String, String)>,
    pub sort: SortRule,
    pub gray: GrayRule,
    /// The camera id of a stereo-layout calibration (which names no camera).
    pub camera_id: String,
}

/// Parses a schedule name: `N-step:P1,P2,…` (N steps at each of the periods, coarsest first,
/// the first ≤ 1 so its phase is absolute: `3-step:1,16` is 3-step phase shifting at 16 periods
/// with a 3-step unit-frequency cue, `4-step:1,8,64` rollscan's default), or levels spelt
/// `PERIODSxSTEPS,…` (`1x3,16x4`).
pub fn parse_schedule(
    spec: &str,
    orientation: FringeOrientation,
    shift_sign: i32,
) -> Result<PatternSchedule, String> {
    let bad = |why: String| format!("schedule {spec:?}: {why}");
    let num = |s: &str, what: &str| -> Result<f64, String> {
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| bad(format!("{what} {s:?} is not a number")))
    };
    let steps_of = |s: &str| -> Result<u32, String> {
        s.trim()
            .parse::<u32>()
            .ok()
            .filter(|n| (3..=64).contains(n))
            .ok_or_else(|| bad(format!("steps {s:?} must be an integer in [3, 64]")))
    };
    let levels: Vec<PatternLevel> = if let Some((n, periods)) = spec.split_once("-step:") {
        let steps = steps_of(n)?;
        periods
            .split(',')
            .map(|p| {
                Ok(PatternLevel {
                    periods: num(p, "periods")?,
                    steps,
                })
            })
            .collect::<Result<_, String>>()?
    } else {
        spec.split(',')
            .map(|l| {
                let (p, n) = l
                    .split_once('x')
                    .ok_or_else(|| bad(format!("level {l:?} is not PERIODSxSTEPS")))?;
                Ok(PatternLevel {
                    periods: num(p, "periods")?,
                    steps: steps_of(n)?,
                })
            })
            .collect::<Result<_, String>>()?
    };
    if levels.len() > 8 {
        return Err(bad("at most 8 levels".into()));
    }
    if let Some(l) = levels.iter().find(|l| l.periods > 10_000.0) {
        return Err(bad(format!("periods {} beyond 10000", l.periods)));
    }
    let s = PatternSchedule {
        orientation,
        shift_sign,
        levels,
    };
    s.validate().map_err(&bad)?;
    Ok(s)
}

/// Why an import failed.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ImportError(pub String);

/// Reads the calibration file (OpenCV FileStorage YAML or XML).
pub fn read_calibration(path: &Path, camera_id: &str) -> Result<RigCalibration, ImportError> {
    let e = |why: String| ImportError(format!("{}: {why}", path.display()));
    let meta = std::fs::metadata(path).map_err(|x| e(format!("cannot read: {x}")))?;
    if meta.len() > MAX_CALIBRATION_BYTES {
        return Err(e(format!(
            "{} bytes; a calibration file is at most {MAX_CALIBRATION_BYTES}",
            meta.len()
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|x| e(format!("cannot read: {x}")))?;
    let tree = filestorage::parse(&text).map_err(&e)?;
    let cal = calibration::rig_from_filestorage(&tree, camera_id).map_err(&e)?;
    cal.validate().map_err(&e)?;
    Ok(cal)
}

/// Imports a frame folder into a frame set at `out` (which must not exist); returns its path.
pub fn import(opts: &ImportOptions, out: &Path) -> Result<PathBuf, ImportError> {
    let cal = read_calibration(&opts.calibration, &opts.camera_id)?;
    for (id, _) in &opts.frames {
        if !cal.cameras.iter().any(|c| &c.id == id) {
            return Err(ImportError(format!(
                "--frames {id}=…: the calibration {} has no camera {id:?} (it has {})",
                opts.calibration.display(),
                cal.cameras
                    .iter()
                    .map(|c| format!("{:?}", c.id))
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
    }
    let n_pat = opts.schedule.frame_count();
    let mut all = Vec::new();
    let mut depth: Option<(u8, PathBuf)> = None;
    for cam in &cal.cameras {
        let glob = opts
            .frames
            .iter()
            .find(|(id, _)| *id == cam.id)
            .map(|(_, g)| g.clone())
            .unwrap_or_else(|| {
                if cal.cameras.len() == 1 {
                    "*".into()
                } else {
                    format!("{}/*", cam.id)
                }
            });
        let files = frames::find_frames(&opts.src, &glob, opts.sort).map_err(ImportError)?;
        if files.len() != n_pat {
            return Err(ImportError(format!(
                "camera {:?}: {} frame files match {:?} in {}, the schedule has {n_pat} patterns",
                cam.id,
                files.len(),
                glob,
                opts.src.display()
            )));
        }
        let want = (cam.model.width, cam.model.height);
        let mut cam_frames = Vec::with_capacity(n_pat);
        for f in &files {
            let r = frames::read_frame(f, want, opts.gray).map_err(ImportError)?;
            let bits = r.pixels.bit_depth();
            match &depth {
                None => depth = Some((bits, f.clone())),
                Some((d, first)) if *d != bits => {
                    return Err(ImportError(format!(
                        "{}: {bits}-bit, but {} is {d}-bit: all frames need one bit depth",
                        f.display(),
                        first.display()
                    )));
                }
                _ => {}
            }
            cam_frames.push(Frame {
                width: r.width,
                height: r.height,
                pixels: r.pixels,
                sequence: 0,
                timestamp_us: 0,
            });
        }
        all.push(cam_frames);
    }
    let fs = FrameSet {
        calibration: cal,
        schedule: opts.schedule.clone(),
        frames: all,
    };
    write_frameset_with(
        out,
        &fs,
        None,
        &WriteOptions {
            source: "imported",
            timing: false,
        },
    )
    .map_err(|e| ImportError(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_names() {
        let v = FringeOrientation::Vertical;
        let s = parse_schedule("3-step:1,16", v, -1).unwrap();
        assert_eq!(s.levels.len(), 2);
        assert_eq!(
            (s.levels[1].periods, s.levels[1].steps, s.shift_sign),
            (16.0, 3, -1)
        );
        assert_eq!(
            parse_schedule("4-step:1,8,64", v, 1).unwrap(),
            PatternSchedule::default()
        );
        let s = parse_schedule("1x3,16x4", v, 1).unwrap();
        assert_eq!(s.levels[1].steps, 4);
        for (bad, want) in [
            ("3-step:8,64", "coarsest"),
            ("2-step:1,16", "steps"),
            ("1x3,16", "PERIODSxSTEPS"),
            ("3-step:1,x", "not a number"),
            ("1000000000-step:1", "steps"),
        ] {
            let e = parse_schedule(bad, v, 1).unwrap_err();
            assert!(e.contains(want), "{bad}: {e}");
        }
    }
}
