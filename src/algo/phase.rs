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
        }
    }
}

impl DecodeParams {
    /// Checks every field against its documented bound; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let bounds: [(&str, f32, f32, f32); 8] = [
            ("min_modulation", self.min_modulation, 0.0, 1.0),
            ("min_snr", self.min_snr, 0.0, 1000.0),
            ("noise_dn", self.noise_dn, 0.0, 255.0),
            ("order_sigma", self.order_sigma, 1.0, 20.0),
            ("order_slack_rad", self.order_slack_rad, 0.0, PI),
            ("min_fringe_contrast", self.min_fringe_contrast, 0.0, 1.0),
            ("grow_step_rad", self.grow_step_rad, 0.0, PI),
            ("edge_margin_px", self.edge_margin_px, 0.0, 10_000.0),
        ];
        for (key, v, lo, hi) in bounds {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(format!("{key}: must be in [{lo}, {hi}], not {v}"));
            }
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
    /// A precise prediction contradicted (motion, multipath, a wrong schedule).
    pub inconsistent_order: usize,
    /// Order not reliable and no reliable neighbour to grow it from.
    pub unreliable_order: usize,
    /// Within `edge_margin_px` of a projector edge.
    pub projector_edge: usize,
}

/// What the decoder measured and decided for one camera.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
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

/// Per-pixel decode states after classification (see [`DecodeCounts`]).
const SATURATED: u8 = 2;
const LOW_MODULATION: u8 = 3;
const INCONSISTENT: u8 = 4;
const WASHED_OUT: u8 = 6;
const UNLIT: u8 = 7;
use super::order_growth::{CANDIDATE, GROWN, SEED};

/// Decodes one camera's frames (in schedule order) into projector coordinates.
///
/// `full_scale` is the largest sample value (255 for 8-bit frames); a sample at or above it marks
/// the pixel saturated. `extent` is the projector extent along the encoded axis.
///
/// Four passes: (1) per row and level, wrapped phase, modulation and the phase-shift residual;
/// (2) the capture's noise from those ([`super::noise`]); (3) per pixel, temporal unwrapping with
/// thresholds from the noise, marking each pixel a seed (order trusted), a candidate (fine phase
/// good, order not trusted) or masked; (4) orders grown from seeds into candidates
/// ([`super::order_growth`]).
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
    let levels = level_tables(schedule);
    let nl = levels.len();
    let w = width as usize;
    // Pass 1.
    let mut fields = LevelFields::new(nl, n_px);
    let mut texture = vec![0f32; n_px];
    fields
        .phase
        .par_chunks_mut(nl * w)
        .zip(fields.modulation.par_chunks_mut(nl * w))
        .zip(fields.residual_var.par_chunks_mut(w))
        .zip(fields.lo.par_chunks_mut(w))
        .zip(fields.hi.par_chunks_mut(w))
        .zip(texture.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || RowScratch::new(w),
            |scratch, (row, (((((phase, modulation), rv), lo), hi), texture))| {
                let span = row * w..(row + 1) * w;
                let rows: Vec<&[T]> = frames.iter().map(|f| &f[span.clone()]).collect();
                let out = RowOut {
                    phase,
                    modulation,
                    residual_var: rv,
                    lo,
                    hi,
                    texture,
                };
                measure_row(&rows, &levels, scratch, out);
            },
        );
    // Pass 2.
    let floor = params.min_modulation * full_scale;
    let noise = if params.noise_dn > 0.0 {
        super::noise::NoiseEstimate {
            sigma_dn: params.noise_dn * full_scale / 255.0,
            method: super::noise::NoiseMethod::Configured,
            samples: 0,
        }
    } else {
        estimate_noise(&fields, &levels, w, full_scale, floor)
    };
    let sigma = noise.sigma_dn.max(1e-3 * full_scale / 255.0);
    // Pass 3.
    let fine_floor = floor.max(params.min_snr * sigma);
    let fringe_contrast = fringe_contrast(&fields, w, full_scale);
    let rules = Rules {
        min_ratio: params.min_fringe_contrast * fringe_contrast,
        floor,
        fine_floor,
        sigma,
        z: params.order_sigma,
        slack: params.order_slack_rad,
        full_scale,
    };
    let mut state = vec![LOW_MODULATION; n_px];
    let mut abs = vec![f32::NAN; n_px];
    let mut resid = vec![f32::NAN; n_px];
    let mut tolerance = vec![f32::INFINITY; n_px];
    state
        .par_chunks_mut(w)
        .zip(abs.par_chunks_mut(w))
        .zip(resid.par_chunks_mut(w))
        .zip(tolerance.par_chunks_mut(w))
        .enumerate()
        .for_each(|(row, (((state, abs), resid), tol))| {
            let out = ClassifyOut {
                state,
                abs,
                resid,
                tol,
            };
            classify_row(&fields, &levels, &rules, row, w, out);
        });
    // Pass 4.
    let fine = &fields.phase;
    let fine_wrapped: Vec<f32> = if params.grow_step_rad > 0.0 && nl > 1 {
        (0..n_px)
            .into_par_iter()
            .map(|i| fine[(i / w) * nl * w + (nl - 1) * w + i % w])
            .collect()
    } else {
        Vec::new()
    };
    let grown = if fine_wrapped.is_empty() {
        0
    } else {
        // A candidate's own prediction: its temporal value plus the residual it missed by.
        let predicted: Vec<f32> = abs.iter().zip(&resid).map(|(a, e)| a + e).collect();
        let input = super::order_growth::GrowthInput {
            wrapped: &fine_wrapped,
            predicted: &predicted,
            tolerance: &tolerance,
            rim_states: &[UNLIT, SATURATED, WASHED_OUT],
        };
        super::order_growth::grow_orders(w, &mut state, &input, &mut abs, params.grow_step_rad)
    };
    // Coordinates, edge margin and the counts.
    let scale = (extent / (std::f64::consts::TAU * schedule.levels[nl - 1].periods)) as f32;
    let (lo, hi) = (params.edge_margin_px, extent as f32 - params.edge_margin_px);
    let mut coord = vec![f32::NAN; n_px];
    let mut modulation = vec![0f32; n_px];
    let _ = grown;
    let row_counts: Vec<DecodeCounts> = coord
        .par_chunks_mut(w)
        .zip(modulation.par_chunks_mut(w))
        .enumerate()
        .map(|(row, (coord, modulation))| {
            let mut counts = DecodeCounts::default();
            for col in 0..w {
                let i = row * w + col;
                match state[i] {
                    SEED | GROWN => {
                        let c = abs[i] * scale;
                        if c >= lo && c <= hi {
                            coord[col] = c;
                            modulation[col] = fields.at(&fields.modulation, nl - 1, row, col, w);
                            counts.decoded += 1;
                            if state[i] == GROWN {
                                counts.decoded_grown += 1;
                            } else {
                                counts.decoded_temporal += 1;
                            }
                        } else {
                            counts.projector_edge += 1;
                        }
                    }
                    CANDIDATE => counts.unreliable_order += 1,
                    SATURATED => counts.saturated += 1,
                    INCONSISTENT => counts.inconsistent_order += 1,
                    WASHED_OUT => counts.washed_out += 1,
                    UNLIT => counts.unlit += 1,
                    _ => counts.low_modulation += 1,
                }
            }
            counts
        })
        .collect();
    let mut counts = DecodeCounts {
        pixels: n_px,
        ..DecodeCounts::default()
    };
    for r in &row_counts {
        counts.decoded += r.decoded;
        counts.decoded_temporal += r.decoded_temporal;
        counts.decoded_grown += r.decoded_grown;
        counts.saturated += r.saturated;
        counts.unlit += r.unlit;
        counts.low_modulation += r.low_modulation;
        counts.washed_out += r.washed_out;
        counts.inconsistent_order += r.inconsistent_order;
        counts.unreliable_order += r.unreliable_order;
        counts.projector_edge += r.projector_edge;
    }
    let mut r: Vec<f32> = resid
        .iter()
        .zip(&coord)
        .filter(|(r, c)| r.is_finite() && c.is_finite())
        .map(|(r, _)| r.abs())
        .collect();
    let median_order_residual_rad = if r.is_empty() {
        0.0
    } else {
        let mid = r.len() / 2;
        *r.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
    };
    Ok(PhaseMap {
        width,
        height,
        coord,
        modulation,
        texture,
        stats: DecodeStats {
            noise,
            counts,
            fine_min_modulation_dn: fine_floor,
            fringe_contrast,
            median_order_residual_rad,
        },
    })
}

/// Per level: first frame index, `(sin δ_n, cos δ_n)` per step, and 2/N.
struct LevelTable {
    first: usize,
    steps: u32,
    trig: Vec<(f32, f32)>,
    two_over_n: f32,
    ratio_to_previous: f32,
}

fn level_tables(schedule: &PatternSchedule) -> Vec<LevelTable> {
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
                steps: l.steps,
                trig,
                two_over_n: 2.0 / l.steps as f32,
                ratio_to_previous: if k == 0 {
                    1.0
                } else {
                    (l.periods / schedule.levels[k - 1].periods) as f32
                },
            };
            first += l.steps as usize;
            t
        })
        .collect()
}

/// Pass 1's whole-image results. `phase` and `modulation` are laid out row by row, each row
/// holding its `levels` rows of `w` values, so a row of the image is one contiguous chunk.
struct LevelFields {
    levels: usize,
    /// Wrapped phase per level, (−π, π].
    phase: Vec<f32>,
    /// Modulation B per level, DN; negative marks a saturated pixel.
    modulation: Vec<f32>,
    /// Σ RSS / Σ (N − 3) over the levels with N ≥ 4 (NaN if none).
    residual_var: Vec<f32>,
    /// min over levels of A − B, and max of A + B (how near black and full scale it goes).
    lo: Vec<f32>,
    hi: Vec<f32>,
}

impl LevelFields {
    fn new(levels: usize, n: usize) -> LevelFields {
        LevelFields {
            levels,
            phase: vec![0.0; levels * n],
            modulation: vec![0.0; levels * n],
            residual_var: vec![f32::NAN; n],
            lo: vec![0.0; n],
            hi: vec![0.0; n],
        }
    }

    #[inline]
    fn at(&self, v: &[f32], k: usize, row: usize, col: usize, w: usize) -> f32 {
        v[row * self.levels * w + k * w + col]
    }
}

struct RowOut<'a> {
    phase: &'a mut [f32],
    modulation: &'a mut [f32],
    residual_var: &'a mut [f32],
    lo: &'a mut [f32],
    hi: &'a mut [f32],
    texture: &'a mut [f32],
}

/// Per-thread row buffers.
struct RowScratch {
    s: Vec<f32>,
    c: Vec<f32>,
    sum: Vec<f32>,
    sq: Vec<f32>,
    max: Vec<f32>,
    rss: Vec<f32>,
}

impl RowScratch {
    fn new(w: usize) -> RowScratch {
        RowScratch {
            s: vec![0.0; w],
            c: vec![0.0; w],
            sum: vec![0.0; w],
            sq: vec![0.0; w],
            max: vec![0.0; w],
            rss: vec![0.0; w],
        }
    }
}

/// Pass 1 on one image row. Simple loops over the row with no branches inside, so the compiler
/// vectorises every step (what makes a 1.3-megapixel camera decode in milliseconds per core).
fn measure_row<T: Sample>(rows: &[&[T]], levels: &[LevelTable], sc: &mut RowScratch, out: RowOut) {
    let w = out.texture.len();
    let last = levels.len() - 1;
    sc.max.iter_mut().for_each(|m| *m = 0.0);
    sc.rss.iter_mut().for_each(|m| *m = 0.0);
    out.lo.iter_mut().for_each(|m| *m = f32::INFINITY);
    out.hi.iter_mut().for_each(|m| *m = f32::NEG_INFINITY);
    let mut dof = 0u32;
    for (k, l) in levels.iter().enumerate() {
        for v in [&mut sc.s, &mut sc.c, &mut sc.sum, &mut sc.sq] {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
        for (n, &(sn, cn)) in l.trig.iter().enumerate() {
            let r = &rows[l.first + n][..w];
            let acc = sc.s[..w]
                .iter_mut()
                .zip(sc.c[..w].iter_mut())
                .zip(sc.max[..w].iter_mut())
                .zip(sc.sum[..w].iter_mut())
                .zip(sc.sq[..w].iter_mut());
            for (((((sv, cv), mx), sm), sq), v) in acc.zip(r) {
                let v = v.value();
                *sv += v * sn;
                *cv += v * cn;
                *mx = mx.max(v);
                *sm += v;
                *sq += v * v;
            }
        }
        let inv_n = l.two_over_n * 0.5;
        let phase = &mut out.phase[k * w..(k + 1) * w];
        let modulation = &mut out.modulation[k * w..(k + 1) * w];
        for i in 0..w {
            let (s, c) = (sc.s[i], sc.c[i]);
            let m2 = s * s + c * c;
            let b = l.two_over_n * m2.sqrt();
            let a = sc.sum[i] * inv_n;
            phase[i] = fast_atan2(-s, c);
            modulation[i] = b;
            out.lo[i] = out.lo[i].min(a - b);
            out.hi[i] = out.hi[i].max(a + b);
            if l.steps >= 4 {
                sc.rss[i] += sc.sq[i] - sc.sum[i] * a - l.two_over_n * m2;
            }
        }
        if l.steps >= 4 {
            dof += l.steps - 3;
        }
        if k == last {
            for (t, &sm) in out.texture.iter_mut().zip(&sc.sum[..w]) {
                *t = sm * inv_n;
            }
        }
    }
    let inv_dof = if dof > 0 { 1.0 / dof as f32 } else { f32::NAN };
    for (rv, &rss) in out.residual_var.iter_mut().zip(&sc.rss[..w]) {
        *rv = rss.max(0.0) * inv_dof;
    }
    for (h, &mx) in out.hi.iter_mut().zip(&sc.max[..w]) {
        // Keep the sample maximum too: a pixel is saturated when any sample reached full scale.
        *h = h.max(mx);
    }
}

/// Degrees of freedom of the phase-shift residuals over the schedule.
fn residual_dof(levels: &[LevelTable]) -> u32 {
    levels.iter().map(|l| l.steps.saturating_sub(3)).sum()
}

/// Pass 2: the capture's noise, from a sample of the pixels (every 2nd row and column) that are
/// well lit and clear of black and full scale; the margin is refined once with the first
/// estimate. Falls back to 2 DN (8-bit) when the frames have too few usable pixels.
fn estimate_noise(
    f: &LevelFields,
    levels: &[LevelTable],
    w: usize,
    full_scale: f32,
    floor: f32,
) -> super::noise::NoiseEstimate {
    use super::noise::{NoiseEstimate, NoiseMethod, from_order_residuals, from_residuals};
    let nl = levels.len();
    let h = f.lo.len() / w.max(1);
    let dof = residual_dof(levels);
    let sample = |margin: f32| -> Option<NoiseEstimate> {
        let usable = |row: usize, col: usize| {
            let i = row * w + col;
            f.lo[i] >= margin
                && f.hi[i] <= full_scale - margin
                && (0..nl).all(|k| f.at(&f.modulation, k, row, col, w) >= floor.max(margin))
        };
        let pixels = (0..h)
            .into_par_iter()
            .step_by(2)
            .flat_map_iter(|r| (0..w).step_by(2).map(move |c| (r, c)));
        if dof > 0 {
            let v: Vec<f32> = pixels
                .filter(|&(r, c)| usable(r, c))
                .map(|(r, c)| f.residual_var[r * w + c])
                .collect();
            from_residuals(v, dof)
        } else if nl > 1 {
            let k = nl - 2;
            let (lk, ln) = (&levels[k], &levels[k + 1]);
            let r2 = ln.ratio_to_previous.powi(2);
            let v: Vec<(f32, f32)> = pixels
                .filter(|&(r, c)| usable(r, c))
                .map(|(r, c)| {
                    // The coarser level's absolute phase is only needed mod 2π/r here: at the
                    // finest transition of a 2-level schedule it is the unit level itself.
                    let pk = absolute_phase(f, levels, r, c, w, k);
                    let pn = f.at(&f.phase, k + 1, r, c, w);
                    let mut e = pk * ln.ratio_to_previous - pn;
                    e -= std::f32::consts::TAU * (e / std::f32::consts::TAU).round();
                    let (bk, bn) = (
                        f.at(&f.modulation, k, r, c, w),
                        f.at(&f.modulation, k + 1, r, c, w),
                    );
                    let g = r2 * lk.two_over_n / (bk * bk) + ln.two_over_n / (bn * bn);
                    (e, g)
                })
                .collect();
            from_order_residuals(v)
        } else {
            None
        }
    };
    let first = sample(0.01 * full_scale);
    let refined = first.and_then(|e| sample((2.0 * e.sigma_dn).max(0.004 * full_scale)));
    refined.or(first).unwrap_or(NoiseEstimate {
        sigma_dn: 2.0 * full_scale / 255.0,
        method: NoiseMethod::Configured,
        samples: 0,
    })
}

/// Median finest/coarsest modulation ratio over well-lit pixels (coarsest B ≥ 10% of full scale),
/// sampled every 2nd row and column; 1 when there is one level or too few such pixels.
fn fringe_contrast(f: &LevelFields, w: usize, full_scale: f32) -> f32 {
    let nl = f.levels;
    if nl < 2 {
        return 1.0;
    }
    let h = f.lo.len() / w.max(1);
    let mut r: Vec<f32> = (0..h)
        .into_par_iter()
        .step_by(2)
        .flat_map_iter(|row| (0..w).step_by(2).map(move |c| (row, c)))
        .filter_map(|(row, c)| {
            let (b0, bn) = (
                f.at(&f.modulation, 0, row, c, w),
                f.at(&f.modulation, nl - 1, row, c, w),
            );
            (b0 >= 0.1 * full_scale && f.hi[row * w + c] < full_scale).then(|| bn / b0)
        })
        .collect();
    if r.len() < super::noise::MIN_SAMPLES {
        return 1.0;
    }
    let mid = r.len() / 2;
    *r.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

/// Temporal absolute phase of level `k` at a pixel (plain rounding, no checks).
fn absolute_phase(
    f: &LevelFields,
    levels: &[LevelTable],
    r: usize,
    c: usize,
    w: usize,
    k: usize,
) -> f32 {
    use std::f32::consts::TAU;
    let mut a = f.at(&f.phase, 0, r, c, w);
    if a < 0.0 {
        a += TAU;
    }
    for (j, l) in levels.iter().enumerate().take(k + 1).skip(1) {
        let p = f.at(&f.phase, j, r, c, w);
        let pred = a * l.ratio_to_previous;
        a = p + TAU * ((pred - p) / TAU).round();
    }
    a
}

struct ClassifyOut<'a> {
    state: &'a mut [u8],
    abs: &'a mut [f32],
    resid: &'a mut [f32],
    tol: &'a mut [f32],
}

struct Rules {
    /// Smallest finest/coarsest modulation ratio.
    min_ratio: f32,
    floor: f32,
    fine_floor: f32,
    sigma: f32,
    z: f32,
    slack: f32,
    full_scale: f32,
}

/// Pass 3 on one row: modulation rules per level, then temporal unwrapping with a per-pixel
/// order test. At the transition k → k+1 the prediction `r·Φ_k` has noise
/// `σ_pred = σ·√(r²·(2/N_k)/B_k² + (2/N_{k+1})/B_{k+1}²)`; rounding picks the order, and the pixel
/// keeps it (a seed) only if `|e| ≤ min(2π − z·σ_pred, z·σ_pred + slack)`: a wrong order then
/// lies ≥ z·σ_pred away (the first bound), and a precise prediction that misses is flagged
/// inconsistent (the second). A pixel whose prediction is too noisy for either becomes a
/// candidate for growth; a grown value must then agree with its own prediction within 3σ_pred
/// (`tol`; infinite when an earlier transition was already untrusted, since the last prediction
/// then rests on a guessed order).
fn classify_row(
    f: &LevelFields,
    levels: &[LevelTable],
    rules: &Rules,
    row: usize,
    w: usize,
    out: ClassifyOut,
) {
    use std::f32::consts::TAU;
    let ClassifyOut {
        state,
        abs,
        resid,
        tol,
    } = out;
    let nl = levels.len();
    for col in 0..w {
        let i = row * w + col;
        if f.hi[i] >= rules.full_scale {
            state[col] = SATURATED;
            continue;
        }
        let b = |k: usize| f.at(&f.modulation, k, row, col, w);
        if (0..nl).any(|k| b(k) < rules.floor) {
            state[col] = UNLIT;
            continue;
        }
        if b(nl - 1) < rules.fine_floor {
            state[col] = LOW_MODULATION;
            continue;
        }
        if nl > 1 && b(nl - 1) < rules.min_ratio * b(0) {
            state[col] = WASHED_OUT;
            continue;
        }
        let mut a = f.at(&f.phase, 0, row, col, w);
        if a < 0.0 {
            a += TAU;
        }
        let mut st = SEED;
        for k in 1..nl {
            let l = &levels[k];
            let p = f.at(&f.phase, k, row, col, w);
            let pred = a * l.ratio_to_previous;
            let next = p + TAU * round_small((pred - p) * (1.0 / TAU));
            let e = pred - next;
            let (bk, bn) = (b(k - 1), b(k));
            let g = l.ratio_to_previous.powi(2) * levels[k - 1].two_over_n / (bk * bk)
                + l.two_over_n / (bn * bn);
            let sp = rules.sigma * g.sqrt();
            let trust = TAU - rules.z * sp;
            let consistent = rules.z * sp + rules.slack;
            if e.abs() > consistent && consistent < trust {
                st = INCONSISTENT;
                break;
            }
            if k == nl - 1 {
                resid[col] = e;
                tol[col] = if st == SEED { 3.0 * sp } else { f32::INFINITY };
            }
            if e.abs() > trust.min(consistent) {
                st = CANDIDATE;
            }
            a = next;
        }
        state[col] = st;
        abs[col] = if st == INCONSISTENT { f32::NAN } else { a };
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
