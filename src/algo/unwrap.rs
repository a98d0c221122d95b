//! Unwrapping a finger cloud to the rolled-equivalent plane, and rendering the print.
//!
//! Both methods work in the cloud's cylindrical frame ([`CylFrame`]) and share its smoothed base
//! ([`surface_base`]), whose radial offset is each point's ridge signal:
//! - `surface`: the base mesh is flattened by landmark MDS + stress majorisation
//!   ([`flatten_mesh`]); any (θ, y) maps to 2D by bilinear interpolation over its base cell.
//! - `hull`: the thesis's method — the scan's convex hull without its closing faces, resampled on
//!   the base grid ([`super::hull`]), flattened the same way.
//! - `cylinder`: Chen et al.'s cylindrical unwrapping, (θ, y) ↦ (R·θ, y) with R the mean radius.
//! - `equidistant`, `sphere`, `springs`: the other methods the thesis compares against
//!   ([`super::classic`]).
//!
//! The 2D frame is then fixed by Procrustes (rotation and, if needed, reflection) against the
//! contact-print convention: the fingertip up, and mirrored like an ink impression — the finger's
//! +θ side (toward `axis × pad`, which a camera facing the pad sees on its right) on the print's
//! left. Coordinates `(u, w)` are mm, u to the right, w downward.

use super::base::{
    BaseParams, BaseSurface, FrameShape, Smoother, bilinear, bilinear_by, normalised_smooth_rows,
    surface_base_with_coords,
};
use super::error::AlgoError;
use super::flatten::{FlattenParams, Flattening, flatten_grid};
use nalgebra::{Matrix2, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Surface,
    Hull,
    Cylinder,
    Equidistant,
    Sphere,
    Springs,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Method, String> {
        match s {
            "surface" => Ok(Method::Surface),
            "hull" => Ok(Method::Hull),
            "cylinder" => Ok(Method::Cylinder),
            "equidistant" => Ok(Method::Equidistant),
            "sphere" => Ok(Method::Sphere),
            "springs" => Ok(Method::Springs),
            other => Err(format!(
                "unknown unwrap method {other:?} (surface, hull, cylinder, equidistant, sphere, \
                 springs)"
            )),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnwrapParams {
    pub method: Method,
    /// What the print draws: the height above the smoothed base, the mean curvature H, the
    /// texture's ridges, or height and texture fused.
    pub ridge_signal: RidgeSignal,
    /// Neighbourhoods for normals and curvature (the `curvature` signal).
    pub knn: super::knn::KnnParams,
    pub base: BaseParams,
    pub flatten: FlattenParams,
    pub springs: super::classic::SpringParams,
    /// Print resolution.
    pub ppi: f64,
    /// The print ends this many finger radii from the tip along the axis: the distal segment a
    /// rolled print covers, tip to the first-joint crease, is about 3 radii long on every finger
    /// (an 8 mm index finger's 24 mm, an 11 mm thumb's 33 mm); 3.5 leaves a margin. 0 keeps
    /// everything the scan saw. The fallback when no crease is found (`crease`).
    pub print_length_radii: f64,
    /// Look for the first-joint crease (a band across the pad, 2.5–5 finger radii from the tip,
    /// where the ridges vanish) and end the print there.
    pub crease: bool,
}

/// The per-point ridge signal drawn into the print (both are positive on ridge crests).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RidgeSignal {
    /// Radial height above the smoothed base surface, mm.
    Height,
    /// Mean curvature H of the quadric fit (thesis §3.3–3.4), 1/mm.
    Curvature,
    /// The ridges as the mean image shades them, converted to a height ([`super::texture`]):
    /// needs a scan (each point's texture and the projector's position).
    Texture,
    /// Height and texture fused region by region by their measured quality
    /// ([`super::texture::fuse`]).
    Fused,
}

impl Default for UnwrapParams {
    fn default() -> Self {
        UnwrapParams {
            method: Method::Surface,
            ridge_signal: RidgeSignal::Height,
            knn: super::knn::KnnParams::default(),
            base: BaseParams::default(),
            flatten: FlattenParams::default(),
            springs: super::classic::SpringParams::default(),
            ppi: 500.0,
            print_length_radii: 3.5,
            crease: true,
        }
    }
}

/// A cloud unwrapped: the map from the finger to the print plane, and per-point results.
pub struct Unwrapped {
    pub method: Method,
    pub base: BaseSurface,
    /// Print-frame (u, w) of every base grid vertex, mm (NaN off the scan).
    pub vertex_uw: Vec<[f64; 2]>,
    /// Print-frame position of every cloud point, mm (shared: the scan's cloud.ply is written
    /// from it while the print renders).
    pub point_uw: std::sync::Arc<Vec<[f32; 2]>>,
    /// The print's fine grid and every cloud point's cell in it (`u32::MAX` outside), from the
    /// base coordinates the unwrap computed, so binning a signal does not transform the points
    /// again; `None` when the grid cannot be built ([`Unwrapped::fine`] says why) and once
    /// `app::render_unwrapped` has binned what it needs (it frees them before the raster).
    pub point_cells: Option<PointCells>,
    /// Ridge signal of every point: height above the base along its rays (mm; `CylFrame::to_base`), or H (1/mm) once
    /// [`curvature_signal`] has replaced it.
    pub ridge_mm: Vec<f32>,
    pub flattening: Option<Flattening>,
    /// `sphere`: the fitted sphere and the map's pole.
    pub sphere: Option<super::classic::SphereFit>,
    /// `springs`: how the relaxation went.
    pub relaxation: Option<super::classic::Relaxation>,
    /// The first-joint crease found, as its distance from the tip along the axis, mm (the
    /// print's lower end); `None` when the print ends at `print_length_radii`.
    pub crease_mm: Option<f64>,
}

/// The fine grid of a scan and each point's cell in it ([`Unwrapped::point_cells`]).
#[derive(Clone, Debug)]
pub struct PointCells {
    pub grid: FineGrid,
    pub cells: Vec<u32>,
}

impl Unwrapped {
    /// The print's fine grid and the points' cells in it; the grid's error when it has none.
    pub fn fine(&self) -> Result<(FineGrid, &[u32]), AlgoError> {
        match &self.point_cells {
            Some(pc) => Ok((pc.grid, &pc.cells)),
            // A grid that could not be built: its error; else the cells were freed.
            None => Err(FineGrid::of(self.point_uw.len(), &self.base)
                .err()
                .unwrap_or_else(|| {
                    AlgoError::Degenerate(
                        "the points' fine-grid cells were freed once the print was rendered".into(),
                    )
                })),
        }
    }

    /// Print-frame (u, w) of a world point on or near the surface (NaN off the scan).
    pub fn map_world(&self, p: &Vector3<f64>) -> [f64; 2] {
        let c = self.base.frame.to_base(p);
        self.map_base(c[0], c[1])
    }

    /// Print-frame (u, w) of base coordinates (θ, v) ([`super::base::CylFrame::to_base`]).
    pub fn map_base(&self, theta: f64, v: f64) -> [f64; 2] {
        let g = &self.base.grid;
        let cell = g.cell(theta, v);
        [0, 1].map(|c| bilinear_by(g.nu, g.nv, cell, |k| self.vertex_uw[k][c]))
    }
}

/// Unwraps a cloud with the chosen method.
pub fn unwrap_cloud(points: &[[f32; 3]], p: &UnwrapParams) -> Result<Unwrapped, AlgoError> {
    super::error::check_cloud(points, 6)?;
    let t0 = std::time::Instant::now();
    // The capsule frame for `surface`; the baselines keep the cylinder they were measured with.
    let frame = if p.method == Method::Surface {
        FrameShape::Capsule
    } else {
        FrameShape::Cylinder
    };
    let (mut base, mut based) = surface_base_with_coords(points, &p.base, frame)?;
    base.mesh = std::mem::replace(
        &mut base.mesh,
        super::mesh::TriMesh::new(Vec::new(), Vec::new()),
    )
    .largest_component();
    let t_base = t0.elapsed();
    let g = base.grid.clone();
    let on_mesh: Vec<bool> = base.mesh.vert_tris.iter().map(|t| !t.is_empty()).collect();
    // Raw 2D per base vertex, and the reference frame (−R·θ, −y) it must be oriented to.
    let (mut sphere, mut relaxation) = (None, None);
    // Every point's base coordinates and its height above the base: its ridge signal. Turned
    // in place from the base fit's coordinates (the same frame, so the same values as
    // transforming the points again), beside the flattening, whose first part (the rim's
    // depth: one march) keeps one thread: with its stress pairs held once (`flatten::Pairs`),
    // holding them through it does not raise the unwrap's heap peak (docs/benchmarks.md:
    // `surface` and `hull`, 55k to 741k points). The flattening reads neither.
    let (flat, ()) = rayon::join(
        || -> Result<(Vec<[f64; 2]>, Option<Flattening>), AlgoError> {
            Ok(match p.method {
                Method::Surface => {
                    let rim = p.flatten.rim_radii * base.frame.radius_mm;
                    let f = flatten_grid(&base.mesh, g.nu, g.nv, &p.flatten, rim)?;
                    (f.uv.clone(), Some(f))
                }
                Method::Hull => {
                    let hr = super::hull::hull_radius(points, &base)?;
                    let verts = (0..g.nu * g.nv)
                        .map(|k| {
                            let (th, y) = (
                                g.theta0 + (k % g.nu) as f64 * g.dtheta,
                                g.y0 + (k / g.nu) as f64 * g.dy,
                            );
                            if hr[k].is_finite() {
                                base.frame.base_to_world(th, y, hr[k]).into()
                            } else {
                                [f64::NAN; 3]
                            }
                        })
                        .collect();
                    let mesh = super::mesh::TriMesh::grid(g.nu, g.nv, verts).largest_component();
                    let rim = p.flatten.rim_radii * base.frame.radius_mm;
                    let f = flatten_grid(&mesh, g.nu, g.nv, &p.flatten, rim)?;
                    (f.uv.clone(), Some(f))
                }
                Method::Cylinder => {
                    // The thesis's projection onto the fitted cylinder: (R·θ, y) of each base vertex in
                    // the true cylindrical frame (not the base grid's capsule coordinates).
                    let r = base.frame.radius_mm;
                    let uv = base
                        .mesh
                        .verts
                        .iter()
                        .map(|v| {
                            let c = base.frame.to_cyl(&Vector3::from(*v));
                            [r * c[0], c[1]]
                        })
                        .collect();
                    (uv, None)
                }
                Method::Equidistant => (super::classic::equidistant(&base), None),
                Method::Sphere => {
                    let (uv, fit) = super::classic::sphere(&base)?;
                    sphere = Some(fit);
                    (uv, None)
                }
                Method::Springs => {
                    let init = super::classic::equidistant(&base);
                    let (uv, r) = super::classic::springs(&base, &init, &p.springs);
                    relaxation = Some(r);
                    (uv, None)
                }
            })
        },
        || {
            based
                .par_iter_mut()
                .for_each(|c| c[2] -= base.radius_at(c[0], c[1]))
        },
    );
    let (raw, flattening) = flat?;
    let t_flat = t0.elapsed();
    let r = base.frame.radius_mm;
    let reference = |k: usize| {
        Vector2::new(
            -(r * (g.theta0 + (k % g.nu) as f64 * g.dtheta)),
            -(g.y0 + (k / g.nu) as f64 * g.dy),
        )
    };
    let used: Vec<usize> = (0..raw.len())
        .filter(|&k| on_mesh[k] && raw[k][0].is_finite())
        .collect();
    let (q, shift) = procrustes(&used, |k| Vector2::new(raw[k][0], raw[k][1]), reference);
    // The print's lower end: the first-joint crease if one is found, else `print_length_radii`
    // finger radii below the tip-most base vertex along the axis (the cut lies on the body,
    // where a grid row's v is its axial position).
    let row_y = |k: usize| g.y0 + (k / g.nu) as f64 * g.dy;
    let y_tip = (0..raw.len())
        .filter(|&k| on_mesh[k] && raw[k][0].is_finite())
        .map(|k| base.frame.to_cyl(&Vector3::from(base.mesh.verts[k]))[1])
        .fold(f64::NEG_INFINITY, f64::max);
    let t_based = t0.elapsed();
    let crease = if p.crease {
        find_crease(&base, &based, y_tip)
    } else {
        None
    };
    let y_end = match crease {
        Some(v) => v,
        None if p.print_length_radii > 0.0 => y_tip - p.print_length_radii * base.frame.radius_mm,
        None => f64::NEG_INFINITY,
    };
    let t_crease = t0.elapsed();
    let vertex_uw: Vec<[f64; 2]> = (0..raw.len())
        .map(|k| {
            if !(on_mesh[k] && raw[k][0].is_finite()) || row_y(k) < y_end {
                return [f64::NAN; 2];
            }
            let v = q * Vector2::new(raw[k][0], raw[k][1]) + shift;
            [v.x, v.y]
        })
        .collect();
    let mut out = Unwrapped {
        method: p.method,
        base,
        vertex_uw,
        point_uw: Default::default(),
        point_cells: None,
        ridge_mm: Vec::new(),
        flattening,
        sphere,
        relaxation,
        crease_mm: crease.map(|v| y_tip - v),
    };
    let point_uw: Vec<[f32; 2]>;
    (point_uw, out.ridge_mm) = based
        .par_iter()
        .map(|c| {
            let uw = out.map_base(c[0], c[1]);
            ([uw[0] as f32, uw[1] as f32], c[2] as f32)
        })
        .unzip();
    out.point_uw = std::sync::Arc::new(point_uw);
    out.point_cells = FineGrid::of(points.len(), &out.base)
        .ok()
        .map(|grid| PointCells {
            cells: based
                .par_iter()
                .map(|c| grid.cell_of(c[0], c[1], &out.base))
                .collect(),
            grid,
        });
    drop(based);
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "unwrap {} points: base {:.1} ms, flattening (the heights beside it) {:.1} ms, orientation {:.1} ms, \
         crease {:.1} ms, points mapped {:.1} ms",
        points.len(),
        ms(t_base),
        ms(t_flat - t_base),
        ms(t_based - t_flat),
        ms(t_crease - t_based),
        ms(t0.elapsed() - t_crease)
    );
    Ok(out)
}

/// The first-joint crease: the base coordinate v of a band across the pad where the ridges
/// vanish, between 2.5 and 5 finger radii below the tip (`y_tip`, axial), or `None`.
///
/// Per base row on the body, the variance of the points' heights within ±0.6 rad of the scanned
/// side's middle (the ridges' energy; a row's mean — the furrow itself, the base's residual — does
/// not count), smoothed along the axis at σ = 0.5 mm. The crease is the window's deepest row if
/// its energy is below a fifth of the pad's (the median over 1–2.5 radii from the tip) *and* the
/// energy recovers past it (above half the pad's within 4 mm farther): a scan whose ridges merely
/// fade toward its end (defocus, grazing view) is not a crease.
fn find_crease(base: &BaseSurface, based: &[[f64; 3]], y_tip: f64) -> Option<f64> {
    let (g, r) = (&base.grid, base.frame.radius_mm);
    let mut acc = vec![(0.0f64, 0.0f64, 0usize); g.nv];
    for c in based {
        if c[2].is_finite() && c[0].abs() <= 0.6 && c[1] <= base.frame.cap_y.min(y_tip) {
            let j = super::round_f64((c[1] - g.y0) / g.dy);
            if j >= 0.0 && (j as usize) < g.nv {
                let a = &mut acc[j as usize];
                a.0 += c[2];
                a.1 += c[2] * c[2];
                a.2 += 1;
            }
        }
    }
    let energy: Vec<(f64, f64)> = acc
        .iter()
        .map(|&(s, s2, n)| {
            if n >= 20 {
                let m = s / n as f64;
                ((s2 / n as f64 - m * m).max(0.0), 1.0)
            } else {
                (0.0, 0.0)
            }
        })
        .collect();
    let sigma = 0.5 / g.dy;
    let reach = (3.0 * sigma).ceil() as isize;
    let smooth: Vec<f64> = (0..g.nv as isize)
        .map(|j| {
            let (mut s, mut w) = (0.0, 0.0);
            for d in -reach..=reach {
                let k = j + d;
                if k >= 0 && (k as usize) < g.nv {
                    let e = energy[k as usize];
                    let gw = (-0.5 * (d as f64 / sigma).powi(2)).exp() * e.1;
                    s += gw * e.0;
                    w += gw;
                }
            }
            // A row counts only where it and its neighbourhood hold data.
            if energy[j as usize].1 > 0.0 && w > 0.5 {
                s / w
            } else {
                f64::NAN
            }
        })
        .collect();
    let depth = |j: usize| y_tip - (g.y0 + j as f64 * g.dy);
    let mut pad: Vec<f64> = (0..g.nv)
        .filter(|&j| (r..=2.5 * r).contains(&depth(j)) && smooth[j].is_finite())
        .map(|j| smooth[j])
        .collect();
    if pad.len() < 8 {
        return None;
    }
    pad.sort_by(f64::total_cmp);
    let reference = pad[pad.len() / 2];
    let (jc, ec) = (0..g.nv)
        .filter(|&j| (2.5 * r..=5.0 * r).contains(&depth(j)) && smooth[j].is_finite())
        .map(|j| (j, smooth[j]))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let recovers = (0..jc)
        .rev()
        .take_while(|&j| depth(j) <= depth(jc) + 4.0)
        .any(|j| smooth[j] > 0.5 * reference);
    (ec < 0.2 * reference && recovers).then_some(g.y0 + jc as f64 * g.dy)
}

/// Orthogonal Q (rotation or reflection) and shift minimising Σ‖Q·a + s − b‖² (Kabsch in 2D,
/// reflection allowed, since MDS's output handedness is arbitrary).
fn procrustes(
    idx: &[usize],
    a: impl Fn(usize) -> Vector2<f64>,
    b: impl Fn(usize) -> Vector2<f64>,
) -> (Matrix2<f64>, Vector2<f64>) {
    let n = idx.len().max(1) as f64;
    let ca = idx.iter().fold(Vector2::zeros(), |s, &k| s + a(k)) / n;
    let cb = idx.iter().fold(Vector2::zeros(), |s, &k| s + b(k)) / n;
    let mut h = Matrix2::zeros();
    for &k in idx {
        h += (a(k) - ca) * (b(k) - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let q = vt.transpose() * u.transpose();
    (q, cb - q * ca)
}

/// A rendered print: 8-bit gray, ridges dark, with its placement in the print frame.
pub struct Print {
    pub width: u32,
    pub height: u32,
    pub ppi: f64,
    /// Print-frame (u, w) of pixel (0, 0)'s centre, mm.
    pub origin_mm: [f64; 2],
    pub gray: Vec<u8>,
    /// Normalised ridge signal per pixel (NaN off the print and in filled holes).
    pub signal: Vec<f32>,
    /// The foreground: finger pixels (mask.png), one region with a smooth boundary and no holes.
    pub mask: Vec<bool>,
}

impl Print {
    pub fn px_per_mm(&self) -> f64 {
        self.ppi / 25.4
    }

    /// Bilinear sample of the normalised signal at print-frame (u, w) mm.
    pub fn sample(&self, u: f64, w: f64) -> f64 {
        let k = self.px_per_mm();
        let (x, y) = ((u - self.origin_mm[0]) * k, (w - self.origin_mm[1]) * k);
        bilinear_by(self.width as usize, self.height as usize, (x, y), |i| {
            self.signal[i] as f64
        })
    }
}

/// The fine (θ, v) grid a print samples its signal from: square cells of 0.75 of the cloud's
/// mean point spacing on the skin (θ steps of one cell at the frame's radius), over the base
/// grid's extent.
#[derive(Clone, Copy, Debug)]
pub struct FineGrid {
    pub nu: usize,
    pub nv: usize,
    /// θ step, rad.
    pub dtheta: f64,
    /// v step, mm (and the θ step's arc at the frame's radius).
    pub cell_mm: f64,
}

impl FineGrid {
    /// The fine grid for `n_points` points over the unwrapped base; at most 60 M cells.
    pub fn of(n_points: usize, base: &BaseSurface) -> Result<FineGrid, AlgoError> {
        let g = &base.grid;
        let covered = base.radius.iter().filter(|r| r.is_finite()).count() as f64 * g.dy * g.dy;
        let spacing = (covered / n_points.max(1) as f64).sqrt().max(1e-3);
        let cell = 0.75 * spacing;
        let fdt = cell / base.frame.radius_mm;
        let (nu, nv) = (
            ((g.nu - 1) as f64 * g.dtheta / fdt).ceil() as usize + 1,
            ((g.nv - 1) as f64 * g.dy / cell).ceil() as usize + 1,
        );
        if nu * nv > 60_000_000 {
            return Err(AlgoError::Degenerate(
                "the point spacing is too fine for the ridge map".into(),
            ));
        }
        Ok(FineGrid {
            nu,
            nv,
            dtheta: fdt,
            cell_mm: cell,
        })
    }

    /// Base coordinates (θ, v) of cell (i, j).
    pub fn base_coords(&self, base: &BaseSurface, i: usize, j: usize) -> (f64, f64) {
        (
            base.grid.theta0 + i as f64 * self.dtheta,
            base.grid.y0 + j as f64 * self.cell_mm,
        )
    }

    /// The cell of base coordinates (θ, v), or `u32::MAX` outside the grid.
    pub fn cell_of(&self, theta: f64, v: f64, base: &BaseSurface) -> u32 {
        let g = &base.grid;
        let (i, j) = (
            super::round_f64((theta - g.theta0) / self.dtheta),
            super::round_f64((v - g.y0) / self.cell_mm),
        );
        if i >= 0.0 && j >= 0.0 && (i as usize) < self.nu && (j as usize) < self.nv {
            (j as usize * self.nu + i as usize) as u32
        } else {
            u32::MAX
        }
    }

    /// Bins one value per point (`None`: no value) into the grid and smooths it over 0.7 cells
    /// (wider in θ where the tip's rows shrink): NaN where no point is near. `cells` are the
    /// points' cells in this grid ([`Unwrapped::fine`]); the sums run in point order.
    pub fn bin(
        &self,
        cells: &[u32],
        base: &BaseSurface,
        value: impl Fn(usize) -> Option<f64> + Sync,
    ) -> Vec<f64> {
        let n = self.nu * self.nv;
        let (mut sum, mut cnt) = (vec![0.0; n], vec![0.0; n]);
        // The cells in bands, one band a task: each task reads every point and adds only those
        // in its band, so every cell's sum still runs in point order (the same sums however
        // the bands fall), and the scattered writes — most of the time, over arrays far larger
        // than a cache — are shared out.
        let band = n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        sum.par_chunks_mut(band)
            .zip(cnt.par_chunks_mut(band))
            .enumerate()
            .for_each(|(b, (sum, cnt))| {
                let lo = b * band;
                for (k, &cell) in cells.iter().enumerate() {
                    let Some(c) = (cell as usize).checked_sub(lo).filter(|&c| c < sum.len()) else {
                        continue;
                    };
                    if let Some(h) = value(k).filter(|h| h.is_finite()) {
                        sum[c] += h;
                        cnt[c] += 1.0;
                    }
                }
            });
        self.smooth(&sum, &cnt, base, 0.7, 0.05)
    }

    /// [`FineGrid::smooth`] for wide kernels (σ of many cells): the sums are pooled into blocks
    /// of about σ/4 cells, smoothed there and interpolated back, which changes the kernel's
    /// variance by a block's (1/12 of a block², under 1% of σ²) and costs a block's area less.
    /// The weight threshold is the same as the fine smoothing's.
    pub fn smooth_wide(
        &self,
        sum: &[f64],
        weight: &[f64],
        base: &BaseSurface,
        sigma_cells: f64,
        min_weight: f64,
    ) -> Vec<f64> {
        let f = (sigma_cells / 4.0).floor() as usize;
        if f < 2 {
            return self.smooth(sum, weight, base, sigma_cells, min_weight);
        }
        let (cu, cv) = (self.nu.div_ceil(f), self.nv.div_ceil(f));
        let (mut cs, mut cw) = (vec![0.0; cu * cv], vec![0.0; cu * cv]);
        let area = (f * f) as f64;
        for j in 0..self.nv {
            for i in 0..self.nu {
                let (k, c) = (j * self.nu + i, (j / f) * cu + i / f);
                cs[c] += sum[k] / area;
                cw[c] += weight[k] / area;
            }
        }
        let (frame, y0, step) = (&base.frame, base.grid.y0, self.cell_mm * f as f64);
        let coarse =
            normalised_smooth_rows(&cs, &cw, cu, cv, sigma_cells / f as f64, min_weight, |j| {
                frame.theta_stretch(y0 + (j as f64 + 0.5) * step)
            });
        // Back to the fine cells: bilinear over the finite block centres around each.
        (0..self.nu * self.nv)
            .into_par_iter()
            .map(|k| {
                let (x, y) = (
                    ((k % self.nu) as f64 + 0.5) / f as f64 - 0.5,
                    ((k / self.nu) as f64 + 0.5) / f as f64 - 0.5,
                );
                let (x0, y0) = (x.floor(), y.floor());
                let (fx, fy) = (x - x0, y - y0);
                let (mut acc, mut wsum) = (0.0, 0.0);
                for (dx, dy, w) in [
                    (0, 0, (1.0 - fx) * (1.0 - fy)),
                    (1, 0, fx * (1.0 - fy)),
                    (0, 1, (1.0 - fx) * fy),
                    (1, 1, fx * fy),
                ] {
                    let (a, b) = (x0 as isize + dx, y0 as isize + dy);
                    let (a, b) = (
                        a.clamp(0, cu as isize - 1) as usize,
                        b.clamp(0, cv as isize - 1) as usize,
                    );
                    let v = coarse[b * cu + a];
                    if v.is_finite() && w > 0.0 {
                        acc += w * v;
                        wsum += w;
                    }
                }
                if wsum > 0.0 { acc / wsum } else { f64::NAN }
            })
            .collect()
    }

    /// [`normalised_smooth_rows`] on this grid, σ in cells (stretched on the tip).
    pub fn smooth(
        &self,
        sum: &[f64],
        weight: &[f64],
        base: &BaseSurface,
        sigma_cells: f64,
        min_weight: f64,
    ) -> Vec<f64> {
        let (frame, y0, cell) = (&base.frame, base.grid.y0, self.cell_mm);
        normalised_smooth_rows(
            sum,
            weight,
            self.nu,
            self.nv,
            sigma_cells,
            min_weight,
            |j| frame.theta_stretch(y0 + j as f64 * cell),
        )
    }
}

/// Renders the ridge signal at `ppi`: every print pixel inside the unwrapped surface is mapped
/// back through the base grid's cells to (θ, y) and samples a ridge-height map binned from the
/// points, so the print has no holes where the scan has none; then contrast is normalised over
/// ~1 mm and ridges (positive height) drawn dark.
pub fn render_print(un: &Unwrapped, ppi: f64) -> Result<Print, AlgoError> {
    let (fine, map) = ridge_map(un)?;
    render_map(un, &fine, &map, ppi)
}

/// The first half of [`render_print`]: the points' ridge signal binned and smoothed on the
/// fine grid. Whoever owns the [`Unwrapped`] can drop its `point_cells` before the raster.
pub fn ridge_map(un: &Unwrapped) -> Result<(FineGrid, Vec<f64>), AlgoError> {
    let t0 = std::time::Instant::now();
    let (fine, cells) = un.fine()?;
    let map = fine.bin(cells, &un.base, |k| Some(un.ridge_mm[k] as f64));
    tracing::debug!(
        "render: ridge map {}×{} binned and smoothed in {:.1} ms",
        fine.nu,
        fine.nv,
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok((fine, map))
}

/// The extent of the unwrapped base vertices in the print frame, `[u0, w0, u1, w1]` mm (None
/// when none was unwrapped). The print's raster starts at (u0, w0): [`render_map`]'s
/// [`Print::origin_mm`], known before the print is rendered (the scan's cloud.ply, with each
/// point's print position, is written while the print renders).
pub fn print_extent(un: &Unwrapped) -> Option<[f64; 4]> {
    let (mut u0, mut u1, mut w0, mut w1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for v in un.vertex_uw.iter().filter(|v| v[0].is_finite()) {
        u0 = u0.min(v[0]);
        u1 = u1.max(v[0]);
        w0 = w0.min(v[1]);
        w1 = w1.max(v[1]);
    }
    (u0 <= u1 && w0 <= w1).then_some([u0, w0, u1, w1])
}

/// Renders a signal given on the fine grid (positive on ridges; NaN where there is none) as a
/// print, as [`render_print`] does the height.
pub fn render_map(
    un: &Unwrapped,
    fine: &FineGrid,
    hmap: &[f64],
    ppi: f64,
) -> Result<Print, AlgoError> {
    let g = &un.base.grid;
    // Print raster over the unwrapped extent.
    let Some([u0, w0, u1, w1]) = print_extent(un) else {
        return Err(AlgoError::Degenerate("no base vertex was unwrapped".into()));
    };
    let k = ppi / 25.4;
    let pixels = ((u1 - u0) * k + 1.0) * ((w1 - w0) * k + 1.0);
    if pixels.is_nan() || pixels > crate::limits::MAX_IMAGE_PIXELS as f64 {
        return Err(AlgoError::TooMuchWork(format!(
            "the print would be {:.0} × {:.0} mm at unwrap.ppi = {ppi}: {pixels:.3e} pixels, more \
             than the limit of {}",
            u1 - u0,
            w1 - w0,
            crate::limits::MAX_IMAGE_PIXELS
        )));
    }
    let (fnu, fnv, fdt, cell) = (fine.nu, fine.nv, fine.dtheta, fine.cell_mm);
    let (width, height) = (
        ((u1 - u0) * k).ceil() as usize + 1,
        ((w1 - w0) * k).ceil() as usize + 1,
    );
    let t0 = std::time::Instant::now();
    let mut raw = vec![f64::NAN; width * height];
    // Rasterise each base cell's two triangles, interpolating (θ, y): in bands of raster rows in
    // parallel, each band visiting every cell in order and writing only its own rows, so a
    // pixel two triangles share keeps the later one's value, as in one pass.
    let band_rows = height.div_ceil(4 * rayon::current_num_threads()).max(1);
    raw.par_chunks_mut(band_rows * width)
        .enumerate()
        .for_each(|(b, band)| {
            let y0 = b * band_rows;
            let rows = y0..y0 + band.len() / width;
            for ids in g.cells() {
                if ids.iter().any(|&v| !un.vertex_uw[v][0].is_finite()) {
                    continue;
                }
                // A cell whose rows all lie outside the band has no pixel in it.
                let ys = ids.map(|v| (un.vertex_uw[v][1] - w0) * k);
                let (lo, hi) = ys
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| {
                        (a.min(y), b.max(y))
                    });
                if hi.ceil() < rows.start as f64 || lo.floor() >= rows.end as f64 {
                    continue;
                }
                let corner = |v: usize| {
                    let (a, b) = (v % g.nu, v / g.nu);
                    (
                        Vector2::new((un.vertex_uw[v][0] - u0) * k, (un.vertex_uw[v][1] - w0) * k),
                        Vector2::new(a as f64, b as f64),
                    )
                };
                let c = ids.map(corner);
                for tri in [[c[0], c[1], c[3]], [c[0], c[3], c[2]]] {
                    raster_triangle(&tri, width, rows.clone(), |px, py, grid_uv| {
                        let th = g.theta0 + grid_uv.x * g.dtheta;
                        let y = g.y0 + grid_uv.y * g.dy;
                        let fi = (th - g.theta0) / fdt;
                        let fj = (y - g.y0) / cell;
                        band[(py - y0) * width + px] = bilinear(hmap, fnu, fnv, (fi, fj));
                    });
                }
            }
        });
    let t_raster = t0.elapsed();
    // Local contrast normalisation over σ ≈ 0.5 mm.
    let valid: Vec<f64> = raw
        .iter()
        .map(|v| if v.is_finite() { 1.0 } else { 0.0 })
        .collect();
    let vals: Vec<f64> = raw
        .iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect();
    let sig = 0.5 * k;
    // One smoothed weight for both (the same bits as a normalised_smooth each).
    let smoother = Smoother::new(&valid, width, height, sig, 0.01, |_| 1.0);
    drop(valid);
    let mean = smoother.smooth(&vals);
    drop(vals);
    let sq: Vec<f64> = raw
        .iter()
        .zip(&mean)
        .map(|(v, m)| if v.is_finite() { (v - m).powi(2) } else { 0.0 })
        .collect();
    let var = smoother.smooth(&sq);
    let t_smooth = t0.elapsed();
    // The foreground (one region, smooth boundary, holes filled: algo::foreground), with the
    // measured signal kept where it exists and the holes filled with their surroundings' level,
    // so print.png has no white holes and a plain white background.
    let covered: Vec<bool> = (0..raw.len())
        .map(|i| raw[i].is_finite() && var[i] > 0.0)
        .collect();
    let mask = super::foreground::print_foreground(&covered, width, height, 0.5 * k);
    let signal: Vec<f32> = (0..raw.len())
        .map(|i| {
            if covered[i] && mask[i] {
                ((raw[i] - mean[i]) / var[i].sqrt()) as f32
            } else {
                f32::NAN
            }
        })
        .collect();
    let t_mask = t0.elapsed();
    let mut level: Vec<f64> = signal.iter().map(|&s| s as f64).collect();
    super::foreground::fill_in(&mut level, &mask, width, height, 0.1 * k);
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "print {width}×{height}: raster {:.1} ms, contrast {:.1} ms, foreground {:.1} ms, \
         fill {:.1} ms",
        ms(t_raster),
        ms(t_smooth - t_raster),
        ms(t_mask - t_smooth),
        ms(t0.elapsed() - t_mask)
    );
    let gray = level
        .iter()
        .zip(&mask)
        .map(|(s, &m)| {
            if m && s.is_finite() {
                (128.0 - 60.0 * s).round().clamp(0.0, 254.0) as u8
            } else if m {
                128
            } else {
                255
            }
        })
        .collect();
    Ok(Print {
        width: width as u32,
        height: height as u32,
        ppi,
        origin_mm: [u0, w0],
        gray,
        signal,
        mask,
    })
}

/// Calls `f(px, py, interpolated attribute)` for every pixel centre inside a 2D triangle given
/// as (position, attribute) corners, on the raster rows `rows` of a `width`-pixel raster.
fn raster_triangle(
    t: &[(Vector2<f64>, Vector2<f64>); 3],
    width: usize,
    rows: std::ops::Range<usize>,
    mut f: impl FnMut(usize, usize, Vector2<f64>),
) {
    let (p0, p1, p2) = (t[0].0, t[1].0, t[2].0);
    let area = (p1 - p0).perp(&(p2 - p0));
    if area.abs() < 1e-12 || rows.is_empty() {
        return;
    }
    let xmin = p0.x.min(p1.x).min(p2.x).floor().max(0.0) as usize;
    let ymin = (p0.y.min(p1.y).min(p2.y).floor().max(0.0) as usize).max(rows.start);
    let xmax = (p0.x.max(p1.x).max(p2.x).ceil() as usize).min(width - 1);
    let ymax = (p0.y.max(p1.y).max(p2.y).ceil() as usize).min(rows.end - 1);
    for py in ymin..=ymax {
        for px in xmin..=xmax {
            let p = Vector2::new(px as f64, py as f64);
            let l1 = (p2 - p1).perp(&(p - p1)) / area;
            let l2 = (p0 - p2).perp(&(p - p2)) / area;
            let l3 = 1.0 - l1 - l2;
            if l1 >= -1e-9 && l2 >= -1e-9 && l3 >= -1e-9 {
                f(px, py, t[0].1 * l1 + t[1].1 * l2 + t[2].1 * l3);
            }
        }
    }
}

/// The `curvature` ridge signal of a cloud, with the wall time of each stage.
pub struct CurvatureSignal {
    /// Mean curvature H per point (positive on ridge crests), 1/mm.
    pub mean_curvature: Vec<f32>,
    /// Ridge (true) or valley by the sign of H (thesis §3.4).
    pub ridge: Vec<bool>,
    /// knn, normals, curvature, ms.
    pub stage_ms: [f64; 3],
}

/// k nearest neighbours (on the cameras' pixel grids when `grid` places the points there, else
/// by k-d tree), PCA normals (outward), quadric curvature.
pub fn curvature_signal(
    points: &[[f32; 3]],
    knn: &super::knn::KnnParams,
    grid: Option<&super::knn::PixelGrid>,
) -> Result<CurvatureSignal, AlgoError> {
    let t0 = std::time::Instant::now();
    let nb = match grid {
        Some(g) => super::knn::grid_neighbours(points, g, knn)?,
        None => super::knn::find_neighbours(points, knn)?,
    };
    let t1 = std::time::Instant::now();
    let normals =
        super::normals::estimate_normals(points, &nb, &super::normals::NormalParams::default())?;
    let t2 = std::time::Instant::now();
    let curv = super::curvature::estimate_curvature(points, &normals, &nb)?;
    let t3 = std::time::Instant::now();
    let h: Vec<f32> = curv.iter().map(|c| c.mean()).collect();
    let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
    Ok(CurvatureSignal {
        ridge: h.iter().map(|&v| v > 0.0).collect(),
        mean_curvature: h,
        stage_ms: [ms(t0, t1), ms(t1, t2), ms(t2, t3)],
    })
}

/// `stretch.png`: the local areal stretch √(A₂D/A₃D) of the unwrap over the scanned surface
/// (thesis fig. 4.2), on the print's raster, with a colour bar.
pub struct StretchMap {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// The colour bar spans 1 ± this.
    pub range: f64,
}

/// Blue (compressed) → white (isometric) → red (stretched).
fn stretch_colour(v: f64, range: f64) -> [u8; 3] {
    let x = ((v - 1.0) / range).clamp(-1.0, 1.0);
    let (r, g, b) = if x < 0.0 {
        (1.0 + x, 1.0 + x, 1.0)
    } else {
        (1.0, 1.0 - x, 1.0 - x)
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// 3 × 5 digit glyphs for the colour bar's labels ("0"–"9", ".", "%", "+", "-").
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '%' => [5, 1, 2, 4, 5],
        '+' => [0, 2, 7, 2, 0],
        '-' => [0, 0, 7, 0, 0],
        _ => [0; 5],
    }
}

pub fn render_stretch(un: &Unwrapped, print: &Print) -> StretchMap {
    let g = &un.base.grid;
    let k = print.px_per_mm();
    let (pw, ph) = (print.width as usize, print.height as usize);
    let bar = 72usize;
    let (w, h) = (pw + bar, ph.max(120));
    let mut value = vec![f64::NAN; pw * ph];
    let verts = &un.base.mesh.verts;
    let mut stretches = Vec::new();
    for ids in g.cells() {
        if ids
            .iter()
            .any(|&v| !un.vertex_uw[v][0].is_finite() || !verts[v][0].is_finite())
        {
            continue;
        }
        for t in [[ids[0], ids[1], ids[3]], [ids[0], ids[3], ids[2]]] {
            let p3 = t.map(|v| Vector3::from(verts[v]));
            let a3 = 0.5 * (p3[1] - p3[0]).cross(&(p3[2] - p3[0])).norm();
            let q = t.map(|v| {
                Vector2::new(
                    (un.vertex_uw[v][0] - print.origin_mm[0]) * k,
                    (un.vertex_uw[v][1] - print.origin_mm[1]) * k,
                )
            });
            let a2 = 0.5 * (q[1] - q[0]).perp(&(q[2] - q[0])).abs() / (k * k);
            if a3 <= 0.0 {
                continue;
            }
            let s = (a2 / a3).sqrt();
            stretches.push((s - 1.0).abs());
            let tri = [
                (q[0], Vector2::zeros()),
                (q[1], Vector2::zeros()),
                (q[2], Vector2::zeros()),
            ];
            raster_triangle(&tri, pw, 0..ph, |x, y, _| value[y * pw + x] = s);
        }
    }
    stretches.sort_by(|a, b| a.total_cmp(b));
    let p99 = stretches
        .get(stretches.len() * 99 / 100)
        .copied()
        .unwrap_or(0.0);
    let range = (p99 * 1.05).max(0.02);
    let mut rgb = vec![255u8; w * h * 3];
    for y in 0..ph {
        for x in 0..pw {
            let v = value[y * pw + x];
            if v.is_finite() {
                rgb[(y * w + x) * 3..(y * w + x) * 3 + 3]
                    .copy_from_slice(&stretch_colour(v, range));
            }
        }
    }
    // Colour bar: 1 + range at the top, 1 − range at the bottom, labelled in percent.
    let (bx, by0, by1) = (pw + 8, 16usize, h - 16);
    for y in by0..by1 {
        let v = 1.0 + range * (1.0 - 2.0 * (y - by0) as f64 / (by1 - by0 - 1) as f64);
        for x in bx..bx + 12 {
            rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&stretch_colour(v, range));
        }
    }
    let mut label = |text: &str, x0: usize, y0: usize| {
        for (n, c) in text.chars().enumerate() {
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 1 {
                        for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                            let (x, y) = (x0 + n * 8 + col * 2 + dx, y0 + row * 2 + dy);
                            if x < w && y < h {
                                rgb[(y * w + x) * 3..(y * w + x) * 3 + 3]
                                    .copy_from_slice(&[0, 0, 0]);
                            }
                        }
                    }
                }
            }
        }
    };
    let pct = format!("{:.1}%", 100.0 * range);
    label(&format!("+{pct}"), bx - 4, 2);
    label(&format!("-{pct}"), bx - 4, h - 12);
    label("0", bx + 16, (by0 + by1) / 2 - 5);
    StretchMap {
        width: w as u32,
        height: h as u32,
        rgb,
        range,
    }
}
