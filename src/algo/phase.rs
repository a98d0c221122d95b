//! Phase-shifting patterns and their decoding: wrapped phase and modulation per frequency,
//! hierarchical temporal unwrapping, and masks (modulation, saturation, fringe-order consistency).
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

use rayon::prelude::*;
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
        if self.levels.is_empty() {
            return Err("levels: at least one level is needed".into());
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
            if l.steps < 3 {
                return Err(format!("levels[{i}].steps: at least 3, not {}", l.steps));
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

/// Decoder thresholds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecodeParams {
    /// Smallest accepted modulation `B`, as a fraction of the frame's full scale.
    pub min_modulation: f32,
    /// Largest accepted disagreement between a level's phase and the coarser level's prediction,
    /// radians. A correct order leaves noise × ratio; a wrong one at least 2π minus this.
    pub max_order_residual_rad: f32,
    /// Sensor noise σ the decoder assumes, in DN of an 8-bit frame (scaled for 16-bit ones).
    /// With it, each level that fixes the next one's fringe order must have the modulation to do
    /// so reliably (see [`level_min_modulation`]).
    pub noise_dn: f32,
    /// Coordinates within this many pixels of either projector edge are masked: a unit-frequency
    /// phase is cyclic, so noise can wrap a point at one edge to the other.
    pub edge_margin_px: f32,
}

impl Default for DecodeParams {
    fn default() -> Self {
        DecodeParams {
            min_modulation: 0.04,
            max_order_residual_rad: 1.2,
            noise_dn: 2.0,
            edge_margin_px: 8.0,
        }
    }
}

/// A camera's decoded projector coordinate and quality, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct PhaseMap {
    pub width: u32,
    pub height: u32,
    /// Projector coordinate along the encoded axis, pixels; NaN where masked.
    pub coord: Vec<f32>,
    /// Modulation `B` of the finest level, in frame DN (0 where masked out early).
    pub modulation: Vec<f32>,
    /// Mean intensity `A` over the finest level (the texture), in frame DN.
    pub texture: Vec<f32>,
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
}

/// Decodes one camera's frames (in schedule order) into projector coordinates.
///
/// `full_scale` is the largest sample value (255 for 8-bit frames); a sample at or above it marks
/// the pixel saturated. `extent` is the projector extent along the encoded axis.
pub fn decode_phase<T: Sample>(
    frames: &[&[T]],
    width: u32,
    height: u32,
    full_scale: f32,
    schedule: &PatternSchedule,
    extent: f64,
    params: &DecodeParams,
) -> Result<PhaseMap, DecodeError> {
    schedule.validate().map_err(DecodeError::Schedule)?;
    let expected = schedule.frame_count();
    if frames.len() != expected {
        return Err(DecodeError::FrameCount {
            expected,
            got: frames.len(),
        });
    }
    let n_px = width as usize * height as usize;
    for (index, f) in frames.iter().enumerate() {
        if f.len() != n_px {
            return Err(DecodeError::FrameSize {
                index,
                expected: n_px,
                got: f.len(),
            });
        }
    }
    let levels = level_tables(schedule, params, full_scale);
    let limits = Limits {
        full_scale,
        max_res: params.max_order_residual_rad,
        lo: params.edge_margin_px,
        hi: extent as f32 - params.edge_margin_px,
        scale: (extent / (std::f64::consts::TAU * schedule.levels.last().unwrap().periods)) as f32,
    };
    let w = width as usize;
    let mut coord = vec![f32::NAN; n_px];
    let mut modulation = vec![0f32; n_px];
    let mut texture = vec![0f32; n_px];
    coord
        .par_chunks_mut(w)
        .zip(modulation.par_chunks_mut(w))
        .zip(texture.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || RowScratch::new(levels.len(), w),
            |scratch, (row, ((coord, modulation), texture))| {
                let span = row * w..(row + 1) * w;
                let rows: Vec<&[T]> = frames.iter().map(|f| &f[span.clone()]).collect();
                decode_row(&rows, &levels, &limits, scratch, coord, modulation, texture);
            },
        );
    Ok(PhaseMap {
        width,
        height,
        coord,
        modulation,
        texture,
    })
}

/// Per level: first frame index, `(sin δ_n, cos δ_n)` per step, and 2/N.
struct LevelTable {
    first: usize,
    trig: Vec<(f32, f32)>,
    two_over_n: f32,
    ratio_to_previous: f32,
    min_b: f32,
}

/// Smallest modulation (DN) at which level `k` may fix the next level's fringe order.
///
/// The next level's predicted phase carries the noise of this level's phase times the frequency
/// ratio r: σ_pred ≈ r·√(2/N)·σ_n/B (N steps, sensor noise σ_n). A wrong order slips past the
/// residual check only if the prediction error exceeds 2π − max_residual, so σ_pred is held to a
/// fifth of that (a 5σ margin, ~6e-7 per pixel). The finest level has no successor; it, and every
/// level, also needs the configured floor `min_modulation`.
pub fn level_min_modulation(
    schedule: &PatternSchedule,
    k: usize,
    params: &DecodeParams,
    full_scale: f32,
) -> f32 {
    let floor = params.min_modulation * full_scale;
    let Some(next) = schedule.levels.get(k + 1) else {
        return floor;
    };
    let l = &schedule.levels[k];
    let ratio = (next.periods / l.periods) as f32;
    let sigma_n = params.noise_dn * full_scale / 255.0;
    let needed = 5.0 * ratio * (2.0 / l.steps as f32).sqrt() * sigma_n
        / (2.0 * PI - params.max_order_residual_rad);
    floor.max(needed)
}

fn level_tables(
    schedule: &PatternSchedule,
    params: &DecodeParams,
    full_scale: f32,
) -> Vec<LevelTable> {
    let mut first = 0;
    let patterns = schedule.patterns();
    schedule
        .levels
        .iter()
        .enumerate()
        .map(|(k, l)| {
            let trig = (0..l.steps as usize)
                .map(|n| {
                    let s = patterns[first + n].shift_rad;
                    (s.sin() as f32, s.cos() as f32)
                })
                .collect();
            let t = LevelTable {
                first,
                trig,
                two_over_n: 2.0 / l.steps as f32,
                ratio_to_previous: if k == 0 {
                    1.0
                } else {
                    (l.periods / schedule.levels[k - 1].periods) as f32
                },
                min_b: level_min_modulation(schedule, k, params, full_scale),
            };
            first += l.steps as usize;
            t
        })
        .collect()
}

struct Limits {
    full_scale: f32,
    max_res: f32,
    lo: f32,
    hi: f32,
    scale: f32,
}

/// Per-thread row buffers: wrapped phase per level, and the running validity.
struct RowScratch {
    s: Vec<f32>,
    c: Vec<f32>,
    phase: Vec<Vec<f32>>,
    /// 1.0 while the pixel is still valid, 0.0 once masked (a float, so the loops vectorise).
    ok: Vec<f32>,
    max: Vec<f32>,
}

impl RowScratch {
    fn new(levels: usize, w: usize) -> RowScratch {
        RowScratch {
            s: vec![0.0; w],
            c: vec![0.0; w],
            phase: vec![vec![0.0; w]; levels],
            ok: vec![1.0; w],
            max: vec![0.0; w],
        }
    }
}

/// Decodes one image row. Written as simple loops over the row, with no branches inside,
/// so the compiler vectorises every step (this is what makes a 1.3-megapixel camera decode
/// in a few milliseconds per core).
#[allow(clippy::too_many_arguments)]
fn decode_row<T: Sample>(
    rows: &[&[T]],
    levels: &[LevelTable],
    lim: &Limits,
    sc: &mut RowScratch,
    coord: &mut [f32],
    modulation: &mut [f32],
    texture: &mut [f32],
) {
    let w = coord.len();
    sc.ok[..w].iter_mut().for_each(|o| *o = 1.0);
    sc.max[..w].iter_mut().for_each(|m| *m = 0.0);
    texture.iter_mut().for_each(|t| *t = 0.0);
    let last = levels.len() - 1;
    for (k, l) in levels.iter().enumerate() {
        sc.s.iter_mut().for_each(|v| *v = 0.0);
        sc.c.iter_mut().for_each(|v| *v = 0.0);
        // One pass per frame accumulates S, C, the saturation maximum and (finest level) the
        // texture sum.
        let finest = if k == last { 1.0 } else { 0.0 };
        for (n, &(sn, cn)) in l.trig.iter().enumerate() {
            let r = &rows[l.first + n][..w];
            let acc = sc.s[..w]
                .iter_mut()
                .zip(sc.c[..w].iter_mut())
                .zip(sc.max[..w].iter_mut());
            for ((((sv, cv), mx), t), v) in acc.zip(texture.iter_mut()).zip(r) {
                let v = v.value();
                *sv += v * sn;
                *cv += v * cn;
                *mx = mx.max(v);
                *t += v * finest;
            }
        }
        // B ≥ min_b  ⇔  S² + C² ≥ (min_b / (2/N))².
        let thr = (l.min_b / l.two_over_n).powi(2);
        let phase = &mut sc.phase[k][..w];
        for (((p, ok), &s), &c) in phase
            .iter_mut()
            .zip(sc.ok[..w].iter_mut())
            .zip(&sc.s[..w])
            .zip(&sc.c[..w])
        {
            let m2 = s * s + c * c;
            *ok = if m2 >= thr { *ok } else { 0.0 };
            *p = fast_atan2(-s, c);
        }
        if k == last {
            for ((m, &s), &c) in modulation.iter_mut().zip(&sc.s[..w]).zip(&sc.c[..w]) {
                *m = l.two_over_n * (s * s + c * c).sqrt();
            }
        }
    }
    // Texture: mean of the finest level.
    let inv_n = levels[last].two_over_n * 0.5;
    texture.iter_mut().for_each(|t| *t *= inv_n);
    // Hierarchical unwrapping, coarsest level first (its phase, at most one period across the
    // projector, is absolute once mapped to [0, 2π)).
    const TAU: f32 = 2.0 * PI;
    let (first, rest) = sc.phase.split_first_mut().unwrap();
    for p in first[..w].iter_mut() {
        *p = if *p < 0.0 { *p + TAU } else { *p };
    }
    let mut abs: &mut Vec<f32> = first;
    for (k, phase) in rest.iter_mut().enumerate() {
        let ratio = levels[k + 1].ratio_to_previous;
        for ((p, ok), &prev) in phase[..w]
            .iter_mut()
            .zip(sc.ok[..w].iter_mut())
            .zip(&abs[..w])
        {
            let predicted = prev * ratio;
            let order = round_small((predicted - *p) * (1.0 / TAU));
            let a = *p + TAU * order;
            *ok = if (predicted - a).abs() <= lim.max_res {
                *ok
            } else {
                0.0
            };
            *p = a;
        }
        abs = phase;
    }
    for ((((out, m), &a), &ok), &mx) in coord
        .iter_mut()
        .zip(modulation.iter_mut())
        .zip(&abs[..w])
        .zip(&sc.ok[..w])
        .zip(&sc.max[..w])
    {
        let c = a * lim.scale;
        let good = ok > 0.0 && mx < lim.full_scale && c >= lim.lo && c <= lim.hi;
        *out = if good { c } else { f32::NAN };
        *m = if good { *m } else { 0.0 };
    }
}

/// Round to nearest for |x| < 2²², without SSE4.1's `roundps` (so it vectorises on baseline
/// x86-64): adding and subtracting 1.5·2²³ leaves the nearest integer in the mantissa.
#[inline(always)]
fn round_small(x: f32) -> f32 {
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
            let map = decode_phase(
                &refs,
                w,
                1,
                255.0,
                &schedule,
                extent,
                &DecodeParams::default(),
            )
            .unwrap();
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
        let map = decode_phase(&refs, 4, 1, 255.0, &s, 912.0, &DecodeParams::default()).unwrap();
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
        let map = decode_phase(&refs, 2, 1, 255.0, &s, 912.0, &DecodeParams::default()).unwrap();
        assert!(map.coord[0].is_finite());
        assert!(map.coord[1].is_nan(), "got {}", map.coord[1]);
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
