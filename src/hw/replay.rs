//! Recorded frame sets on disk: writing (`rollscan simulate`, recording) and reading (`replay`).
//!
//! A frame set is a folder with a versioned manifest, `frameset.toml`, that carries the rig
//! calibration, the pattern schedule, the camera ids and every frame's sequence number, timestamp
//! and file; the frames are 8- or 16-bit grayscale PNGs. A simulated set adds ground truth under
//! `truth/`. docs/frameset.md documents the format. Reading validates everything before any
//! decoding: an error names the file and the field at fault.

use crate::algo::camera::{Distortion, Pinhole};
use crate::algo::phase::PatternSchedule;
use crate::output::{self, NpyElement, StagingDir, npy_bytes, read_npy};
use crate::types::{Device, Frame, FrameSet, Pixels, RigCalibration};
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

pub const MANIFEST: &str = "frameset.toml";
pub const FORMAT: &str = "rollscan-frameset";
pub const VERSION: u32 = 1;

/// Why a frame set cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum FrameSetError {
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error("{path}: {field}: {why}")]
    Field {
        path: PathBuf,
        field: String,
        why: String,
    },
}

/// A calibrated device as the manifest stores it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceEntry {
    pub id: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
    /// World → device rotation, rows.
    pub rotation: [[f64; 3]; 3],
    /// World → device translation, mm.
    pub translation_mm: [f64; 3],
}

impl DeviceEntry {
    pub fn from_device(d: &Device) -> DeviceEntry {
        let m = &d.model;
        let r = &m.rotation;
        DeviceEntry {
            id: d.id.clone(),
            width: m.width,
            height: m.height,
            fx: m.fx,
            fy: m.fy,
            cx: m.cx,
            cy: m.cy,
            distortion: m.distortion,
            rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
            translation_mm: [m.translation_mm.x, m.translation_mm.y, m.translation_mm.z],
        }
    }

    pub fn to_device(&self) -> Device {
        let r = &self.rotation;
        Device {
            id: self.id.clone(),
            model: Pinhole {
                width: self.width,
                height: self.height,
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
                distortion: self.distortion,
                rotation: Matrix3::new(
                    r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
                ),
                translation_mm: Vector3::from(self.translation_mm),
            },
        }
    }
}

/// One frame's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameEntry {
    pub camera: String,
    /// Index into the pattern schedule.
    pub pattern: usize,
    /// The camera's frame number; optional (imported sets from other systems may have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<u64>,
    /// Exposure start, device clock, µs; optional like `sequence`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp_us: Option<u64>,
    pub file: String,
}

/// Ground-truth files of a simulated set (paths relative to the folder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthEntry {
    pub seed: u64,
    pub print: String,
    pub minutiae: String,
    pub grid: String,
    /// Truth for the unwrap metrics (print area, grid, geodesics, minutiae pairs), JSON.
    pub unwrap: String,
    /// The finger's offset from its frame-0 pose at every frame, JSON (absent before
    /// `[sim.motion]` existed: a still finger).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<String>,
    pub cameras: Vec<CameraTruthFiles>,
}

/// Per-camera truth arrays (.npy, row-major H × W [× k], float32 unless noted).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTruthFiles {
    pub camera: String,
    /// uint8 flags: bit 0 the ray hits the finger, bit 1 the projector lights that point.
    pub flags: String,
    /// Ridged hit point, world mm (NaN where no hit), × 3.
    pub hit: String,
    /// Depth of the hit along the camera's optical axis, mm.
    pub depth: String,
    /// Projector coordinates (u, v) of the hit, pixels (NaN where not lit), × 2.
    pub proj: String,
    /// Rolled coordinates (s, t), mm, × 2.
    pub st: String,
    /// Base-surface normal under the hit, × 3.
    pub base_normal: String,
    /// Ridge height of the hit above the base surface, mm.
    pub ridge: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub created_by: String,
    /// "simulated", "hardware" or "imported".
    pub source: String,
    pub bit_depth: u8,
    pub patterns: PatternSchedule,
    pub projector: DeviceEntry,
    pub cameras: Vec<DeviceEntry>,
    pub frames: Vec<FrameEntry>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthEntry>,
}

/// Per-camera truth arrays read back from a simulated set.
#[derive(Clone, Debug)]
pub struct CameraTruth {
    pub flags: Vec<u8>,
    pub hit: Vec<[f32; 3]>,
    pub proj: Vec<[f32; 2]>,
    pub st: Vec<[f32; 2]>,
    pub base_normal: Vec<[f32; 3]>,
    pub ridge: Vec<f32>,
}

/// Ground truth to record beside the frames.
pub struct TruthFiles<'a> {
    pub seed: u64,
    /// PNG bytes of the truth print.
    pub print_png: Vec<u8>,
    pub minutiae_json: Vec<u8>,
    pub grid_json: Vec<u8>,
    pub unwrap_json: Vec<u8>,
    /// The finger's offset at every frame of the sequence (`[sim.motion]`), JSON.
    pub motion_json: Vec<u8>,
    pub cameras: Vec<CameraTruthRef<'a>>,
}

/// Borrowed per-camera truth to write.
pub struct CameraTruthRef<'a> {
    pub flags: &'a [u8],
    pub hit: &'a [[f32; 3]],
    pub proj: &'a [[f32; 2]],
    pub st: &'a [[f32; 2]],
    pub base_normal: &'a [[f32; 3]],
    pub ridge: &'a [f32],
}

/// How a frame set is labelled when written.
pub struct WriteOptions<'a> {
    /// `source` in the manifest: "simulated", "hardware" or "imported".
    pub source: &'a str,
    /// Write the frames' sequence numbers and timestamps (false when the source has none).
    pub timing: bool,
}

/// Writes `fs` (and truth) as a frame set folder at `dir`, atomically: nothing appears at `dir`
/// unless every file was written.
pub fn write_frameset(
    dir: &Path,
    fs: &FrameSet,
    truth: Option<&TruthFiles>,
) -> Result<PathBuf, FrameSetError> {
    let source = if truth.is_some() {
        "simulated"
    } else {
        "hardware"
    };
    write_frameset_with(
        dir,
        fs,
        truth,
        &WriteOptions {
            source,
            timing: true,
        },
    )
}

/// [`write_frameset`] with the manifest's labels given.
pub fn write_frameset_with(
    dir: &Path,
    fs: &FrameSet,
    truth: Option<&TruthFiles>,
    opts: &WriteOptions,
) -> Result<PathBuf, FrameSetError> {
    let io = |why: std::io::Error| FrameSetError::File {
        path: dir.to_path_buf(),
        why: why.to_string(),
    };
    let stage = StagingDir::new(dir).map_err(io)?;
    let bit_depth = fs
        .frames
        .first()
        .and_then(|f| f.first())
        .map_or(8, |f| f.pixels.bit_depth());
    let mut frames = Vec::new();
    for (ci, cam) in fs.calibration.cameras.iter().enumerate() {
        for (k, f) in fs.frames[ci].iter().enumerate() {
            let file = format!("{}/{:03}.png", cam.id, k);
            let bytes = match &f.pixels {
                Pixels::U8(v) => output::png_gray8(f.width, f.height, v, None),
                Pixels::U16(v) => output::png_gray16(f.width, f.height, v),
            };
            stage.write(&file, &bytes).map_err(io)?;
            frames.push(FrameEntry {
                camera: cam.id.clone(),
                pattern: k,
                sequence: opts.timing.then_some(f.sequence),
                timestamp_us: opts.timing.then_some(f.timestamp_us),
                file,
            });
        }
    }
    let truth_entry = match truth {
        None => None,
        Some(t) => {
            stage.write("truth/print.png", &t.print_png).map_err(io)?;
            stage
                .write("truth/minutiae.json", &t.minutiae_json)
                .map_err(io)?;
            stage.write("truth/grid.json", &t.grid_json).map_err(io)?;
            stage
                .write("truth/unwrap.json", &t.unwrap_json)
                .map_err(io)?;
            stage
                .write("truth/motion.json", &t.motion_json)
                .map_err(io)?;
            let mut cams = Vec::new();
            for (cam, ct) in fs.calibration.cameras.iter().zip(&t.cameras) {
                let (w, h) = (cam.model.width as usize, cam.model.height as usize);
                let p = |name: &str| format!("truth/{}_{name}.npy", cam.id);
                let files = CameraTruthFiles {
                    camera: cam.id.clone(),
                    flags: p("flags"),
                    hit: p("hit"),
                    depth: p("depth"),
                    proj: p("proj"),
                    st: p("st"),
                    base_normal: p("base_normal"),
                    ridge: p("ridge"),
                };
                let depth = ct.hit.iter().map(|q| {
                    let v = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                    cam.model.to_device(&v).z as f32
                });
                let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
                let flat2 = |v: &[[f32; 2]]| v.iter().flatten().copied().collect::<Vec<f32>>();
                let writes: [(&str, Vec<u8>); 7] = [
                    (&files.flags, npy_bytes(&[h, w], ct.flags.iter().copied())),
                    (&files.hit, npy_bytes(&[h, w, 3], flat3(ct.hit))),
                    (&files.depth, npy_bytes(&[h, w], depth)),
                    (&files.proj, npy_bytes(&[h, w, 2], flat2(ct.proj))),
                    (&files.st, npy_bytes(&[h, w, 2], flat2(ct.st))),
                    (
                        &files.base_normal,
                        npy_bytes(&[h, w, 3], flat3(ct.base_normal)),
                    ),
                    (&files.ridge, npy_bytes(&[h, w], ct.ridge.iter().copied())),
                ];
                for (name, bytes) in writes {
                    stage.write(name, &bytes).map_err(io)?;
                }
                cams.push(files);
            }
            Some(TruthEntry {
                seed: t.seed,
                print: "truth/print.png".into(),
                minutiae: "truth/minutiae.json".into(),
                grid: "truth/grid.json".into(),
                unwrap: "truth/unwrap.json".into(),
                motion: Some("truth/motion.json".into()),
                cameras: cams,
            })
        }
    };
    let manifest = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        created_by: format!("rollscan {}", env!("CARGO_PKG_VERSION")),
        source: opts.source.into(),
        bit_depth,
        patterns: fs.schedule.clone(),
        projector: DeviceEntry::from_device(&fs.calibration.projector),
        cameras: fs
            .calibration
            .cameras
            .iter()
            .map(DeviceEntry::from_device)
            .collect(),
        frames,
        truth: truth_entry,
    };
    let text = toml::to_string(&manifest).map_err(|e| FrameSetError::File {
        path: dir.join(MANIFEST),
        why: e.to_string(),
    })?;
    stage
        .write(
            MANIFEST,
            format!("# rollscan frame set — see docs/frameset.md\n{text}").as_bytes(),
        )
        .map_err(io)?;
    stage.commit().map_err(io)
}

/// A frame set read from disk, with its manifest.
pub struct LoadedFrameSet {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub frames: FrameSet,
}

/// Resolves a manifest path inside `dir`, refusing absolute paths, `..` and links that leave it.
fn inside(dir: &Path, rel: &str, field: &str) -> Result<PathBuf, FrameSetError> {
    let manifest = dir.join(MANIFEST);
    let bad = |why: String| FrameSetError::Field {
        path: manifest.clone(),
        field: field.to_string(),
        why,
    };
    let p = Path::new(rel);
    if rel.is_empty() || p.components().any(|c| !matches!(c, Component::Normal(_))) {
        return Err(bad(format!(
            "path {rel:?} points outside the frame set folder"
        )));
    }
    let full = dir.join(p);
    let (canon_dir, canon) = (
        dir.canonicalize()
            .map_err(|e| bad(format!("{}: {e}", dir.display())))?,
        full.canonicalize().map_err(|e| FrameSetError::File {
            path: full.clone(),
            why: format!("cannot open ({e}), named by {field}"),
        })?,
    );
    if !canon.starts_with(&canon_dir) {
        return Err(bad(format!(
            "path {rel:?} resolves outside the frame set folder"
        )));
    }
    Ok(full)
}

/// Reads a file of at most `max` bytes (`crate::limits`).
fn read_file(path: &Path, max: u64) -> Result<Vec<u8>, FrameSetError> {
    crate::limits::read_bounded(path, max).map_err(|why| FrameSetError::File {
        path: path.to_path_buf(),
        why,
    })
}

/// A manifest that passed every check that needs no frame file: its devices, its schedule and
/// which frame entry fills each (camera, pattern) slot.
pub struct CheckedManifest {
    pub manifest: Manifest,
    pub calibration: RigCalibration,
    /// `slots[camera][pattern]`: the index into `manifest.frames`.
    pub slots: Vec<Vec<usize>>,
}

/// Reads and validates a frame set folder.
pub fn read_frameset(dir: &Path) -> Result<LoadedFrameSet, FrameSetError> {
    let mpath = dir.join(MANIFEST);
    let text = String::from_utf8(read_file(&mpath, crate::limits::MAX_TEXT_FILE_BYTES)?).map_err(
        |_| FrameSetError::File {
            path: mpath.clone(),
            why: "not UTF-8 text".into(),
        },
    )?;
    let CheckedManifest {
        manifest: m,
        calibration,
        slots,
    } = check_manifest(&text, &mpath)?;
    let mut frames = Vec::with_capacity(m.cameras.len());
    for (ci, cam) in m.cameras.iter().enumerate() {
        let mut cam_frames = Vec::with_capacity(slots[ci].len());
        for &k in &slots[ci] {
            cam_frames.push(read_frame(dir, &m.frames[k], cam, m.bit_depth)?);
        }
        frames.push(cam_frames);
    }
    Ok(LoadedFrameSet {
        dir: dir.to_path_buf(),
        frames: FrameSet {
            calibration,
            schedule: m.patterns.clone(),
            frames,
        },
        manifest: m,
    })
}

/// Checks a manifest's text (`mpath` names it in errors): format and version, devices, schedule
/// (bounded by `crate::limits`), and exactly one frame entry per camera and pattern. Reads no
/// file: `fuzz/fuzz_targets/frameset.rs` feeds it any text.
pub fn check_manifest(text: &str, mpath: &Path) -> Result<CheckedManifest, FrameSetError> {
    let mpath = mpath.to_path_buf();
    let field = |f: &str, why: String| FrameSetError::Field {
        path: mpath.clone(),
        field: f.to_string(),
        why,
    };
    // Format and version first, so a newer manifest gets a clear message, not a schema error.
    let table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| FrameSetError::File {
            path: mpath.clone(),
            why: e.to_string().trim_end().to_string(),
        })?;
    match table.get("format").and_then(|v| v.as_str()) {
        Some(FORMAT) => {}
        other => {
            return Err(field(
                "format",
                format!("expected {FORMAT:?}, found {other:?}"),
            ));
        }
    }
    match table.get("version").and_then(|v| v.as_integer()) {
        Some(v) if v == VERSION as i64 => {}
        Some(v) => {
            return Err(field(
                "version",
                format!("unknown manifest version {v} (this rollscan reads version {VERSION})"),
            ));
        }
        None => return Err(field("version", "missing".into())),
    }
    let m: Manifest = toml::from_str(text).map_err(|e| FrameSetError::File {
        path: mpath.clone(),
        why: e.to_string().trim_end().to_string(),
    })?;
    if m.bit_depth != 8 && m.bit_depth != 16 {
        return Err(field(
            "bit_depth",
            format!("must be 8 or 16, not {}", m.bit_depth),
        ));
    }
    m.patterns.validate().map_err(|e| field("patterns", e))?;
    let calibration = RigCalibration {
        projector: m.projector.to_device(),
        cameras: m.cameras.iter().map(|c| c.to_device()).collect(),
    };
    if let Err(e) = m.projector.to_device().model.validate() {
        return Err(field("projector", e.to_string()));
    }
    for (i, c) in calibration.cameras.iter().enumerate() {
        c.model
            .validate()
            .map_err(|e| field(&format!("cameras[{i}] ({:?})", c.id), e.to_string()))?;
    }
    if calibration.cameras.is_empty() {
        return Err(field("cameras", "no cameras".into()));
    }
    let index: HashMap<&str, usize> = m
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| (c.id.as_str(), i))
        .collect();
    if index.len() != m.cameras.len() {
        return Err(field("cameras", "camera ids are not unique".into()));
    }
    let n_pat = m.patterns.frame_count();
    let mut slots: Vec<Vec<Option<usize>>> = vec![vec![None; n_pat]; m.cameras.len()];
    for (k, f) in m.frames.iter().enumerate() {
        let fname = format!("frames[{k}]");
        let ci = *index.get(f.camera.as_str()).ok_or_else(|| {
            field(
                &format!("{fname}.camera"),
                format!("unknown camera {:?}", f.camera),
            )
        })?;
        if f.pattern >= n_pat {
            return Err(field(
                &format!("{fname}.pattern"),
                format!(
                    "extra frame: pattern {} but the schedule has {n_pat} patterns",
                    f.pattern
                ),
            ));
        }
        if slots[ci][f.pattern].is_some() {
            return Err(field(
                &fname,
                format!(
                    "extra frame: camera {:?} pattern {} appears twice",
                    f.camera, f.pattern
                ),
            ));
        }
        slots[ci][f.pattern] = Some(k);
    }
    let mut filled = Vec::with_capacity(m.cameras.len());
    for (ci, cam) in m.cameras.iter().enumerate() {
        let mut row = Vec::with_capacity(n_pat);
        for (k, slot) in slots[ci].iter().enumerate() {
            row.push(slot.ok_or_else(|| {
                field(
                    "frames",
                    format!("missing frame: camera {:?} pattern {k}", cam.id),
                )
            })?);
        }
        filled.push(row);
    }
    Ok(CheckedManifest {
        manifest: m,
        calibration,
        slots: filled,
    })
}

fn read_frame(
    dir: &Path,
    f: &FrameEntry,
    cam: &DeviceEntry,
    bit_depth: u8,
) -> Result<Frame, FrameSetError> {
    let path = inside(dir, &f.file, "frames.file")?;
    let bad = |why: String| FrameSetError::File {
        path: path.clone(),
        why,
    };
    // The header's size is compared with the calibration before any pixel is decoded.
    let bytes = read_file(&path, crate::limits::MAX_PNG_BYTES)?;
    let img = output::read_gray_png_as(&bytes, Some((cam.width, cam.height))).map_err(|why| {
        bad(if why.contains("expected") {
            format!(
                "frame is {why}, the size camera {:?} is calibrated at",
                cam.id
            )
        } else {
            why
        })
    })?;
    if img.bit_depth != bit_depth {
        return Err(bad(format!(
            "frame is {}-bit, the manifest says bit_depth = {bit_depth}",
            img.bit_depth
        )));
    }
    Ok(Frame {
        width: img.width,
        height: img.height,
        pixels: if bit_depth == 8 {
            Pixels::U8(img.samples8)
        } else {
            Pixels::U16(img.samples16)
        },
        sequence: f.sequence.unwrap_or(0),
        timestamp_us: f.timestamp_us.unwrap_or(0),
    })
}

fn read_array<T: NpyElement>(
    dir: &Path,
    rel: &str,
    field: &str,
    shape: &[usize],
) -> Result<Vec<T>, FrameSetError> {
    let path = inside(dir, rel, field)?;
    // The expected shape (a calibrated camera's, so within the limits) bounds the file: its
    // data plus a header.
    let max = shape.iter().product::<usize>() as u64 * T::SIZE as u64 + 64 * 1024;
    read_npy(&read_file(&path, max)?, shape).map_err(|why| FrameSetError::File { path, why })
}

/// Reads the per-camera truth arrays of a simulated set (in calibration camera order).
pub fn read_camera_truth(set: &LoadedFrameSet) -> Result<Option<Vec<CameraTruth>>, FrameSetError> {
    let Some(t) = &set.manifest.truth else {
        return Ok(None);
    };
    let mut out = Vec::new();
    for cam in &set.manifest.cameras {
        let files = t
            .cameras
            .iter()
            .find(|c| c.camera == cam.id)
            .ok_or_else(|| FrameSetError::Field {
                path: set.dir.join(MANIFEST),
                field: "truth.cameras".into(),
                why: format!("no truth for camera {:?}", cam.id),
            })?;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let d = &set.dir;
        let to3 = |v: Vec<f32>| v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let to2 = |v: Vec<f32>| v.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        out.push(CameraTruth {
            flags: read_array(d, &files.flags, "truth.cameras.flags", &[h, w])?,
            hit: to3(read_array(d, &files.hit, "truth.cameras.hit", &[h, w, 3])?),
            proj: to2(read_array(
                d,
                &files.proj,
                "truth.cameras.proj",
                &[h, w, 2],
            )?),
            st: to2(read_array(d, &files.st, "truth.cameras.st", &[h, w, 2])?),
            base_normal: to3(read_array(
                d,
                &files.base_normal,
                "truth.cameras.base_normal",
                &[h, w, 3],
            )?),
            ridge: read_array(d, &files.ridge, "truth.cameras.ridge", &[h, w])?,
        });
    }
    Ok(Some(out))
}

/// Reads a simulated set's unwrap truth and truth print: the print as (width, height, ppi, gray).
pub fn read_unwrap_truth(
    set: &LoadedFrameSet,
) -> Result<Option<(crate::hw::sim::truth::UnwrapTruth, crate::output::GrayPng)>, FrameSetError> {
    let Some(t) = &set.manifest.truth else {
        return Ok(None);
    };
    let path = inside(&set.dir, &t.unwrap, "truth.unwrap")?;
    let truth = serde_json::from_slice(&read_file(&path, crate::limits::MAX_TEXT_FILE_BYTES)?)
        .map_err(|e| FrameSetError::File {
            path: path.clone(),
            why: format!("not valid unwrap truth: {e}"),
        })?;
    let ppath = inside(&set.dir, &t.print, "truth.print")?;
    let print = output::read_gray_png(&read_file(&ppath, crate::limits::MAX_PNG_BYTES)?)
        .map_err(|why| FrameSetError::File { path: ppath, why })?;
    Ok(Some((truth, print)))
}
