//! Decode metrics against per-pixel ground truth (DESIGN.md, "Metrics").

use super::camera::Pinhole;
use super::phase::PhaseMap;
use super::triangulate::CameraPoints;
use serde::Serialize;

/// Per-pixel truth of one camera, as plain slices (the simulator fills them).
pub struct PixelTruth<'a> {
    /// Whether the camera and the projector both see the pixel's surface point.
    pub seen: &'a dyn Fn(usize) -> bool,
    /// True projector coordinate along the encoded axis, pixels.
    pub coord: &'a dyn Fn(usize) -> f32,
    /// True surface point, world mm.
    pub point: &'a [[f32; 3]],
    /// Base-surface normal under it.
    pub base_normal: &'a [[f32; 3]],
    /// True ridge height above the base, mm.
    pub height: &'a [f32],
}

/// How well one camera decoded.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DecodeMetrics {
    /// Pixels whose surface point both the camera and the projector see.
    pub pixels_seen: usize,
    /// Of those, the pixels decoded.
    pub pixels_decoded: usize,
    pub decoded_fraction: f64,
    /// Pixels decoded although truth says nothing is seen there.
    pub decoded_unseen: usize,
    pub proj_coord_rms_px: f64,
    pub proj_coord_max_px: f64,
    /// Decoded pixels whose coordinate is off by more than half the finest fringe period.
    pub fringe_order_errors: usize,
    pub depth_rms_um: f64,
    pub depth_max_um: f64,
    /// Least-squares ratio of the ridge height seen in the cloud to the true ridge height
    /// (1 = ridges recovered at full amplitude, 0 = smoothed away).
    pub ridge_amplitude_ratio: f64,
}

/// Compares a camera's phase map and points with truth. `finest_period_px` is the size of one
/// fringe-order error.
pub fn decode_metrics(
    camera: &Pinhole,
    phase: &PhaseMap,
    points: &CameraPoints,
    truth: &PixelTruth,
    finest_period_px: f64,
) -> DecodeMetrics {
    let mut m = DecodeMetrics::default();
    let (mut se_c, mut se_d, mut hh, mut hm) = (0f64, 0f64, 0f64, 0f64);
    let mut n_points = 0usize;
    for i in 0..phase.coord.len() {
        let seen = (truth.seen)(i);
        let c = phase.coord[i];
        m.pixels_seen += seen as usize;
        if !c.is_finite() {
            continue;
        }
        if !seen {
            m.decoded_unseen += 1;
            continue;
        }
        m.pixels_decoded += 1;
        let e = (c - (truth.coord)(i)).abs() as f64;
        se_c += e * e;
        m.proj_coord_max_px = m.proj_coord_max_px.max(e);
        if e > 0.5 * finest_period_px {
            m.fringe_order_errors += 1;
        }
        let Some(p) = points.get(i) else { continue };
        let t = truth.point[i];
        let tv = nalgebra::Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64);
        let dz = (camera.to_device(&p).z - camera.to_device(&tv).z) * 1000.0;
        se_d += dz * dz;
        m.depth_max_um = m.depth_max_um.max(dz.abs());
        n_points += 1;
        let n = truth.base_normal[i];
        let dn = (p - tv).dot(&nalgebra::Vector3::new(
            n[0] as f64,
            n[1] as f64,
            n[2] as f64,
        ));
        let h = truth.height[i] as f64;
        hh += h * h;
        hm += (h + dn) * h;
    }
    if m.pixels_seen > 0 {
        m.decoded_fraction = m.pixels_decoded as f64 / m.pixels_seen as f64;
    }
    if m.pixels_decoded > 0 {
        m.proj_coord_rms_px = (se_c / m.pixels_decoded as f64).sqrt();
    }
    if n_points > 0 {
        m.depth_rms_um = (se_d / n_points as f64).sqrt();
    }
    if hh > 0.0 {
        m.ridge_amplitude_ratio = hm / hh;
    }
    m
}

/// Pools several cameras' metrics (RMS pooled by pixel count, maxima and counts combined).
pub fn pool(all: &[DecodeMetrics]) -> DecodeMetrics {
    let mut m = DecodeMetrics::default();
    let (mut c2, mut d2, mut amp) = (0.0, 0.0, 0.0);
    for a in all {
        m.pixels_seen += a.pixels_seen;
        m.pixels_decoded += a.pixels_decoded;
        m.decoded_unseen += a.decoded_unseen;
        m.fringe_order_errors += a.fringe_order_errors;
        m.proj_coord_max_px = m.proj_coord_max_px.max(a.proj_coord_max_px);
        m.depth_max_um = m.depth_max_um.max(a.depth_max_um);
        let n = a.pixels_decoded as f64;
        c2 += a.proj_coord_rms_px.powi(2) * n;
        d2 += a.depth_rms_um.powi(2) * n;
        amp += a.ridge_amplitude_ratio * n;
    }
    if m.pixels_seen > 0 {
        m.decoded_fraction = m.pixels_decoded as f64 / m.pixels_seen as f64;
    }
    if m.pixels_decoded > 0 {
        let n = m.pixels_decoded as f64;
        m.proj_coord_rms_px = (c2 / n).sqrt();
        m.depth_rms_um = (d2 / n).sqrt();
        m.ridge_amplitude_ratio = amp / n;
    }
    m
}

/// Unwrap distortion over grid pairs (DESIGN.md): `|d_2D − d_geo| / d_geo`.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DistortionMetrics {
    /// Pairs compared (both points mapped).
    pub pairs: usize,
    /// Grid points the unwrap could not map (off the scan).
    pub unmapped_points: usize,
    /// Mean over all pairs, against base-surface geodesics.
    pub all_pairs: f64,
    /// Mean over pairs closer than 3 mm (geodesic).
    pub local_pairs: f64,
    pub local_pair_count: usize,
    /// The thesis's variant: against 3D Euclidean distances, all pairs.
    pub euclidean_all_pairs: f64,
    /// The print's scale against the surface: the least-squares factor `Σ d_2D·d_geo / Σ d_geo²`
    /// over all pairs (1 = millimetres kept).
    pub scale: f64,
}

/// Distortion of 2D positions `uw` of grid points against geodesics from `sources`.
pub fn grid_distortion(
    sources: &[usize],
    geodesic: &[Vec<f64>],
    pos3d: &[[f64; 3]],
    uw: &[[f64; 2]],
) -> DistortionMetrics {
    let mut m = DistortionMetrics {
        unmapped_points: uw.iter().filter(|p| !p[0].is_finite()).count(),
        ..Default::default()
    };
    let (mut all, mut local, mut euc, mut dg, mut gg) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (k, &i) in sources.iter().enumerate() {
        for j in 0..uw.len() {
            let g = geodesic[k][j];
            if j == i || g.is_nan() || g <= 1e-6 || !uw[i][0].is_finite() || !uw[j][0].is_finite() {
                continue;
            }
            let d2 = (uw[i][0] - uw[j][0]).hypot(uw[i][1] - uw[j][1]);
            let d3 = ((0..3)
                .map(|c| (pos3d[i][c] - pos3d[j][c]).powi(2))
                .sum::<f64>())
            .sqrt();
            all += (d2 - g).abs() / g;
            dg += d2 * g;
            gg += g * g;
            euc += (d2 - d3).abs() / d3;
            m.pairs += 1;
            if g < 3.0 {
                local += (d2 - g).abs() / g;
                m.local_pair_count += 1;
            }
        }
    }
    if m.pairs > 0 {
        m.all_pairs = all / m.pairs as f64;
        m.euclidean_all_pairs = euc / m.pairs as f64;
        m.scale = dg / gg;
    }
    if m.local_pair_count > 0 {
        m.local_pairs = local / m.local_pair_count as f64;
    }
    m
}

/// Normalised cross-correlation of two equally long samples (NaN pairs skipped).
pub fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let pairs: Vec<(f64, f64)> = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (*x, *y))
        .collect();
    let n = pairs.len() as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let (ma, mb) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in pairs {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

/// The dominant ridge period (mm) of a print signal in a square window of `size_mm` centred at
/// print-frame `(u, w)` mm: the direction across the ridges from the window's structure tensor,
/// then the peak of the windowed power spectrum along that direction (±10°), over periods
/// 0.3–0.8 mm, refined by a parabola through the peak. `None` if the window leaves the print.
pub fn ridge_period_mm(
    print: &crate::algo::unwrap::Print,
    centre: [f64; 2],
    size_mm: f64,
) -> Option<f64> {
    let k = print.px_per_mm();
    let half = (0.5 * size_mm * k) as isize;
    let (cx, cy) = (
        ((centre[0] - print.origin_mm[0]) * k) as isize,
        ((centre[1] - print.origin_mm[1]) * k) as isize,
    );
    let w = print.width as isize;
    let at = |x: isize, y: isize| -> Option<f64> {
        if x < 0 || y < 0 || x >= w || y >= print.height as isize {
            return None;
        }
        let v = print.signal[(y * w + x) as usize];
        v.is_finite().then_some(v as f64)
    };
    let (mut jxx, mut jxy, mut jyy) = (0.0, 0.0, 0.0);
    let mut samples = Vec::new();
    for y in cy - half..cy + half {
        for x in cx - half..cx + half {
            let v = at(x, y)?;
            let gx = 0.5 * (at(x + 1, y)? - at(x - 1, y)?);
            let gy = 0.5 * (at(x, y + 1)? - at(x, y - 1)?);
            jxx += gx * gx;
            jxy += gx * gy;
            jyy += gy * gy;
            // A Hann window against leakage from the window's edges.
            let (fx, fy) = (
                (x - cx + half) as f64 / (2 * half) as f64,
                (y - cy + half) as f64 / (2 * half) as f64,
            );
            let wgt = (std::f64::consts::PI * fx).sin().powi(2)
                * (std::f64::consts::PI * fy).sin().powi(2);
            samples.push(((x - cx) as f64 / k, (y - cy) as f64 / k, v * wgt));
        }
    }
    let across = 0.5 * (2.0 * jxy).atan2(jxx - jyy);
    let step = 0.002;
    let periods: Vec<f64> = (0..=250).map(|i| 0.3 + i as f64 * step).collect();
    let power: Vec<f64> = periods
        .iter()
        .map(|&p| {
            (-2..=2)
                .map(|a| {
                    let th = across + (a as f64 * 5.0).to_radians();
                    let (kx, ky) = (
                        std::f64::consts::TAU / p * th.cos(),
                        std::f64::consts::TAU / p * th.sin(),
                    );
                    let (mut re, mut im) = (0.0, 0.0);
                    for &(x, y, v) in &samples {
                        let (sn, cs) = (kx * x + ky * y).sin_cos();
                        re += v * cs;
                        im += v * sn;
                    }
                    re * re + im * im
                })
                .sum()
        })
        .collect();
    let i = (1..power.len() - 1).max_by(|&a, &b| power[a].total_cmp(&power[b]))?;
    let (a, b, c) = (power[i - 1], power[i], power[i + 1]);
    let denom = a - 2.0 * b + c;
    let shift = if denom.abs() > 0.0 {
        (0.5 * (a - c) / denom).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    Some(periods[i] + shift * step)
}
