//! The simulated projector/camera rig: the project's measuring instrument.
//!
//! [`SimRig`] builds a seeded synthetic finger, places the pinhole projector and cameras from
//! [`SimParams`], casts every camera's rays once, and then renders any number of captures of the
//! configured pattern schedule with exact per-pixel ground truth ([`truth`]).

pub mod artefact;
pub mod camera;
pub mod finger;
pub mod params;
pub mod projector;
pub mod render;
pub mod ridges;
pub mod rng;
pub mod scatter;
pub mod shooting;
pub mod target;
pub mod truth;

use crate::algo::camera::Pinhole;
use crate::algo::phase::PatternSchedule;
use crate::types::{Device, Frame, FrameSet, RigCalibration};
use finger::{Base, Finger, Shape};
use nalgebra::{Rotation3, Vector3};
pub use params::SimParams;
use render::{Albedo, CameraCast, PatternLight};
use ridges::{RidgeField, RidgeParams};
use rng::{Rng, stream};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Why a simulated rig cannot be built; names the `[sim]` key at fault.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("sim.{key}: {why}")]
    Invalid { key: String, why: String },
}

fn invalid(key: impl Into<String>, why: impl Into<String>) -> SimError {
    SimError::Invalid {
        key: key.into(),
        why: why.into(),
    }
}

/// A ready simulated rig.
pub struct SimRig {
    pub params: SimParams,
    pub schedule: PatternSchedule,
    pub finger: Finger,
    pub albedo: Albedo,
    /// The true calibration: what the rig is rendered with.
    pub calibration: RigCalibration,
    /// What the scanner believes (the calibration its captures carry and are decoded with): the
    /// true one, unless the config names a calibration file (`calibration =`, e.g. one
    /// `rollscan calibrate` recovered).
    pub decode_calibration: RigCalibration,
    pub casts: Vec<CameraCast>,
    lights: Vec<PatternLight>,
    /// The finger's offset from its frame-0 pose at each frame of the sequence, world mm
    /// (`[sim.motion]`; all zero for a still finger).
    pub motion: Vec<[f64; 3]>,
    /// With a lens aperture (`[sim.render] aperture_mm`): per camera, each pixel's blur σ in
    /// pixels at its hit's distance (the still finger's; `blur_px` where nothing is hit).
    pub defocus: Vec<Option<Vec<f32>>>,
    /// With subsurface scattering: the skin grid, the still finger's light on it, and the
    /// scattered light of each pattern once rendered (the same for every camera and scan).
    skin: Option<SkinState>,
    /// While a target capture runs (`ctl calibrate-capture`): the printed target the cameras see
    /// instead of the finger.
    target_scene: Mutex<Option<Arc<TargetScene>>>,
    /// With `prerendered_captures`: frames by (capture mod that, camera, pattern).
    prerendered: Mutex<std::collections::HashMap<FrameKey, Frame>>,
}

/// A pre-rendered frame's key: (capture mod `prerendered_captures`, camera, pattern).
type FrameKey = (u64, usize, Option<usize>);

/// The printed target at one pose, as every camera sees it, and the projector's table.
pub struct TargetScene {
    casts: Vec<target::BoardCast>,
    /// Per table entry, its light and the projector axis it varies along.
    lights: Vec<(PatternLight, usize)>,
}

struct SkinState {
    grid: scatter::SkinGrid,
    still: scatter::GridLight,
    profile: Vec<(f64, f64)>,
    scattered: Mutex<HashMap<usize, Arc<Vec<f32>>>>,
}

fn vec3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

#[allow(clippy::too_many_arguments)]
fn pinhole(
    key: &str,
    width: u32,
    height: u32,
    (fx, fy, cx, cy): (f64, f64, f64, f64),
    distortion: crate::algo::camera::Distortion,
    position: [f64; 3],
    look_at: [f64; 3],
    up: [f64; 3],
) -> Result<Pinhole, SimError> {
    let (rotation, translation_mm) = Pinhole::look_at(vec3(position), vec3(look_at), vec3(up))
        .ok_or_else(|| {
            invalid(
                format!("{key}.up"),
                "position, look_at_mm and up are degenerate",
            )
        })?;
    let p = Pinhole {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        distortion,
        rotation,
        translation_mm,
    };
    p.validate().map_err(|e| invalid(key, e.to_string()))?;
    Ok(p)
}

/// The simulated rig's true calibration: its devices as `[sim.projector]` and `[[sim.cameras]]`
/// place them, without building the finger.
pub fn rig_calibration(params: &SimParams) -> Result<RigCalibration, SimError> {
    let p = &params.projector;
    let projector = pinhole(
        "projector",
        p.width,
        p.height,
        (p.fx, p.fy, p.cx, p.cy),
        p.distortion,
        p.position_mm,
        p.look_at_mm,
        p.up,
    )?;
    let mut cameras = Vec::new();
    for (i, c) in params.cameras.iter().enumerate() {
        let model = pinhole(
            &format!("cameras[{i}]"),
            c.width,
            c.height,
            (c.fx, c.fy, c.cx, c.cy),
            c.distortion,
            c.position_mm,
            c.look_at_mm,
            c.up,
        )?;
        cameras.push(Device {
            id: c.id.clone(),
            model,
        });
    }
    Ok(RigCalibration {
        projector: Device {
            id: p.id.clone(),
            model: projector,
        },
        cameras,
    })
}

impl SimRig {
    /// Builds the finger and the devices, and casts every camera's rays.
    pub fn new(params: &SimParams, schedule: &PatternSchedule) -> Result<SimRig, SimError> {
        validate(params)?;
        schedule.validate().map_err(|e| invalid("patterns", e))?;
        let f = &params.finger;
        let seed = params.seed;
        let base = Base::new(family_member(f, seed));
        let pr = &params.print;
        let ridges = RidgeField::new(
            &RidgeParams {
                class: f.pattern,
                period_mm: f.ridge_period_mm,
                minutiae: f.minutiae,
                s_half_mm: pr.s_half_mm,
                t_min_mm: pr.t_min_mm,
                t_max_mm: pr.t_max_mm,
            },
            seed,
        );
        // Pose: the axis point under the middle of the print area goes to offset_mm.
        let mut rng = Rng::new(seed, stream::POSE);
        let mut jit = |v: f64| v + rng.uniform(-1.0, 1.0) * f.pose_jitter_deg;
        let (roll, pitch, yaw) = (jit(f.roll_deg), jit(f.pitch_deg), jit(f.yaw_deg));
        let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw.to_radians())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch.to_radians())
            * Rotation3::from_axis_angle(&Vector3::y_axis(), roll.to_radians());
        let t_mid = 0.5 * (pr.t_min_mm + pr.t_max_mm);
        let (_, q_mid) = base
            .param_of_st(0.0, t_mid)
            .ok_or_else(|| invalid("print", "the print area's middle is not on the finger"))?;
        let axis_mid = Vector3::new(0.0, base.sample(0.0, q_mid).point.y, 0.0);
        let mut jitter = [0.0; 3];
        for j in jitter.iter_mut() {
            *j = rng.uniform(-1.0, 1.0) * f.pose_jitter_mm;
        }
        let translation = vec3(f.offset_mm) + vec3(jitter) - rotation * axis_mid;
        let mut finger = Finger::new(base, ridges, f.ridge_amplitude_mm, rotation, translation);
        finger.crease = finger::Crease {
            t_mm: f.crease_t_mm,
            depth_mm: f.crease_depth_mm,
            width_mm: f.crease_width_mm,
        };
        let albedo = Albedo::new(f.albedo_min, f.albedo_max, seed);

        let RigCalibration { projector, cameras } = rig_calibration(params)?;
        let projector = projector.model;
        let p = &params.projector;
        let casts: Vec<CameraCast> = cameras
            .iter()
            .map(|c| CameraCast::new(&c.model, &projector, &finger, &albedo, &params.skin))
            .collect();
        let defocus = cameras
            .iter()
            .zip(&casts)
            .map(|(c, cast)| render::defocus_map(&c.model, cast, &params.render))
            .collect();
        let extent = schedule.extent(p.width, p.height) as u32;
        let lights = schedule
            .patterns()
            .iter()
            .map(|pat| PatternLight::new(pat, extent, p))
            .collect();
        let motion = trajectory(
            &params.motion,
            seed,
            schedule.frame_count(),
            motion_reference(schedule),
            params.render.frame_period_us,
        );
        let profile = params.skin.profile();
        let skin = (!profile.is_empty()).then(|| {
            let grid = scatter::SkinGrid::new(&finger, &albedo, scatter::grid_spacing(&profile));
            let axis = orientation_axis(schedule.orientation);
            let still = grid.light(&finger, &projector, axis, &Vector3::zeros());
            SkinState {
                grid,
                still,
                profile,
                scattered: Mutex::new(HashMap::new()),
            }
        });
        Ok(SimRig {
            target_scene: Mutex::new(None),
            prerendered: Mutex::new(Default::default()),
            defocus,
            skin,
            motion,
            params: params.clone(),
            schedule: schedule.clone(),
            finger,
            albedo,
            decode_calibration: RigCalibration {
                projector: Device {
                    id: p.id.clone(),
                    model: projector.clone(),
                },
                cameras: cameras.clone(),
            },
            calibration: RigCalibration {
                projector: Device {
                    id: p.id.clone(),
                    model: projector,
                },
                cameras,
            },
            casts,
            lights,
        })
    }

    /// Renders capture number `scan` (which, with the seed, keys the sensor noise).
    pub fn capture(&self, scan: u64) -> FrameSet {
        let n_pat = self.lights.len();
        let frames = (0..self.casts.len())
            .map(|ci| {
                (0..n_pat)
                    .map(|k| {
                        let sequence = scan * n_pat as u64 + k as u64;
                        self.render(ci, Some(k), scan, sequence)
                    })
                    .collect()
            })
            .collect();
        FrameSet {
            calibration: self.decode_calibration.clone(),
            schedule: self.schedule.clone(),
            frames,
        }
    }

    /// Decodes with `cal` instead of the true calibration: it must name the rig's devices, in
    /// its order, with their image sizes.
    pub fn set_decode_calibration(&mut self, cal: RigCalibration) -> Result<(), String> {
        let same = |a: &Device, b: &Device| {
            a.id == b.id && (a.model.width, a.model.height) == (b.model.width, b.model.height)
        };
        let t = &self.calibration;
        let list = |c: &RigCalibration| {
            std::iter::once(&c.projector)
                .chain(&c.cameras)
                .map(|d| format!("{} {}×{}", d.id, d.model.width, d.model.height))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if !same(&cal.projector, &t.projector)
            || cal.cameras.len() != t.cameras.len()
            || !cal.cameras.iter().zip(&t.cameras).all(|(a, b)| same(a, b))
        {
            return Err(format!(
                "its devices ({}) are not the simulated rig's ({})",
                list(&cal),
                list(t)
            ));
        }
        self.decode_calibration = cal;
        Ok(())
    }

    /// One frame of camera `camera` while the projector shows `pattern` (None: blank), with the
    /// noise of capture `scan`; frame `sequence` of the camera.
    pub fn render(&self, camera: usize, pattern: Option<usize>, scan: u64, sequence: u64) -> Frame {
        let n = self.params.prerendered_captures as u64;
        let target = self
            .target_scene
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some();
        if n == 0 || target {
            return self.render_live(camera, pattern, scan, sequence);
        }
        let key = (scan % n, camera, pattern);
        let cached = self
            .prerendered
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&key)
            .cloned();
        let mut f = match cached {
            Some(f) => f,
            None => {
                let f = self.render_live(camera, pattern, scan % n, sequence);
                self.prerendered
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .insert(key, f.clone());
                f
            }
        };
        f.sequence = sequence;
        f.timestamp_us = sequence * self.params.render.frame_period_us;
        f
    }

    /// Renders the `prerendered_captures` captures' frames (every camera, every pattern), so
    /// the cameras serve them at once from then on. Returns how many frames.
    pub fn prerender(&self) -> usize {
        use rayon::prelude::*;
        let n = self.params.prerendered_captures as u64;
        let patterns = self.schedule.frame_count();
        let jobs: Vec<(u64, usize, usize)> = (0..n)
            .flat_map(|s| {
                (0..self.casts.len()).flat_map(move |c| (0..patterns).map(move |k| (s, c, k)))
            })
            .collect();
        let frames: Vec<_> = jobs
            .par_iter()
            .map(|&(s, c, k)| ((s, c, Some(k)), self.render_live(c, Some(k), s, 0)))
            .collect();
        let count = frames.len();
        self.prerendered
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .extend(frames);
        count
    }

    fn render_live(
        &self,
        camera: usize,
        pattern: Option<usize>,
        scan: u64,
        sequence: u64,
    ) -> Frame {
        let r = &self.params.render;
        let scene = self
            .target_scene
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        if let Some(scene) = scene {
            let cast = &scene.casts[camera];
            let light = pattern.and_then(|k| scene.lights.get(k));
            let dark = PatternLight::dark();
            let key = render::noise_key(self.params.seed, scan, camera, pattern.unwrap_or(999))
                ^ sequence.rotate_left(17);
            let px = cast.frame(
                r,
                Some(light.map_or((&dark, 0), |(l, a)| (l, *a))),
                0.0,
                key,
            );
            return Frame {
                width: cast.width,
                height: cast.height,
                pixels: crate::types::Pixels::U8(px),
                sequence,
                timestamp_us: sequence * r.frame_period_us,
            };
        }
        let dark;
        let (light, k) = match pattern.filter(|&k| k < self.lights.len()) {
            Some(k) => (&self.lights[k], k),
            None => {
                dark = PatternLight::dark();
                (&dark, usize::MAX >> 1)
            }
        };
        let key = render::noise_key(self.params.seed, scan, camera, k);
        let shift = self
            .motion
            .get(k)
            .map(|m| Vector3::from(*m))
            .unwrap_or_default();
        let moved;
        let cast = if shift == Vector3::zeros() {
            &self.casts[camera]
        } else {
            let p = &self.params;
            moved = CameraCast::moved(
                &self.calibration.cameras[camera].model,
                &self.calibration.projector.model,
                &self.finger,
                &self.albedo,
                &p.skin,
                &shift,
                Some(&self.casts[camera]),
            );
            &moved
        };
        let field = self.skin.as_ref().and_then(|sk| {
            (k < self.lights.len()).then(|| {
                let mut cache = sk.scattered.lock().unwrap_or_else(|e| e.into_inner());
                cache
                    .entry(k)
                    .or_insert_with(|| {
                        let moved;
                        let gl = if shift == Vector3::zeros() {
                            &sk.still
                        } else {
                            moved = sk.grid.light(
                                &self.finger,
                                &self.calibration.projector.model,
                                orientation_axis(self.schedule.orientation),
                                &shift,
                            );
                            &moved
                        };
                        Arc::new(sk.grid.scattered(gl, light, r.peak_dn as f32, &sk.profile))
                    })
                    .clone()
            })
        });
        render::render_frame(
            cast,
            light,
            self.schedule.orientation,
            r,
            &self.params.skin,
            field
                .as_ref()
                .zip(self.skin.as_ref())
                .map(|(f, sk)| (&sk.grid, f.as_slice())),
            self.defocus[camera].as_deref(),
            key,
            sequence,
            sequence * r.frame_period_us,
        )
    }

    /// From now on the cameras see `board` at `pose` (in front of the finger's place, lit by
    /// the projector's `table`) until [`SimRig::hide_target`].
    pub fn show_target(
        &self,
        board: &crate::algo::target::Board,
        pose: &target::BoardPose,
        table: &[crate::acquire::TablePattern],
    ) {
        let proj = &self.calibration.projector.model;
        let casts = self
            .calibration
            .cameras
            .iter()
            .map(|c| target::BoardCast::new(&c.model, proj, board, pose, None))
            .collect();
        let lights = table
            .iter()
            .map(|t| {
                let (extent, axis) = match t.orientation {
                    crate::algo::phase::FringeOrientation::Vertical => (proj.width, 0),
                    crate::algo::phase::FringeOrientation::Horizontal => (proj.height, 1),
                };
                let pattern = crate::algo::phase::Pattern {
                    periods: t.periods,
                    shift_rad: t.shift_rad,
                };
                (
                    PatternLight::new(&pattern, extent, &self.params.projector),
                    axis,
                )
            })
            .collect();
        *self.target_scene.lock().unwrap_or_else(|e| e.into_inner()) =
            Some(Arc::new(TargetScene { casts, lights }));
    }

    /// The cameras see the finger again.
    pub fn hide_target(&self) {
        *self.target_scene.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }

    pub fn pattern_count(&self) -> usize {
        self.lights.len()
    }

    /// truth/motion.json: the motion parameters and every frame's offset from frame 0.
    pub fn motion_truth(&self) -> serde_json::Value {
        let period = self.params.render.frame_period_us;
        serde_json::json!({
            "model": "translation: drift + tremor (docs/algorithms.md, \"Motion\")",
            "reference_pattern": motion_reference(&self.schedule),
            "params": self.params.motion,
            "frames": self.motion.iter().enumerate().map(|(k, d)| serde_json::json!({
                "pattern": k,
                "t_us": k as u64 * period,
                "offset_mm": d,
            })).collect::<Vec<_>>(),
        })
    }
}

/// The frame whose pose the truth describes: the middle of the finest (last) level's frames,
/// which give the cloud its depth.
pub fn motion_reference(schedule: &PatternSchedule) -> usize {
    let n = schedule.levels.len();
    let first: usize = schedule.levels[..n - 1]
        .iter()
        .map(|l| l.steps as usize)
        .sum();
    first + schedule.levels[n - 1].steps as usize / 2
}

fn orientation_axis(o: crate::algo::phase::FringeOrientation) -> usize {
    match o {
        crate::algo::phase::FringeOrientation::Vertical => 0,
        crate::algo::phase::FringeOrientation::Horizontal => 1,
    }
}

/// The finger's offset at each of `frames` frames `period_us` apart from its pose at frame
/// `reference` (`MotionParams`).
pub fn trajectory(
    m: &params::MotionParams,
    seed: u64,
    frames: usize,
    reference: usize,
    period_us: u64,
) -> Vec<[f64; 3]> {
    if m.is_still() {
        return vec![[0.0; 3]; frames];
    }
    let mut rng = Rng::new(seed, stream::MOTION);
    // A direction uniform on the sphere, and a phase.
    let z = rng.uniform(-1.0, 1.0);
    let a = rng.uniform(0.0, std::f64::consts::TAU);
    let r = (1.0 - z * z).sqrt();
    let u = Vector3::new(r * a.cos(), r * a.sin(), z);
    let phase = rng.uniform(0.0, std::f64::consts::TAU);
    let amp = m.tremor_um * 1e-3;
    let at = |k: usize| {
        let t = k as f64 * period_us as f64 * 1e-6;
        vec3(m.drift_mm_s) * t + u * amp * (std::f64::consts::TAU * m.tremor_hz * t + phase).sin()
    };
    let r = at(reference);
    (0..frames)
        .map(|k| {
            let d = at(k) - r;
            [d.x, d.y, d.z]
        })
        .collect()
}

/// The finger's shape: the `[sim.finger]` keys, moved by the seeded `shape_jitter` (each key by
/// up to jitter × its spread, then clamped to the bounds `validate` enforces).
pub fn family_member(f: &params::FingerParams, seed: u64) -> Shape {
    let mut rng = Rng::new(seed, stream::SHAPE);
    let j = f.shape_jitter;
    let mut vary = |v: f64, spread: f64, lo: f64, hi: f64| {
        let d = rng.uniform(-1.0, 1.0) * spread * j;
        (v + d).clamp(lo, hi)
    };
    let a = vary(f.half_width_mm, 0.15 * f.half_width_mm, 3.0, 15.0);
    let b = vary(f.half_thickness_mm, 0.15 * f.half_thickness_mm, 3.0, 15.0);
    let c = vary(f.tip_length_mm, 0.15 * f.tip_length_mm, 3.0, 20.0);
    let off_max = 0.5 * a.min(b);
    Shape {
        taper: vary(f.taper, 0.1, 0.0, 0.5),
        section_exponent: vary(f.section_exponent, 0.5, 2.0, 6.0),
        pad_exponent: vary(f.pad_exponent, 1.0, 2.0, 6.0),
        tip_exponent: vary(f.tip_exponent, 0.6, 2.0, 6.0),
        tip_offset_mm: [
            vary(f.tip_offset_mm[0], 0.1 * a, -off_max, off_max),
            vary(f.tip_offset_mm[1], 0.1 * b, -off_max, off_max),
        ],
        bend_deg: vary(f.bend_deg, 8.0, -30.0, 30.0),
        ..Shape::elliptic(a, b, c, f.body_length_mm)
    }
}

fn validate(p: &SimParams) -> Result<(), SimError> {
    let f = &p.finger;
    // The family's bounds: a child's little finger to a large thumb, and shapes the tabulated
    // surface represents smoothly (docs/config.md).
    let ranges = [
        ("finger.half_width_mm", f.half_width_mm, 3.0, 15.0),
        ("finger.half_thickness_mm", f.half_thickness_mm, 3.0, 15.0),
        ("finger.tip_length_mm", f.tip_length_mm, 3.0, 20.0),
        ("finger.body_length_mm", f.body_length_mm, 5.0, 80.0),
        ("finger.taper", f.taper, 0.0, 0.5),
        ("finger.section_exponent", f.section_exponent, 2.0, 6.0),
        ("finger.pad_exponent", f.pad_exponent, 2.0, 6.0),
        ("finger.tip_exponent", f.tip_exponent, 2.0, 6.0),
        ("finger.bend_deg", f.bend_deg, -30.0, 30.0),
        ("finger.shape_jitter", f.shape_jitter, 0.0, 1.0),
    ];
    for (k, v, lo, hi) in ranges {
        if !(v >= lo && v <= hi) {
            return Err(invalid(k, format!("must be in [{lo}, {hi}], not {v}")));
        }
    }
    let off_max = 0.5 * f.half_width_mm.min(f.half_thickness_mm);
    if !f.tip_offset_mm.iter().all(|v| v.abs() <= off_max) {
        return Err(invalid(
            "finger.tip_offset_mm",
            format!("each coordinate within ±{off_max} mm (half the smaller semi-axis)"),
        ));
    }
    let positive = [
        ("finger.ridge_period_mm", f.ridge_period_mm),
        ("print.ppi", p.print.ppi),
        ("print.s_half_mm", p.print.s_half_mm),
        ("projector.gamma", p.projector.gamma),
        ("projector.gamma_correction", p.projector.gamma_correction),
    ];
    for (k, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(invalid(k, format!("must be a positive number, not {v}")));
        }
    }
    if !(f.crease_t_mm == 0.0 || (5.0..=100.0).contains(&f.crease_t_mm)) {
        return Err(invalid(
            "finger.crease_t_mm",
            format!(
                "must be 0 (no crease) or in [5, 100], not {}",
                f.crease_t_mm
            ),
        ));
    }
    for (key, v, lo, hi) in [
        ("finger.crease_depth_mm", f.crease_depth_mm, 0.0, 0.5),
        ("finger.crease_width_mm", f.crease_width_mm, 0.3, 5.0),
    ] {
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            return Err(invalid(key, format!("must be in [{lo}, {hi}], not {v}")));
        }
    }
    if f.crease_t_mm > 0.0 && f.crease_t_mm < p.print.t_max_mm + f.crease_width_mm {
        return Err(invalid(
            "finger.crease_t_mm",
            format!(
                "the crease ({} mm) must lie below the print area (t_max_mm {} + its width {})",
                f.crease_t_mm, p.print.t_max_mm, f.crease_width_mm
            ),
        ));
    }
    if !(f.ridge_amplitude_mm >= 0.0 && f.ridge_amplitude_mm < 0.2) {
        return Err(invalid(
            "finger.ridge_amplitude_mm",
            "must be in [0, 0.2) mm",
        ));
    }
    if !(f.albedo_min > 0.0 && f.albedo_min <= f.albedo_max && f.albedo_max <= 1.0) {
        return Err(invalid(
            "finger.albedo_min",
            "need 0 < albedo_min ≤ albedo_max ≤ 1",
        ));
    }
    if !(p.print.t_min_mm >= 0.0 && p.print.t_min_mm < p.print.t_max_mm) {
        return Err(invalid("print.t_min_mm", "need 0 ≤ t_min_mm < t_max_mm"));
    }
    if p.print.grid_points < 2 {
        return Err(invalid("print.grid_points", "at least 2"));
    }
    let r = &p.render;
    if r.bit_depth != 8 && r.bit_depth != 16 {
        return Err(invalid(
            "render.bit_depth",
            format!("8 or 16, not {}", r.bit_depth),
        ));
    }
    for (k, v) in [
        ("render.noise_dn", r.noise_dn),
        ("render.blur_px", r.blur_px),
        ("render.ambient_dn", r.ambient_dn),
        ("projector.defocus_px", p.projector.defocus_px),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(invalid(k, format!("must be ≥ 0, not {v}")));
        }
    }
    let (sk, m) = (&p.skin, &p.motion);
    for (k, v, lo, hi) in [
        ("skin.scatter_scale", sk.scatter_scale, 0.0, 4.0),
        ("skin.specular_f0", sk.specular_f0, 0.0, 1.0),
        (
            "skin.specular_exponent",
            sk.specular_exponent,
            1.0,
            10_000.0,
        ),
        ("motion.drift_mm_s", m.drift_mm_s[0], -100.0, 100.0),
        ("motion.drift_mm_s", m.drift_mm_s[1], -100.0, 100.0),
        ("motion.drift_mm_s", m.drift_mm_s[2], -100.0, 100.0),
        ("motion.tremor_um", m.tremor_um, 0.0, 1000.0),
        ("motion.tremor_hz", m.tremor_hz, 0.1, 100.0),
        ("render.aperture_mm", r.aperture_mm, 0.0, 50.0),
        ("render.focus_mm", r.focus_mm, 1.0, 10_000.0),
    ] {
        if !(v >= lo && v <= hi) {
            return Err(invalid(k, format!("must be in [{lo}, {hi}], not {v}")));
        }
    }
    if !(p.projector.pattern_bits >= 1 && p.projector.pattern_bits <= 16) {
        return Err(invalid("projector.pattern_bits", "1 to 16"));
    }
    if p.cameras.is_empty() {
        return Err(invalid("cameras", "at least one camera"));
    }
    let mut ids: Vec<&str> = p.cameras.iter().map(|c| c.id.as_str()).collect();
    ids.sort();
    if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
        return Err(invalid(
            "cameras",
            format!("duplicate camera id {:?}", w[0]),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod family_tests {
    use super::*;

    /// No jitter keeps the keys exactly; full jitter draws a different member per seed, each
    /// within the keys' bounds and a surface the simulator can build (rays find it).
    #[test]
    fn the_seed_draws_family_members_within_bounds() {
        let f = params::FingerParams::default();
        let exact = family_member(&f, 7);
        assert_eq!(
            exact,
            Shape::elliptic(
                f.half_width_mm,
                f.half_thickness_mm,
                f.tip_length_mm,
                f.body_length_mm
            )
        );
        let jittered = params::FingerParams {
            shape_jitter: 1.0,
            ..f.clone()
        };
        let members: Vec<Shape> = (1..=12).map(|s| family_member(&jittered, s)).collect();
        for (k, m) in members.iter().enumerate() {
            assert!(
                (3.0..=15.0).contains(&m.a) && (3.0..=15.0).contains(&m.b),
                "{m:?}"
            );
            assert!((2.0..=6.0).contains(&m.pad_exponent) && (0.0..=0.5).contains(&m.taper));
            assert!(
                m.bend_deg.abs() <= 30.0
                    && m.tip_offset_mm
                        .iter()
                        .all(|v| v.abs() <= 0.5 * m.a.min(m.b))
            );
            for other in &members[..k] {
                assert_ne!(m, other, "two seeds drew the same finger");
            }
        }
        // Every member is a surface rays find where the formula puts it.
        for m in &members[..3] {
            let base = finger::Base::new(*m);
            let s = base.sample(0.2, -5.0);
            let (_, th, q) = base
                .intersect(&(s.point + s.normal * 20.0), &-s.normal, 0.0)
                .expect("a ray down the normal hits");
            assert!((th - 0.2).abs() < 1e-9 && (q + 5.0).abs() < 1e-9, "{m:?}");
        }
    }
}
