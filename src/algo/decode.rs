//! Decoding one camera's frame stack into projector coordinates (the schedule, thresholds and
//! results are in [`super::phase`]).
//!
//! Three passes, each over image rows in parallel, with per-thread row buffers so no per-level
//! image is ever allocated (fresh pages cost ~0.5 ms per MB here, more than the arithmetic):
//! 1. every 4th row: wrapped phase, modulation and phase-shift residual per level, from which the
//!    capture's noise ([`super::noise`]) and fringe contrast are measured;
//! 2. every row again: the same measurements, then per pixel the modulation rules and temporal
//!    unwrapping with a per-pixel order test, marking it a seed (order trusted), a candidate (fine
//!    phase good, order not trusted) or masked by cause;
//! 3. orders grown from seeds into candidates ([`super::order_growth`]), then coordinates, the
//!    edge margin and the counts.

use super::noise::{NoiseEstimate, NoiseMethod, from_order_residuals, from_residuals};
use super::order_growth::{CANDIDATE, Candidate, GROWN, SEED, grow_orders};
use super::phase::{
    DecodeCounts, DecodeError, DecodeParams, DecodeStats, PatternSchedule, PhaseMap, Sample,
    fast_atan2, round_small,
};
use rayon::prelude::*;
use std::f32::consts::TAU;

/// Per-pixel states besides those of [`super::order_growth`].
const SATURATED: u8 = 2;
const LOW_MODULATION: u8 = 3;
const INCONSISTENT: u8 = 4;
const WASHED_OUT: u8 = 6;
const UNLIT: u8 = 7;
const INCONSISTENT_FRAMES: u8 = 8;
const UNCONFIRMED: u8 = 9;
const NEIGHBOURS_8: [(isize, isize); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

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
    decode_phase_at(
        crate::simd::detected(),
        frames,
        width,
        height,
        full_scale,
        schedule,
        extent,
        params,
    )
}

/// [`decode_phase`] with its row loops compiled for `level` (the tests run every level the CPU
/// has and compare the results bit for bit).
#[allow(clippy::too_many_arguments)]
pub fn decode_phase_at<T: Sample>(
    level: crate::simd::Level,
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
    let (w, h) = (width as usize, height as usize);
    let row_of =
        |row: usize| -> Vec<&[T]> { frames.iter().map(|f| &f[row * w..(row + 1) * w]).collect() };
    let floor = params.min_modulation * full_scale;

    let t0 = std::time::Instant::now();
    // Pass 1: samples for the noise and the fringe contrast.
    let samples: Vec<Samples> = (0..h)
        .into_par_iter()
        .step_by(4)
        .map_init(
            || RowScratch::new(nl, w),
            |sc, row| {
                measure_row(level, &row_of(row), &levels, sc, None);
                collect_samples(sc, &levels, full_scale, floor)
            },
        )
        .collect();
    let noise = if params.noise_dn > 0.0 {
        NoiseEstimate {
            sigma_dn: params.noise_dn * full_scale / 255.0,
            method: NoiseMethod::Configured,
            samples: 0,
        }
    } else {
        estimate_noise(&samples, residual_dof(&levels), full_scale, floor)
    };
    let fringe_contrast = median_contrast(&samples);
    drop(samples);
    let sigma = noise.sigma_dn.max(1e-3 * full_scale / 255.0);
    let fine_floor = floor.max(params.min_snr * sigma);
    let dof = residual_dof(&levels);
    let rules = Rules {
        max_residual_var: if dof > 0 {
            chi2_quantile_1e6(dof) / dof as f32 * sigma * sigma
        } else {
            f32::INFINITY
        },
        min_ratio: params.min_fringe_contrast * fringe_contrast,
        floor,
        fine_floor,
        sigma,
        z: params.order_sigma,
        slack: params.order_slack_rad,
        full_scale,
    };

    let t_noise = t0.elapsed();
    // Pass 2. `coord` holds the absolute fine phase until the last pass.
    let mut coord = vec![f32::NAN; n_px];
    let mut modulation = vec![0f32; n_px];
    let mut texture = vec![0f32; n_px];
    let mut state = vec![UNLIT; n_px];
    let per_row: Vec<(Vec<Candidate>, ResidualHistogram, SignedHistogram)> = coord
        .par_chunks_mut(w)
        .zip(modulation.par_chunks_mut(w))
        .zip(texture.par_chunks_mut(w))
        .zip(state.par_chunks_mut(w))
        .enumerate()
        .map_init(
            || RowScratch::new(nl, w),
            |sc, (row, (((abs, modulation), texture), state))| {
                measure_row(level, &row_of(row), &levels, sc, Some(texture));
                let fine = &sc.modulation[nl - 1];
                modulation.copy_from_slice(&fine[..w]);
                classify_row(level, sc, &levels, &rules, row, state, abs)
            },
        )
        .collect();
    let mut histogram = ResidualHistogram::default();
    let mut signed = SignedHistogram::new(nl.saturating_sub(1));
    let mut candidates = Vec::new();
    for (c, hist, sh) in per_row {
        candidates.extend(c);
        histogram.add(&hist);
        signed.add(&sh);
    }
    // The motion between levels: e = prediction − measurement in level k's radians, so the
    // finer level's coordinate moved by −e/2π of its period.
    let motion_px: Vec<f32> = (1..nl)
        .map(|k| {
            let period = (extent / schedule.levels[k].periods) as f32;
            -signed.median(k - 1) / TAU * period
        })
        .collect();
    if params.max_motion_px > 0.0
        && let Some((k, m)) = motion_px
            .iter()
            .enumerate()
            .find(|(_, m)| m.abs() > params.max_motion_px)
    {
        return Err(DecodeError::Motion {
            previous: k,
            level: k + 1,
            motion_px: *m,
            limit: params.max_motion_px,
        });
    }

    let t_measure = t0.elapsed();
    // Pass 3.
    if params.grow_step_rad > 0.0 && nl > 1 {
        grow_orders(
            w,
            &mut state,
            &candidates,
            &mut coord,
            params.grow_step_rad,
            &[UNLIT, SATURATED, WASHED_OUT],
        );
    }
    let t_grow = t0.elapsed();
    let scale = (extent / (std::f64::consts::TAU * schedule.levels[nl - 1].periods)) as f32;
    let (lo, hi) = (params.edge_margin_px, extent as f32 - params.edge_margin_px);
    if nl > 1 {
        check_neighbours(
            &mut state,
            &coord,
            w,
            h,
            (lo / scale, hi / scale),
            params.min_region_px as usize,
        );
    }
    let t_check = t0.elapsed();
    let row_counts: Vec<DecodeCounts> = coord
        .par_chunks_mut(w)
        .zip(modulation.par_chunks_mut(w))
        .zip(state.par_chunks(w))
        .map(|((coord, modulation), state)| {
            let mut n = DecodeCounts::default();
            for ((c, m), &s) in coord.iter_mut().zip(modulation.iter_mut()).zip(state) {
                let mut keep = false;
                match s {
                    SEED | GROWN => {
                        let x = *c * scale;
                        if x >= lo && x <= hi {
                            *c = x;
                            keep = true;
                            n.decoded += 1;
                            if s == GROWN {
                                n.decoded_grown += 1;
                            } else {
                                n.decoded_temporal += 1;
                            }
                        } else {
                            n.projector_edge += 1;
                        }
                    }
                    CANDIDATE => n.unreliable_order += 1,
                    SATURATED => n.saturated += 1,
                    INCONSISTENT => n.inconsistent_order += 1,
                    INCONSISTENT_FRAMES => n.inconsistent_frames += 1,
                    UNCONFIRMED => n.unconfirmed_order += 1,
                    WASHED_OUT => n.washed_out += 1,
                    LOW_MODULATION => n.low_modulation += 1,
                    _ => n.unlit += 1,
                }
                if !keep {
                    *c = f32::NAN;
                    *m = 0.0;
                }
            }
            n
        })
        .collect();
    let mut counts = DecodeCounts {
        pixels: n_px,
        ..DecodeCounts::default()
    };
    for r in &row_counts {
        counts.add(r);
    }
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    tracing::debug!(
        "decode {width}×{height} ({}): noise pass {:.1} ms, measure and classify {:.1} ms, growth \
         {:.1} ms, neighbour check {:.1} ms, coordinates {:.1} ms",
        level.name(),
        ms(t_noise),
        ms(t_measure - t_noise),
        ms(t_grow - t_measure),
        ms(t_check - t_grow),
        ms(t0.elapsed() - t_check)
    );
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
            median_order_residual_rad: histogram.median(),
            motion_px,
            scatter: Default::default(),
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

/// The neighbour check of the decoded orders, in three steps.
///
/// 1. An order that disagrees with most of its decoded neighbours (at least 4) by more than
///    half a period is wrong, or its pixel saw another surface point (an edge that moved, a
///    mixed pixel): masked as inconsistent. Neighbours' coordinates differ by the local
///    gradient, ≪ π on the surface.
/// 2. Decoded pixels joined where 8-neighbours agree (within π) form regions; a region smaller
///    than `min_region` pixels has no neighbour to confirm its order and is masked as
///    unconfirmed. Such regions are specks left where most of the area failed — near an edge
///    that moved during the capture a mixed pixel's frames can still fit a sinusoid at a wrong
///    phase, alone or with a few like it — while a correct pixel on the decoded area's border
///    belongs to the area's region however few neighbours it has.
/// 3. A border pixel more than a quarter of the finest period off the plane of its decoded 7×7
///    neighbours is masked as inconsistent: lit mostly by light from brighter neighbours, it
///    carries their phase, joined smoothly to them. One with fewer than 6 decoded pixels in its
///    7×7 has no plane to be checked against — the tip of a chain of dim pixels reaching out of
///    a region, each agreeing with the next — and is masked as unconfirmed.
///
/// `usable` is the absolute fine phase range inside the projector's edge margin: pixels outside
/// it are dropped later, and neither checked nor joined.
fn check_neighbours(
    state: &mut [u8],
    coord: &[f32],
    w: usize,
    h: usize,
    usable: (f32, f32),
    min_region: usize,
) {
    let mut ok: Vec<bool> = state
        .par_iter()
        .zip(coord)
        .map(|(&s, c)| (s == SEED || s == GROWN) && (usable.0..=usable.1).contains(c))
        .collect();
    let agree = |i: usize, j: usize| (coord[j] - coord[i]).abs() <= std::f32::consts::PI;
    // Step 1. Counting the neighbours that agree rather than taking their median: the same
    // verdict wherever most neighbours agree, at a fraction of a sort's cost. The same pass
    // notes the pixels on a region's border (a neighbour missing, undecoded or disagreeing) for
    // step 2.
    let (outliers, mut border): (Vec<usize>, Vec<usize>) = (0..h)
        .into_par_iter()
        .map_init(
            || (vec![0u8; w], vec![0u8; w]),
            |(n, agreeing), y| {
                let (mut out, mut border) = (Vec::new(), Vec::new());
                let row = y * w..(y + 1) * w;
                if !ok[row.clone()].contains(&true) {
                    return (out, border);
                }
                // Per neighbour offset, the whole row at once (branch-free, vectorised): the
                // decoded neighbours and those that agree, counted per pixel.
                n.fill(0);
                agreeing.fill(0);
                for (dx, dy) in NEIGHBOURS_8 {
                    let yy = y as isize + dy;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    let (lo, hi) = ((-dx).max(0) as usize, (w as isize - dx.max(0)) as usize);
                    let from = (yy * w as isize + lo as isize + dx) as usize;
                    let len = hi.saturating_sub(lo);
                    let (ok_j, c_j) = (&ok[from..from + len], &coord[from..from + len]);
                    let c_i = &coord[y * w + lo..y * w + lo + len];
                    let (n, a) = (&mut n[lo..lo + len], &mut agreeing[lo..lo + len]);
                    for x in 0..len {
                        let close = (c_j[x] - c_i[x]).abs() <= std::f32::consts::PI;
                        n[x] += u8::from(ok_j[x]);
                        a[x] += u8::from(ok_j[x] & close);
                    }
                }
                for (x, i) in row.enumerate() {
                    if !ok[i] {
                        continue;
                    }
                    let (n, agreeing) = (u32::from(n[x]), u32::from(agreeing[x]));
                    if n >= 4 && 2 * agreeing < n {
                        out.push(i);
                    } else if agreeing < 8 {
                        border.push(i);
                    }
                }
                (out, border)
            },
        )
        .reduce(
            || (Vec::new(), Vec::new()),
            |(mut a, mut b), (c, d)| {
                a.extend(c);
                b.extend(d);
                (a, b)
            },
        );
    for &i in &outliers {
        state[i] = INCONSISTENT;
        ok[i] = false;
    }
    if min_region <= 1 {
        return;
    }
    // Step 2. Every region has pixels on its border, so fills from the border pixels (those of
    // step 1 and the neighbours of its outliers), in raster order, find every region. A fill
    // stops once it holds `min_region` pixels or touches a pixel an earlier fill found in a
    // large region (then its pixels are marked as in one too); a fill that runs out first is a
    // small region. The cost is about the border's length.
    for &i in &outliers {
        each_neighbour(i, w, h, |j| {
            if ok[j] {
                border.push(j)
            }
        });
    }
    border.sort_unstable();
    border.dedup();
    // `mark`: 0 not visited, 1 in a large region, 2 in the fill under way (so a fill costs its
    // size, whatever `min_region` is).
    const LARGE: u8 = 1;
    const FILLING: u8 = 2;
    let mut mark = vec![0u8; state.len()];
    let mut region: Vec<usize> = Vec::with_capacity(min_region.min(4096));
    for &i in &border {
        if !ok[i] || mark[i] == LARGE {
            continue;
        }
        region.clear();
        region.push(i);
        mark[i] = FILLING;
        let (mut k, mut is_large) = (0, false);
        'fill: while k < region.len() {
            let p = region[k];
            k += 1;
            let (mut nb, mut n) = ([0usize; 8], 0);
            each_neighbour(p, w, h, |j| {
                nb[n] = j;
                n += 1;
            });
            for &j in &nb[..n] {
                if ok[j] && mark[j] != FILLING && agree(p, j) {
                    if mark[j] == LARGE || region.len() + 1 >= min_region {
                        is_large = true;
                        break 'fill;
                    }
                    mark[j] = FILLING;
                    region.push(j);
                }
            }
        }
        for &p in &region {
            if is_large {
                mark[p] = LARGE;
            } else {
                mark[p] = 0;
                state[p] = UNCONFIRMED;
                ok[p] = false;
            }
        }
    }
    // Step 3. On a region's border the light a pixel reads can come mostly from its brighter
    // neighbours (scattered in the skin, or blurred), and its phase then is theirs, smoothly
    // joined to them: the rules above cannot see it. Its coordinate leaves the plane its
    // decoded neighbours (7×7, at least 6) span; one more than a quarter of the finest period
    // off that plane is masked as inconsistent, one without 6 such neighbours as unconfirmed
    // (on the default rig under "typical", a dim pixel at the end of a sparse chain was 10.7 px
    // off, joined to a region through neighbours that agreed with it). (Inside a region the
    // plane holds to ~2 px on the
    // default rig under skin scattering, a quarter period being 3.6 px.)
    let off_plane = |ok: &[bool], i: usize| {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        // Σ a·aᵀ and Σ a·Δc over the neighbours, a = (1, dx, dy): the moments are sums of small
        // integers (exact in any order), and Δc's products are added in the neighbours' order.
        let ([mut s1, mut sx, mut sy, mut sxx, mut sxy, mut syy], [mut v0, mut v1, mut v2]) =
            ([0f64; 6], [0f64; 3]);
        let mut n = 0;
        for dy in -3..=3isize {
            for dx in -3..=3isize {
                let (xx, yy) = (x + dx, y + dy);
                if (dx, dy) == (0, 0) || xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                    continue;
                }
                let j = yy as usize * w + xx as usize;
                if ok[j] {
                    let (fx, fy, d) = (dx as f64, dy as f64, (coord[j] - coord[i]) as f64);
                    s1 += 1.0;
                    sx += fx;
                    sy += fy;
                    sxx += fx * fx;
                    sxy += fx * fy;
                    syy += fy * fy;
                    v0 += d;
                    v1 += fx * d;
                    v2 += fy * d;
                    n += 1;
                }
            }
        }
        let m = nalgebra::Matrix3::new(s1, sx, sy, sx, sxx, sxy, sy, sxy, syy);
        let v = nalgebra::Vector3::new(v0, v1, v2);
        // The fitted plane at the pixel, relative to its own coordinate; None when too few
        // neighbours span one.
        (n >= 6)
            .then(|| m.try_inverse().map(|inv| (inv * v)[0].abs()))
            .flatten()
    };
    // A pixel masked here no longer vouches for its neighbours: a sparse cluster of dim pixels
    // that span planes for each other erodes over a few rounds (the default rig's "typical" has
    // such clusters of ~10 pixels). Bounded: a region's own border pixels keep ≫ 6 neighbours.
    // A round rechecks only the border pixels whose 7×7 lost a pixel in the round before (the
    // others' verdicts cannot change).
    let mut is_border = vec![false; state.len()];
    for &i in &border {
        is_border[i] = true;
    }
    let mut pending = border;
    for _round in 0..16 {
        let off: Vec<(usize, u8)> = pending
            .par_iter()
            .copied()
            .filter(|&i| ok[i])
            .filter_map(|i| match off_plane(&ok, i) {
                None => Some((i, UNCONFIRMED)),
                Some(d) if d > std::f64::consts::FRAC_PI_2 => Some((i, INCONSISTENT)),
                Some(_) => None,
            })
            .collect();
        if off.is_empty() {
            break;
        }
        for &(i, s) in &off {
            state[i] = s;
            ok[i] = false;
        }
        pending.clear();
        for &(i, _) in &off {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for yy in (y - 3).max(0)..(y + 4).min(h as isize) {
                for xx in (x - 3).max(0)..(x + 4).min(w as isize) {
                    let j = yy as usize * w + xx as usize;
                    if is_border[j] && ok[j] {
                        pending.push(j);
                    }
                }
            }
        }
        pending.sort_unstable();
        pending.dedup();
    }
}

/// Calls `f` with the index of each of pixel `i`'s 8 neighbours inside a `w`×`h` image (fixed
/// offsets away from the image's edge, where nearly every pixel is).
#[inline(always)]
fn each_neighbour(i: usize, w: usize, h: usize, mut f: impl FnMut(usize)) {
    let (x, y) = (i % w, i / w);
    if x > 0 && y > 0 && x + 1 < w && y + 1 < h {
        for j in [
            i - w - 1,
            i - w,
            i - w + 1,
            i - 1,
            i + 1,
            i + w - 1,
            i + w,
            i + w + 1,
        ] {
            f(j);
        }
    } else {
        for (dx, dy) in NEIGHBOURS_8 {
            let (xx, yy) = (x as isize + dx, y as isize + dy);
            if xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize {
                f(yy as usize * w + xx as usize);
            }
        }
    }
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

/// Degrees of freedom of the phase-shift residuals over the schedule.
fn residual_dof(levels: &[LevelTable]) -> u32 {
    levels.iter().map(|l| l.steps.saturating_sub(3)).sum()
}

/// Per-thread row buffers: one row's measurements per level.
struct RowScratch {
    /// Wrapped phase per level, (−π, π].
    phase: Vec<Vec<f32>>,
    /// Modulation B per level, DN.
    modulation: Vec<Vec<f32>>,
    /// min over levels of A − B, and max of A + B and of the samples.
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// Σ RSS / Σ (N − 3) over the levels with N ≥ 4 (NaN if none).
    residual_var: Vec<f32>,
    s: Vec<f32>,
    c: Vec<f32>,
    sum: Vec<f32>,
    sq: Vec<f32>,
    max: Vec<f32>,
    rss: Vec<f32>,
    /// Temporal unwrapping ([`unwrap_row`]): the absolute phase of the finest level, per
    /// transition k → k+1 (index k+1) the order residual, and the pixel's state and growth
    /// tolerance.
    abs: Vec<f32>,
    residual: Vec<Vec<f32>>,
    state: Vec<u32>,
    tolerance: Vec<f32>,
    /// Per transition the residual's [`SignedHistogram`] bin, and the last one's
    /// [`ResidualHistogram`] bin (0 with one level).
    signed_bin: Vec<Vec<u32>>,
    residual_bin: Vec<u32>,
}

impl RowScratch {
    fn new(levels: usize, w: usize) -> RowScratch {
        RowScratch {
            phase: vec![vec![0.0; w]; levels],
            modulation: vec![vec![0.0; w]; levels],
            lo: vec![0.0; w],
            hi: vec![0.0; w],
            residual_var: vec![0.0; w],
            s: vec![0.0; w],
            c: vec![0.0; w],
            sum: vec![0.0; w],
            sq: vec![0.0; w],
            max: vec![0.0; w],
            rss: vec![0.0; w],
            abs: vec![0.0; w],
            residual: vec![vec![0.0; w]; levels],
            state: vec![0; w],
            tolerance: vec![0.0; w],
            signed_bin: vec![vec![0; w]; levels],
            residual_bin: vec![0; w],
        }
    }
}

crate::simd::dispatch! {
    /// [`measure_row_body`] compiled for `level` (the same code at 128 and 256 bits: identical
    /// results).
    fn measure_row<T: Sample>(
        rows: &[&[T]],
        levels: &[LevelTable],
        sc: &mut RowScratch,
        texture: Option<&mut [f32]>,
    ) => measure_row_body
}

/// Measures one image row: per level S, C (so φ and B), the mean A, the phase-shift residual, and
/// the sample maximum. Every slice is cut to exactly the row width, so the loops have no bounds
/// checks and no branches, and the compiler vectorises them.
#[inline(always)]
fn measure_row_body<T: Sample>(
    rows: &[&[T]],
    levels: &[LevelTable],
    sc: &mut RowScratch,
    texture: Option<&mut [f32]>,
) {
    let w = sc.lo.len();
    let last = levels.len() - 1;
    sc.max.iter_mut().for_each(|m| *m = 0.0);
    sc.rss.iter_mut().for_each(|m| *m = 0.0);
    sc.lo.iter_mut().for_each(|m| *m = f32::INFINITY);
    sc.hi.iter_mut().for_each(|m| *m = f32::NEG_INFINITY);
    let mut dof = 0u32;
    let mut texture = texture;
    for (k, l) in levels.iter().enumerate() {
        for v in [&mut sc.s, &mut sc.c, &mut sc.sum, &mut sc.sq] {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
        // The level's frames four at a time (then what is left), each pixel's sums held in
        // registers across them: the same additions in the same order as one frame at a time,
        // with a quarter of the loads and stores of the row buffers.
        let frames = &rows[l.first..l.first + l.trig.len()];
        let mut n = 0;
        while n < frames.len() {
            let (f, t) = (&frames[n..], &l.trig[n..]);
            n += match f.len() {
                1 => accumulate::<T, 1>(f, t, sc, w),
                2 => accumulate::<T, 2>(f, t, sc, w),
                3 => accumulate::<T, 3>(f, t, sc, w),
                _ => accumulate::<T, 4>(f, t, sc, w),
            };
        }
        let inv_n = l.two_over_n * 0.5;
        let two_over_n = l.two_over_n;
        // Branch-free: the residual only counts for levels of 4 or more steps.
        let rss_weight = if l.steps >= 4 { 1.0 } else { 0.0 };
        let (phase, modulation) = (&mut sc.phase[k][..w], &mut sc.modulation[k][..w]);
        let (lo, hi) = (&mut sc.lo[..w], &mut sc.hi[..w]);
        let (ss, cc, sum, sq, rss) = (
            &sc.s[..w],
            &sc.c[..w],
            &sc.sum[..w],
            &sc.sq[..w],
            &mut sc.rss[..w],
        );
        for i in 0..w {
            let (s, c) = (ss[i], cc[i]);
            let m2 = s * s + c * c;
            let b = two_over_n * m2.sqrt();
            let a = sum[i] * inv_n;
            phase[i] = fast_atan2(-s, c);
            modulation[i] = b;
            lo[i] = lo[i].min(a - b);
            hi[i] = hi[i].max(a + b);
            rss[i] += rss_weight * (sq[i] - sum[i] * a - two_over_n * m2);
        }
        if l.steps >= 4 {
            dof += l.steps - 3;
        }
        if k == last
            && let Some(t) = texture.as_deref_mut()
        {
            for (t, &sm) in t.iter_mut().zip(&sc.sum[..w]) {
                *t = sm * inv_n;
            }
        }
    }
    let inv_dof = if dof > 0 { 1.0 / dof as f32 } else { f32::NAN };
    for (rv, &rss) in sc.residual_var.iter_mut().zip(&sc.rss[..w]) {
        *rv = rss.max(0.0) * inv_dof;
    }
    // A pixel is saturated when any sample reached full scale: keep the sample maximum in `hi`.
    for (h, &mx) in sc.hi.iter_mut().zip(&sc.max[..w]) {
        *h = h.max(mx);
    }
}

/// Adds frames `rows[..N]` (with their `(sin δ, cos δ)` in `trig`) into the row buffers: per
/// pixel S += v·sin δ, C += v·cos δ, the sum, the sum of squares and the maximum, frame after
/// frame. Returns N.
#[inline(always)]
fn accumulate<T: Sample, const N: usize>(
    rows: &[&[T]],
    trig: &[(f32, f32)],
    sc: &mut RowScratch,
    w: usize,
) -> usize {
    let r: [&[T]; N] = std::array::from_fn(|n| &rows[n][..w]);
    let t: [(f32, f32); N] = std::array::from_fn(|n| trig[n]);
    let (sv, cv, mx) = (&mut sc.s[..w], &mut sc.c[..w], &mut sc.max[..w]);
    let (sm, sq) = (&mut sc.sum[..w], &mut sc.sq[..w]);
    for i in 0..w {
        let (mut s, mut c, mut m, mut u, mut q) = (sv[i], cv[i], mx[i], sm[i], sq[i]);
        for n in 0..N {
            let v = r[n][i].value();
            s += v * t[n].0;
            c += v * t[n].1;
            m = m.max(v);
            u += v;
            q += v * v;
        }
        (sv[i], cv[i], mx[i], sm[i], sq[i]) = (s, c, m, u, q);
    }
    N
}

/// One sampled pixel for the noise estimate: how close it comes to black and full scale, its
/// weakest modulation, its residual variance, and its order residual with that residual's
/// variance per unit σ² (at the finest transition).
#[derive(Clone, Copy)]
struct NoiseSample {
    lo: f32,
    hi: f32,
    min_b: f32,
    residual_var: f32,
    order_residual: f32,
    order_g: f32,
}

#[derive(Default)]
struct Samples {
    noise: Vec<NoiseSample>,
    /// Finest/coarsest modulation ratios of well-lit pixels.
    contrast: Vec<f32>,
}

/// Samples every 2nd pixel of a measured row that is lit on every level.
fn collect_samples(sc: &RowScratch, levels: &[LevelTable], full_scale: f32, floor: f32) -> Samples {
    let nl = levels.len();
    let w = sc.lo.len();
    let mut out = Samples::default();
    for col in (0..w).step_by(2) {
        let b = |k: usize| sc.modulation[k][col];
        let min_b = (0..nl).map(b).fold(f32::INFINITY, f32::min);
        if min_b < floor || sc.hi[col] >= full_scale {
            continue;
        }
        let (mut order_residual, mut order_g) = (f32::NAN, f32::NAN);
        if nl > 1 {
            let a = absolute_phase(sc, levels, col, nl - 2);
            let ln = &levels[nl - 1];
            let mut e = a * ln.ratio_to_previous - sc.phase[nl - 1][col];
            e -= TAU * super::round_f32(e / TAU);
            let (bk, bn) = (b(nl - 2), b(nl - 1));
            order_residual = e;
            order_g = ln.ratio_to_previous.powi(2) * levels[nl - 2].two_over_n / (bk * bk)
                + ln.two_over_n / (bn * bn);
            if b(0) >= 0.1 * full_scale {
                out.contrast.push(bn / b(0));
            }
        }
        out.noise.push(NoiseSample {
            lo: sc.lo[col],
            hi: sc.hi[col],
            min_b,
            residual_var: sc.residual_var[col],
            order_residual,
            order_g,
        });
    }
    out
}

/// Temporal absolute phase of level `k` at a pixel of a measured row (plain rounding).
fn absolute_phase(sc: &RowScratch, levels: &[LevelTable], col: usize, k: usize) -> f32 {
    let mut a = sc.phase[0][col];
    if a < 0.0 {
        a += TAU;
    }
    for (j, l) in levels.iter().enumerate().take(k + 1).skip(1) {
        let p = sc.phase[j][col];
        let pred = a * l.ratio_to_previous;
        a = p + TAU * super::round_f32((pred - p) / TAU);
    }
    a
}

/// The capture's noise from the sampled pixels that are clear of black and full scale by a
/// margin (first 1% of full scale, then 2σ of that first estimate): from the phase-shift
/// residuals when the schedule has them, else from the order residuals. Falls back to 2 DN
/// (8-bit) when the frames have too few usable pixels.
fn estimate_noise(samples: &[Samples], dof: u32, full_scale: f32, floor: f32) -> NoiseEstimate {
    let all = || samples.iter().flat_map(|s| s.noise.iter());
    let estimate = |margin: f32| {
        let usable = |s: &&NoiseSample| {
            s.lo >= margin && s.hi <= full_scale - margin && s.min_b >= floor.max(margin)
        };
        if dof > 0 {
            from_residuals(all().filter(usable).map(|s| s.residual_var).collect(), dof)
        } else {
            from_order_residuals(
                all()
                    .filter(usable)
                    .map(|s| (s.order_residual, s.order_g))
                    .collect(),
            )
        }
    };
    let first = estimate(0.01 * full_scale);
    let refined = first.and_then(|e| estimate((2.0 * e.sigma_dn).max(0.004 * full_scale)));
    refined.or(first).unwrap_or(NoiseEstimate {
        sigma_dn: 2.0 * full_scale / 255.0,
        method: NoiseMethod::Configured,
        samples: 0,
    })
}

/// Median finest/coarsest modulation ratio (1 with one level or too few well-lit pixels).
fn median_contrast(samples: &[Samples]) -> f32 {
    let mut r: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.contrast.iter().copied())
        .collect();
    if r.len() < super::noise::MIN_SAMPLES {
        return 1.0;
    }
    let mid = r.len() / 2;
    *r.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

/// The χ² quantile with `dof` degrees of freedom exceeded with probability 10⁻⁶
/// (Wilson–Hilferty: within 2% of the exact value for dof ≥ 1).
fn chi2_quantile_1e6(dof: u32) -> f32 {
    let (d, z) = (dof as f32, 4.753_424);
    let a = 2.0 / (9.0 * d);
    d * (1.0 - a + z * a.sqrt()).powi(3)
}

struct Rules {
    /// Largest per-pixel phase-shift residual variance (Σ RSS / Σ (N − 3)) the noise explains.
    max_residual_var: f32,
    /// Smallest finest/coarsest modulation ratio.
    min_ratio: f32,
    floor: f32,
    fine_floor: f32,
    sigma: f32,
    z: f32,
    slack: f32,
    full_scale: f32,
}

/// |order residual| of the seeds in 1024 bins over [0, π]: the median without storing them.
#[derive(Clone)]
struct ResidualHistogram([u32; 1024]);

impl Default for ResidualHistogram {
    fn default() -> Self {
        ResidualHistogram([0; 1024])
    }
}

impl ResidualHistogram {
    /// The bin of residual `e` (saturating: NaN in bin 0, beyond π in the last).
    #[inline(always)]
    fn bin(e: f32) -> u32 {
        ((e.abs() * (1024.0 / std::f32::consts::PI)) as u32).min(1023)
    }

    #[cfg(test)]
    fn push(&mut self, e: f32) {
        self.0[Self::bin(e) as usize] += 1;
    }

    fn add(&mut self, o: &ResidualHistogram) {
        for (a, b) in self.0.iter_mut().zip(o.0.iter()) {
            *a += b;
        }
    }

    fn median(&self) -> f32 {
        let n: u64 = self.0.iter().map(|&c| c as u64).sum();
        let mut seen = 0u64;
        for (i, &c) in self.0.iter().enumerate() {
            seen += c as u64;
            if n > 0 && 2 * seen >= n {
                return (i as f32 + 0.5) * std::f32::consts::PI / 1024.0;
            }
        }
        0.0
    }
}

/// Signed order residuals of the seeds in 512 bins over [−π, π], per transition: their median
/// without storing them.
#[derive(Clone)]
struct SignedHistogram(Vec<[u32; 512]>);

impl SignedHistogram {
    fn new(transitions: usize) -> SignedHistogram {
        SignedHistogram(vec![[0; 512]; transitions])
    }

    /// The bin of residual `e` (saturating: NaN and below −π in bin 0, beyond π in the last).
    #[inline(always)]
    fn bin(e: f32) -> u32 {
        (((e + std::f32::consts::PI) * (512.0 / TAU)) as u32).min(511)
    }

    #[cfg(test)]
    fn push(&mut self, k: usize, e: f32) {
        self.0[k][Self::bin(e) as usize] += 1;
    }

    fn add(&mut self, o: &SignedHistogram) {
        for (a, b) in self.0.iter_mut().zip(&o.0) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }

    /// The median of transition `k`, interpolated within its bin (0 when empty).
    fn median(&self, k: usize) -> f32 {
        let h = &self.0[k];
        let n: u64 = h.iter().map(|&c| c as u64).sum();
        if n == 0 {
            return 0.0;
        }
        let mut seen = 0u64;
        for (i, &c) in h.iter().enumerate() {
            if c > 0 && 2 * (seen + c as u64) >= n {
                let frac = (n as f64 / 2.0 - seen as f64) / c as f64;
                return ((i as f64 + frac) * (TAU as f64 / 512.0)) as f32 - std::f32::consts::PI;
            }
            seen += c as u64;
        }
        0.0
    }
}

/// Classifies one measured row: modulation rules per level, then temporal unwrapping with a
/// per-pixel order test. At the transition k → k+1 the prediction `r·Φ_k` has noise
/// `σ_pred = σ·√(r²·(2/N_k)/B_k² + (2/N_{k+1})/B_{k+1}²)`; rounding picks the order, and the pixel
/// keeps it (a seed) only if `|e| ≤ min(2π − z·σ_pred, z·σ_pred + slack)`: a wrong order then
/// lies ≥ z·σ_pred away (the first bound), and a precise prediction that misses is flagged
/// inconsistent (the second). A pixel whose prediction is too noisy for either becomes a
/// candidate for growth; a grown value must then agree with its own prediction within 3σ_pred
/// (infinite when an earlier transition was already untrusted, since the last prediction then
/// rests on a guessed order). Writes the absolute fine phase of seeds into `abs`; returns the
/// row's candidates and the seeds' residual histogram.
fn classify_row(
    level: crate::simd::Level,
    sc: &mut RowScratch,
    levels: &[LevelTable],
    rules: &Rules,
    row: usize,
    state: &mut [u8],
    abs: &mut [f32],
) -> (Vec<Candidate>, ResidualHistogram, SignedHistogram) {
    unwrap_row(level, sc, levels, rules);
    let nl = levels.len();
    let w = state.len();
    let mut candidates = Vec::new();
    let mut hist = ResidualHistogram::default();
    let mut signed = SignedHistogram::new(nl.saturating_sub(1));
    let last = &sc.residual[nl - 1][..w];
    for col in 0..w {
        let st = sc.state[col] as u8;
        state[col] = st;
        match st {
            SEED => {
                abs[col] = sc.abs[col];
                hist.0[sc.residual_bin[col] as usize] += 1;
                for (h, bins) in signed.0.iter_mut().zip(&sc.signed_bin[1..nl]) {
                    h[bins[col] as usize] += 1;
                }
            }
            CANDIDATE => candidates.push(Candidate {
                index: (row * w + col) as u32,
                wrapped: sc.phase[nl - 1][col],
                predicted: sc.abs[col] + if nl > 1 { last[col] } else { 0.0 },
                tolerance: sc.tolerance[col],
            }),
            _ => {}
        }
    }
    (candidates, hist, signed)
}

crate::simd::dispatch! {
    /// [`unwrap_row_body`] compiled for `level` (identical results at every level).
    fn unwrap_row(sc: &mut RowScratch, levels: &[LevelTable], rules: &Rules) => unwrap_row_body
}

/// [`classify_row`]'s arithmetic over a whole row at once, branch-free so it vectorises: every
/// transition's order, residual and σ_pred for every pixel (masked pixels' values are computed
/// and ignored), then each pixel's state from the rules in their order of precedence. The same
/// operations in the same order as [`classify_row_reference`]'s pixel loop, so the same bits.
#[inline(always)]
fn unwrap_row_body(sc: &mut RowScratch, levels: &[LevelTable], rules: &Rules) {
    let nl = levels.len();
    let w = sc.abs.len();
    // Bits per pixel: an inconsistent transition, a transition whose order is not trusted, one
    // of those before the last transition.
    const INCONSISTENT_BIT: u32 = 1;
    const UNTRUSTED_BIT: u32 = 2;
    const UNTRUSTED_EARLY_BIT: u32 = 4;
    const UNLIT_BIT: u32 = 8;
    let (a, flags) = (&mut sc.abs[..w], &mut sc.state[..w]);
    for ((a, f), &p) in a.iter_mut().zip(flags.iter_mut()).zip(&sc.phase[0][..w]) {
        *a = if p < 0.0 { p + TAU } else { p };
        *f = 0;
    }
    let tol = &mut sc.tolerance[..w];
    tol.iter_mut().for_each(|t| *t = f32::INFINITY);
    for k in 1..nl {
        let l = &levels[k];
        let r = l.ratio_to_previous;
        let c_prev = l.ratio_to_previous.powi(2) * levels[k - 1].two_over_n;
        let c_this = l.two_over_n;
        let early = if k < nl - 1 { UNTRUSTED_EARLY_BIT } else { 0 };
        let is_last = k == nl - 1;
        let (p, bk, bn) = (
            &sc.phase[k][..w],
            &sc.modulation[k - 1][..w],
            &sc.modulation[k][..w],
        );
        let res = &mut sc.residual[k][..w];
        let sbin = &mut sc.signed_bin[k][..w];
        for i in 0..w {
            let pred = a[i] * r;
            let next = p[i] + TAU * round_small((pred - p[i]) * (1.0 / TAU));
            let e = pred - next;
            let g = c_prev / (bk[i] * bk[i]) + c_this / (bn[i] * bn[i]);
            let sp = rules.sigma * g.sqrt();
            let trust = TAU - rules.z * sp;
            let consistent = rules.z * sp + rules.slack;
            let inconsistent = e.abs() > consistent && consistent < trust;
            let untrusted = e.abs() > trust.min(consistent);
            flags[i] |= if inconsistent { INCONSISTENT_BIT } else { 0 }
                | if untrusted { UNTRUSTED_BIT | early } else { 0 };
            if is_last {
                tol[i] = if flags[i] & UNTRUSTED_EARLY_BIT == 0 {
                    3.0 * sp
                } else {
                    f32::INFINITY
                };
            }
            res[i] = e;
            sbin[i] = SignedHistogram::bin(e);
            a[i] = next;
        }
    }
    let last = &sc.residual[nl - 1][..w];
    for (b, &e) in sc.residual_bin[..w].iter_mut().zip(last) {
        *b = if nl > 1 { ResidualHistogram::bin(e) } else { 0 };
    }
    for m in &sc.modulation[..nl] {
        for (f, &b) in flags.iter_mut().zip(&m[..w]) {
            *f |= if b < rules.floor { UNLIT_BIT } else { 0 };
        }
    }
    let fine = &sc.modulation[nl - 1][..w];
    let coarse = &sc.modulation[0][..w];
    let (hi, rv) = (&sc.hi[..w], &sc.residual_var[..w]);
    for i in 0..w {
        let f = flags[i];
        let mut st = if f & INCONSISTENT_BIT != 0 {
            INCONSISTENT
        } else if f & UNTRUSTED_BIT != 0 {
            CANDIDATE
        } else {
            SEED
        };
        if nl > 1 && fine[i] < rules.min_ratio * coarse[i] {
            st = WASHED_OUT;
        }
        if rv[i] > rules.max_residual_var {
            st = INCONSISTENT_FRAMES;
        }
        if fine[i] < rules.fine_floor {
            st = LOW_MODULATION;
        }
        if f & UNLIT_BIT != 0 {
            st = UNLIT;
        }
        if hi[i] >= rules.full_scale {
            st = SATURATED;
        }
        flags[i] = st as u32;
    }
}

/// [`classify_row`] pixel by pixel, as it was first written: the definition the fast path is
/// tested against.
#[cfg(test)]
fn classify_row_reference(
    sc: &RowScratch,
    levels: &[LevelTable],
    rules: &Rules,
    row: usize,
    state: &mut [u8],
    abs: &mut [f32],
) -> (Vec<Candidate>, ResidualHistogram, SignedHistogram) {
    let nl = levels.len();
    let w = state.len();
    let mut candidates = Vec::new();
    let mut hist = ResidualHistogram::default();
    let mut signed = SignedHistogram::new(nl.saturating_sub(1));
    let mut residuals = [0f32; crate::limits::MAX_LEVELS];
    for col in 0..w {
        let b = |k: usize| sc.modulation[k][col];
        if sc.hi[col] >= rules.full_scale {
            state[col] = SATURATED;
            continue;
        }
        if (0..nl).any(|k| b(k) < rules.floor) {
            state[col] = UNLIT;
            continue;
        }
        if b(nl - 1) < rules.fine_floor {
            state[col] = LOW_MODULATION;
            continue;
        }
        if sc.residual_var[col] > rules.max_residual_var {
            state[col] = INCONSISTENT_FRAMES;
            continue;
        }
        if nl > 1 && b(nl - 1) < rules.min_ratio * b(0) {
            state[col] = WASHED_OUT;
            continue;
        }
        let mut a = sc.phase[0][col];
        if a < 0.0 {
            a += TAU;
        }
        let (mut st, mut e_last, mut tol) = (SEED, 0.0, f32::INFINITY);
        for k in 1..nl {
            let l = &levels[k];
            let p = sc.phase[k][col];
            let pred = a * l.ratio_to_previous;
            let next = p + TAU * round_small((pred - p) * (1.0 / TAU));
            let e = pred - next;
            let (bk, bn) = (b(k - 1), b(k));
            let g = l.ratio_to_previous.powi(2) * levels[k - 1].two_over_n / (bk * bk)
                + l.two_over_n / (bn * bn);
            let sp = rules.sigma * g.sqrt();
            let trust = TAU - rules.z * sp;
            let consistent = rules.z * sp + rules.slack;
            residuals[k] = e;
            if e.abs() > consistent && consistent < trust {
                st = INCONSISTENT;
                break;
            }
            if k == nl - 1 {
                e_last = e;
                if st == SEED {
                    tol = 3.0 * sp;
                }
            }
            if e.abs() > trust.min(consistent) {
                st = CANDIDATE;
            }
            a = next;
        }
        state[col] = st;
        match st {
            SEED => {
                abs[col] = a;
                hist.push(e_last);
                for (k, e) in residuals.iter().enumerate().take(nl).skip(1) {
                    signed.push(k - 1, *e);
                }
            }
            CANDIDATE => candidates.push(Candidate {
                index: (row * w + col) as u32,
                wrapped: sc.phase[nl - 1][col],
                predicted: a + e_last,
                tolerance: tol,
            }),
            _ => {}
        }
    }
    (candidates, hist, signed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::phase::PatternLevel;

    /// Frames of a `w`×`h` ramp whose fringe amplitude falls from full to nothing across each
    /// row (so every rule fires somewhere: unlit, low modulation, washed out, untrusted and
    /// inconsistent orders), with noise, a saturated band and, every 7th pixel, the middle
    /// level's frames of a point a third of a period away; on row 5 the finest level's fringes
    /// are faint against the coarsest's.
    fn graded_frames(schedule: &PatternSchedule, w: usize, h: usize) -> Vec<Vec<u16>> {
        let mut next = crate::algo::test_shapes::uniform(0x9e37_79b9_7f4a_7c15);
        let first = schedule.levels[0].steps as usize;
        let middle = first..first + schedule.levels.get(1).map_or(0, |l| l.steps as usize);
        let finest = schedule.frame_count() - schedule.levels.last().unwrap().steps as usize;
        schedule
            .patterns()
            .iter()
            .enumerate()
            .map(|(n, p)| {
                (0..w * h)
                    .map(|i| {
                        let (c, r) = (i % w, i / w);
                        let mut amplitude = 1.0 - c as f64 / w as f64;
                        if r == 5 && n >= finest && schedule.levels.len() > 1 {
                            amplitude *= 0.15; // washed out
                        }
                        let off = if middle.contains(&n) && i % 7 == 0 {
                            912.0 / 24.0
                        } else {
                            0.0
                        };
                        let coord = 40.0 + c as f64 * 2.1 + r as f64 + off;
                        let v = 2000.0
                            + amplitude * 30000.0 * p.intensity(coord, 912.0)
                            + 1000.0 * next();
                        let v = if r == 3 && c % 5 == 0 { 70000.0 } else { v };
                        v.round().min(65535.0) as u16
                    })
                    .collect()
            })
            .collect()
    }

    /// The row-at-once classification equals the pixel-by-pixel definition bit for bit at every
    /// SIMD level: states, seeds' absolute phases, candidates and both histograms, for three
    /// schedules (3 levels of 4 steps; 2 levels of 3 steps, so no phase-shift residual; one
    /// level).
    #[test]
    fn classify_row_equals_the_pixel_by_pixel_definition() {
        let level = |periods: f64, steps: u32| PatternLevel { periods, steps };
        let schedules = [
            PatternSchedule::default(),
            PatternSchedule {
                levels: vec![level(1.0, 3), level(12.0, 3)],
                ..PatternSchedule::default()
            },
            PatternSchedule {
                levels: vec![level(1.0, 5)],
                ..PatternSchedule::default()
            },
        ];
        for schedule in &schedules {
            let (w, h) = (333usize, 9usize);
            let frames = graded_frames(schedule, w, h);
            let levels = level_tables(schedule);
            let nl = levels.len();
            let dof = residual_dof(&levels);
            let sigma = 300.0f32;
            let rules = Rules {
                max_residual_var: if dof > 0 {
                    4.0 * sigma * sigma
                } else {
                    f32::INFINITY
                },
                min_ratio: 0.2,
                floor: 655.0,
                fine_floor: 1200.0,
                sigma,
                z: 6.0,
                slack: 0.5,
                full_scale: 65535.0,
            };
            let mut seen = [0usize; 10];
            for simd in crate::simd::available() {
                let mut sc = RowScratch::new(nl, w);
                for row in 0..h {
                    let rows: Vec<&[u16]> =
                        frames.iter().map(|f| &f[row * w..(row + 1) * w]).collect();
                    measure_row(simd, &rows, &levels, &mut sc, None);
                    let (mut state, mut abs) = (vec![0u8; w], vec![f32::NAN; w]);
                    let (mut state_ref, mut abs_ref) = (vec![0u8; w], vec![f32::NAN; w]);
                    let (c, hist, signed) =
                        classify_row(simd, &mut sc, &levels, &rules, row, &mut state, &mut abs);
                    let (c_ref, hist_ref, signed_ref) = classify_row_reference(
                        &sc,
                        &levels,
                        &rules,
                        row,
                        &mut state_ref,
                        &mut abs_ref,
                    );
                    assert_eq!(state, state_ref, "{} row {row}", simd.name());
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&abs), bits(&abs_ref), "{} row {row}", simd.name());
                    let cand = |c: &[Candidate]| {
                        c.iter()
                            .map(|c| {
                                let b = [c.wrapped, c.predicted, c.tolerance].map(f32::to_bits);
                                (c.index, b)
                            })
                            .collect::<Vec<_>>()
                    };
                    assert_eq!(cand(&c), cand(&c_ref), "{} row {row}", simd.name());
                    assert_eq!(hist.0, hist_ref.0, "{} row {row}", simd.name());
                    assert_eq!(signed.0, signed_ref.0, "{} row {row}", simd.name());
                    for &s in &state {
                        seen[s as usize] += 1;
                    }
                }
            }
            // The frames reach every rule the schedule has.
            let mut expected = vec![SEED, UNLIT, LOW_MODULATION, SATURATED];
            if nl > 1 {
                expected.extend([CANDIDATE, INCONSISTENT, WASHED_OUT]);
            }
            if dof > 0 {
                expected.push(INCONSISTENT_FRAMES);
            }
            for s in expected {
                assert!(seen[s as usize] > 0, "no pixel in state {s}: {seen:?}");
            }
        }
    }
}
