//! Phase-shifting patterns, the decoder's thresholds and its results (`PhaseMap`, with the
//! noise it measured and every pixel counted by cause); the decoder itself is
//! [`super::decode`].
//!
//! A level with `f` periods across the projector's extent `E` (its width for vertical fringes)
//! and `N` steps shows, at step `n`, the intensity `½ + ½·cos(2π·f·c/E + σ·2πn/N)` at projector
//! coordinate `c` (pixel centres at integers) with shift sign `σ = ±1`. The camera sees
//! `I_n = A + B·cos(φ + σ·2πn/N)`, so with `S = Σ I_n sin δ_n`, `C = Σ I_n cos δ_n` the wrapped
//! phase is `φ = atan2(−S, C)` and the modulation `B = (2/N)·√(S² + C²)` (Malacara, *Optical Shop
//! Testing*, ch. 14). Temporal unwrapping goes from the coarsest level (at most one period, so its
//! phase is absolute) to the finest, each level fixing the fringe order of the next (Huntley &
//! Saldner 1993; Zuo et al. 2016 review the noise limits: a ratio of 8 tolerates the noise of
//! ordinary scanners with a wide margin).

use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

/// Which projector axis the fringes encode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FringeOrientation {
    /// Vertical stripes: intensity varies along projector columns (encodes the column, `u`).
    Vertical,
    /// Horizontal stripes: intensity varies along projector rows (encodes the row, `v`).
    Horizontal,
}

/// One frequency of the schedule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatternLevel {
    /// Fringe periods across the projector's extent.
    pub periods: f64,
    /// Phase steps (frames) at this frequency, at least 3.
    pub steps: u32,
}

/// The ordered list of patterns one capture shows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatternSchedule {
    pub orientation: FringeOrientation,
    /// +1 or −1: the sign of the phase step between consecutive frames.
    pub shift_sign: i32,
    /// Coarsest first.
    pub levels: Vec<PatternLevel>,
}

impl Default for PatternSchedule {
    fn default() -> Self {
        let level = |periods| PatternLevel { periods, steps: 4 };
        PatternSchedule {
            orientation: FringeOrientation::Vertical,
            shift_sign: 1,
            levels: vec![level(1.0), level(8.0), level(64.0)],
        }
    }
}

/// One pattern of the schedule: level and step within it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pattern {
    pub periods: f64,
    /// Phase offset of this step, radians.
    pub shift_rad: f64,
}

impl Pattern {
    /// Ideal relative intensity in [0, 1] at projector coordinate `coord` (extent `extent`).
    pub fn intensity(&self, coord: f64, extent: f64) -> f64 {
        0.5 + 0.5 * (std::f64::consts::TAU * self.periods * coord / extent + self.shift_rad).cos()
    }
}

impl PatternSchedule {
    /// Checks the schedule can be decoded; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        use crate::limits::{MAX_LEVELS, MAX_STEPS};
        if self.levels.is_empty() || self.levels.len() > MAX_LEVELS {
            return Err(format!(
                "levels: 1 to {MAX_LEVELS} levels, not {}",
                self.levels.len()
            ));
        }
        if self.shift_sign != 1 && self.shift_sign != -1 {
            return Err(format!(
                "shift_sign: must be 1 or -1, not {}",
                self.shift_sign
            ));
        }
        if !(self.levels[0].periods > 0.0 && self.levels[0].periods <= 1.0) {
            return Err(format!(
                "levels[0].periods: the coarsest level must have at most one period across the \
                 projector (so its phase is absolute), not {}",
                self.levels[0].periods
            ));
        }
        for (i, l) in self.levels.iter().enumerate() {
            if !(3..=MAX_STEPS).contains(&l.steps) {
                return Err(format!(
                    "levels[{i}].steps: must be in [3, {MAX_STEPS}], not {}",
                    l.steps
                ));
            }
            if i > 0 && !(l.periods.is_finite() && l.periods > self.levels[i - 1].periods) {
                return Err(format!(
                    "levels[{i}].periods: frequencies must increase ({} after {})",
                    l.periods,
                    self.levels[i - 1].periods
                ));
            }
        }
        Ok(())
    }

    pub fn frame_count(&self) -> usize {
        self.levels.iter().map(|l| l.steps as usize).sum()
    }

    /// All patterns in capture order.
    pub fn patterns(&self) -> Vec<Pattern> {
        let sign = self.shift_sign as f64;
        self.levels
            .iter()
            .flat_map(|l| {
                (0..l.steps).map(move |n| Pattern {
                    periods: l.periods,
                    shift_rad: sign * std::f64::consts::TAU * n as f64 / l.steps as f64,
                })
            })
            .collect()
    }

    /// The projector extent along the encoded axis, in projector pixels.
    pub fn extent(&self, projector_width: u32, projector_height: u32) -> f64 {
        match self.orientation {
            FringeOrientation::Vertical => projector_width as f64,
            FringeOrientation::Horizontal => projector_height as f64,
        }
    }

    /// Finest projector-coordinate period, pixels: the size of one fringe-order error.
    pub fn finest_period_px(&self, extent: f64) -> f64 {
        extent / self.levels.last().map_or(1.0, |l| l.periods)
    }
}

/// Decoder thresholds. The noise they scale with is measured from each capture
/// ([`super::noise`]) unless `noise_dn` fixes it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecodeParams {
    /// Floor on every level's modulation `B`, as a fraction of the frame's full scale: below it
    /// a pixel is taken as unlit whatever the noise.
    pub min_modulation: f32,
    /// The finest level's precision: its modulation must be at least this many noise σ (its
    /// phase noise is then at most √(2/N)/min_snr rad).
    pub min_snr: f32,
    /// Sensor noise σ in DN of an 8-bit frame (scaled for 16-bit ones); 0 measures it from each
    /// capture (the default).
    pub noise_dn: f32,
    /// A pixel's own fringe order is trusted only where a wrong order would be at least this
    /// many σ of its coarser prediction away (6: ~2e-9 per pixel).
    pub order_sigma: f32,
    /// Allowance for systematic order residuals (gamma, blur, calibration), radians: a pixel
    /// whose prediction is precise but misses by more than `order_sigma·σ + order_slack_rad`
    /// is inconsistent and masked.
    pub order_slack_rad: f32,
    /// A pixel whose finest-to-coarsest modulation ratio is below this fraction of the capture's
    /// median ratio is masked as washed out: it mixes surface points whose fine fringes cancel (a
    /// silhouette at a grazing angle, a defocused or scattering spot), so its phases are
    /// averages, not measurements. 0 turns the rule off.
    pub min_fringe_contrast: f32,
    /// Largest wrapped fine-phase step between neighbouring pixels an order is grown across,
    /// radians ([`super::order_growth`]); 0 turns growth off.
    pub grow_step_rad: f32,
    /// Coordinates within this many pixels of either projector edge are masked: a unit-frequency
    /// phase is cyclic, so noise can wrap a point at one edge to the other.
    pub edge_margin_px: f32,
    /// Largest motion between pattern levels a capture may show, projector pixels (the median
    /// signed order residual of each transition, `DecodeStats::motion_px`); beyond it the
    /// decode fails naming the transition ("the finger moved"). 0: no limit.
    pub max_motion_px: f32,
    /// Decoded pixels joined where 8-neighbours agree on the order form regions; a region
    /// smaller than this has nothing to confirm its order and is masked as unconfirmed (specks
    /// near edges that moved during the capture). 1 turns the rule off.
    pub min_region_px: u32,
    /// The skin's effective scattering variance for the phase bias, mm²
    /// ([`super::subsurface`]): after triangulation each coordinate is corrected by
    /// `−variance·∇c·∇ln A` and the camera triangulated again. 0 (the default) leaves the phase
    /// as decoded.
    pub scatter_variance_mm2: f32,
}

impl Default for DecodeParams {
    fn default() -> Self {
        DecodeParams {
            min_modulation: 0.01,
            min_snr: 3.0,
            noise_dn: 0.0,
            order_sigma: 6.0,
            order_slack_rad: 0.5,
            min_fringe_contrast: 0.5,
            grow_step_rad: 1.0,
            edge_margin_px: 8.0,
            max_motion_px: 2.0,
            min_region_px: 32,
            scatter_variance_mm2: 0.0,
        }
    }
}

impl DecodeParams {
    /// Checks every field against its documented bound; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let bounds: [(&str, f32, f32, f32); 10] = [
            ("min_modulation", self.min_modulation, 0.0, 1.0),
            ("min_snr", self.min_snr, 0.0, 1000.0),
            ("noise_dn", self.noise_dn, 0.0, 255.0),
            ("order_sigma", self.order_sigma, 1.0, 20.0),
            ("order_slack_rad", self.order_slack_rad, 0.0, PI),
            ("min_fringe_contrast", self.min_fringe_contrast, 0.0, 1.0),
            ("grow_step_rad", self.grow_step_rad, 0.0, PI),
            ("edge_margin_px", self.edge_margin_px, 0.0, 10_000.0),
            ("max_motion_px", self.max_motion_px, 0.0, 10_000.0),
            ("scatter_variance_mm2", self.scatter_variance_mm2, 0.0, 0.1),
        ];
        for (key, v, lo, hi) in bounds {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!("{key}: must be in [{lo}, {hi}], not {v}"));
            }
        }
        if !(1..=1_000_000).contains(&self.min_region_px) {
            return Err(format!(
                "min_region_px: must be in [1, 1000000], not {}",
                self.min_region_px
            ));
        }
        if self.min_modulation >= 1.0 || self.min_modulation <= 0.0 {
            return Err(format!(
                "min_modulation: must be in (0, 1), not {}",
                self.min_modulation
            ));
        }
        Ok(())
    }
}

/// Where a camera's pixels went, by cause (each pixel counted once, under the first cause that
/// applies in this order).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DecodeCounts {
    pub pixels: usize,
    pub decoded: usize,
    /// Decoded from their own temporal order.
    pub decoded_temporal: usize,
    /// Decoded with an order grown from a neighbour.
    pub decoded_grown: usize,
    /// Some frame at full scale.
    pub saturated: usize,
    /// A level's modulation under `min_modulation`: nothing lit there (background, shadow).
    pub unlit: usize,
    /// The finest level's modulation under `min_snr`·σ: too dim to measure precisely.
    pub low_modulation: usize,
    /// Fine fringes washed out relative to the coarse ones (`min_fringe_contrast`).
    pub washed_out: usize,
    /// A precise prediction contradicted (motion, multipath, a wrong schedule), an order most
    /// decoded neighbours disagree with, or a border pixel off its neighbours' plane by more
    /// than a quarter of the finest period (light from brighter neighbours).
    pub inconsistent_order: usize,
    /// A level's frames do not fit one sinusoid beyond what the noise allows (the phase-shift
    /// residual past its χ² quantile at 10⁻⁶): the surface point changed during the level —
    /// motion, or a pixel on an edge that motion moves across.
    pub inconsistent_frames: usize,
    /// Order not reliable and no reliable neighbour to grow it from.
    pub unreliable_order: usize,
    /// Decoded, but nothing confirms the order: the pixel's region (joined where 8-neighbours
    /// agree) is smaller than `min_region_px`, or it lies on a region's border with fewer than 6
    /// decoded pixels in its 7×7 (specks where most of the area failed, the tips of chains of
    /// dim pixels).
    pub unconfirmed_order: usize,
    /// Within `edge_margin_px` of a projector edge.
    pub projector_edge: usize,
}

/// What the decoder measured and decided for one camera.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DecodeStats {
    pub noise: super::noise::NoiseEstimate,
    pub counts: DecodeCounts,
    /// The finest level's modulation floor used, frame DN.
    pub fine_min_modulation_dn: f32,
    /// Median finest/coarsest modulation ratio of the well-lit pixels (the fringe contrast the
    /// optics leave at the finest frequency); 1 for a one-level schedule.
    pub fringe_contrast: f32,
    /// Median |order residual| of the decoded pixels at the finest transition, radians (0 for a
    /// one-level schedule): near the noise for a right schedule, near π/2 for a wrong one.
    pub median_order_residual_rad: f32,
    /// Per transition between consecutive levels (coarse → fine), the median signed shift of
    /// the finer level's coordinate from the coarser level's prediction over the trusted
    /// pixels, projector pixels: the finger's motion between the two levels' frames, projected
    /// on the encoded axis (≈ 0 for a still finger; the systematic part of the order residual).
    pub motion_px: Vec<f32>,
    /// The scattering-bias correction (`DecodeParams::scatter_variance_mm2`; zero when off).
    pub scatter: super::subsurface::ScatterCorrection,
}

/// A camera's decoded projector coordinate and quality, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct PhaseMap {
    pub width: u32,
    pub height: u32,
    /// Projector coordinate along the encoded axis, pixels; NaN where masked.
    pub coord: Vec<f32>,
    /// Modulation `B` of the finest level, in frame DN (0 where masked).
    pub modulation: Vec<f32>,
    /// Mean intensity `A` over the finest level (the texture), in frame DN.
    pub texture: Vec<f32>,
    pub stats: DecodeStats,
}

impl DecodeCounts {
    /// Adds another part's counts (all fields but `pixels`).
    pub fn add(&mut self, o: &DecodeCounts) {
        self.decoded += o.decoded;
        self.decoded_temporal += o.decoded_temporal;
        self.decoded_grown += o.decoded_grown;
        self.saturated += o.saturated;
        self.unlit += o.unlit;
        self.low_modulation += o.low_modulation;
        self.washed_out += o.washed_out;
        self.inconsistent_order += o.inconsistent_order;
        self.unconfirmed_order += o.unconfirmed_order;
        self.inconsistent_frames += o.inconsistent_frames;
        self.unreliable_order += o.unreliable_order;
        self.projector_edge += o.projector_edge;
    }
}

impl PhaseMap {
    pub fn decoded(&self) -> usize {
        self.coord.iter().filter(|c| c.is_finite()).count()
    }
}

/// Pixel samples a decoder can read.
pub trait Sample: Copy + Send + Sync {
    fn value(self) -> f32;
}
impl Sample for u8 {
    fn value(self) -> f32 {
        self as f32
    }
}
impl Sample for u16 {
    fn value(self) -> f32 {
        self as f32
    }
}

/// Why a frame stack cannot be decoded.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    #[error("expected {expected} frames for the pattern schedule, got {got}")]
    FrameCount { expected: usize, got: usize },
    #[error("frame {index} has {got} pixels, expected {expected}")]
    FrameSize {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error("invalid pattern schedule: {0}")]
    Schedule(String),
    #[error(
        "the finger moved during the capture: level {level}'s fringes are {motion_px:+.2} \
         projector px from level {previous}'s prediction (decode.max_motion_px = {limit}); \
         hold still and scan again"
    )]
    Motion {
        previous: usize,
        level: usize,
        motion_px: f32,
        limit: f32,
    },
}

pub use super::decode::{decode_phase, decode_phase_at};

/// Round to nearest for |x| < 2²², without SSE4.1's `roundps` (so it vectorises on baseline
/// x86-64): adding and subtracting 1.5·2²³ leaves the nearest integer in the mantissa.
#[inline(always)]
pub(crate) fn round_small(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x + MAGIC) - MAGIC
}

/// atan2 to within 1e-5 rad (Hastings' minimax polynomial for atan on [0, 1]), branch-free so
/// it vectorises; the decoder's phase noise is three orders of magnitude larger.
#[inline(always)]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (mx, mn) = (ax.max(ay), ax.min(ay));
    let z = mn / mx.max(f32::MIN_POSITIVE);
    let z2 = z * z;
    let mut r = z
        * (0.999_977_26
            + z2 * (-0.332_623_47
                + z2 * (0.193_543_46
                    + z2 * (-0.116_432_87 + z2 * (0.052_653_32 - 0.011_721_2 * z2)))));
    r = if ay > ax {
        std::f32::consts::FRAC_PI_2 - r
    } else {
        r
    };
    r = if x < 0.0 { PI - r } else { r };
    r.copysign(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_matches_libm() {
        let mut worst = 0f32;
        for i in 0..10_000 {
            let a = i as f32 * 0.000_628_3 - 3.1;
            let (y, x) = (a.sin() * 3.7, a.cos() * 3.7);
            worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
        }
        assert!(worst < 2e-5, "worst error {worst}");
    }

    /// A known linear phase ramp across a synthetic frame stack decodes to the ramp.
    fn ramp_frames(schedule: &PatternSchedule, w: u32, extent: f64, offset: f64) -> Vec<Vec<u8>> {
        schedule
            .patterns()
            .iter()
            .map(|p| {
                (0..w)
                    .map(|c| {
                        let coord = offset + c as f64 * 0.73;
                        (20.0 + 200.0 * p.intensity(coord, extent)).round() as u8
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn ramp_decodes_to_projector_coordinate() {
        for schedule in [
            PatternSchedule::default(),
            PatternSchedule {
                orientation: FringeOrientation::Horizontal,
                shift_sign: -1,
                levels: vec![
                    PatternLevel {
                        periods: 1.0,
                        steps: 3,
                    },
                    PatternLevel {
                        periods: 16.0,
                        steps: 3,
                    },
                ],
            },
        ] {
            let (w, extent) = (1000u32, 912.0);
            let frames = ramp_frames(&schedule, w, extent, 90.0);
            let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
            // One row: its end pixels have too few neighbours for the neighbour check.
            let map =
                decode_phase(&refs, w, 1, 255.0, &schedule, extent, &tiny_image_params()).unwrap();
            for c in 0..w as usize {
                let truth = 90.0 + c as f64 * 0.73;
                let got = map.coord[c] as f64;
                // 8-bit quantisation of a 200 DN fringe: ~0.3% of a period at worst.
                let tol = 0.004 * schedule.finest_period_px(extent);
                assert!((got - truth).abs() < tol, "col {c}: {got} vs {truth}");
            }
        }
    }

    #[test]
    fn dark_and_saturated_pixels_are_masked() {
        let s = PatternSchedule::default();
        let mut frames = ramp_frames(&s, 4, 912.0, 100.0);
        for f in frames.iter_mut() {
            f[1] = 3; // no modulation
        }
        frames[5][2] = 255; // saturated in one frame
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let map = decode_phase(&refs, 4, 1, 255.0, &s, 912.0, &tiny_image_params()).unwrap();
        assert!(map.coord[0].is_finite() && map.coord[3].is_finite());
        assert!(map.coord[1].is_nan() && map.coord[2].is_nan());
    }

    #[test]
    fn inconsistent_fringe_order_is_masked() {
        let s = PatternSchedule::default();
        let mut frames = ramp_frames(&s, 2, 912.0, 300.0);
        // Replace the middle level of pixel 1 with the phase of a point half a period away.
        let other = ramp_frames(&s, 1, 912.0, 300.0 + 912.0 / 16.0);
        for n in 4..8 {
            frames[n][1] = other[n][0];
        }
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let map = decode_phase(&refs, 2, 1, 255.0, &s, 912.0, &tiny_image_params()).unwrap();
        assert!(map.coord[0].is_finite());
        assert!(map.coord[1].is_nan(), "got {}", map.coord[1]);
    }

    /// A few pixels are no region the neighbour check could confirm: its region rule is off.
    /// The decoder's row loops at every SIMD level this CPU runs decode a noisy, partly dark
    /// image to the same map bit for bit (coordinates, modulation, texture, counts, noise).
    #[test]
    fn every_simd_level_decodes_bit_for_bit_alike() {
        let schedule = PatternSchedule::default();
        let (w, h, extent) = (301u32, 23u32, 912.0);
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let frames: Vec<Vec<u16>> = schedule
            .patterns()
            .iter()
            .map(|p| {
                (0..w * h)
                    .map(|i| {
                        seed ^= seed << 13;
                        seed ^= seed >> 7;
                        seed ^= seed << 17;
                        let (c, r) = (i % w, i / w);
                        let lit = if (c + 3 * r) % 97 < 80 { 1.0 } else { 0.02 };
                        let v = 3000.0
                            + lit * 40000.0 * p.intensity(40.0 + c as f64 * 2.1 + r as f64, extent)
                            + (seed % 700) as f64;
                        v.round().min(65535.0) as u16
                    })
                    .collect()
            })
            .collect();
        let refs: Vec<&[u16]> = frames.iter().map(|f| f.as_slice()).collect();
        let maps: Vec<PhaseMap> = crate::simd::available()
            .into_iter()
            .map(|level| {
                super::super::decode::decode_phase_at(
                    level,
                    &refs,
                    w,
                    h,
                    65535.0,
                    &schedule,
                    extent,
                    &DecodeParams::default(),
                )
                .unwrap()
            })
            .collect();
        assert!(maps[0].decoded() > 1000, "{} decoded", maps[0].decoded());
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for m in &maps[1..] {
            assert_eq!(bits(&m.coord), bits(&maps[0].coord));
            assert_eq!(bits(&m.modulation), bits(&maps[0].modulation));
            assert_eq!(bits(&m.texture), bits(&maps[0].texture));
            assert_eq!(format!("{:?}", m.stats), format!("{:?}", maps[0].stats));
        }
    }

    fn tiny_image_params() -> DecodeParams {
        DecodeParams {
            min_region_px: 1,
            ..DecodeParams::default()
        }
    }

    #[test]
    fn a_speck_of_wrong_orders_is_masked_as_unconfirmed() {
        // A 40×40 capture of a ramp with a dark 6×6 patch; in the patch's middle a 2×2 speck
        // shows the fringes of a point a whole middle-level period away, consistently in every
        // frame (a mixed pixel that fits a sinusoid at a wrong phase, where most of the area
        // failed): every frame test passes, and with 3 decoded neighbours each the majority
        // rule cannot apply. Only the region rule can tell.
        let s = PatternSchedule::default();
        let (w, h) = (40usize, 40usize);
        let row = ramp_frames(&s, w as u32, 912.0, 200.0);
        let other = ramp_frames(&s, w as u32, 912.0, 200.0 + 912.0 / 8.0);
        let mut frames: Vec<Vec<u8>> = row.iter().map(|r| r.repeat(h)).collect();
        let speck = |x: usize, y: usize| (20..22).contains(&x) && (20..22).contains(&y);
        for (f, o) in frames.iter_mut().zip(&other) {
            for y in 18..24 {
                for x in 18..24 {
                    f[y * w + x] = if speck(x, y) { o[x] } else { 3 };
                }
            }
        }
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let decode = |p: &DecodeParams| {
            decode_phase(&refs, w as u32, h as u32, 255.0, &s, 912.0, p).unwrap()
        };
        let map = decode(&DecodeParams::default());
        for i in (0..w * h).filter(|i| speck(i % w, i / w)) {
            assert!(map.coord[i].is_nan(), "{i}: {}", map.coord[i]);
        }
        assert_eq!(map.stats.counts.unconfirmed_order, 4);
        assert_eq!(map.stats.counts.unlit, 32);
        assert_eq!(map.stats.counts.decoded, w * h - 36);
        // Without the rule the speck is decoded a middle period (114 px) off.
        let off = decode(&tiny_image_params());
        let c = off.coord[20 * w + 20] as f64;
        assert!((c - (200.0 + 20.0 * 0.73 + 912.0 / 8.0)).abs() < 1.0, "{c}");
        // At the range's top every region here is small: all masked, none decoded.
        let all = decode(&DecodeParams {
            min_region_px: 1_000_000,
            ..DecodeParams::default()
        });
        assert_eq!(all.stats.counts.decoded, 0);
        assert_eq!(all.stats.counts.unconfirmed_order, w * h - 32);
    }

    /// A `w`×`h` capture of the ramp starting at 200 px whose columns from 20 on are dark (3 DN),
    /// each frame then edited by `patch(frame, ramp row, row of the ramp moved `pull` px on)`.
    fn half_dark_ramp(
        s: &PatternSchedule,
        w: usize,
        h: usize,
        pull: f64,
        patch: impl Fn(&mut [u8], &[u8], &[u8]),
    ) -> Vec<Vec<u8>> {
        let row = ramp_frames(s, w as u32, 912.0, 200.0);
        let pulled = ramp_frames(s, w as u32, 912.0, 200.0 + pull);
        row.iter()
            .zip(&pulled)
            .map(|(r, p)| {
                let mut line = r.clone();
                for v in &mut line[20..] {
                    *v = 3;
                }
                let mut f = line.repeat(h);
                patch(&mut f, r, p);
                f
            })
            .collect()
    }

    #[test]
    fn a_rim_pixel_pulled_off_its_neighbours_plane_is_masked() {
        // A 40×40 ramp whose right half is dark; one pixel of the last lit column reads the
        // fringes of a point `pull` px further on (light from brighter neighbours). Pulled 5 px
        // — more than a quarter of the 14.25 px finest period, less than half — it agrees with
        // its neighbours but leaves their plane: masked. Pulled 2 px: kept.
        let s = PatternSchedule::default();
        let (w, h) = (40usize, 40usize);
        let rim = 20 * w + 19;
        for (pull, masked) in [(5.0, true), (2.0, false)] {
            let frames = half_dark_ramp(&s, w, h, pull, |f, _, p| f[rim] = p[19]);
            let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
            let p = DecodeParams::default();
            let map = decode_phase(&refs, w as u32, h as u32, 255.0, &s, 912.0, &p).unwrap();
            assert_eq!(
                map.coord[rim].is_nan(),
                masked,
                "pull {pull}: {}",
                map.coord[rim]
            );
            let c = &map.stats.counts;
            assert_eq!(c.decoded, 20 * h - usize::from(masked), "pull {pull}");
            assert_eq!(c.inconsistent_order, usize::from(masked), "pull {pull}");
        }
    }

    #[test]
    fn the_tip_of_a_chain_of_dim_pixels_is_masked_as_unconfirmed() {
        // A 40×40 ramp whose right half is dark but for a chain of four pixels reaching out of
        // the lit half along row 20; the chain's tip reads the fringes of a point 6 px further
        // on. Each link agrees with the next (the region rule joins the tip to the lit half),
        // the tip has one decoded neighbour (the majority rule cannot judge it) and only three
        // decoded pixels in its 7×7 (no plane to check it against): masked as unconfirmed, the
        // rest of the chain kept.
        let s = PatternSchedule::default();
        let (w, h) = (40usize, 40usize);
        let tip = 20 * w + 23;
        let frames = half_dark_ramp(&s, w, h, 6.0, |f, r, p| {
            f[20 * w + 20..20 * w + 23].copy_from_slice(&r[20..23]);
            f[tip] = p[23];
        });
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let map = decode_phase(
            &refs,
            w as u32,
            h as u32,
            255.0,
            &s,
            912.0,
            &DecodeParams::default(),
        )
        .unwrap();
        assert!(map.coord[tip].is_nan(), "tip: {}", map.coord[tip]);
        for x in 20..23 {
            assert!(map.coord[20 * w + x].is_finite(), "link {x}");
        }
        let c = &map.stats.counts;
        assert_eq!(c.unconfirmed_order, 1);
        assert_eq!(c.decoded, 20 * h + 3);
    }

    #[test]
    fn wrong_frame_count_is_an_error() {
        let s = PatternSchedule::default();
        let f = vec![0u8; 4];
        let refs = vec![f.as_slice(); 11];
        let e = decode_phase(&refs, 4, 1, 255.0, &s, 912.0, &DecodeParams::default());
        assert_eq!(
            e.unwrap_err(),
            DecodeError::FrameCount {
                expected: 12,
                got: 11
            }
        );
    }
}
