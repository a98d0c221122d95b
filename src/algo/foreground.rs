//! The print's foreground: which pixels of print.png are finger, as an AFIS expects it — one
//! region, a smooth boundary, no holes.
//!
//! The rasterised unwrap covers the print unevenly: cells the scan did not reach leave holes
//! (1.5–2.2% of the pixels inside a print were plain white), and the border is ragged at cell
//! scale, which a minutiae detector reads as ridge endings. The foreground is the covered
//! indicator smoothed by a Gaussian of σ = `smooth_px` and thresholded at ½, then closed and
//! opened with a disc of radius σ (exact Euclidean distance transforms, Felzenszwalb &
//! Huttenlocher 2012), so no notch or spur sharper than that radius survives (the Gaussian alone
//! left some where coverage had a wedge missing); its largest 4-connected region, with every
//! hole (background not reachable from the image border) filled. The raster's own edge is not
//! background to these operations: a foreground cut by the print's border stays cut straight.

use super::order_growth::neighbours;
use rayon::prelude::*;
use std::collections::VecDeque;

/// The foreground mask of a `w × h` raster from the pixels `covered`.
pub fn print_foreground(covered: &[bool], w: usize, h: usize, smooth_px: f64) -> Vec<bool> {
    let c: Vec<f64> = covered.iter().map(|&b| b as u8 as f64).collect();
    let s = super::base::Smoother::unit(w, h, smooth_px.max(0.5), 0.0).smooth(&c);
    let mask: Vec<bool> = s.par_iter().map(|v| *v >= 0.5).collect();
    let r2 = smooth_px.max(0.5).powi(2);
    let dilate = |m: &[bool]| -> Vec<bool> { within(m, w, h, r2) };
    let erode = |m: &[bool]| -> Vec<bool> {
        let bg: Vec<bool> = m.iter().map(|v| !v).collect();
        within(&bg, w, h, r2).iter().map(|&n| !n).collect()
    };
    let closed = erode(&dilate(&mask));
    let mut mask = dilate(&erode(&closed));
    keep_largest_region(&mut mask, w, h);
    fill_holes(&mut mask, w, h);
    mask
}

/// Whether each pixel's squared Euclidean distance (pixels) to the nearest `source` pixel is at
/// most `r2`: [`edt_sq`] ≤ `r2`, which is what the closing and opening ask of it, for every
/// raster (unit test). The same separable minimum, d(x, y)² = min over y′ of (y − y′)² + g(x, y′)
/// with g each row's squared distance to its nearest source, but taken only over
/// |y − y′| ≤ ⌊√r2⌋ — a farther row adds more than `r2` on its own — and row by row over whole
/// rows, so it reads contiguous memory, needs no transpose and vectorises. Every sum is of
/// integers below 2⁵³, so exact: the minimum is the transform's wherever it is ≤ `r2`.
fn within(source: &[bool], w: usize, h: usize, r2: f64) -> Vec<bool> {
    // Any value above every r2 the window could reach: a row with no source.
    const FAR: f64 = 1e20;
    let mut g = vec![FAR; w * h];
    if w == 0 || h == 0 {
        return Vec::new();
    }
    g.par_chunks_mut(w)
        .zip(source.par_chunks(w))
        .for_each(|(row, src)| {
            if src.contains(&true) {
                nearest_in_row(src, row);
            }
        });
    let reach = r2.max(0.0).sqrt().floor().min(h as f64) as usize;
    let mut out = vec![false; w * h];
    out.par_chunks_mut(w).enumerate().for_each_init(
        || vec![0f64; w],
        |best, (y, out)| {
            best.copy_from_slice(&g[y * w..(y + 1) * w]);
            for dy in 1..=reach {
                let d2 = (dy * dy) as f64;
                let mut take = |yy: usize| {
                    for (b, &v) in best.iter_mut().zip(&g[yy * w..(yy + 1) * w]) {
                        let c = v + d2;
                        *b = if c < *b { c } else { *b };
                    }
                };
                if y >= dy {
                    take(y - dy);
                }
                if y + dy < h {
                    take(y + dy);
                }
            }
            for (o, &b) in out.iter_mut().zip(best.iter()) {
                *o = b <= r2;
            }
        },
    );
    out
}

/// Squared Euclidean distance (pixels) from every pixel to the nearest `source` pixel of the
/// raster (1e20 where there is none): the exact separable transform, a lower envelope of
/// parabolas per row, then per column (the columns as rows of the transposed raster, so both
/// passes read contiguous memory; each pixel's arithmetic is the same in either layout). The
/// definition [`within`] is tested against.
#[cfg(test)]
fn edt_sq(source: &[bool], w: usize, h: usize) -> Vec<f64> {
    const FAR: f64 = 1e20;
    let mut g: Vec<f64> = source.iter().map(|&b| if b { 0.0 } else { FAR }).collect();
    if w == 0 || h == 0 {
        return g;
    }
    // The row pass on the binary source: where a row has a source pixel the lower envelope is
    // the nearest source's parabola, so each pixel's value is its squared distance to the
    // nearest source in the row, found by two scans (the same value Dt1d computes:
    // (q − p)² + 0, exact integers). A row without one keeps Dt1d's own envelope of the FAR
    // parabolas (which rounds, so it is not recomputed another way).
    g.par_chunks_mut(w).zip(source.par_chunks(w)).for_each_init(
        || Dt1d::new(w),
        |dt, (row, src)| {
            if src.contains(&true) {
                nearest_in_row(src, row);
            } else {
                dt.transform(row);
            }
        },
    );
    let mut t = transpose(&g, w, h);
    t.par_chunks_mut(h)
        .for_each_init(|| Dt1d::new(h), |dt, row| dt.transform(row));
    transpose(&t, h, w)
}

/// `out[q]` = the squared distance from `q` to the nearest `true` of `src` (which has one).
fn nearest_in_row(src: &[bool], out: &mut [f64]) {
    let mut last = None;
    for (q, (o, &s)) in out.iter_mut().zip(src).enumerate() {
        if s {
            last = Some(q);
        }
        *o = last.map_or(f64::INFINITY, |p| (q - p) as f64);
    }
    let mut next = None;
    for (q, (o, &s)) in out.iter_mut().zip(src).enumerate().rev() {
        if s {
            next = Some(q);
        }
        let d = next.map_or(f64::INFINITY, |p| (p - q) as f64).min(*o);
        *o = d * d;
    }
}

/// The `w × h` row-major raster `a` as `h × w`, in tiles (rows of tiles in parallel).
#[cfg(test)]
fn transpose(a: &[f64], w: usize, h: usize) -> Vec<f64> {
    const TILE: usize = 32;
    let mut out = vec![0.0; a.len()];
    // Output rows x0..x0 + TILE (input columns) per task.
    out.par_chunks_mut(TILE * h)
        .enumerate()
        .for_each(|(tx, block)| {
            let x0 = tx * TILE;
            let xs = block.len() / h.max(1);
            for y0 in (0..h).step_by(TILE) {
                for y in y0..(y0 + TILE).min(h) {
                    for dx in 0..xs {
                        block[dx * h + y] = a[y * w + x0 + dx];
                    }
                }
            }
        });
    out
}

/// One dimension of [`edt_sq`]: d(p) = min_q (p − q)² + f(q), with its buffers kept between
/// rows.
#[cfg(test)]
struct Dt1d {
    d: Vec<f64>,
    v: Vec<usize>,
    z: Vec<f64>,
}

#[cfg(test)]
impl Dt1d {
    fn new(n: usize) -> Dt1d {
        Dt1d {
            d: vec![0.0; n],
            v: vec![0; n],
            z: vec![0.0; n + 1],
        }
    }

    /// Replaces `f` by its transform.
    fn transform(&mut self, f: &mut [f64]) {
        let n = f.len();
        let (d, v, z) = (&mut self.d[..n], &mut self.v[..n], &mut self.z[..n + 1]);
        let mut k = 0usize;
        v[0] = 0;
        z[0] = f64::NEG_INFINITY;
        z[1] = f64::INFINITY;
        let meet = |q: usize, p: usize| {
            ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * q as f64 - 2.0 * p as f64)
        };
        for q in 1..n {
            let mut s = meet(q, v[k]);
            while s <= z[k] {
                k -= 1;
                s = meet(q, v[k]);
            }
            k += 1;
            v[k] = q;
            z[k] = s;
            z[k + 1] = f64::INFINITY;
        }
        k = 0;
        for (q, dq) in d.iter_mut().enumerate() {
            while z[k + 1] < q as f64 {
                k += 1;
            }
            let p = v[k];
            *dq = (q as f64 - p as f64).powi(2) + f[p];
        }
        f.copy_from_slice(d);
    }
}

/// Keeps the largest 4-connected region of `true` pixels.
fn keep_largest_region(mask: &mut [bool], w: usize, h: usize) {
    let mut label = vec![0u32; mask.len()];
    let (mut best, mut best_size, mut next) = (0u32, 0usize, 1u32);
    let mut queue = VecDeque::new();
    for start in 0..mask.len() {
        if !mask[start] || label[start] != 0 {
            continue;
        }
        let mut size = 0;
        label[start] = next;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            size += 1;
            for j in neighbours(i, w, h) {
                if mask[j] && label[j] == 0 {
                    label[j] = next;
                    queue.push_back(j);
                }
            }
        }
        if size > best_size {
            (best, best_size) = (next, size);
        }
        next += 1;
    }
    for (m, l) in mask.iter_mut().zip(&label) {
        *m = *m && *l == best;
    }
}

/// Sets every background pixel not 4-connected to the image border.
fn fill_holes(mask: &mut [bool], w: usize, h: usize) {
    let mut outside = vec![false; mask.len()];
    let mut queue = VecDeque::new();
    for i in 0..mask.len() {
        let (r, c) = (i / w, i % w);
        if (r == 0 || c == 0 || r + 1 == h || c + 1 == w) && !mask[i] {
            outside[i] = true;
            queue.push_back(i);
        }
    }
    while let Some(i) = queue.pop_front() {
        for j in neighbours(i, w, h) {
            if !mask[j] && !outside[j] {
                outside[j] = true;
                queue.push_back(j);
            }
        }
    }
    for (m, o) in mask.iter_mut().zip(&outside) {
        *m = !*o;
    }
}

/// Fills `values` (NaN where unknown) at the `mask` pixels that have none, by normalised
/// Gaussian smoothing of the known ones at doubling widths from `sigma_px`, so a hole takes the
/// local mean level of its surroundings.
pub fn fill_in(values: &mut [f64], mask: &[bool], w: usize, h: usize, sigma_px: f64) {
    let mut sigma = sigma_px.max(1.0);
    for _ in 0..8 {
        if !values.iter().zip(mask).any(|(v, m)| *m && !v.is_finite()) {
            return;
        }
        let known: Vec<f64> = values.iter().map(|v| v.is_finite() as u8 as f64).collect();
        let vals: Vec<f64> = values
            .iter()
            .map(|v| if v.is_finite() { *v } else { 0.0 })
            .collect();
        let s = super::base::normalised_smooth(&vals, &known, w, h, sigma, 1e-6);
        for ((v, m), f) in values.iter_mut().zip(mask).zip(&s) {
            if *m && !v.is_finite() && f.is_finite() {
                *v = *f;
            }
        }
        sigma *= 2.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A disk with pepper holes, a ragged rim and a stray island: one smooth region, no holes.
    #[test]
    fn holes_filled_rim_smoothed_islands_dropped() {
        let (w, h) = (120usize, 100usize);
        let covered: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 60.0, (i / w) as f64 - 50.0);
                let r = (x * x + y * y).sqrt();
                let ragged = 35.0 + 2.0 * ((x * 7.0).sin() + (y * 5.0).cos());
                let hole = (i * 2_654_435_761) % 97 == 0 || (x - 5.0).hypot(y) < 4.0;
                let island = (x - 55.0).abs() < 2.0 && (y - 45.0).abs() < 2.0;
                (r < ragged && !hole) || island
            })
            .collect();
        let m = print_foreground(&covered, w, h, 2.0);
        for (i, &fg) in m.iter().enumerate() {
            let (x, y) = ((i % w) as f64 - 60.0, (i / w) as f64 - 50.0);
            let r = (x * x + y * y).sqrt();
            if r < 30.0 {
                assert!(fg, "hole left at ({x}, {y})");
            }
            if r > 40.0 {
                assert!(!fg, "island or rim kept at ({x}, {y})");
            }
        }
    }

    /// The distance transform with both passes by the lower envelope, as it was first written:
    /// the definition the row pass's two scans are compared with.
    fn edt_sq_reference(source: &[bool], w: usize, h: usize) -> Vec<f64> {
        let mut g: Vec<f64> = source.iter().map(|&b| if b { 0.0 } else { 1e20 }).collect();
        let pass = |rows: &mut [f64], n: usize| {
            let mut dt = Dt1d::new(n);
            rows.chunks_mut(n).for_each(|row| dt.transform(row));
        };
        pass(&mut g, w);
        let mut t = transpose(&g, w, h);
        pass(&mut t, h);
        transpose(&t, h, w)
    }

    /// Bit for bit the envelope's values, rows without a source, full rows, one column and
    /// one pixel included.
    #[test]
    fn distance_transform_equals_the_envelope_in_both_passes_bit_for_bit() {
        let mut rnd = crate::algo::test_shapes::uniform(0x51_7cc1_b727_220a);
        for (w, h, density) in [
            (97, 61, 0.02),
            (40, 33, 0.5),
            (1, 9, 0.3),
            (9, 1, 0.3),
            (1, 1, 1.0),
            (300, 7, 0.001),
        ] {
            let src: Vec<bool> = (0..w * h)
                .map(|i| (i / w) % 5 != 2 && rnd() < density || (i / w) % 7 == 3)
                .collect();
            let fast = edt_sq(&src, w, h);
            let want = edt_sq_reference(&src, w, h);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fast), bits(&want), "{w}×{h} at {density}");
        }
    }

    /// The disc test by a bounded window equals the distance transform's threshold on rasters
    /// of every density (rows and columns without a source, one row, one column, one pixel),
    /// at the radii the print uses (σ ≈ 9.8 px at 500 ppi) and at ones below a pixel.
    #[test]
    fn disc_test_equals_the_distance_transform_threshold() {
        let mut rnd = crate::algo::test_shapes::uniform(0x2d35_8dcc_aa6c_78a5);
        for (w, h, density) in [
            (97, 61, 0.02),
            (120, 90, 0.0005),
            (40, 33, 0.5),
            (1, 29, 0.1),
            (29, 1, 0.1),
            (1, 1, 1.0),
            (300, 7, 0.001),
            (64, 64, 0.0),
        ] {
            let src: Vec<bool> = (0..w * h)
                .map(|i| (i / w) % 5 != 2 && rnd() < density || (i % w) % 37 == 36 && rnd() < 0.3)
                .collect();
            let d = edt_sq(&src, w, h);
            for r2 in [0.25, 1.0, 2.0, 24.5, 96.8, 97.0, 400.0] {
                let want: Vec<bool> = d.iter().map(|v| *v <= r2).collect();
                assert_eq!(
                    within(&src, w, h, r2),
                    want,
                    "{w}×{h} at {density}, r² {r2}"
                );
            }
        }
    }

    #[test]
    fn distance_transform_is_exact() {
        let (w, h) = (37usize, 23usize);
        let src: Vec<bool> = (0..w * h).map(|i| (i * 2_654_435_761) % 53 == 0).collect();
        let d = edt_sq(&src, w, h);
        for (i, got) in d.iter().enumerate() {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let want = (0..w * h)
                .filter(|&j| src[j])
                .map(|j| ((j % w) as f64 - x).powi(2) + ((j / w) as f64 - y).powi(2))
                .fold(f64::INFINITY, f64::min);
            assert_eq!(*got, want, "pixel {i}");
        }
    }

    /// A wedge cut into the disc (narrower than the rounding disc) is closed; a spur sticking
    /// out of it is cut off; a straight edge along the raster's border stays. The Gaussian
    /// threshold alone keeps both notch and spur (coverage 0.45 and 0.55 at their middles).
    #[test]
    fn notches_and_spurs_are_rounded_away() {
        let (w, h) = (160usize, 120usize);
        let covered: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 80.0, (i / w) as f64 - 60.0);
                let r = (x * x + y * y).sqrt();
                let wedge = x > 0.0 && y.abs() < 0.1 * x; // a notch from the right, 6 px wide at x = 30
                let spur = x < -40.0 && x > -70.0 && y.abs() < 3.0;
                (r < 45.0 && !wedge) || spur || (i / w) >= h - 20
            })
            .collect();
        let m = print_foreground(&covered, w, h, 4.0);
        let at = |x: f64, y: f64| m[((y + 60.0) as usize) * w + (x + 80.0) as usize];
        assert!(at(30.0, 0.0), "the notch was not closed");
        assert!(!at(-60.0, 0.0), "the spur survived");
        assert!(
            (0..w).all(|x| m[(h - 1) * w + x]),
            "the border row was eroded"
        );
    }

    #[test]
    fn fill_in_takes_the_surrounding_level() {
        let (w, h) = (20usize, 20usize);
        let mut v: Vec<f64> = (0..w * h)
            .map(|i| {
                if (i % w).abs_diff(10) < 3 && (i / w).abs_diff(10) < 3 {
                    f64::NAN
                } else {
                    7.0
                }
            })
            .collect();
        fill_in(&mut v, &vec![true; w * h], w, h, 1.0);
        assert!(v.iter().all(|x| (x - 7.0).abs() < 1e-9), "{v:?}");
    }
}
