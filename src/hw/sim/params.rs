//! Parameters of the simulated rig, as read from the `[sim]` tables of a config file.
//! Every field has a default; docs/config.md lists them all.

use crate::algo::camera::Distortion;
use crate::hw::sim::ridges::PatternClass;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    /// A named set of skin, light and motion values (`PRESETS`) filling in the keys the file
    /// does not set; none: the ideal defaults.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Seeds the finger (ridges, minutiae, pose, albedo) and the sensor noise.
    pub seed: u64,
    /// Render this many captures' frames once (at the daemon's start) and serve capture n as
    /// capture n mod this, so the simulated cameras deliver at the hardware's pace and the
    /// daemon's throughput is not the renderer's (0 = render every capture; ≤ 8, ~45 MB each on
    /// the default rig).
    pub prerendered_captures: u32,
    pub finger: FingerParams,
    pub print: PrintParams,
    pub render: RenderParams,
    pub skin: SkinParams,
    pub motion: MotionParams,
    pub projector: SimProjector,
    pub cameras: Vec<SimCamera>,
    pub devices: DeviceParams,
}

/// The simulator's presets (`[sim] preset = "…"`): "ideal" (the defaults: light leaves where it
/// lands, a still finger), "typical" and "hard" (config/presets/, their values and sources
/// commented there).
pub const PRESETS: [(&str, &str); 3] = [
    ("ideal", ""),
    (
        "typical",
        include_str!("../../../config/presets/typical.toml"),
    ),
    ("hard", include_str!("../../../config/presets/hard.toml")),
];

/// A preset's TOML (the `[sim]` tables without the `sim.` prefix).
pub fn preset(name: &str) -> Option<&'static str> {
    PRESETS.iter().find(|p| p.0 == name).map(|p| p.1)
}

/// `[sim.devices]`: timing of the simulated projector device and cameras.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceParams {
    /// A triggered camera's exposure starts this long after the trigger pulse, µs.
    pub trigger_latency_us: u64,
    /// A shown pattern reaches the DMD (and is confirmed) this long after the request, µs.
    pub pattern_switch_us: u64,
}

impl Default for DeviceParams {
    fn default() -> Self {
        DeviceParams {
            trigger_latency_us: 150,
            pattern_switch_us: 300,
        }
    }
}

impl Default for SimParams {
    fn default() -> Self {
        let cam = |id: &str, angle_deg: f64| {
            let a = angle_deg.to_radians();
            SimCamera {
                id: id.into(),
                position_mm: [110.0 * a.sin(), 0.0, 110.0 * a.cos()],
                ..SimCamera::default()
            }
        };
        SimParams {
            preset: None,
            seed: 1,
            prerendered_captures: 0,
            finger: FingerParams::default(),
            print: PrintParams::default(),
            render: RenderParams::default(),
            skin: SkinParams::default(),
            motion: MotionParams::default(),
            projector: SimProjector::default(),
            cameras: vec![
                cam("cam-left", -45.0),
                cam("cam-centre", 0.0),
                cam("cam-right", 45.0),
            ],
            devices: DeviceParams::default(),
        }
    }
}

/// The synthetic finger (DESIGN.md, "The simulated rig").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FingerParams {
    pub half_width_mm: f64,
    pub half_thickness_mm: f64,
    pub tip_length_mm: f64,
    pub body_length_mm: f64,
    /// The shape family (src/hw/sim/finger.rs): radii grow to (1 + taper)× at the body's end.
    pub taper: f64,
    /// Superellipse exponents of the cross-section on the nail side and on the pad.
    pub section_exponent: f64,
    pub pad_exponent: f64,
    /// Superellipse exponent of the tip cap's meridian (2 ellipsoidal, larger blunter).
    pub tip_exponent: f64,
    /// Displacement of the tip's apex (X, Z), mm.
    pub tip_offset_mm: [f64; 2],
    /// Bend of the finger's axis toward the pad over its length, degrees.
    pub bend_deg: f64,
    /// Seeded variation of the shape, 0–1: each shape key above moves by up to this fraction of
    /// its documented spread (docs/config.md), clamped to its bounds; 0 keeps the keys exact.
    pub shape_jitter: f64,
    pub ridge_period_mm: f64,
    pub ridge_amplitude_mm: f64,
    /// The first-joint crease (src/hw/sim/finger.rs, `Crease`): its centre's arc length from the
    /// apex along t (0: none), its depth and its full width at half depth, mm.
    pub crease_t_mm: f64,
    pub crease_depth_mm: f64,
    pub crease_width_mm: f64,
    pub pattern: PatternClass,
    pub minutiae: usize,
    /// Nominal pose: rotations about the finger axis (roll), X (pitch) and Z (yaw).
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
    /// Where the middle of the print area's axis sits in the world, mm.
    pub offset_mm: [f64; 3],
    /// Seeded uniform jitter added to each angle and offset.
    pub pose_jitter_deg: f64,
    pub pose_jitter_mm: f64,
    pub albedo_min: f64,
    pub albedo_max: f64,
}

impl Default for FingerParams {
    fn default() -> Self {
        FingerParams {
            half_width_mm: 8.0,
            half_thickness_mm: 6.5,
            tip_length_mm: 8.0,
            body_length_mm: 30.0,
            taper: 0.0,
            section_exponent: 2.0,
            pad_exponent: 2.0,
            tip_exponent: 2.0,
            tip_offset_mm: [0.0, 0.0],
            bend_deg: 0.0,
            shape_jitter: 0.0,
            ridge_period_mm: 0.47,
            ridge_amplitude_mm: 0.03,
            crease_t_mm: 0.0,
            crease_depth_mm: 0.12,
            crease_width_mm: 1.5,
            pattern: PatternClass::Loop,
            minutiae: 30,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
            offset_mm: [0.0, 0.0, 0.0],
            pose_jitter_deg: 2.0,
            pose_jitter_mm: 0.5,
            albedo_min: 0.75,
            albedo_max: 0.95,
        }
    }
}

/// The printed area in the rolled domain and the truth raster.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrintParams {
    pub ppi: f64,
    /// s spans ±s_half_mm; t spans [t_min_mm, t_max_mm] (t = 0 at the tip apex).
    pub s_half_mm: f64,
    pub t_min_mm: f64,
    pub t_max_mm: f64,
    /// Points per side of the distortion grid (47 → 2,209 points, as in the thesis).
    pub grid_points: usize,
}

impl Default for PrintParams {
    fn default() -> Self {
        PrintParams {
            ppi: 500.0,
            s_half_mm: 8.0,
            t_min_mm: 6.0,
            t_max_mm: 24.0,
            grid_points: 47,
        }
    }
}

/// Image formation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderParams {
    /// DN of a white pattern on albedo 1 at normal incidence and the reference distance.
    pub peak_dn: f64,
    /// DN of ambient light on albedo 1.
    pub ambient_dn: f64,
    /// Gaussian sensor noise, σ in DN.
    pub noise_dn: f64,
    /// Camera blur at the focal distance: Gaussian σ in camera pixels (0 disables).
    pub blur_px: f64,
    /// Depth of field: the camera lens's entrance-pupil diameter, mm (0: a pinhole, every
    /// depth as sharp as the focal plane). A point at distance `d` from a camera focused at
    /// `focus_mm` spreads over a disc of diameter `aperture·f_px·|d − focus|/(d·focus)` pixels
    /// (thin lens, f ≪ focus), a Gaussian of σ a quarter of that, added in variance to
    /// `blur_px`.
    pub aperture_mm: f64,
    /// The distance from each camera's centre that is in focus, mm.
    pub focus_mm: f64,
    /// 8 or 16.
    pub bit_depth: u8,
    pub exposure_us: u64,
    pub frame_period_us: u64,
}

impl Default for RenderParams {
    fn default() -> Self {
        RenderParams {
            peak_dn: 230.0,
            ambient_dn: 6.0,
            noise_dn: 2.0,
            blur_px: 0.5,
            aperture_mm: 0.0,
            focus_mm: 110.0,
            bit_depth: 8,
            exposure_us: 8000,
            frame_period_us: 16_667,
        }
    }
}

/// Colour of the projector's light, which sets how far it spreads under the skin.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LightColour {
    Red,
    Green,
    Blue,
    /// Equal parts of the three (a white LED seen by a monochrome camera).
    White,
}

/// `[sim.skin]`: how skin returns the projected light (docs/algorithms.md, "Skin").
///
/// Subsurface scattering: light entering at one point leaves within millimetres of it, with the
/// diffusion profile of d'Eon & Luebke (GPU Gems 3, ch. 14, 2007), a sum of six Gaussians fitted
/// to measured skin, per colour channel; the profile's widths are scaled by `scatter_scale`
/// (0: no scattering, light leaves where it lands — today's ideal). A thin specular layer (sebum,
/// the stratum corneum's Fresnel reflection) keeps the pattern's full contrast: Schlick's
/// Fresnel term with reflectance `specular_f0` at normal incidence and a normalised Blinn–Phong
/// lobe of exponent `specular_exponent`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SkinParams {
    pub light: LightColour,
    /// Multiplies the profile's widths (1: the measured profile; 0: none), [0, 4].
    pub scatter_scale: f64,
    /// Specular reflectance at normal incidence (skin ≈ 0.028: refractive index 1.4), [0, 1].
    pub specular_f0: f64,
    /// Blinn–Phong exponent of the specular lobe, [1, 10000].
    pub specular_exponent: f64,
}

impl Default for SkinParams {
    fn default() -> Self {
        SkinParams {
            light: LightColour::Blue,
            scatter_scale: 0.0,
            specular_f0: 0.0,
            specular_exponent: 20.0,
        }
    }
}

/// `[sim.motion]`: the finger's rigid motion during a capture — a hand held in the air drifts
/// and trembles (physiological tremor, 8–12 Hz). A translation of the whole finger, frame by
/// frame: at tₖ = k · `render.frame_period_us` the finger is at
/// `drift_mm_s`·tₖ + `tremor_um`·u·sin(2π·`tremor_hz`·tₖ + φ) (u and φ drawn from the seed),
/// offset so that the reference frame — the middle of the finest level's frames, which give the
/// cloud its depth — is the still finger the truth describes; truth/motion.json gives every
/// frame's offset. Rotation is not modelled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionParams {
    /// Constant velocity, world mm/s, each within ±100.
    pub drift_mm_s: [f64; 3],
    /// Tremor's peak displacement, µm, [0, 1000].
    pub tremor_um: f64,
    /// Tremor's frequency, Hz, [0.1, 100].
    pub tremor_hz: f64,
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams {
            drift_mm_s: [0.0; 3],
            tremor_um: 0.0,
            tremor_hz: 10.0,
        }
    }
}

impl MotionParams {
    pub fn is_still(&self) -> bool {
        self.tremor_um == 0.0 && self.drift_mm_s.iter().all(|v| *v == 0.0)
    }
}

/// d'Eon & Luebke's skin diffusion profile (GPU Gems 3, ch. 14, "Advanced Techniques for
/// Realistic Real-Time Skin Rendering", 2007): variances in mm² and the (red, green, blue)
/// weight of each normalised 2D Gaussian. Each channel's weights sum to 1.
pub const SKIN_PROFILE: [(f64, [f64; 3]); 6] = [
    (0.0064, [0.233, 0.455, 0.649]),
    (0.0484, [0.100, 0.336, 0.344]),
    (0.187, [0.118, 0.198, 0.0]),
    (0.567, [0.113, 0.007, 0.007]),
    (1.99, [0.358, 0.004, 0.0]),
    (7.41, [0.078, 0.0, 0.0]),
];

impl SkinParams {
    /// The scattering profile for this light: (σ in mm, weight) of each Gaussian with a weight,
    /// widths scaled by `scatter_scale`; empty without scattering.
    pub fn profile(&self) -> Vec<(f64, f64)> {
        if self.scatter_scale <= 0.0 {
            return Vec::new();
        }
        SKIN_PROFILE
            .iter()
            .map(|(var, w)| {
                let weight = match self.light {
                    LightColour::Red => w[0],
                    LightColour::Green => w[1],
                    LightColour::Blue => w[2],
                    LightColour::White => (w[0] + w[1] + w[2]) / 3.0,
                };
                (var.sqrt() * self.scatter_scale, weight)
            })
            .filter(|&(_, w)| w > 0.0)
            .collect()
    }

    /// The fraction of a sinusoid's modulation of period `period_mm` on a plane that survives
    /// the scattering: the profile's transfer function Σ wₖ·exp(−2π²σₖ²/Λ²).
    pub fn modulation_transfer(&self, period_mm: f64) -> f64 {
        let p = self.profile();
        if p.is_empty() {
            return 1.0;
        }
        p.iter()
            .map(|(s, w)| w * (-2.0 * (std::f64::consts::PI * s / period_mm).powi(2)).exp())
            .sum()
    }
}

/// The simulated projector (a DLP LightCrafter 4500-like 912 × 1140 light engine).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimProjector {
    pub id: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
    pub position_mm: [f64; 3],
    pub look_at_mm: [f64; 3],
    /// Direction that appears up in the projector image.
    pub up: [f64; 3],
    /// The light engine's true gamma.
    pub gamma: f64,
    /// The gamma the rig pre-compensates patterns with (a mismatch shows as phase harmonics).
    pub gamma_correction: f64,
    /// Bits per pattern value on the DMD.
    pub pattern_bits: u8,
    /// Defocus: Gaussian σ in projector pixels, on top of the DMD pixel's box.
    pub defocus_px: f64,
}

impl Default for SimProjector {
    fn default() -> Self {
        SimProjector {
            id: "sim-projector".into(),
            width: 912,
            height: 1140,
            fx: 2500.0,
            fy: 2500.0,
            cx: 455.5,
            cy: 569.5,
            distortion: Distortion::default(),
            position_mm: [0.0, 45.0, 100.0],
            look_at_mm: [0.0, 0.0, 0.0],
            up: [-1.0, 0.0, 0.0],
            gamma: 2.2,
            gamma_correction: 2.2,
            pattern_bits: 8,
            defocus_px: 0.8,
        }
    }
}

/// One simulated camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimCamera {
    pub id: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
    pub position_mm: [f64; 3],
    pub look_at_mm: [f64; 3],
    pub up: [f64; 3],
}

impl Default for SimCamera {
    fn default() -> Self {
        SimCamera {
            id: "cam".into(),
            width: 1280,
            height: 1024,
            fx: 3900.0,
            fy: 3900.0,
            cx: 639.5,
            cy: 511.5,
            distortion: Distortion {
                k1: -0.05,
                k2: 0.02,
                p1: 2e-4,
                p2: -1e-4,
                k3: 0.0,
                ..Default::default()
            },
            position_mm: [0.0, 0.0, 110.0],
            look_at_mm: [0.0, 0.0, 0.0],
            up: [-1.0, 0.0, 0.0],
        }
    }
}
