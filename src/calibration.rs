//! `rollscan calibrate`: target captures on disk (docs/calibration.md), the simulator's and the
//! daemon's writers of them, and the job that turns them into a rig calibration with a report.
//!
//! A capture folder holds, per pose of the printed checkerboard, every camera's view of it under
//! the projector's white light and under the phase schedule in both fringe orientations (u: the
//! projector's columns, v: its rows). Per pose and camera the board is detected in the white
//! frame; both schedules are decoded per pixel and every corner gets its projector coordinate by
//! a local homography; then every device is calibrated alone and all of them together
//! ([`crate::algo::calibrate::calibrate_rig`], the projector the reference).

use crate::algo::calibrate::{
    CalibrateParams, NamedImage, RigCalibrationResult, View, calibrate_rig, projector_corners,
    views_from_images,
};
use crate::algo::phase::{DecodeParams, FringeOrientation, PatternSchedule};
use crate::algo::target::{Board, Gray};
use crate::hw::replay::DeviceEntry;
use crate::types::{Device, Pixels, RigCalibration};
use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The manifest's file name.
pub const MANIFEST: &str = "captures.toml";
pub const FORMAT: &str = "rollscan-target-captures";
pub const VERSION: u32 = 1;
/// Most poses a capture folder may list.
pub const MAX_POSES: usize = 1000;
/// A projector view needs this share of the board's corners decoded.
pub const MIN_PROJECTOR_SHARE: f64 = 0.8;

/// A device as the manifest names it: id and image size (what calibration is to find).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSize {
    pub id: String,
    pub width: u32,
    pub height: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseEntry {
    pub name: String,
}

/// `captures.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub created_by: String,
    /// "simulated" or "hardware".
    pub source: String,
    /// 8 or 16.
    pub bit_depth: u8,
    pub target: Board,
    /// The schedule shown at every pose, once per orientation (its own `orientation` is unused).
    pub patterns: PatternSchedule,
    pub projector: DeviceSize,
    pub cameras: Vec<DeviceSize>,
    pub poses: Vec<PoseEntry>,
    /// Simulated captures: the rig's true calibration, as `calibration.toml` holds one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<String>,
}

/// A name that becomes a path component: 1–64 of `A–Z a–z 0–9 . _ -`, not starting with a dot.
fn check_name(name: &str, field: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if !ok {
        bail!("{field}: {name:?} must be 1–64 of A–Z a–z 0–9 . _ - and not start with a dot");
    }
    Ok(())
}

/// The frame files of one camera at one pose, relative to the capture folder.
pub fn frame_file(pose: &str, camera: &str, frame: &FrameName) -> String {
    format!("{pose}/{}", camera_file(camera, frame))
}

/// A frame's file relative to its pose's folder.
fn camera_file(camera: &str, frame: &FrameName) -> String {
    match frame {
        FrameName::White => format!("{camera}/white.png"),
        FrameName::U(k) => format!("{camera}/u-{k:03}.png"),
        FrameName::V(k) => format!("{camera}/v-{k:03}.png"),
    }
}

/// Adds one pose to the capture folder `dir` (created if need be): `frames[c]` are camera c's
/// frames in [`frame_names`] order, as `acquire::calibration_table` shows them. `m` is the
/// folder's manifest so far (no poses for a new folder). The pose's folder is staged and renamed
/// into place, then the manifest replaced atomically, so a crash leaves the folder as it was
/// (at worst with an unlisted pose folder, which readers ignore). Returns the new manifest.
pub fn add_pose(
    dir: &Path,
    m: &Manifest,
    name: &str,
    frames: &[Vec<crate::types::Frame>],
    truth: Option<&RigCalibration>,
) -> Result<Manifest> {
    check_name(name, "pose")?;
    let names = frame_names(&m.patterns);
    if frames.len() != m.cameras.len() {
        bail!(
            "{} cameras of frames for {} cameras",
            frames.len(),
            m.cameras.len()
        );
    }
    crate::output::create_private_dir(dir)
        .with_context(|| format!("{}: cannot create", dir.display()))?;
    let stage = crate::output::StagingDir::new(&dir.join(name))
        .with_context(|| format!("{}: cannot stage pose {name}", dir.display()))?;
    let mut depth = None;
    for (cam, fr) in m.cameras.iter().zip(frames) {
        if fr.len() != names.len() {
            bail!(
                "camera {}: {} frames, not {}",
                cam.id,
                fr.len(),
                names.len()
            );
        }
        for (n, f) in names.iter().zip(fr) {
            if (f.width, f.height) != (cam.width, cam.height) {
                bail!(
                    "camera {}: a {} × {} frame, calibrated {} × {}",
                    cam.id,
                    f.width,
                    f.height,
                    cam.width,
                    cam.height
                );
            }
            let (png, d) = match &f.pixels {
                Pixels::U8(v) => (crate::output::png_gray8(f.width, f.height, v, None), 8u8),
                Pixels::U16(v) => (crate::output::png_gray16(f.width, f.height, v), 16),
            };
            if depth.is_some_and(|x| x != d) {
                bail!("camera {}: frames of mixed bit depth", cam.id);
            }
            depth = Some(d);
            stage.write(&camera_file(&cam.id, n), &png)?;
        }
    }
    let mut m = m.clone();
    if let (None, Some(t)) = (&m.truth, truth) {
        crate::output::create_private_dir(&dir.join("truth"))?;
        crate::output::write_atomic(
            &dir.join("truth/calibration.toml"),
            calibration_toml(t)?.as_bytes(),
        )?;
        m.truth = Some("truth/calibration.toml".into());
    }
    let depth = depth.unwrap_or(8);
    if !m.poses.is_empty() && m.bit_depth != depth {
        bail!(
            "{}-bit frames in a folder of {}-bit captures",
            depth,
            m.bit_depth
        );
    }
    m.bit_depth = depth;
    m.poses.push(PoseEntry { name: name.into() });
    m.validate()?;
    stage.commit()?;
    crate::output::write_atomic(&dir.join(MANIFEST), toml::to_string(&m)?.as_bytes())
        .with_context(|| format!("{}: cannot write {MANIFEST}", dir.display()))?;
    Ok(m)
}

/// The manifest of the capture folder `dir` to add a pose to: read if it exists (and then it
/// must have been captured with the same devices, schedule and target), else a new one.
pub fn session_manifest(
    dir: &Path,
    source: &str,
    target: Board,
    schedule: &PatternSchedule,
    rig: &RigCalibration,
) -> Result<Manifest> {
    let size = |d: &Device| DeviceSize {
        id: d.id.clone(),
        width: d.model.width,
        height: d.model.height,
    };
    let fresh = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        created_by: format!("rollscan {}", env!("CARGO_PKG_VERSION")),
        source: source.into(),
        bit_depth: 8,
        target,
        patterns: schedule.clone(),
        projector: size(&rig.projector),
        cameras: rig.cameras.iter().map(size).collect(),
        poses: Vec::new(),
        truth: None,
    };
    if !dir.join(MANIFEST).exists() {
        return Ok(fresh);
    }
    let old = read_manifest(dir)?;
    for (what, same) in [
        ("the target", old.target == fresh.target),
        ("the schedule", old.patterns == fresh.patterns),
        ("the projector", old.projector == fresh.projector),
        ("the cameras", old.cameras == fresh.cameras),
    ] {
        if !same {
            bail!(
                "{}: captured with other {what}; start a new session",
                dir.join(MANIFEST).display()
            );
        }
    }
    Ok(old)
}

/// Which frame of a pose: the white one, or pattern k of the schedule along u or v.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameName {
    White,
    U(usize),
    V(usize),
}

/// Every frame of one camera at one pose, in capture order: white, u 0…n−1, v 0…n−1.
pub fn frame_names(schedule: &PatternSchedule) -> Vec<FrameName> {
    let n = schedule.frame_count();
    std::iter::once(FrameName::White)
        .chain((0..n).map(FrameName::U))
        .chain((0..n).map(FrameName::V))
        .collect()
}

impl Manifest {
    /// Checks every field against its bound, naming it.
    pub fn validate(&self) -> Result<()> {
        if self.format != FORMAT {
            bail!("format: {:?} is not {FORMAT:?}", self.format);
        }
        if self.version != VERSION {
            bail!(
                "version: {} is not one this rollscan reads ({VERSION})",
                self.version
            );
        }
        if !matches!(self.bit_depth, 8 | 16) {
            bail!("bit_depth: must be 8 or 16, not {}", self.bit_depth);
        }
        self.target.validate().map_err(|e| anyhow!("target: {e}"))?;
        self.patterns
            .validate()
            .map_err(|e| anyhow!("patterns.{e}"))?;
        if self.cameras.is_empty() || self.cameras.len() > crate::limits::MAX_CAMERAS {
            bail!(
                "cameras: 1 to {} cameras, not {}",
                crate::limits::MAX_CAMERAS,
                self.cameras.len()
            );
        }
        for (field, d) in std::iter::once(("projector".to_string(), &self.projector)).chain(
            self.cameras
                .iter()
                .enumerate()
                .map(|(i, c)| (format!("cameras[{i}]"), c)),
        ) {
            check_name(&d.id, &format!("{field}.id"))?;
            crate::limits::check_image_size(d.width as u64, d.height as u64)
                .map_err(|e| anyhow!("{field}: {e}"))?;
            if d.width < 8 || d.height < 8 {
                bail!("{field}: {} × {} is too small", d.width, d.height);
            }
        }
        let mut ids: Vec<&str> = self.cameras.iter().map(|c| c.id.as_str()).collect();
        ids.sort();
        if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
            bail!("cameras: duplicate id {:?}", w[0]);
        }
        if self.poses.is_empty() || self.poses.len() > MAX_POSES {
            bail!("poses: 1 to {MAX_POSES} poses, not {}", self.poses.len());
        }
        let mut names: Vec<&str> = self.poses.iter().map(|p| p.name.as_str()).collect();
        for (i, n) in names.iter().enumerate() {
            check_name(n, &format!("poses[{i}].name"))?;
        }
        names.sort();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!("poses: duplicate name {:?}", w[0]);
        }
        Ok(())
    }
}

/// Reads and checks `DIR/captures.toml`, naming the file and field at fault.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    let bytes = crate::limits::read_bounded(&path, crate::limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let text =
        String::from_utf8(bytes).map_err(|_| anyhow!("{}: not UTF-8 text", path.display()))?;
    let m: Manifest = toml::from_str(&text)
        .map_err(|e| anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
    m.validate()
        .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(m)
}

/// One camera's frames at one pose, in [`frame_names`] order.
pub struct PoseFrames {
    pub frames: Vec<Pixels>,
}

/// Reads camera `ci`'s frames at pose `pose` (each file bounded, its size and depth checked).
pub fn read_pose(dir: &Path, m: &Manifest, pose: &str, ci: usize) -> Result<PoseFrames> {
    let cam = &m.cameras[ci];
    let mut frames = Vec::new();
    for name in frame_names(&m.patterns) {
        let rel = frame_file(pose, &cam.id, &name);
        let path = dir.join(&rel);
        let bytes = crate::limits::read_bounded(&path, crate::limits::MAX_PNG_BYTES)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let png = crate::output::read_gray_png_as(&bytes, Some((cam.width, cam.height)))
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        if png.bit_depth != m.bit_depth {
            bail!(
                "{}: {}-bit, the manifest says bit_depth = {}",
                path.display(),
                png.bit_depth,
                m.bit_depth
            );
        }
        frames.push(if png.bit_depth == 8 {
            Pixels::U8(png.samples8)
        } else {
            Pixels::U16(png.samples16)
        });
    }
    Ok(PoseFrames { frames })
}

/// Writes a capture folder: `frames(pose, camera)` gives each camera's frames at each pose in
/// [`frame_names`] order (8-bit). Atomic: the folder appears complete or not at all.
pub fn write_captures(
    out: &Path,
    m: &Manifest,
    truth: Option<&RigCalibration>,
    mut frames: impl FnMut(usize, usize) -> Vec<Vec<u8>>,
) -> Result<PathBuf> {
    m.validate()?;
    let stage = crate::output::StagingDir::new(out)
        .with_context(|| format!("{}: cannot create", out.display()))?;
    let mut m = m.clone();
    if let Some(t) = truth {
        stage.write("truth/calibration.toml", calibration_toml(t)?.as_bytes())?;
        m.truth = Some("truth/calibration.toml".into());
    }
    let names = frame_names(&m.patterns);
    for (pi, pose) in m.poses.iter().enumerate() {
        for (ci, cam) in m.cameras.iter().enumerate() {
            let f = frames(pi, ci);
            if f.len() != names.len() {
                bail!(
                    "{}/{}: {} frames, not {}",
                    pose.name,
                    cam.id,
                    f.len(),
                    names.len()
                );
            }
            for (name, px) in names.iter().zip(&f) {
                let png = crate::output::png_gray8(cam.width, cam.height, px, None);
                stage.write(&frame_file(&pose.name, &cam.id, name), &png)?;
            }
        }
    }
    stage.write(MANIFEST, toml::to_string(&m)?.as_bytes())?;
    Ok(stage.commit()?)
}

/// The calibration file rollscan reads (`calibration =` in the config): `[projector]` and
/// `[[cameras]]` device entries.
pub fn calibration_toml(rig: &RigCalibration) -> Result<String> {
    #[derive(Serialize)]
    struct File {
        projector: DeviceEntry,
        cameras: Vec<DeviceEntry>,
    }
    Ok(format!(
        "# rollscan rig calibration (docs/calibration.md). Pose convention: X_device = rotation · \
         X_world + translation_mm.\n{}",
        toml::to_string(&File {
            projector: DeviceEntry::from_device(&rig.projector),
            cameras: rig.cameras.iter().map(DeviceEntry::from_device).collect(),
        })?
    ))
}

/// Simulated target captures: `poses` seeded poses of the config's target (`[calibrate]
/// target`) in front of the simulated rig (tilted up to 30°, the centre within ±3, ±2.5, ±4 mm of
/// the working point), each camera's frames rendered with the sensor noise of `[sim.render]`;
/// the true calibration is kept as truth.
pub fn simulate_captures(
    cfg: &crate::config::Config,
    poses: usize,
    seed: u64,
    out: &Path,
) -> Result<PathBuf> {
    use crate::hw::sim::render::PatternLight;
    use crate::hw::sim::target::{BoardCast, board_poses};
    let sim = &cfg.file.sim;
    let board = cfg.file.calibrate.target;
    if !(1..=MAX_POSES).contains(&poses) {
        bail!("--poses: 1 to {MAX_POSES}, not {poses}");
    }
    let rig = crate::hw::sim::rig_calibration(sim)?;
    let size = |d: &Device| DeviceSize {
        id: d.id.clone(),
        width: d.model.width,
        height: d.model.height,
    };
    let m = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        created_by: format!("rollscan {}", env!("CARGO_PKG_VERSION")),
        source: "simulated".into(),
        bit_depth: 8,
        target: board,
        patterns: cfg.file.patterns.clone(),
        projector: size(&rig.projector),
        cameras: rig.cameras.iter().map(size).collect(),
        poses: (0..poses)
            .map(|k| PoseEntry {
                name: format!("pose-{k:02}"),
            })
            .collect(),
        truth: None,
    };
    let poses = board_poses(&board, poses, 30.0, [3.0, 2.5, 4.0], seed);
    let proj = &rig.projector.model;
    let schedule = &cfg.file.patterns;
    let lights: Vec<(PatternLight, usize)> = [(proj.width, 0usize), (proj.height, 1)]
        .iter()
        .flat_map(|&(extent, axis)| {
            schedule
                .patterns()
                .iter()
                .map(|p| (PatternLight::new(p, extent, &sim.projector), axis))
                .collect::<Vec<_>>()
        })
        .collect();
    write_captures(out, &m, Some(&rig), |pi, ci| {
        let cast = BoardCast::new(&rig.cameras[ci].model, proj, &board, &poses[pi], None);
        let key = (seed << 40) ^ ((pi as u64) << 20) ^ ((ci as u64) << 12);
        std::iter::once(cast.frame(&sim.render, None, 0.0, key))
            .chain(lights.iter().enumerate().map(|(k, (l, axis))| {
                cast.frame(&sim.render, Some((l, *axis)), 0.0, key + 1 + k as u64)
            }))
            .collect()
    })
}

/// A finished calibration: the rig (in the output frame) and the report.
pub struct Outcome {
    pub rig: RigCalibration,
    pub result: RigCalibrationResult,
    pub report: serde_json::Value,
}

/// Where the calibrated rig's world frame is put.
#[derive(Clone, Debug)]
pub enum WorldFrame {
    /// The projector's frame: the projector at the origin looking along +z.
    Projector,
    /// The frame in which the projector has the pose it has in this calibration (a previous
    /// calibration of the same scanner, so its working volume and config keep their meaning).
    AlignedTo(Box<RigCalibration>),
}

/// Calibrates the rig from the capture folder `dir`.
pub fn calibrate(
    dir: &Path,
    params: &CalibrateParams,
    decode: &DecodeParams,
    frame: &WorldFrame,
) -> Result<Outcome> {
    params.validate().map_err(|e| anyhow!("calibrate.{e}"))?;
    let m = read_manifest(dir)?;
    let board = m.target;
    let full_scale = if m.bit_depth == 8 { 255.0 } else { 65535.0 };
    let n_frames = m.patterns.frame_count();
    let mut camera_views: Vec<Vec<View>> = vec![Vec::new(); m.cameras.len()];
    let mut projector_views: Vec<Vec<View>> = vec![Vec::new(); m.cameras.len()];
    let mut rejected: Vec<serde_json::Value> = Vec::new();
    for pose in &m.poses {
        for (ci, cam) in m.cameras.iter().enumerate() {
            let name = pose.name.clone();
            let f = read_pose(dir, &m, &pose.name, ci)?;
            let white: Vec<f32> = match &f.frames[0] {
                Pixels::U8(v) => v.iter().map(|&x| x as f32).collect(),
                Pixels::U16(v) => v.iter().map(|&x| x as f32 * (255.0 / 65535.0)).collect(),
            };
            let img = NamedImage {
                name: name.clone(),
                gray: Gray {
                    width: cam.width as usize,
                    height: cam.height as usize,
                    pixels: &white,
                },
            };
            let (mut views, why) = views_from_images(std::slice::from_ref(&img), &board, params);
            for r in why {
                rejected.push(serde_json::json!({
                    "device": cam.id, "view": r.name, "why": r.why
                }));
            }
            let Some(view) = views.pop() else { continue };
            let mut coords = Vec::new();
            for (axis, orientation) in [FringeOrientation::Vertical, FringeOrientation::Horizontal]
                .into_iter()
                .enumerate()
            {
                let mut schedule = m.patterns.clone();
                schedule.orientation = orientation;
                let extent = schedule.extent(m.projector.width, m.projector.height);
                let frames = &f.frames[1 + axis * n_frames..1 + (axis + 1) * n_frames];
                let map = match &frames[0] {
                    Pixels::U8(_) => {
                        let refs: Vec<&[u8]> = frames
                            .iter()
                            .filter_map(|p| match p {
                                Pixels::U8(v) => Some(v.as_slice()),
                                Pixels::U16(_) => None,
                            })
                            .collect();
                        crate::algo::decode::decode_phase(
                            &refs, cam.width, cam.height, full_scale, &schedule, extent, decode,
                        )
                    }
                    Pixels::U16(_) => {
                        let refs: Vec<&[u16]> = frames
                            .iter()
                            .filter_map(|p| match p {
                                Pixels::U16(v) => Some(v.as_slice()),
                                Pixels::U8(_) => None,
                            })
                            .collect();
                        crate::algo::decode::decode_phase(
                            &refs, cam.width, cam.height, full_scale, &schedule, extent, decode,
                        )
                    }
                }
                .map_err(|e| {
                    anyhow!(
                        "{}/{}: decoding the {} fringes: {e}",
                        pose.name,
                        cam.id,
                        ["u", "v"][axis]
                    )
                })?;
                coords.push(map.coord);
            }
            let c = &view.pixels;
            let spacing = (c[1][0] - c[0][0]).hypot(c[1][1] - c[0][1]);
            let pc = projector_corners(
                c,
                &coords[0],
                &coords[1],
                cam.width as usize,
                0.45 * spacing,
            );
            let (mut board_mm, mut pixels) = (Vec::new(), Vec::new());
            for (q, p) in pc.iter().enumerate() {
                if let Some(p) = p {
                    board_mm.push(board.corner_mm(q));
                    pixels.push(*p);
                }
            }
            let share = pixels.len() as f64 / board.len() as f64;
            if share >= MIN_PROJECTOR_SHARE {
                projector_views[ci].push(View {
                    name: name.clone(),
                    board_mm,
                    pixels,
                });
            } else {
                rejected.push(serde_json::json!({
                    "device": m.projector.id, "view": format!("{}/{}", name, cam.id),
                    "why": format!("the projector's light decoded at {} of the board's {} corners \
                                    (fewer than {:.0}%)", pixels.len(), board.len(), 100.0 * MIN_PROJECTOR_SHARE)
                }));
            }
            camera_views[ci].push(view);
        }
    }
    let result = calibrate_rig(&camera_views, &projector_views, params).map_err(|e| {
        let why: Vec<String> = rejected
            .iter()
            .map(|r| {
                format!(
                    "{} {}: {}",
                    r["device"].as_str().unwrap_or("?"),
                    r["view"].as_str().unwrap_or("?"),
                    r["why"].as_str().unwrap_or("?")
                )
            })
            .collect();
        if why.is_empty() {
            anyhow!("{}: {e}", dir.display())
        } else {
            anyhow!(
                "{}: {e}; views refused before calibration: {}",
                dir.display(),
                why.join("; ")
            )
        }
    })?;
    let mut devices = vec![(
        m.projector.id.clone(),
        m.projector.width,
        m.projector.height,
    )];
    devices.extend(m.cameras.iter().map(|c| (c.id.clone(), c.width, c.height)));
    let in_projector = crate::algo::calibrate::rig_of_fit(&result.fit, &devices, 0);
    let rig = match frame {
        WorldFrame::Projector => in_projector,
        WorldFrame::AlignedTo(reference) => align(&in_projector, &reference.projector.model)?,
    };
    rig.validate()
        .map_err(|e| anyhow!("the calibrated rig: {e}"))?;
    let truth = match &m.truth {
        Some(rel) => {
            let p = dir.join(rel);
            check_name_path(rel)?;
            Some(crate::hw::rig::read_calibration(&p)?)
        }
        None => None,
    };
    let report = report(&m, &result, &rig, &rejected, truth.as_ref());
    Ok(Outcome {
        rig,
        result,
        report,
    })
}

fn check_name_path(rel: &str) -> Result<()> {
    for (i, c) in rel.split('/').enumerate() {
        check_name(c, &format!("truth (component {i})"))?;
    }
    Ok(())
}

/// `rig` (in its projector's frame) moved to the frame where its projector has `projector`'s pose.
pub fn align(
    rig: &RigCalibration,
    projector: &crate::algo::camera::Pinhole,
) -> Result<RigCalibration> {
    let (rp, tp) = (projector.rotation, projector.translation_mm);
    let moved = |d: &Device| {
        let mut d = d.clone();
        let (r, t) = (d.model.rotation, d.model.translation_mm);
        d.model.rotation = r * rp;
        d.model.translation_mm = r * tp + t;
        d
    };
    Ok(RigCalibration {
        projector: moved(&rig.projector),
        cameras: rig.cameras.iter().map(moved).collect(),
    })
}

fn report(
    m: &Manifest,
    r: &RigCalibrationResult,
    rig: &RigCalibration,
    rejected: &[serde_json::Value],
    truth: Option<&RigCalibration>,
) -> serde_json::Value {
    use serde_json::json;
    let fit = &r.fit;
    let device = |d: usize, alone: &crate::algo::calibrate::CameraCalibration, dev: &Device| {
        let i = &fit.intrinsics[d];
        let s = &alone.sigma;
        let mut v = json!({
            "id": dev.id,
            "rms_px": fit.rms_px[d],
            "alone_rms_px": alone.rms_px,
            "views": alone.views,
            "rejected": alone.rejected,
            "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
            "distortion": i.distortion,
            "sigma": {"fx": s[0], "fy": s[1], "cx": s[2], "cy": s[3], "k1": s[4], "k2": s[5],
                      "p1": s[6], "p2": s[7], "k3": s[8]},
        });
        if d > 0 {
            let p = fit.pose_sigma[d];
            v["pose_sigma"] = json!({
                "rotation_deg": p[..3].iter().map(|x| x * x).sum::<f64>().sqrt().to_degrees(),
                "translation_mm": p[3..].iter().map(|x| x * x).sum::<f64>().sqrt(),
            });
        }
        v
    };
    let mut cameras = Vec::new();
    for (ci, c) in r.cameras.iter().enumerate() {
        cameras.push(device(ci + 1, c, &rig.cameras[ci]));
    }
    let mut v = json!({
        "rollscan_version": env!("CARGO_PKG_VERSION"),
        "target": m.target,
        "poses": m.poses.len(),
        "projector": device(0, &r.projector, &rig.projector),
        "cameras": cameras,
        "rejected": rejected,
    });
    if let Some(t) = truth {
        v["truth"] = compare(rig, t);
    }
    v
}

/// Per device: the intrinsics' and (camera → projector) pose's errors against `truth`.
pub fn compare(rig: &RigCalibration, truth: &RigCalibration) -> serde_json::Value {
    use nalgebra::Rotation3;
    let p = (&rig.projector.model, &truth.projector.model);
    let dev =
        |a: &crate::algo::camera::Pinhole, b: &crate::algo::camera::Pinhole, relative: bool| {
            let mut v = serde_json::json!({
                "fx_rel": a.fx / b.fx - 1.0, "fy_rel": a.fy / b.fy - 1.0,
                "cx_px": a.cx - b.cx, "cy_px": a.cy - b.cy,
            });
            if relative {
                // Device pose relative to the projector, in both.
                let ra = a.rotation * p.0.rotation.transpose();
                let rb = b.rotation * p.1.rotation.transpose();
                let ta = a.translation_mm - ra * p.0.translation_mm;
                let tb = b.translation_mm - rb * p.1.translation_mm;
                v["rotation_deg"] = Rotation3::from_matrix_unchecked(ra * rb.transpose())
                    .angle()
                    .to_degrees()
                    .into();
                v["translation_mm"] = (ta - tb).norm().into();
            }
            v
        };
    let mut cams = Vec::new();
    for c in &rig.cameras {
        if let Some(t) = truth.cameras.iter().find(|t| t.id == c.id) {
            let mut v = dev(&c.model, &t.model, true);
            v["id"] = c.id.clone().into();
            cams.push(v);
        }
    }
    serde_json::json!({ "projector": dev(p.0, p.1, false), "cameras": cams })
}

/// Writes `out` (a new folder, atomically): calibration.toml (rollscan's, for `calibration =`),
/// calibration.yml (OpenCV FileStorage) and report.json.
pub fn write_outcome(out: &Path, o: &Outcome) -> Result<PathBuf> {
    let stage = crate::output::StagingDir::new(out)
        .with_context(|| format!("{}: cannot create", out.display()))?;
    stage.write("calibration.toml", calibration_toml(&o.rig)?.as_bytes())?;
    let yaml = crate::import::filestorage::to_yaml(
        &crate::import::calibration::rig_to_filestorage(&o.rig),
    );
    stage.write("calibration.yml", yaml.as_bytes())?;
    stage.write(
        "report.json",
        serde_json::to_string_pretty(&o.report)?.as_bytes(),
    )?;
    Ok(stage.commit()?)
}
