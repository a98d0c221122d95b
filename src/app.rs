//! The jobs behind the command line: build the rig from config, run the stages, write outputs.
//!
//! `scan` captures on the configured rig (the simulated one) and writes a scan folder;
//! `simulate` records a frame set with ground truth; `replay` decodes recorded frame sets into scan
//! folders. A scan folder appears whole or not at all ([`crate::output::StagingDir`]).

use crate::algo::finger_check::{FingerCheck, check_finger};
use crate::algo::metrics::{
    DecodeMetrics, DistortionMetrics, PixelTruth, decode_metrics, grid_distortion, ncc, pool,
};
use crate::algo::texture::{Fusion, Lighting, fuse, texture_map};
use crate::algo::unwrap::{
    self as unwrap, FineGrid, Method, Print, RidgeSignal, StretchMap, UnwrapParams, Unwrapped,
    curvature_signal, render_map, render_stretch, ridge_map, unwrap_cloud,
};
use crate::config::Config;
use crate::hw::replay::{self, CameraTruthRef, TruthFiles};
use crate::hw::sim::SimRig;
use crate::hw::sim::truth::{MinutiaPair, UnwrapTruth};
use crate::output::{self, StagingDir};
use crate::pipeline::{self, Prepared, ScanResult, StageTime};
use crate::types::FrameSet;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// `report.json`: what a scan folder holds besides its data files. Names are documented in
/// docs/outputs.md.
#[derive(Serialize)]
pub struct Report {
    pub rollscan_version: &'static str,
    pub scan_id: String,
    /// The finger the scan holds (`scan --finger`, `ctl scan --finger`, `output.finger`), as
    /// every record labels it.
    pub finger_position: FingerLabel,
    pub source: Source,
    pub stages: Vec<StageTime>,
    pub cameras: Vec<CameraReport>,
    pub cloud: CloudReport,
    /// The finger check before the unwrap (absent when `finger.check` is off).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finger: Option<FingerCheck>,
    /// Why the folder has no print.png: the cloud is not a finger, or no print was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub no_print: Option<String>,
    /// Present when the capture has ground truth (simulated rig or simulated frame set).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decode: Option<DecodeReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unwrap: Option<UnwrapReport>,
}

/// A finger position by name and by its ANSI/NIST-ITL / ISO code (FGP).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct FingerLabel {
    pub name: crate::formats::finger::FingerPosition,
    pub code: u8,
}

impl FingerLabel {
    pub fn of(cfg: &Config) -> FingerLabel {
        let f = cfg.file.output.finger;
        FingerLabel {
            name: f,
            code: f.code(),
        }
    }
}

/// The unwrap section of `report.json` (docs/outputs.md).
#[derive(Serialize)]
pub struct UnwrapReport {
    pub method: Method,
    /// What the print draws (`unwrap.ridge_signal`).
    pub ridge_signal: RidgeSignal,
    /// `fused`: how the height and the texture were weighed (docs/outputs.md).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<Fusion>,
    pub print: PrintReport,
    /// Normalised stress of the flattening after landmark MDS and after refinement (surface).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stress_mds: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stress_final: Option<f64>,
    /// `sphere`: the fitted sphere and the pole of its map.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sphere: Option<crate::algo::classic::SphereFit>,
    /// `springs`: sweeps, convergence and spring energy before and after.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub springs: Option<crate::algo::classic::Relaxation>,
    /// The first-joint crease the print ends at: its distance from the tip along the finger's
    /// axis, mm; `null` when none was found (the print then ends at `print_length_radii`).
    pub crease_mm: Option<f64>,
    /// Against ground truth (live simulated scans).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distortion: Option<DistortionMetrics>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub print_ncc: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub print_ncc_mirrored: Option<f64>,
    /// `fused`: the print correlation each signal alone would have had.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub print_ncc_height: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub print_ncc_texture: Option<f64>,
    /// Four minutiae pairs' distances in 3D, on the surface and in the print (thesis table 4.1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub minutiae_pairs: Option<Vec<crate::hw::sim::truth::MinutiaPair>>,
}

#[derive(Serialize)]
pub struct PrintReport {
    pub file: &'static str,
    pub width_px: u32,
    pub height_px: u32,
    pub ppi: f64,
    /// stretch.png's colour bar spans 1 ± this (areal stretch √(A₂D/A₃D)).
    pub stretch_range: f64,
}

/// A cloud unwrapped and rendered.
pub struct UnwrapOut {
    pub unwrapped: Unwrapped,
    pub print: Print,
    pub stretch: StretchMap,
    /// What the print draws.
    pub signal: RidgeSignal,
    /// `fused`: the two signals it was made of, and how.
    pub fused: Option<FusedParts>,
}

/// What a scan knows beside its points, for the unwrap: for the texture signal each point's
/// mean image level (the cloud's gray colour) and where the light came from (the projector's
/// centre, world mm); for the curvature signal where each point lies on its camera's pixel grid
/// (its neighbours are found there instead of in a k-d tree: [`crate::algo::knn::grid_neighbours`]).
pub struct ScanContext<'a> {
    pub colors: &'a [[u8; 3]],
    pub light_mm: [f64; 3],
    /// Each point's (camera, pixel), when the cloud came from a scan.
    pub origin: Option<&'a [(u16, u32)]>,
    /// Each camera's grid size (width, height), pixels.
    pub grid_sizes: Vec<(u32, u32)>,
}

impl<'a> ScanContext<'a> {
    /// A scan's context: its cloud's colours lit by the calibrated projector, and its points'
    /// pixels on the calibrated cameras (`None` for a cloud without colours).
    pub fn of_scan(
        cloud: &'a crate::types::PointCloud,
        calibration: &crate::types::RigCalibration,
    ) -> Option<ScanContext<'a>> {
        Some(ScanContext {
            colors: cloud.colors.as_deref()?,
            light_mm: calibration.projector.model.centre_mm().into(),
            origin: cloud.origin.as_deref(),
            grid_sizes: calibration
                .cameras
                .iter()
                .map(|c| (c.model.width, c.model.height))
                .collect(),
        })
    }

    /// The points' pixel grid, if the cloud came from a scan.
    pub fn pixel_grid(&self) -> Option<crate::algo::knn::PixelGrid<'_>> {
        self.origin.map(|origin| crate::algo::knn::PixelGrid {
            origin,
            sizes: &self.grid_sizes,
        })
    }
}

/// The two signals a `fused` print was made of, on the print's fine grid.
pub struct FusedParts {
    pub fine: FineGrid,
    pub height: Vec<f64>,
    pub texture: Vec<f64>,
    pub fusion: Fusion,
}

impl UnwrapOut {
    /// Writes the print in `output.formats` (print.png, print.wsq, print.an2, print.fir,
    /// mesh.obj + mesh.mtl), mask.png, stretch.png and (if asked) ridges.ply into a staged folder.
    fn write(
        &self,
        stage: &StagingDir,
        cfg: &Config,
        points: &[[f32; 3]],
        scan_id: &str,
    ) -> Result<()> {
        use crate::config::OutputFormat;
        let p = &self.print;
        let formats = &cfg.file.output.formats;
        // print.png always ("png" is required in output.formats).
        let png = output::png_gray8(p.width, p.height, &p.gray, Some(p.ppi));
        stage
            .write("print.png", &png)
            .context("writing print.png")?;
        let labels = crate::formats::Labels {
            scan_id,
            finger: cfg.file.output.finger,
            utc: utc_now(),
            records: &cfg.file.output.records,
        };
        let records = [
            OutputFormat::Wsq,
            OutputFormat::An2k,
            OutputFormat::Iso19794_4,
        ];
        if records.iter().any(|f| formats.contains(f)) {
            let img = crate::formats::RecordImage::of(p.width, p.height, p.ppi, &p.gray);
            for (name, bytes) in crate::formats::record_files(&img, &labels, formats)? {
                stage
                    .write(name, &bytes)
                    .with_context(|| format!("writing {name}"))?;
            }
        }
        if formats.contains(&OutputFormat::Obj) {
            let (obj, mtl) = textured_mesh(&self.unwrapped, p);
            stage.write("mesh.obj", &obj).context("writing mesh.obj")?;
            stage.write("mesh.mtl", &mtl).context("writing mesh.mtl")?;
        }
        let mask: Vec<u8> = p.mask.iter().map(|&m| if m { 255 } else { 0 }).collect();
        let png = output::png_gray8(p.width, p.height, &mask, Some(p.ppi));
        stage.write("mask.png", &png).context("writing mask.png")?;
        let s = &self.stretch;
        let png = output::png_rgb8(s.width, s.height, &s.rgb, Some(p.ppi));
        stage
            .write("stretch.png", &png)
            .context("writing stretch.png")?;
        if cfg.file.output.ridges_ply {
            // Thesis fig. 3.4: ridges blue, valleys red.
            let cloud = crate::types::PointCloud {
                points: points.to_vec(),
                colors: Some(
                    self.unwrapped
                        .ridge_mm
                        .iter()
                        .map(|&h| {
                            if h > 0.0 {
                                [40, 60, 220]
                            } else {
                                [220, 50, 40]
                            }
                        })
                        .collect(),
                ),
                ..Default::default()
            };
            let ply = crate::ply::ply_bytes(&cloud, cfg.file.output.ply);
            stage
                .write("ridges.ply", &ply)
                .context("writing ridges.ply")?;
        }
        Ok(())
    }
}

/// The print pixel (x right, y down, pixel centres at integers) of a print-frame point, mm.
pub fn print_pixel(p: &Print, uw: [f64; 2]) -> [f64; 2] {
    pixel_of(p.origin_mm, p.px_per_mm(), uw)
}

/// [`print_pixel`] of a print whose pixel (0, 0) is at `origin_mm`, at `k` pixels per mm.
fn pixel_of(origin_mm: [f64; 2], k: f64, uw: [f64; 2]) -> [f64; 2] {
    [(uw[0] - origin_mm[0]) * k, (uw[1] - origin_mm[1]) * k]
}

/// The unwrap's base mesh (world mm) with each vertex's print position as its texture
/// coordinate, as OBJ + MTL with print.png as the texture (MeshLab, Blender, Open3D read it).
/// Only triangles whose three vertices were unwrapped are kept; OBJ's t runs up the image.
pub fn textured_mesh(un: &Unwrapped, p: &Print) -> (Vec<u8>, Vec<u8>) {
    use std::fmt::Write;
    let mesh = &un.base.mesh;
    let ok = |v: u32| un.vertex_uw[v as usize].iter().all(|c| c.is_finite());
    let tris: Vec<[u32; 3]> = mesh
        .tris
        .iter()
        .copied()
        .filter(|t| t.iter().all(|&v| ok(v)))
        .collect();
    let mut index = vec![0u32; mesh.verts.len()];
    let mut used = Vec::new();
    for t in &tris {
        for &v in t {
            if index[v as usize] == 0 {
                used.push(v);
                index[v as usize] = used.len() as u32;
            }
        }
    }
    let mut o = String::with_capacity(used.len() * 64 + tris.len() * 24);
    let _ = writeln!(
        o,
        "# rollscan {} base mesh, world mm; texture coordinates: print.png\nmtllib mesh.mtl\nusemtl print",
        env!("CARGO_PKG_VERSION")
    );
    for &v in &used {
        let x = mesh.verts[v as usize];
        let _ = writeln!(o, "v {:.4} {:.4} {:.4}", x[0], x[1], x[2]);
    }
    for &v in &used {
        let [px, py] = print_pixel(p, un.vertex_uw[v as usize]);
        let s = (px + 0.5) / p.width as f64;
        let t = 1.0 - (py + 0.5) / p.height as f64;
        let _ = writeln!(o, "vt {s:.6} {t:.6}");
    }
    for t in &tris {
        let [a, b, c] = t.map(|v| index[v as usize]);
        let _ = writeln!(o, "f {a}/{a} {b}/{b} {c}/{c}");
    }
    let mtl = "# rollscan: the print as the base mesh's texture\nnewmtl print\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd print.png\n";
    (o.into_bytes(), mtl.as_bytes().to_vec())
}

/// Runs the unwrap stages on a cloud, timing them into `stages`. The `texture` and `fused`
/// signals need the scan's context (`ctx`); the curvature signal uses its pixel grids if given.
pub fn unwrap_and_render(
    points: &[[f32; 3]],
    p: &UnwrapParams,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
) -> Result<UnwrapOut> {
    let unwrapped = unwrap_only(points, p, ctx, stages)?;
    render_unwrapped(unwrapped, p, ctx, stages)
}

/// The unwrap half of [`unwrap_and_render`]: the flattening (and, for the curvature signal,
/// the neighbours, normals and curvature), timed into `stages`.
pub fn unwrap_only(
    points: &[[f32; 3]],
    p: &UnwrapParams,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
) -> Result<Unwrapped> {
    let needs_texture = matches!(p.ridge_signal, RidgeSignal::Texture | RidgeSignal::Fused);
    match ctx {
        Some(s) if needs_texture && s.colors.len() != points.len() => anyhow::bail!(
            "the cloud has {} colours for {} points",
            s.colors.len(),
            points.len()
        ),
        None if needs_texture => anyhow::bail!(
            "unwrap.ridge_signal = {:?} needs a scan's texture and the projector's position; a \
             cloud read from a file has no light (use \"height\" or \"curvature\")",
            signal_name(p.ridge_signal)
        ),
        _ => {}
    }
    crate::progress::enter("unwrap");
    let t0 = Instant::now();
    let mut unwrapped = unwrap_cloud(points, p).context("unwrapping the cloud")?;
    let t1 = Instant::now();
    if p.ridge_signal == RidgeSignal::Curvature {
        let grid = ctx.and_then(ScanContext::pixel_grid);
        let c = curvature_signal(points, &p.knn, grid.as_ref()).context("estimating curvature")?;
        unwrapped.ridge_mm = c.mean_curvature;
        for (stage, wall_ms) in ["knn", "normals", "curvature"].into_iter().zip(c.stage_ms) {
            stages.push(StageTime {
                stage: stage.into(),
                wall_ms,
            });
        }
    }
    stages.push(StageTime {
        stage: format!(
            "unwrap:{}",
            serde_json::to_value(p.method)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default()
        ),
        wall_ms: (t1 - t0).as_secs_f64() * 1e3,
    });
    Ok(unwrapped)
}

/// The render half of [`unwrap_and_render`]: the print (and the texture and fusion maps it is
/// drawn from, for those signals) and the stretch map.
pub fn render_unwrapped(
    mut unwrapped: Unwrapped,
    p: &UnwrapParams,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
) -> Result<UnwrapOut> {
    let ctx = if matches!(p.ridge_signal, RidgeSignal::Texture | RidgeSignal::Fused) {
        ctx
    } else {
        None
    };
    crate::progress::enter("render");
    let t1r = Instant::now();
    let mut fused = None;
    let print = match (p.ridge_signal, ctx) {
        (RidgeSignal::Texture | RidgeSignal::Fused, Some(sh)) => {
            let (fine, cells) = unwrapped.fine().context("rendering the print")?;
            let t0 = Instant::now();
            let gray: Vec<u8> = sh.colors.iter().map(|c| c[0]).collect();
            let lighting = Lighting::new(&fine, &unwrapped.base, sh.light_mm);
            let texture = texture_map(cells, &gray, &lighting, &unwrapped.base, &fine);
            stages.push(StageTime {
                stage: "texture".into(),
                wall_ms: t0.elapsed().as_secs_f64() * 1e3,
            });
            let t0 = Instant::now();
            let height = (p.ridge_signal == RidgeSignal::Fused).then(|| {
                fine.bin(cells, &unwrapped.base, |k| {
                    Some(unwrapped.ridge_mm[k] as f64)
                })
            });
            // The points' cells are not needed past the binning: freed before the raster (the
            // render's heap peak).
            unwrapped.point_cells = None;
            if let Some(height) = height {
                let (map, fusion) = fuse(&height, &texture, &lighting, &unwrapped.base, &fine);
                stages.push(StageTime {
                    stage: "fusion".into(),
                    wall_ms: t0.elapsed().as_secs_f64() * 1e3,
                });
                let print = render_map(&unwrapped, &fine, &map, p.ppi);
                fused = Some(FusedParts {
                    fine,
                    height,
                    texture,
                    fusion,
                });
                print
            } else {
                render_map(&unwrapped, &fine, &texture, p.ppi)
            }
        }
        _ => {
            let (fine, map) = ridge_map(&unwrapped).context("rendering the print")?;
            unwrapped.point_cells = None;
            let t0 = Instant::now();
            let print = render_map(&unwrapped, &fine, &map, p.ppi);
            tracing::debug!(
                "render: print in {:.1} ms",
                t0.elapsed().as_secs_f64() * 1e3
            );
            print
        }
    }
    .context("rendering the print")?;
    let stretch = render_stretch(&unwrapped, &print);
    stages.push(StageTime {
        stage: "render".into(),
        wall_ms: t1r.elapsed().as_secs_f64() * 1e3,
    });
    Ok(UnwrapOut {
        unwrapped,
        print,
        stretch,
        signal: p.ridge_signal,
        fused,
    })
}

/// The config name of a ridge signal.
fn signal_name(s: RidgeSignal) -> String {
    serde_json::to_value(s)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

/// The stages after the cloud: the finger check, then (if it passes and a print is wanted) the
/// unwrap and render.
pub struct PrintStage {
    pub finger: Option<FingerCheck>,
    pub out: Option<UnwrapOut>,
    /// Why there is no print (None when there is one).
    pub no_print: Option<String>,
}

impl PrintStage {
    /// The unwrap section of the report, when there is a print.
    pub fn report(&self) -> Option<UnwrapReport> {
        self.out.as_ref().map(unwrap_report)
    }

    /// Whether the cloud was refused as not a finger.
    pub fn refused(&self) -> bool {
        self.finger.as_ref().is_some_and(|f| !f.is_finger)
    }
}

/// Checks the cloud is a finger (`[finger]`) and unwraps it unless `print` is false, timing the
/// stages into `stages`. A cloud that is not a finger gets no unwrap at all, so the unwrap's cost
/// is bounded by a finger's size.
pub fn print_stage(
    points: &[[f32; 3]],
    cfg: &Config,
    unwrap: &UnwrapParams,
    print: bool,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
) -> Result<PrintStage> {
    let half = print_unwrap(points, cfg, unwrap, print, ctx, stages, || ())?;
    print_render(half, unwrap, ctx, stages)
}

/// The first half of [`print_stage`]: the finger check and the unwrap.
pub struct PrintHalf {
    pub finger: Option<FingerCheck>,
    pub unwrapped: Option<Unwrapped>,
    pub no_print: Option<String>,
}

impl PrintHalf {
    /// Whether the finger check refused the cloud (as [`PrintStage::refused`]).
    pub fn refused(&self) -> bool {
        self.finger.as_ref().is_some_and(|f| !f.is_finger)
    }
}

/// [`print_stage`] up to the unwrap (the finger check, then the flattening if the check passes
/// and a print is wanted).
/// `passed` is called once the cloud has passed the finger check, before the unwrap: the scan
/// frees there what only a refused cloud's diagnosis reads (its cameras' grids).
pub fn print_unwrap(
    points: &[[f32; 3]],
    cfg: &Config,
    unwrap: &UnwrapParams,
    print: bool,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
    passed: impl FnOnce(),
) -> Result<PrintHalf> {
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        anyhow::bail!("point {i} of the cloud has a non-finite coordinate");
    }
    let fp = &cfg.file.finger;
    let finger = fp.check.then(|| {
        let t0 = Instant::now();
        let c = check_finger(points, fp);
        stages.push(StageTime {
            stage: "finger check".into(),
            wall_ms: t0.elapsed().as_secs_f64() * 1e3,
        });
        c
    });
    if let Some(reason) = finger.as_ref().and_then(|f| f.reason.clone()) {
        tracing::warn!("not a finger: {reason}; writing the cloud without a print");
        return Ok(PrintHalf {
            finger,
            unwrapped: None,
            no_print: Some(format!("not a finger: {reason}")),
        });
    }
    if !print {
        return Ok(PrintHalf {
            finger,
            unwrapped: None,
            no_print: Some("no print asked for (--no-unwrap or output.print = false)".into()),
        });
    }
    passed();
    let unwrapped = unwrap_only(points, unwrap, ctx, stages)?;
    Ok(PrintHalf {
        finger,
        unwrapped: Some(unwrapped),
        no_print: None,
    })
}

/// The second half of [`print_stage`]: the render, when there is an unwrap.
pub fn print_render(
    half: PrintHalf,
    unwrap: &UnwrapParams,
    ctx: Option<&ScanContext>,
    stages: &mut Vec<StageTime>,
) -> Result<PrintStage> {
    let out = match half.unwrapped {
        Some(u) => Some(render_unwrapped(u, unwrap, ctx, stages)?),
        None => None,
    };
    Ok(PrintStage {
        finger: half.finger,
        out,
        no_print: half.no_print,
    })
}

/// When a decoded capture is refused as not a finger, checks whether the schedule is wrong
/// instead (a wrong `orientation` triangulates a distorted surface that may not look like a
/// finger); if so, that is the error, naming the key.
pub fn refuse_wrong_schedule(
    fs: &FrameSet,
    prepared: &Prepared,
    result: &mut ScanResult,
    cfg: &Config,
    ps: &PrintStage,
) -> Result<()> {
    if !ps.refused() {
        return Ok(());
    }
    let t0 = Instant::now();
    let found =
        pipeline::diagnose_schedule(fs, prepared, result, &cfg.file.checks, &cfg.file.finger);
    result.stages.push(StageTime {
        stage: "schedule diagnosis".into(),
        wall_ms: t0.elapsed().as_secs_f64() * 1e3,
    });
    match found {
        Some(msg) => anyhow::bail!(
            "the cloud is not finger-shaped ({}); {msg}",
            ps.no_print.as_deref().unwrap_or("")
        ),
        None => Ok(()),
    }
}

/// What a job wrote, and whether the cloud was refused as not a finger.
pub struct Written {
    pub dir: PathBuf,
    pub refused: bool,
}

impl UnwrapReport {
    /// The report of an unwrap with no truth metrics yet.
    pub fn empty(out: &UnwrapOut) -> UnwrapReport {
        unwrap_report(out)
    }
}

fn unwrap_report(out: &UnwrapOut) -> UnwrapReport {
    let f = out.unwrapped.flattening.as_ref();
    UnwrapReport {
        method: out.unwrapped.method,
        ridge_signal: out.signal,
        fusion: out.fused.as_ref().map(|f| f.fusion),
        print: PrintReport {
            file: "print.png",
            width_px: out.print.width,
            height_px: out.print.height,
            ppi: out.print.ppi,
            stretch_range: out.stretch.range,
        },
        stress_mds: f.map(|f| f.stress_mds),
        stress_final: f.map(|f| f.stress_final),
        sphere: out.unwrapped.sphere,
        springs: out.unwrapped.relaxation,
        crease_mm: out.unwrapped.crease_mm,
        distortion: None,
        print_ncc: None,
        print_ncc_mirrored: None,
        print_ncc_height: None,
        print_ncc_texture: None,
        minutiae_pairs: None,
    }
}

#[derive(Serialize)]
pub struct Source {
    /// "simulated" (a live capture on the simulated rig), "replay" or "cloud" (`rollscan unwrap`).
    pub kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frameset: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// One camera's account of its pixels: every pixel is counted once, under the first stage and
/// cause that dropped it, or in the cloud (docs/outputs.md).
#[derive(Serialize)]
pub struct CameraReport {
    pub id: String,
    pub decoded_pixels: usize,
    pub points_in_cloud: usize,
    /// The decoder's measured noise, thresholds and per-cause pixel counts.
    pub decode: crate::algo::phase::DecodeStats,
    /// Decoded pixels whose ray does not meet the projector's stripe surface in front of both.
    pub triangulation_failed: usize,
    /// Triangulated points outside the working volume (`[checks]`).
    pub outside_working_volume: usize,
    pub merge: crate::algo::merge::MergeCounts,
}

#[derive(Serialize)]
pub struct CloudReport {
    pub file: &'static str,
    pub points: usize,
}

#[derive(Serialize)]
pub struct DecodeReport {
    /// All cameras pooled (RMS pooled over decoded pixels).
    pub all: DecodeMetrics,
    pub cameras: Vec<CameraMetrics>,
}

#[derive(Serialize)]
pub struct CameraMetrics {
    pub id: String,
    #[serde(flatten)]
    pub metrics: DecodeMetrics,
}

/// Builds the simulated rig of a config, with an optional seed override.
pub fn build_sim(cfg: &Config, seed: Option<u64>) -> Result<SimRig> {
    let mut params = cfg.file.sim.clone();
    if let Some(s) = seed {
        params.seed = s;
    }
    let mut rig = SimRig::new(&params, &cfg.file.patterns)
        .with_context(|| format!("{}: cannot build the simulated rig", cfg.source))?;
    let file = &cfg.file.calibration;
    if !file.as_os_str().is_empty() {
        let cal = crate::hw::rig::read_calibration(file)?;
        rig.set_decode_calibration(cal)
            .map_err(|e| anyhow::anyhow!("calibration {}: {e}", file.display()))?;
    }
    Ok(rig)
}

/// The truth of a simulated rig's cameras, borrowed.
pub fn sim_truth(rig: &SimRig) -> Vec<CameraTruthRef<'_>> {
    rig.casts
        .iter()
        .map(|c| CameraTruthRef {
            flags: &c.flags,
            hit: &c.point,
            proj: &c.proj,
            st: &c.st,
            base_normal: &c.base_normal,
            ridge: &c.ridge_mm,
        })
        .collect()
}

/// Decode metrics of every camera against truth.
pub fn decode_report(fs: &FrameSet, result: &ScanResult, truth: &[CameraTruthRef]) -> DecodeReport {
    use crate::hw::sim::render::{HIT, LIT};
    let proj = &fs.calibration.projector.model;
    let extent = fs.schedule.extent(proj.width, proj.height);
    let axis = match fs.schedule.orientation {
        crate::algo::phase::FringeOrientation::Vertical => 0,
        crate::algo::phase::FringeOrientation::Horizontal => 1,
    };
    use rayon::prelude::*;
    let cameras: Vec<CameraMetrics> = result
        .cameras
        .par_iter()
        .zip(truth.par_iter())
        .zip(fs.calibration.cameras.par_iter())
        .map(|((c, t), dev)| {
            let seen = |i: usize| t.flags[i] & (HIT | LIT) == HIT | LIT;
            let coord = |i: usize| t.proj[i][axis];
            let pt = PixelTruth {
                seen: &seen,
                coord: &coord,
                point: t.hit,
                base_normal: t.base_normal,
                height: t.ridge,
            };
            CameraMetrics {
                id: c.id.clone(),
                metrics: decode_metrics(
                    &dev.model,
                    &c.phase,
                    &c.points,
                    &pt,
                    fs.schedule.finest_period_px(extent),
                ),
            }
        })
        .collect();
    let all = pool(
        &cameras
            .iter()
            .map(|c| c.metrics.clone())
            .collect::<Vec<_>>(),
    );
    DecodeReport { all, cameras }
}

static SCAN_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A new scan id: UTC time to the second, process id and a counter, so ids sort by time and
/// never collide within or across processes.
pub fn new_scan_id() -> String {
    let (y, m, d, hh, mm, ss) = utc_now();
    let n = SCAN_COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(
        "scan-{y:04}{m:02}{d:02}T{hh:02}{mm:02}{ss:02}Z-{}-{n}",
        std::process::id()
    )
}

/// Now, UTC: (year, month, day, hour, minute, second).
pub fn utc_now() -> (i64, u32, u32, u32, u32, u32) {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs();
    let (days, secs) = ((now / 86_400) as i64, now % 86_400);
    let (y, m, d) = civil_from_days(days);
    let s = secs as u32;
    (y, m, d, s / 3600, s / 60 % 60, s % 60)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + (m <= 2) as i64, m, d)
}

/// Writes a scan folder (cloud.ply, report.json) into `spool`; returns its path.
pub fn write_scan(
    spool: &Path,
    cfg: &Config,
    result: &ScanResult,
    unwrapped: Option<&UnwrapOut>,
    report: &Report,
    frames: Option<&FrameSet>,
) -> Result<PathBuf> {
    let frame = unwrapped.map(|u| (u.print.origin_mm, u.print.ppi));
    let coords = PrintCoords::of(cfg, unwrapped.map(|u| &u.unwrapped), frame);
    let stage = stage_folder(
        spool,
        cfg,
        &result.cloud,
        coords.as_ref(),
        &report.scan_id,
        frames,
    )?;
    finish_folder(stage, cfg, &result.cloud.points, unwrapped, report)
}

/// Each point's print position (x, y pixels: [`print_pixel`]) for cloud.ply's `print_u` and
/// `print_v`, when `output.print_coords` asks for them and there is a print: the points'
/// print-frame positions and the print's origin (mm) and pixels per mm ([`Print::origin_mm`],
/// [`Print::px_per_mm`]; [`unwrap::print_extent`] gives the origin before the print is rendered).
#[derive(Clone)]
struct PrintCoords {
    point_uw: std::sync::Arc<Vec<[f32; 2]>>,
    origin_mm: [f64; 2],
    k: f64,
}

impl PrintCoords {
    fn of(
        cfg: &Config,
        unwrapped: Option<&Unwrapped>,
        frame: Option<([f64; 2], f64)>,
    ) -> Option<PrintCoords> {
        let (u, (origin_mm, ppi)) = unwrapped.zip(frame)?;
        cfg.file.output.print_coords.then(|| PrintCoords {
            point_uw: u.point_uw.clone(),
            origin_mm,
            k: ppi / 25.4,
        })
    }

    /// Point `i`'s print pixel, axis `axis` (0: x, 1: y), as [`print_pixel`] computes it.
    fn at(&self, i: usize, axis: usize) -> f32 {
        let w = self.point_uw[i];
        pixel_of(self.origin_mm, self.k, [w[0] as f64, w[1] as f64])[axis] as f32
    }
}

/// Starts a scan folder: its staging folder (named for `scan_id`, in `spool`) with the recorded
/// frame set (when `frames`) and cloud.ply (with the print positions `coords`). What does not
/// depend on the print: the staged path writes it while the print renders.
fn stage_folder(
    spool: &Path,
    cfg: &Config,
    cloud: &crate::types::PointCloud,
    coords: Option<&PrintCoords>,
    scan_id: &str,
    frames: Option<&FrameSet>,
) -> Result<StagingDir> {
    let target = spool.join(scan_id);
    let stage = StagingDir::new(&target)
        .with_context(|| format!("cannot create a scan folder in {}", spool.display()))?;
    if let Some(fs) = frames {
        // Inside the staged folder, so the recording appears with the scan or not at all.
        replay::write_frameset(&stage.path().join("frames"), fs, None)
            .context("recording the frame set")?;
    }
    // Each point's print position beside it when there is a print (docs/outputs.md), computed
    // as the records are encoded.
    let coords = coords.filter(|c| c.point_uw.len() == cloud.len());
    let (x, y) = (
        |i: usize| coords.map_or(0.0, |c| c.at(i, 0)),
        |i: usize| coords.map_or(0.0, |c| c.at(i, 1)),
    );
    let extra: Vec<crate::ply::Column> = match coords {
        Some(_) => vec![("print_u", &x), ("print_v", &y)],
        None => Vec::new(),
    };
    let t0 = Instant::now();
    stage
        .write_with("cloud.ply", |f| {
            crate::ply::write_ply_with(f, cloud, cfg.file.output.ply, &extra)
        })
        .context("writing cloud.ply")?;
    tracing::debug!(
        "write: cloud.ply encoded and written in {:.1} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok(stage)
}

/// Completes a scan folder [`stage_folder`] started: the print files (when there is a print)
/// and report.json, then the commit (every file fsynced, the folder renamed into place).
fn finish_folder(
    stage: StagingDir,
    cfg: &Config,
    points: &[[f32; 3]],
    unwrapped: Option<&UnwrapOut>,
    report: &Report,
) -> Result<PathBuf> {
    let t1 = Instant::now();
    if let Some(u) = unwrapped {
        u.write(&stage, cfg, points, &report.scan_id)?;
    }
    let json = serde_json::to_vec_pretty(report).context("encoding report.json")?;
    stage
        .write("report.json", &json)
        .context("writing report.json")?;
    let t2 = Instant::now();
    let target = stage.target().to_path_buf();
    let dir = stage
        .commit()
        .with_context(|| format!("committing {}", target.display()))?;
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "write: print files and report {:.1} ms; fsyncs and commit {:.1} ms",
        ms(t2 - t1),
        ms(t2.elapsed())
    );
    Ok(dir)
}

fn camera_reports(result: &ScanResult) -> Vec<CameraReport> {
    let origin = result.cloud.origin.as_deref().unwrap_or(&[]);
    result
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let decoded = c.decoded();
            CameraReport {
                id: c.id.clone(),
                decoded_pixels: decoded,
                points_in_cloud: origin.iter().filter(|o| o.0 as usize == i).count(),
                decode: c.phase.stats.clone(),
                triangulation_failed: decoded
                    .saturating_sub(c.valid_points() + c.outside_working_volume),
                outside_working_volume: c.outside_working_volume,
                merge: result.merge.get(i).copied().unwrap_or_default(),
            }
        })
        .collect()
}

/// Unwrap metrics against truth: grid distortion against base-surface geodesics, the minutiae
/// pairs, and the print's correlation with the truth signal at every cloud point in the print
/// area (and with the mirrored truth, which a correct print must not match). `st` gives a cloud
/// point's true (s, t) from its origin (camera, pixel); `signal(s, t)` is the truth print.
pub fn unwrap_metrics(
    truth: &UnwrapTruth,
    cloud: &crate::types::PointCloud,
    out: &UnwrapOut,
    st: impl Fn(u16, u32) -> [f32; 2] + Sync,
    signal: impl Fn(u16, u32, f64, f64) -> [f64; 2] + Sync,
    report: &mut UnwrapReport,
) {
    let map = |p: &[f64; 3]| out.unwrapped.map_world(&nalgebra::Vector3::from(*p));
    let pos3d: Vec<[f64; 3]> = truth.grid.iter().map(|g| g.base_mm).collect();
    let uw: Vec<[f64; 2]> = pos3d.iter().map(map).collect();
    let g = &truth.geodesics;
    report.distortion = Some(grid_distortion(&g.sources, &g.dist, &pos3d, &uw));
    report.minutiae_pairs = Some(
        truth
            .minutiae_pairs
            .iter()
            .map(|p| {
                let (a, b) = (map(&p.a_base_mm), map(&p.b_base_mm));
                MinutiaPair {
                    print_mm: (a[0] - b[0]).hypot(a[1] - b[1]),
                    ..p.clone()
                }
            })
            .collect(),
    );
    use rayon::prelude::*;
    let origin = cloud.origin.as_deref().unwrap_or(&[]);
    // (cloud point, truth, mirrored truth) for every point in the print area.
    let samples: Vec<(usize, [f64; 2])> = origin
        .par_iter()
        .enumerate()
        .filter_map(|(k, o)| {
            let [s, t] = st(o.0, o.1).map(|v| v as f64);
            if !(s.abs() <= truth.s_half_mm && t >= truth.t_min_mm && t <= truth.t_max_mm) {
                return None;
            }
            Some((k, signal(o.0, o.1, s, t)))
        })
        .collect();
    let want: Vec<f64> = samples.iter().map(|x| x.1[0]).collect();
    let mirrored: Vec<f64> = samples.iter().map(|x| x.1[1]).collect();
    let got = |print: &Print| -> Vec<f64> {
        samples
            .iter()
            .map(|(k, _)| {
                let p = out.unwrapped.point_uw[*k];
                print.sample(p[0] as f64, p[1] as f64)
            })
            .collect()
    };
    let g = got(&out.print);
    report.print_ncc = Some(ncc(&g, &want));
    report.print_ncc_mirrored = Some(ncc(&g, &mirrored));
    if let Some(f) = &out.fused {
        let part = |map: &[f64]| {
            render_map(&out.unwrapped, &f.fine, map, out.print.ppi)
                .ok()
                .map(|p| ncc(&got(&p), &want))
        };
        report.print_ncc_height = part(&f.height);
        report.print_ncc_texture = part(&f.texture);
    }
}

/// Everything a scan job needs once: the config's rig, built and prepared.
pub struct SimScanner {
    pub rig: std::sync::Arc<SimRig>,
    pub prepared: Prepared,
    /// Truth for the unwrap metrics (grid, its geodesics, minutiae pairs).
    pub truth: UnwrapTruth,
    /// Per camera and pixel in the print area, the truth ridge signal cos φ(s, t) and its
    /// mirror cos φ(−s, t) (NaN elsewhere): computed once, so each scan's print correlation is
    /// a lookup instead of 30 spiral phases per point.
    truth_signal: Vec<Vec<[f32; 2]>>,
    pub setup_ms: f64,
}

impl SimScanner {
    pub fn new(cfg: &Config, seed: Option<u64>) -> Result<SimScanner> {
        let t0 = Instant::now();
        let rig = build_sim(cfg, seed)?;
        let prepared = Prepared::new(&rig.decode_calibration, rig.schedule.orientation);
        let truth = rig.unwrap_truth();
        let ridges = &rig.finger.ridges;
        let truth_signal = rig
            .casts
            .iter()
            .map(|c| {
                use rayon::prelude::*;
                c.st.par_iter()
                    .map(|&[s, t]| {
                        let (s, t) = (s as f64, t as f64);
                        if s.abs() <= truth.s_half_mm && t >= truth.t_min_mm && t <= truth.t_max_mm
                        {
                            [
                                ridges.phase(s, t).0.cos() as f32,
                                ridges.phase(-s, t).0.cos() as f32,
                            ]
                        } else {
                            [f32::NAN; 2]
                        }
                    })
                    .collect()
            })
            .collect();
        Ok(SimScanner {
            truth_signal,
            rig: std::sync::Arc::new(rig),
            prepared,
            truth,
            setup_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// The truth ridge signal and its mirror at pixel `i` of camera `c`.
    fn truth_signal(&self, c: u16, i: u32) -> [f64; 2] {
        self.truth_signal[c as usize][i as usize].map(|v| v as f64)
    }

    /// Fills the unwrap metrics of `report` for a cloud of this rig (each point's origin pixel
    /// gives its truth (s, t) and ridge signal).
    pub fn measure_unwrap(
        &self,
        cloud: &crate::types::PointCloud,
        out: &UnwrapOut,
        report: &mut UnwrapReport,
    ) {
        let casts = &self.rig.casts;
        unwrap_metrics(
            &self.truth,
            cloud,
            out,
            |c, i| casts[c as usize].st[i as usize],
            |c, i, _, _| self.truth_signal(c, i),
            report,
        );
    }

    /// Captures, decodes and unwraps scan number `n`.
    pub fn scan(&self, cfg: &Config, n: u64) -> Result<(FrameSet, ScanResult, PrintStage, Report)> {
        let (fs, result) = self.capture_and_decode(cfg, n)?;
        let (result, out, report) = self.unwrap_and_report(cfg, &fs, result)?;
        Ok((fs, result, out, report))
    }

    /// The first half of a scan: capture number `n` and decode it to a cloud.
    pub fn capture_and_decode(&self, cfg: &Config, n: u64) -> Result<(FrameSet, ScanResult)> {
        let t0 = Instant::now();
        let fs = self.rig.capture(n);
        let capture_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut result = pipeline::process(&fs, &self.prepared, &cfg.process_params())?;
        result.stages.insert(
            0,
            StageTime {
                stage: "capture".into(),
                wall_ms: capture_ms,
            },
        );
        Ok((fs, result))
    }

    /// The second half: unwrap, render and measure against truth.
    pub fn unwrap_and_report(
        &self,
        cfg: &Config,
        fs: &FrameSet,
        result: ScanResult,
    ) -> Result<(ScanResult, PrintStage, Report)> {
        let (mut result, half, decode) = self.unwrap_measuring(cfg, fs, result)?;
        let mut stages = std::mem::take(&mut result.stages);
        let rendered =
            self.render_and_report(cfg, fs, &result, &mut stages, half, decode, new_scan_id());
        result.stages = stages;
        let (ps, report) = rendered?;
        Ok((result, ps, report))
    }

    /// The finger check and unwrap, with the decode metrics against truth measured alongside
    /// (they need only the decode). Returns them with their time.
    pub fn unwrap_measuring(
        &self,
        cfg: &Config,
        fs: &FrameSet,
        mut result: ScanResult,
    ) -> Result<(ScanResult, PrintHalf, (DecodeReport, f64))> {
        let mut stages = std::mem::take(&mut result.stages);
        // The unwrap may run on a pool thread: it reports its stages to this scan's slot.
        let slot = crate::progress::current();
        let (half, decode) = rayon::join(
            || {
                crate::progress::within(slot, || {
                    print_unwrap(
                        &result.cloud.points,
                        cfg,
                        &cfg.file.unwrap,
                        cfg.file.output.print,
                        ScanContext::of_scan(&result.cloud, &fs.calibration).as_ref(),
                        &mut stages,
                        || (),
                    )
                })
            },
            || {
                let t0 = Instant::now();
                let d = decode_report(fs, &result, &sim_truth(&self.rig));
                (d, t0.elapsed().as_secs_f64() * 1e3)
            },
        );
        result.stages = stages;
        tracing::debug!(
            "decode metrics against truth: {:.0} ms (beside the unwrap)",
            decode.1
        );
        Ok((result, half?, decode))
    }

    /// The render, the unwrap metrics against truth, and the report (of scan `scan_id`); the
    /// stage times go to `stages` (the result's own, taken out while the result is shared).
    #[allow(clippy::too_many_arguments)]
    pub fn render_and_report(
        &self,
        cfg: &Config,
        fs: &FrameSet,
        result: &ScanResult,
        stages: &mut Vec<StageTime>,
        half: PrintHalf,
        (decode, decode_ms): (DecodeReport, f64),
        scan_id: String,
    ) -> Result<(PrintStage, Report)> {
        let ps = print_render(
            half,
            &cfg.file.unwrap,
            ScanContext::of_scan(&result.cloud, &fs.calibration).as_ref(),
            stages,
        )?;
        let mut unwrap = ps.report();
        crate::progress::enter("truth metrics");
        let t0 = Instant::now();
        if let (Some(out), Some(u)) = (&ps.out, unwrap.as_mut()) {
            self.measure_unwrap(&result.cloud, out, u);
        }
        let decode = Some(decode);
        // Measuring against truth is the simulator's cost, not the scanner's: its own stage
        // (the decode part ran alongside the unwrap).
        stages.push(StageTime {
            stage: "truth metrics".into(),
            wall_ms: t0.elapsed().as_secs_f64() * 1e3 + decode_ms,
        });
        let report = Report {
            rollscan_version: env!("CARGO_PKG_VERSION"),
            finger_position: FingerLabel::of(cfg),
            scan_id,
            source: Source {
                kind: "simulated",
                frameset: None,
                seed: Some(self.rig.params.seed),
            },
            stages: stages.clone(),
            cameras: camera_reports(result),
            cloud: CloudReport {
                file: "cloud.ply",
                points: result.cloud.len(),
            },
            finger: ps.finger.clone(),
            no_print: ps.no_print.clone(),
            decode,
            unwrap,
        };
        Ok((ps, report))
    }
}

/// `rollscan scan`: one scan on the configured rig into the spool; returns the scan folder.
pub fn scan(cfg: &Config, seed: Option<u64>, spool: Option<&Path>) -> Result<Written> {
    let scanner = SimScanner::new(cfg, seed)?;
    let (_, result, ps, report) = scanner.scan(cfg, 0)?;
    log_decode(&report);
    let spool = spool.unwrap_or(&cfg.file.output.spool_dir);
    let dir = write_scan(spool, cfg, &result, ps.out.as_ref(), &report, None)?;
    Ok(Written {
        dir,
        refused: ps.refused(),
    })
}

/// `rollscan scan --count N`: N scans on the simulated rig through the two-stage pipeline
/// (capture + decode of scan n+1 overlaps unwrap + write of scan n). A failed scan is logged and
/// counted; the others proceed. Returns the scan folders written and the number that failed.
pub fn scan_many(
    cfg: &Config,
    seed: Option<u64>,
    spool: Option<&Path>,
    count: u64,
) -> Result<(Vec<PathBuf>, usize)> {
    let scanner = std::sync::Arc::new(SimScanner::new(cfg, seed)?);
    let cfg = std::sync::Arc::new(cfg.clone());
    let spool = spool.unwrap_or(&cfg.file.output.spool_dir).to_path_buf();
    let (s1, c1) = (scanner.clone(), cfg.clone());
    let (s2, c2) = (scanner, cfg);
    let outcomes = pipeline::staged(
        0..count,
        move |n| {
            s1.capture_and_decode(&c1, n)
                .map_err(|e| format!("scan {n}: {e:#}"))
        },
        move |(fs, result)| {
            let (result, ps, report) = s2
                .unwrap_and_report(&c2, &fs, result)
                .map_err(|e| format!("{e:#}"))?;
            log_decode(&report);
            write_scan(&spool, &c2, &result, ps.out.as_ref(), &report, None)
                .map_err(|e| format!("{e:#}"))
        },
        1,
    );
    let (mut dirs, mut failed) = (Vec::new(), 0);
    for o in outcomes {
        match o {
            Ok(d) => dirs.push(d),
            Err(e) => {
                tracing::error!("{e}");
                failed += 1;
            }
        }
    }
    Ok((dirs, failed))
}

/// `rollscan unwrap`: unwraps a PLY cloud into a folder with print.png and report.json.
pub fn unwrap_ply(
    cfg: &Config,
    ply: &Path,
    method: Option<Method>,
    spool: &Path,
) -> Result<Written> {
    let t0 = Instant::now();
    let bytes = crate::limits::read_bounded(ply, crate::limits::MAX_PLY_BYTES)
        .map_err(|e| anyhow::anyhow!("{}: {e}", ply.display()))?;
    let cloud =
        crate::ply::read_ply(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", ply.display()))?;
    let mut stages = vec![StageTime {
        stage: "load".into(),
        wall_ms: t0.elapsed().as_secs_f64() * 1e3,
    }];
    let mut p = cfg.file.unwrap;
    if let Some(m) = method {
        p.method = m;
    }
    let ps = print_stage(&cloud.points, cfg, &p, true, None, &mut stages)
        .with_context(|| format!("{}", ply.display()))?;
    let report = Report {
        rollscan_version: env!("CARGO_PKG_VERSION"),
        finger_position: FingerLabel::of(cfg),
        scan_id: new_scan_id(),
        source: Source {
            kind: "cloud",
            frameset: Some(ply.to_path_buf()),
            seed: None,
        },
        stages,
        cameras: Vec::new(),
        cloud: CloudReport {
            file: if ps.out.is_some() { "" } else { "cloud.ply" },
            points: cloud.len(),
        },
        finger: ps.finger.clone(),
        no_print: ps.no_print.clone(),
        decode: None,
        unwrap: ps.report(),
    };
    let target = spool.join(&report.scan_id);
    let stage = StagingDir::new(&target)
        .with_context(|| format!("cannot create a folder in {}", spool.display()))?;
    match &ps.out {
        Some(out) => out.write(&stage, cfg, &cloud.points, &report.scan_id)?,
        // Refused: the folder keeps the cloud it judged beside the report saying why.
        None => stage
            .write(
                "cloud.ply",
                &crate::ply::ply_bytes(&cloud, cfg.file.output.ply),
            )
            .context("writing cloud.ply")?,
    }
    stage.write("report.json", &serde_json::to_vec_pretty(&report)?)?;
    let dir = stage
        .commit()
        .with_context(|| format!("committing {}", target.display()))?;
    Ok(Written {
        dir,
        refused: ps.refused(),
    })
}

/// `rollscan simulate`: records capture 0 of the simulated rig, with truth, as a frame set.
pub fn simulate(cfg: &Config, seed: Option<u64>, out: &Path) -> Result<PathBuf> {
    let rig = build_sim(cfg, seed)?;
    let fs = rig.capture(0);
    let print = rig.truth_print();
    let truth = TruthFiles {
        seed: rig.params.seed,
        print_png: output::png_gray8(print.width, print.height, &print.gray, Some(print.ppi)),
        minutiae_json: serde_json::to_vec_pretty(&rig.minutiae())?,
        grid_json: serde_json::to_vec_pretty(&rig.grid())?,
        unwrap_json: serde_json::to_vec(&rig.unwrap_truth())?,
        motion_json: serde_json::to_vec_pretty(&rig.motion_truth())?,
        cameras: sim_truth(&rig),
    };
    Ok(replay::write_frameset(out, &fs, Some(&truth))?)
}

/// `rollscan replay`: decodes one recorded frame set into a scan folder in `spool` (with a print
/// unless `print` is false or the cloud is not a finger).
pub fn replay_one(cfg: &Config, dir: &Path, spool: &Path, print: bool) -> Result<Written> {
    let t0 = Instant::now();
    let set = replay::read_frameset(dir)?;
    let truth = replay::read_camera_truth(&set)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let fs = &set.frames;
    let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
    let mut result = pipeline::process(fs, &prepared, &cfg.process_params())
        .with_context(|| format!("{}: decoding failed", dir.display()))?;
    result.stages.insert(
        0,
        StageTime {
            stage: "load".into(),
            wall_ms: load_ms,
        },
    );
    let ps = print_stage(
        &result.cloud.points,
        cfg,
        &cfg.file.unwrap,
        print && cfg.file.output.print,
        ScanContext::of_scan(&result.cloud, &fs.calibration).as_ref(),
        &mut result.stages,
    )
    .with_context(|| format!("{}: unwrapping failed", dir.display()))?;
    refuse_wrong_schedule(fs, &prepared, &mut result, cfg, &ps)
        .with_context(|| format!("{}", dir.display()))?;
    let decode = truth.as_ref().map(|t| {
        let refs: Vec<CameraTruthRef> = t
            .iter()
            .map(|c| CameraTruthRef {
                flags: &c.flags,
                hit: &c.hit,
                proj: &c.proj,
                st: &c.st,
                base_normal: &c.base_normal,
                ridge: &c.ridge,
            })
            .collect();
        decode_report(fs, &result, &refs)
    });
    let report = Report {
        rollscan_version: env!("CARGO_PKG_VERSION"),
        finger_position: FingerLabel::of(cfg),
        scan_id: new_scan_id(),
        source: Source {
            kind: "replay",
            frameset: Some(dir.to_path_buf()),
            seed: set.manifest.truth.as_ref().map(|t| t.seed),
        },
        stages: result.stages.clone(),
        cameras: camera_reports(&result),
        cloud: CloudReport {
            file: "cloud.ply",
            points: result.cloud.len(),
        },
        finger: ps.finger.clone(),
        no_print: ps.no_print.clone(),
        decode,
        unwrap: ps.report(),
    };
    let mut report = report;
    if let (Some(cams), Some((ut, print)), Some(out)) =
        (&truth, replay::read_unwrap_truth(&set)?, ps.out.as_ref())
        && let Some(u) = report.unwrap.as_mut()
    {
        // The truth print, sampled at (s, t): ridges are dark, so the signal is 127.5 − gray.
        let k = print
            .pixels_per_metre
            .map_or(500.0 / 25.4, |p| p as f64 / 1000.0);
        let (w, h) = (print.width as usize, print.height as usize);
        let signal = |s: f64, t: f64| {
            let (x, y) = ((ut.s_half_mm - s) * k - 0.5, (t - ut.t_min_mm) * k - 0.5);
            crate::algo::base::bilinear_by(w, h, (x, y), |i| 127.5 - print.samples8[i] as f64)
        };
        unwrap_metrics(
            &ut,
            &result.cloud,
            out,
            |c, i| cams[c as usize].st[i as usize],
            |_, _, s, t| [signal(s, t), signal(-s, t)],
            u,
        );
    }
    log_decode(&report);
    let dir = write_scan(spool, cfg, &result, ps.out.as_ref(), &report, None)?;
    Ok(Written {
        dir,
        refused: ps.refused(),
    })
}

fn log_decode(report: &Report) {
    if let Some(d) = report.unwrap.as_ref().and_then(|u| u.distortion.as_ref()) {
        tracing::info!(
            "unwrap vs truth: grid error {:.2}% all pairs, {:.2}% local pairs, {:.2}% (thesis Euclidean variant)",
            100.0 * d.all_pairs,
            100.0 * d.local_pairs,
            100.0 * d.euclidean_all_pairs
        );
    }
    if let Some(d) = &report.decode {
        let a = &d.all;
        tracing::info!(
            "decode vs truth: coordinate RMS {:.4} px, depth RMS {:.2} µm, decoded {:.2}%, fringe-order errors {}, ridge amplitude ×{:.3}",
            a.proj_coord_rms_px,
            a.depth_rms_um,
            100.0 * a.decoded_fraction,
            a.fringe_order_errors,
            a.ridge_amplitude_ratio
        );
    }
}

/// How the daemon processes captures: the prepared calibration and, on the simulated rig, the
/// truth its scans are measured against.
pub enum Processor {
    Sim(std::sync::Arc<SimScanner>),
    Hardware(Box<Prepared>),
}

/// The processing stages of a capture, in order: the daemon runs each on its own thread, joined
/// by bounded channels (docs/architecture.md); [`process_capture`] runs them in turn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanStage {
    /// Every camera decoded and triangulated, the points checked against the working volume.
    Decode,
    /// The cameras' points merged into one cloud.
    Merge,
    /// The finger check and the flattening (on the simulated rig, the decode metrics alongside).
    Unwrap,
    /// The print, the stretch map, the report (and the truth metrics on the simulated rig).
    Render,
    /// The scan folder written and committed.
    Write,
}

impl ScanStage {
    pub const ALL: [ScanStage; 5] = [
        ScanStage::Decode,
        ScanStage::Merge,
        ScanStage::Unwrap,
        ScanStage::Render,
        ScanStage::Write,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ScanStage::Decode => "decode",
            ScanStage::Merge => "merge",
            ScanStage::Unwrap => "unwrap",
            ScanStage::Render => "render",
            ScanStage::Write => "write",
        }
    }
}

/// One capture on its way through the [`ScanStage`]s: its inputs, and what each stage has made.
pub struct ScanJob {
    pub cfg: std::sync::Arc<Config>,
    pub frames: std::sync::Arc<FrameSet>,
    pub capture_ms: f64,
    pub spool: PathBuf,
    /// Record the frame set under frames/ in the folder.
    pub record: bool,
    stages: Vec<StageTime>,
    cameras: Vec<pipeline::CameraResult>,
    result: Option<ScanResult>,
    half: Option<PrintHalf>,
    decode: Option<(DecodeReport, f64)>,
    written: Option<(PrintStage, Report)>,
    /// The scan folder with its cloud.ply, staged during [`ScanStage::Render`].
    staged: Option<StagingDir>,
    /// The committed scan folder, after [`ScanStage::Write`].
    pub folder: Option<PathBuf>,
}

impl ScanJob {
    pub fn new(
        cfg: std::sync::Arc<Config>,
        frames: std::sync::Arc<FrameSet>,
        capture_ms: f64,
        spool: PathBuf,
        record: bool,
    ) -> ScanJob {
        ScanJob {
            cfg,
            frames,
            capture_ms,
            spool,
            record,
            stages: Vec::new(),
            cameras: Vec::new(),
            result: None,
            half: None,
            decode: None,
            written: None,
            staged: None,
            folder: None,
        }
    }
}

/// Runs one stage of a scan. A stage given a job that skipped an earlier one fails naming it.
pub fn run_stage(stage: ScanStage, processor: &Processor, mut job: ScanJob) -> Result<ScanJob> {
    let prepared = match processor {
        Processor::Sim(s) => &s.prepared,
        Processor::Hardware(p) => p,
    };
    let missing =
        |what: &str| anyhow::anyhow!("stage {}: no {what} (a stage was skipped)", stage.name());
    let cfg = job.cfg.clone();
    let fs = job.frames.clone();
    match stage {
        ScanStage::Decode => {
            crate::progress::enter("decode");
            let (cameras, stages) = pipeline::decode_all(&fs, prepared, &cfg.process_params())
                .context("decoding failed")?;
            job.stages = std::iter::once(StageTime {
                stage: "capture".into(),
                wall_ms: job.capture_ms,
            })
            .chain(stages)
            .collect();
            job.cameras = cameras;
        }
        ScanStage::Merge => {
            crate::progress::enter("merge");
            let cameras = std::mem::take(&mut job.cameras);
            let stages = std::mem::take(&mut job.stages);
            job.result = Some(pipeline::merge_cameras(
                &fs,
                cameras,
                stages,
                &cfg.process_params().merge,
            ));
        }
        ScanStage::Unwrap => {
            let mut result = job.result.take().ok_or_else(|| missing("cloud"))?;
            match processor {
                Processor::Sim(s) => {
                    let (mut result, half, decode) = s.unwrap_measuring(&cfg, &fs, result)?;
                    // The decode metrics (beside the unwrap) were the grids' last reader.
                    if !half.refused() {
                        result.cameras.iter_mut().for_each(|c| c.release_grids());
                    }
                    job.result = Some(result);
                    job.half = Some(half);
                    job.decode = Some(decode);
                }
                Processor::Hardware(_) => {
                    let half = print_unwrap(
                        &result.cloud.points,
                        &cfg,
                        &cfg.file.unwrap,
                        cfg.file.output.print,
                        ScanContext::of_scan(&result.cloud, &fs.calibration).as_ref(),
                        &mut result.stages,
                        // A finger: no schedule diagnosis will re-triangulate the cameras.
                        || result.cameras.iter_mut().for_each(|c| c.release_grids()),
                    )
                    .context("unwrapping failed")?;
                    job.result = Some(result);
                    job.half = Some(half);
                }
            }
        }
        ScanStage::Render => {
            let mut result = job.result.take().ok_or_else(|| missing("cloud"))?;
            let half = job.half.take().ok_or_else(|| missing("unwrap"))?;
            let decode = match processor {
                Processor::Sim(_) => {
                    Some(job.decode.take().ok_or_else(|| missing("decode metrics"))?)
                }
                Processor::Hardware(_) => None,
            };
            let scan_id = new_scan_id();
            // cloud.ply (with each point's print position: the print's origin is known from the
            // unwrap) and the recorded frames are written and their fsyncs started on a thread
            // of their own while the print renders: the scan folder's biggest file and its
            // fsync leave the path to the commit. The folder stays staged (hidden, removed if
            // the scan fails) until the write stage commits it.
            let frame = half
                .unwrapped
                .as_ref()
                .and_then(unwrap::print_extent)
                .map(|e| ([e[0], e[1]], cfg.file.unwrap.ppi));
            let coords = PrintCoords::of(&cfg, half.unwrapped.as_ref(), frame);
            let mut stages = std::mem::take(&mut result.stages);
            let stage_cloud = || {
                stage_folder(
                    &job.spool,
                    &cfg,
                    &result.cloud,
                    coords.as_ref(),
                    &scan_id,
                    job.record.then_some(&*fs),
                )
            };
            let (rendered, staged) = std::thread::scope(|scope| {
                let writer = std::thread::Builder::new()
                    .name("rollscan-cloud".into())
                    .spawn_scoped(scope, stage_cloud);
                let rendered = match (processor, decode) {
                    (Processor::Sim(s), Some(decode)) => s
                        .render_and_report(
                            &cfg,
                            &fs,
                            &result,
                            &mut stages,
                            half,
                            decode,
                            scan_id.clone(),
                        )
                        .map(|(ps, report)| (ps, Some(report))),
                    _ => print_render(
                        half,
                        &cfg.file.unwrap,
                        ScanContext::of_scan(&result.cloud, &fs.calibration).as_ref(),
                        &mut stages,
                    )
                    .context("unwrapping failed")
                    .map(|ps| (ps, None)),
                };
                let staged = match writer {
                    Ok(w) => w
                        .join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("the cloud.ply writer panicked"))),
                    // No thread to be had: written here, after the print.
                    Err(_) => stage_cloud(),
                };
                (rendered, staged)
            });
            result.stages = stages;
            let (ps, report) = rendered?;
            let staged = staged?;
            if let (Some(out), Some((origin_mm, ppi))) = (&ps.out, frame)
                && coords.is_some()
                && (out.print.origin_mm != origin_mm || out.print.ppi != ppi)
            {
                anyhow::bail!(
                    "internal error: the print's frame ({:?} mm, {} ppi) is not the one cloud.ply's \
                     print positions were written for ({origin_mm:?} mm, {ppi} ppi)",
                    out.print.origin_mm,
                    out.print.ppi
                );
            }
            let report = match report {
                Some(r) => r,
                None => {
                    refuse_wrong_schedule(&fs, prepared, &mut result, &cfg, &ps)?;
                    Report {
                        rollscan_version: env!("CARGO_PKG_VERSION"),
                        finger_position: FingerLabel::of(&cfg),
                        scan_id,
                        source: Source {
                            kind: "hardware",
                            frameset: None,
                            seed: None,
                        },
                        stages: result.stages.clone(),
                        cameras: camera_reports(&result),
                        cloud: CloudReport {
                            file: "cloud.ply",
                            points: result.cloud.len(),
                        },
                        finger: ps.finger.clone(),
                        no_print: ps.no_print.clone(),
                        decode: None,
                        unwrap: ps.report(),
                    }
                }
            };
            job.result = Some(result);
            job.written = Some((ps, report));
            job.staged = Some(staged);
        }
        ScanStage::Write => {
            let result = job.result.take().ok_or_else(|| missing("cloud"))?;
            let (ps, report) = job.written.take().ok_or_else(|| missing("report"))?;
            let staged = job.staged.take().ok_or_else(|| missing("staged folder"))?;
            log_decode(&report);
            if !crate::progress::begin_commit() {
                anyhow::bail!(
                    "the processing budget ran out before the scan folder was written; nothing \
                     written"
                );
            }
            let t0 = Instant::now();
            let dir = finish_folder(staged, &cfg, &result.cloud.points, ps.out.as_ref(), &report)?;
            tracing::debug!(
                "{}: written in {:.0} ms",
                dir.display(),
                t0.elapsed().as_secs_f64() * 1e3
            );
            job.folder = Some(dir);
        }
    }
    Ok(job)
}

/// Decodes, unwraps and writes one capture into a scan folder in `spool` (with its frame set
/// under frames/ when `record`): every [`ScanStage`] in turn, on this thread. Returns the folder.
pub fn process_capture(
    cfg: &std::sync::Arc<Config>,
    processor: &Processor,
    fs: &std::sync::Arc<FrameSet>,
    capture_ms: f64,
    spool: &Path,
    record: bool,
) -> Result<PathBuf> {
    let mut job = ScanJob::new(
        cfg.clone(),
        fs.clone(),
        capture_ms,
        spool.to_path_buf(),
        record,
    );
    for stage in ScanStage::ALL {
        job = run_stage(stage, processor, job)?;
    }
    job.folder
        .ok_or_else(|| anyhow::anyhow!("the write stage wrote no folder"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_800), (2026, 12, 13));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }
}
