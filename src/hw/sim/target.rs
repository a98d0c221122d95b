//! The printed calibration target in the simulator: a checkerboard ([`Board`]) on a plane at a
//! seeded pose, rendered by a camera under the projector's white light with the finger's optics
//! (lens distortion, Lambertian light with the projector's falloff, ambient light, blur and
//! sensor noise). Each pixel integrates the board's albedo over 4 × 4 sub-pixel samples, their
//! board coordinates interpolated from the exact ray–plane hits at the pixel's corners.

use super::params::RenderParams;
use super::render::PatternLight;
use super::rng::{Rng, gaussian, mix64};
use crate::algo::camera::Pinhole;
use crate::algo::target::Board;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rayon::prelude::*;

/// A board's pose: board frame → world, `X = R·x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoardPose {
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl BoardPose {
    /// World position of board point (x, y).
    pub fn world(&self, x: f64, y: f64) -> Vector3<f64> {
        self.rotation * Vector3::new(x, y, 0.0) + self.translation_mm
    }
}

/// `n` seeded poses of `board` around the rig's working point (the world origin): the board's
/// centre within ±`shift_mm` of it in x, y and depth (z), its printed side facing +z (the
/// cameras) tilted by 30–100% of `tilt_deg` about a random axis in the plane and turned by any
/// angle about its normal.
pub fn board_poses(
    board: &Board,
    n: usize,
    tilt_deg: f64,
    shift_mm: [f64; 3],
    seed: u64,
) -> Vec<BoardPose> {
    let mut rng = Rng::new(seed, 0xB0A4D);
    let centre = Vector3::new(
        0.5 * (board.cols - 1) as f64 * board.pitch_mm,
        0.5 * (board.rows - 1) as f64 * board.pitch_mm,
        0.0,
    );
    (0..n)
        .map(|_| {
            let spin = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            let axis_angle = rng.uniform(0.0, std::f64::consts::TAU);
            let tilt = rng.uniform(0.3, 1.0) * tilt_deg.to_radians();
            // Board z into the board: facing the cameras means z along world −z.
            let face = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
            let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), spin);
            let axis = nalgebra::Unit::new_normalize(Vector3::new(
                axis_angle.cos(),
                axis_angle.sin(),
                0.0,
            ));
            let tilt = Rotation3::from_axis_angle(&axis, tilt);
            let r = (tilt * face * turn).into_inner();
            let c = Vector3::new(
                rng.uniform(-shift_mm[0], shift_mm[0]),
                rng.uniform(-shift_mm[1], shift_mm[1]),
                rng.uniform(-shift_mm[2], shift_mm[2]),
            );
            BoardPose {
                rotation: r,
                translation_mm: c - r * centre,
            }
        })
        .collect()
}

/// Where the ray through pixel (col, row) meets the board plane, in board (x, y) mm.
fn board_hit(cam: &Pinhole, pose: &BoardPose, col: f64, row: f64) -> Option<[f64; 2]> {
    let o = cam.centre_mm();
    let d = cam.pixel_ray(col, row);
    let n = pose.rotation.column(2).into_owned();
    let denom = d.dot(&n);
    if denom.abs() < 1e-9 {
        return None;
    }
    let s = (pose.translation_mm - o).dot(&n) / denom;
    if s <= 0.0 {
        return None;
    }
    let local = pose.rotation.transpose() * (o + d * s - pose.translation_mm);
    Some([local.x, local.y])
}

/// One camera's view of the board at a pose, cast once: per pixel the board's albedo (4 × 4
/// sub-pixel samples, their board coordinates interpolated from the exact ray–plane hits at the
/// pixel's corners), the projector's light on it (cos of incidence × inverse-square falloff,
/// 0 where the projector does not reach) and where in the projector that light comes from (the
/// pixel centre's point, projected with the projector's lens).
pub struct BoardCast {
    pub width: u32,
    pub height: u32,
    pub albedo: Vec<f32>,
    pub irradiance: Vec<f32>,
    /// Projector (u, v) of each pixel's board point (NaN off the board or the projector).
    pub proj: Vec<[f32; 2]>,
}

impl BoardCast {
    /// `occlude_x_mm` blacks out the board where x < it (a hand or a shadow across it).
    pub fn new(
        cam: &Pinhole,
        projector: &Pinhole,
        board: &Board,
        pose: &BoardPose,
        occlude_x_mm: Option<f64>,
    ) -> BoardCast {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let corners: Vec<Option<[f64; 2]>> = (0..(w + 1) * (h + 1))
            .into_par_iter()
            .map(|k| {
                let (x, y) = ((k % (w + 1)) as f64 - 0.5, (k / (w + 1)) as f64 - 0.5);
                board_hit(cam, pose, x, y)
            })
            .collect();
        let light = projector.centre_mm();
        let d0 = light.norm();
        let normal = -pose.rotation.column(2).into_owned();
        let (pw, ph) = (projector.width as f64, projector.height as f64);
        let px: Vec<(f32, f32, [f32; 2])> = (0..w * h)
            .into_par_iter()
            .map(|k| {
                let (x, y) = (k % w, k / w);
                let c = |dx: usize, dy: usize| corners[(y + dy) * (w + 1) + x + dx];
                let (Some(a), Some(b), Some(cc), Some(d)) = (c(0, 0), c(1, 0), c(0, 1), c(1, 1))
                else {
                    return (0.0, 0.0, [f32::NAN; 2]);
                };
                const N: usize = 4;
                let mut sum = 0.0;
                for sy in 0..N {
                    for sx in 0..N {
                        let (u, v) = ((sx as f64 + 0.5) / N as f64, (sy as f64 + 0.5) / N as f64);
                        let bx = (a[0] * (1.0 - u) + b[0] * u) * (1.0 - v)
                            + (cc[0] * (1.0 - u) + d[0] * u) * v;
                        let by = (a[1] * (1.0 - u) + b[1] * u) * (1.0 - v)
                            + (cc[1] * (1.0 - u) + d[1] * u) * v;
                        sum += match board.albedo(bx, by) {
                            Some(_) if occlude_x_mm.is_some_and(|o| bx < o) => 0.0,
                            Some(al) => al,
                            None => 0.0,
                        };
                    }
                }
                // The pixel centre's board point: its corners' mean (the map is smooth at
                // the pixel's scale).
                let centre = [
                    0.25 * (a[0] + b[0] + cc[0] + d[0]),
                    0.25 * (a[1] + b[1] + cc[1] + d[1]),
                ];
                let p = pose.world(centre[0], centre[1]);
                let to_light = light - p;
                let dist = to_light.norm();
                let cos_inc = (to_light / dist).dot(&normal).max(0.0);
                let uv = projector.project(&p).filter(|uv| {
                    (-0.5..pw - 0.5).contains(&uv[0]) && (-0.5..ph - 0.5).contains(&uv[1])
                });
                let (irr, proj) = match uv {
                    Some(uv) => (cos_inc * (d0 / dist).powi(2), [uv[0] as f32, uv[1] as f32]),
                    None => (0.0, [f32::NAN; 2]),
                };
                ((sum / (N * N) as f64) as f32, irr as f32, proj)
            })
            .collect();
        BoardCast {
            width: cam.width,
            height: cam.height,
            albedo: px.iter().map(|p| p.0).collect(),
            irradiance: px.iter().map(|p| p.1).collect(),
            proj: px.iter().map(|p| p.2).collect(),
        }
    }

    /// An 8-bit frame of the board lit by `light` (`None`: the projector's full white; a
    /// fringe pattern varies along projector axis `axis`, 0 = u, 1 = v), with ambient light,
    /// the camera's blur (plus `extra_blur_px`) and sensor noise keyed by `noise_seed`.
    pub fn frame(
        &self,
        r: &RenderParams,
        light: Option<(&PatternLight, usize)>,
        extra_blur_px: f64,
        noise_seed: u64,
    ) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let peak = r.peak_dn as f32;
        let mut img: Vec<f32> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let lit = match light {
                    None => 1.0,
                    Some((l, axis)) if self.proj[i][axis].is_finite() => l.at(self.proj[i][axis]),
                    Some(_) => 0.0,
                };
                self.albedo[i] * (peak * self.irradiance[i] * lit + r.ambient_dn as f32)
            })
            .collect();
        let sigma = (r.blur_px * r.blur_px + extra_blur_px * extra_blur_px).sqrt();
        if sigma > 1e-3 {
            img = super::render::blur_any(&img, w, h, sigma);
        }
        let key = mix64(noise_seed ^ 0x007A_46E7);
        img.par_iter()
            .enumerate()
            .map(|(i, &v)| {
                (v as f64 + gaussian(key, i as u64) * r.noise_dn)
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect()
    }
}

/// A view of the board under the projector's white light (see [`BoardCast`]), 8-bit, row-major.
#[allow(clippy::too_many_arguments)]
pub fn render_board(
    cam: &Pinhole,
    projector: &Pinhole,
    board: &Board,
    pose: &BoardPose,
    r: &RenderParams,
    extra_blur_px: f64,
    occlude_x_mm: Option<f64>,
    noise_seed: u64,
) -> Vec<u8> {
    BoardCast::new(cam, projector, board, pose, occlude_x_mm).frame(
        r,
        None,
        extra_blur_px,
        noise_seed,
    )
}
